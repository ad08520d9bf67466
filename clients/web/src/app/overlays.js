// Marks on the shown surfaces, placed on the current tessellation: annotation pins, others'
// pointers, the incision being drawn and the incision lines (sampled between their anchors and
// projected onto the surface, so a line follows it). While a lesson step is current, only the
// marks it names are shown.

import { marksShown } from "./optypes/lesson.js";

/**
 * @typedef {import("./conference.js").App} App
 * @typedef {import("../lattice/surface.js").LatticeSurface} LatticeSurface
 * @typedef {import("./viewer.js").SurfacePoint} SurfacePoint
 */

const PIN = 0xffcc00;
const DRAFT = 0xff3b30;
const POINTER_COLORS = [0x4cc9f0, 0xf72585, 0x80ed99, 0xffa62b, 0xb388eb];
/** Points projected onto the surface between two anchors of an incision. */
const BETWEEN = 7;

/**
 * @param {[string, number, number, number]} anchor
 * @returns {SurfacePoint}
 */
const anchorPoint = (anchor) => ({ patch: anchor[1], u: anchor[2], v: anchor[3] });

export class Overlays {
  /** @param {App} app */
  constructor(app) {
    this.app = app;
    /** @type {Map<string, {key: string, points: SurfacePoint[]}>} */
    this.incisionPaths = new Map();
  }

  /** Pins, pointers and incision lines of every shown node, on the current tessellation. */
  update() {
    const app = this.app;
    const scene = app.shown;
    if (!scene || !app.scene) return;
    const colors = [...app.scene.participants.keys()].sort();
    const shows = marksShown(scene); // a lesson step shows its own marks only
    for (const [id, view] of app.viewer.nodes) {
      const pins = [];
      for (const [key, ann] of scene.annotations) {
        if (ann.anchor[0] === id && shows("annotations", key)) pins.push({ at: anchorPoint(ann.anchor), color: PIN });
      }
      for (const [by, anchor] of app.eph.pointers) {
        if (anchor[0] !== id) continue;
        const color = POINTER_COLORS[colors.indexOf(by) % POINTER_COLORS.length];
        pins.push({ at: anchorPoint(anchor), color, scale: 0.008 });
      }
      for (const p of app.draft) if (p.node === id) pins.push({ at: p, color: DRAFT, scale: 0.006 });
      const lines = [];
      for (const [key, inc] of scene.incisions) {
        if (inc.node === id && shows("incisions", key)) lines.push({ points: this.incisionPath(key, view.surface, inc.points), closed: inc.closed });
      }
      app.viewer.setOverlays(view, pins, lines);
    }
  }

  /**
   * Surface points of an incision: its anchors, with 7 points between each pair projected onto
   * the surface (cached per incision and surface state).
   * @param {string} key
   * @param {LatticeSurface} surface
   * @param {[number, number, number][]} anchors
   */
  incisionPath(key, surface, anchors) {
    const stamp = `${anchors.length}:${surface.vertices.length}:${surface.vertices[0]}`;
    const cached = this.incisionPaths.get(key);
    if (cached?.key === stamp) return cached.points;
    const at = surface.evaluate(anchors.map((a) => a[0]), anchors.map((a) => a[1]), anchors.map((a) => a[2])).points;
    const chord = [];
    for (let k = 0; k + 1 < anchors.length; k++) {
      for (let s = 1; s <= BETWEEN; s++) {
        for (let d = 0; d < 3; d++) chord.push(at[3 * k + d] + ((at[3 * k + 3 + d] - at[3 * k + d]) * s) / (BETWEEN + 1));
      }
    }
    const found = chord.length ? surface.project(chord) : { patch: [], u: [], v: [] };
    const points = [];
    for (let k = 0; k < anchors.length; k++) {
      points.push({ patch: anchors[k][0], u: anchors[k][1], v: anchors[k][2] });
      if (k + 1 === anchors.length) break;
      for (let s = 0; s < BETWEEN; s++) {
        const q = BETWEEN * k + s;
        points.push({ patch: found.patch[q], u: found.u[q], v: found.v[q] });
      }
    }
    this.incisionPaths.set(key, { key: stamp, points });
    return points;
  }
}
