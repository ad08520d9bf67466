// Measurements on the surfaces, and the scale bar. A measurement is an annotation of kind
// `distance` (anchor to anchors[0]) or `angle` (at anchors[0], between anchor and anchors[1]);
// the scene keeps only the anchors, so the value is evaluated here, on the exact surface (not
// the current triangles: the value does not change with the level of detail), in world space
// (the nodes' transforms, tracks and drags), in the unit of the first anchor's model.

import * as THREE from "three";

/**
 * @typedef {import("./conference.js").App} App
 * @typedef {import("./scene.js").Annotation} Annotation
 * @typedef {import("./scene.js").Anchor} Anchor
 */

/** Metres per unit, for the units a .lat file may name (lattice_core/units.py). */
const METRES = { m: 1, cm: 0.01, mm: 0.001, um: 1e-6, in: 0.0254 };
export const DEFAULT_UNITS = "mm";

/**
 * The length unit of a decoded model: its metadata's `units` entry if present, else the
 * header's, else millimetres.
 * @param {{units?: string, metadata?: Record<string, unknown>}} decoded
 */
export function modelUnits(decoded) {
  const meta = decoded.metadata?.units;
  if (typeof meta === "string" && meta in METRES) return meta;
  if (typeof decoded.units === "string" && decoded.units in METRES) return decoded.units;
  return DEFAULT_UNITS;
}

/**
 * World position of an anchor on the exact surface, or null when its node is not shown.
 * @param {App} app
 * @param {Anchor} anchor
 */
export function anchorWorld(app, anchor) {
  const view = app.viewer.nodes.get(anchor[0]);
  if (!view) return null;
  const p = view.surface.evaluate([anchor[1]], [anchor[2]], [anchor[3]]).points;
  view.group.updateMatrixWorld();
  return new THREE.Vector3(p[0], p[1], p[2]).applyMatrix4(view.group.matrixWorld);
}

/**
 * A measurement's value: distance in the first model's unit, or angle in degrees; null while a
 * node it needs is not shown.
 * @param {App} app
 * @param {{kind: string, anchor: Anchor, anchors: Anchor[]}} a
 * @returns {{value: number, units: string} | null}
 */
export function measurementValue(app, a) {
  const points = [a.anchor, ...a.anchors].map((anchor) => anchorWorld(app, anchor));
  if (points.some((p) => p === null)) return null;
  const [p, q, r] = /** @type {THREE.Vector3[]} */ (points);
  if (a.kind === "distance") return { value: p.distanceTo(q), units: app.surfaces.unitsOf(a.anchor[0]) };
  const u = p.clone().sub(q);
  const v = r.clone().sub(q);
  return { value: THREE.MathUtils.radToDeg(u.angleTo(v)), units: "°" };
}

/**
 * @param {{value: number, units: string} | null} m
 */
export function formatMeasurement(m) {
  if (!m) return "…";
  return m.units === "°" ? `${m.value.toFixed(1)}°` : `${m.value.toFixed(1)} ${m.units}`;
}

/**
 * The scale bar: a bar of a round length (1, 2 or 5 times a power of ten) that is between 60
 * and 150 pixels long at the depth of the orbit target, in the shown models' unit.
 * @param {App} app
 * @returns {{length: number, pixels: number, units: string} | null}
 */
export function scaleBar(app) {
  const viewer = app.viewer;
  const height = viewer.canvas.clientHeight;
  if (!height || viewer.nodes.size === 0) return null;
  const distance = viewer.camera.position.distanceTo(viewer.orbit.target);
  const world = 2 * distance * Math.tan(THREE.MathUtils.degToRad(viewer.camera.fov / 2));
  const perUnit = height / world; // pixels per model unit at the target's depth
  let length = 10 ** Math.floor(Math.log10(60 / perUnit));
  for (const step of [1, 2, 5, 10]) {
    if (step * length * perUnit >= 60) {
      length *= step;
      break;
    }
  }
  const first = viewer.nodes.keys().next().value;
  return { length, pixels: length * perUnit, units: first === undefined ? DEFAULT_UNITS : app.surfaces.unitsOf(first) };
}
