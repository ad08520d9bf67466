// Marks on the shown surfaces, placed on the current tessellation (drawn by marks3d.js): pins
// with their notes, others' pointers with their names, measurements with their values, the
// points being placed, and the incision lines (sampled between their anchors and projected onto
// the surface, so a line follows it), each in its author's colour. While a lesson step is
// current, only the marks it names are shown.

import { participantColor } from "./colors.js";
import { MarkLayer, SIZES } from "./marks3d.js";
import { formatMeasurement, measurementValue } from "./measure.js";
import { marksShown } from "./optypes/lesson.js";
import { $ } from "./ui.js";

/**
 * @typedef {import("./conference.js").App} App
 * @typedef {import("../lattice/surface.js").LatticeSurface} LatticeSurface
 * @typedef {import("./viewer.js").SurfacePoint} SurfacePoint
 * @typedef {import("./marks3d.js").Disc} Disc
 * @typedef {import("./marks3d.js").Stroke} Stroke
 * @typedef {import("./marks3d.js").Span} Span
 */

const PIN = 0xffcc00;
const DRAFT = 0xff3b30;
const MEASURE = 0x00e5ff;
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
    /** @type {MarkLayer | null} made with the view */
    this.layer = null;
  }

  /** The mark layer, made once the view exists. */
  get marks() {
    this.layer ??= new MarkLayer(this.app.viewer, $("labels"), (id) => this.app.selectMark(id, true));
    return this.layer;
  }

  /** Pins, pointers, measurements and incision lines of every shown node. Draws nothing
   * itself: it runs in a frame, or its caller asks for one (App.requestRefresh). */
  update() {
    const app = this.app;
    const scene = app.shown;
    if (!scene || !app.scene) return;
    const live = app.scene;
    const layer = this.marks;
    const selected = app.selection;
    const shows = marksShown(scene); // a lesson step shows its own marks only
    layer.begin();
    for (const [id, view] of app.viewer.nodes) {
      /** @type {Disc[]} */
      const discs = [];
      /** @type {Stroke[]} */
      const strokes = [];
      for (const [key, ann] of scene.annotations) {
        if (!shows("annotations", key)) continue;
        if (ann.kind === "note") {
          if (ann.anchor[0] !== id) continue;
          const size = key === selected ? SIZES.selected : SIZES.pin;
          discs.push({ at: anchorPoint(ann.anchor), color: PIN, size, label: ann.text, id: key, selected: key === selected });
        } else {
          for (const anchor of [ann.anchor, ...ann.anchors]) {
            if (anchor[0] === id) discs.push({ at: anchorPoint(anchor), color: MEASURE, size: SIZES.measure });
          }
        }
      }
      for (const [by, anchor] of app.eph.pointers) {
        if (anchor[0] !== id || !live.participants.get(by)?.online) continue;
        const name = app.panels.nameOf(by);
        discs.push({ at: anchorPoint(anchor), color: participantColor(live, by), size: SIZES.pointer, label: name, id: `pointer:${by}` });
      }
      const draft = app.draft.filter((p) => p.node === id);
      for (const p of draft) discs.push({ at: p, color: DRAFT, size: SIZES.draft });
      if (app.state.tool === "incise" && draft.length >= 2) strokes.push({ points: draft, closed: false, color: DRAFT, width: SIZES.line });
      for (const [key, inc] of scene.incisions) {
        if (inc.node !== id || !shows("incisions", key)) continue;
        strokes.push({
          points: this.incisionPath(key, view.surface, inc.points),
          closed: inc.closed,
          color: participantColor(live, inc.by),
          width: key === selected ? SIZES.lineSelected : SIZES.line,
          id: key,
        });
      }
      layer.setNodeMarks(view, discs, strokes, (text, labelKey, disc) => {
        const pointer = disc.id?.startsWith("pointer:");
        return layer.label(labelKey, text, disc.color, pointer ? "pointer" : disc.selected ? "pin selected" : "pin", pointer ? undefined : disc.id);
      });
    }
    /** @type {Span[]} */
    const spans = [];
    for (const [key, ann] of scene.annotations) {
      if (ann.kind === "note") continue;
      const text = () => {
        const value = formatMeasurement(measurementValue(app, ann));
        return ann.text ? `${value} ${ann.text}` : value;
      };
      spans.push({
        id: key,
        points: [ann.anchor, ...ann.anchors].map((a) => ({ node: a[0], at: anchorPoint(a) })),
        text,
        color: MEASURE,
        selected: key === selected,
      });
      layer.label(`span|${key}`, text(), MEASURE, key === selected ? "measure selected" : "measure", key);
    }
    layer.end(spans);
  }

  /** Every frame: labels and measurement segments follow the camera and the models. */
  frame() {
    this.layer?.frame();
  }

  /**
   * Surface points of an incision: its anchors, with 7 points between each pair projected onto
   * the surface (cached per incision and surface state).
   * @param {string} key
   * @param {LatticeSurface} surface
   * @param {[number, number, number][]} anchors
   */
  incisionPath(key, surface, anchors) {
    const stamp = `${JSON.stringify(anchors)}:${surface.vertices.length}:${surface.vertices[0]}`;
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
