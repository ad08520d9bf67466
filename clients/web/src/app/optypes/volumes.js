// Volumes shown with the models: the `volumes` scene part and its op types, a port of
// session/optypes/volumes.py, and where a slice image lies in the world, a port of
// lattice_core/volume/slices.py (slice_placement). DOM-free; tested in Node against records and
// placements the Python server computed (tests/golden/v1/parts/volumes.json).

import { F64, OpRejected, floats, registerPart } from "../scene.js";

/**
 * @typedef {import("../scene.js").Scene} Scene
 * @typedef {{index: number, shown: boolean, window: number, level: number}} Slice
 * @typedef {object} SceneVolume
 * @property {string} data  sha256 of the stored samples
 * @property {string} name
 * @property {number[]} shape  (I, J, K) samples
 * @property {number[]} affine  row-major 4x4 index -> world (mm)
 * @property {number[]} indexAxes  the index axis each of AXES is normal to
 * @property {string} modality
 * @property {[string, [number, number]][]} presets  (name, [window, level]) sorted by name
 * @property {[number, number]} defaultWindow  (window, level) the volume came with
 * @property {Record<string, Slice>} slices  by axis name
 */

/** The anatomical axes a slice is normal to, in the order of `indexAxes`. */
export const AXES = ["axial", "coronal", "sagittal"];
const MAX_VOLUMES = 8;
/** @type {[string, [number, number]][]} standard CT windows (width, level), sorted by name */
const CT_PRESETS = [["bone", [2000.0, 500.0]], ["brain", [80.0, 40.0]], ["soft_tissue", [400.0, 40.0]]];

/**
 * The scene's volumes (an empty map when it has none).
 * @param {Scene} scene
 * @returns {Map<string, SceneVolume>}
 */
export function volumesOf(scene) {
  return scene.parts.get("volumes") ?? new Map();
}

/**
 * @param {Scene} scene
 * @param {string} id
 */
function volumeOf(scene, id) {
  const volume = volumesOf(scene).get(id);
  if (!volume) throw new OpRejected("not_found", `volume=${JSON.stringify(id)} is not a volume of the scene`);
  return volume;
}

/**
 * The index axis the slices of an anatomical axis are normal to.
 * @param {SceneVolume} volume
 * @param {string} axis
 */
export const indexAxis = (volume, axis) => volume.indexAxes[AXES.indexOf(axis)];

/**
 * @param {Scene} scene
 * @param {string} id
 * @param {SceneVolume | null} volume  null removes it
 */
function setVolume(scene, id, volume) {
  const table = new Map(volumesOf(scene));
  if (volume) table.set(id, volume);
  else table.delete(id);
  if (table.size) scene.parts.set("volumes", table);
  else scene.parts.delete("volumes");
}

/** @type {Record<string, (scene: Scene, op: any) => void>} */
const HANDLERS = {
  "volume.add"(scene, op) {
    const table = volumesOf(scene);
    if (table.has(op.volume)) throw new OpRejected("exists", `volume=${op.volume} already exists`);
    if (table.size >= MAX_VOLUMES) throw new OpRejected("limit", `the scene already has ${MAX_VOLUMES} volumes`);
    const info = op.volume_info;
    /** @type {[string, [number, number]][]} */
    let presets = Object.entries(op.presets).sort((a, b) => (a[0] < b[0] ? -1 : 1)).map(([k, v]) => [k, [v[0], v[1]]]);
    if (!presets.length && info.modality === "CT") presets = CT_PRESETS.map(([k, v]) => [k, [...v]]);
    /** @type {Record<string, Slice>} */
    const slices = {};
    AXES.forEach((axis, a) => {
      slices[axis] = { index: Math.floor(info.shape[info.index_axes[a]] / 2), shown: false, window: info.window[0], level: info.window[1] };
    });
    setVolume(scene, op.volume, {
      data: op.data,
      name: op.name,
      shape: [...info.shape],
      affine: [...info.affine],
      indexAxes: [...info.index_axes],
      modality: info.modality,
      presets,
      defaultWindow: [info.window[0], info.window[1]],
      slices,
    });
  },
  "volume.remove"(scene, op) {
    volumeOf(scene, op.volume);
    setVolume(scene, op.volume, null);
  },
  "volume.slice"(scene, op) {
    const volume = volumeOf(scene, op.volume);
    const current = volume.slices[op.axis];
    const index = op.index ?? current.index;
    const count = volume.shape[indexAxis(volume, op.axis)];
    if (index >= count) {
      throw new OpRejected("out_of_range", `index=${index} is outside 0..${count - 1} (${op.axis} slices of volume ${op.volume})`);
    }
    const slices = { ...volume.slices, [op.axis]: { ...current, index, shown: op.shown ?? current.shown } };
    setVolume(scene, op.volume, { ...volume, slices });
  },
  "volume.window"(scene, op) {
    const volume = volumeOf(scene, op.volume);
    const slices = { ...volume.slices };
    for (const axis of op.axis === undefined ? AXES : [op.axis]) {
      slices[axis] = { ...slices[axis], window: op.window, level: op.level };
    }
    setVolume(scene, op.volume, { ...volume, slices });
  },
};

/**
 * The part's canonical structure (session/optypes/volumes.py _to_wire).
 * @param {Map<string, SceneVolume>} table
 */
function toWire(table) {
  /** @type {Record<string, any>} */
  const out = {};
  for (const [k, v] of table) {
    /** @type {Record<string, any>} */
    const slices = {};
    for (const axis of AXES) {
      const s = v.slices[axis];
      slices[axis] = { index: s.index, level: new F64(s.level), shown: s.shown, window: new F64(s.window) };
    }
    out[k] = {
      affine: floats(v.affine),
      data: v.data,
      default_window: floats(v.defaultWindow),
      index_axes: [...v.indexAxes],
      modality: v.modality,
      name: v.name,
      presets: Object.fromEntries(v.presets.map(([name, [w, l]]) => [name, [new F64(w), new F64(l)]])),
      shape: [...v.shape],
      slices,
    };
  }
  return out;
}

/**
 * @param {any} wire
 * @returns {Map<string, SceneVolume>}
 */
function fromWire(wire) {
  const table = new Map();
  for (const [k, v] of Object.entries(wire)) {
    /** @type {Record<string, Slice>} */
    const slices = {};
    for (const axis of AXES) {
      const s = v.slices[axis];
      slices[axis] = { index: s.index, shown: s.shown, window: s.window, level: s.level };
    }
    table.set(k, {
      data: v.data,
      name: v.name,
      shape: [...v.shape],
      affine: [...v.affine],
      indexAxes: [...v.index_axes],
      modality: v.modality,
      presets: Object.entries(v.presets).sort((a, b) => (a[0] < b[0] ? -1 : 1)).map(([name, p]) => [name, [p[0], p[1]]]),
      defaultWindow: [v.default_window[0], v.default_window[1]],
      slices,
    });
  }
  return table;
}

registerPart({ key: "volumes", handlers: HANDLERS, toWire, fromWire });

// -- where a slice image lies ----------------------------------------------------------------

/**
 * Column `c` of the 3x3 part of a row-major 4x4 matrix.
 * @param {number[]} m
 * @param {number} c
 */
const column = (m, c) => [m[c], m[4 + c], m[8 + c]];

/**
 * Where the image of a slice lies in the world (lattice_core/volume/slices.py slice_placement):
 * pixel (column c, row r), at its centre, is at `origin + c * col + r * row` (mm). Columns run
 * along the first other index axis, rows along the second, backwards when the slice is not
 * normal to index axis 2 and the second axis points to world +z (superior is up).
 * @param {number[]} affine  row-major 4x4 index -> world
 * @param {number[]} shape  (I, J, K)
 * @param {number} axis  index axis normal to the slice
 * @param {number} index  slice index along it
 * @returns {{origin: number[], col: number[], row: number[], normal: number[], width: number, height: number}}
 */
export function slicePlacement(affine, shape, axis, index) {
  const [u, v] = [0, 1, 2].filter((a) => a !== axis);
  const flip = axis !== 2 && affine[8 + v] > 0;
  const ijk = [0, 0, 0];
  ijk[axis] = index;
  if (flip) ijk[v] = shape[v] - 1;
  const col = column(affine, u);
  const row = column(affine, v).map((x) => (flip ? -x : x));
  const step = column(affine, axis);
  const length = Math.hypot(...step);
  const origin = [0, 1, 2].map((r) => affine[4 * r] * ijk[0] + affine[4 * r + 1] * ijk[1] + affine[4 * r + 2] * ijk[2] + affine[4 * r + 3]);
  return { origin, col, row, normal: step.map((x) => x / length), width: shape[u], height: shape[v] };
}

/**
 * The outer corners of a slice image in the world: top-left, top-right, bottom-right,
 * bottom-left (half a pixel beyond the corner pixels' centres).
 * @param {ReturnType<typeof slicePlacement>} p
 */
export function sliceCorners(p) {
  const at = (/** @type {number} */ c, /** @type {number} */ r) => p.origin.map((o, k) => o + c * p.col[k] + r * p.row[k]);
  const w = p.width - 0.5;
  const h = p.height - 0.5;
  return [at(-0.5, -0.5), at(w, -0.5), at(w, h), at(-0.5, h)];
}
