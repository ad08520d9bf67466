// Compare the JavaScript rounding and tessellation with golden vectors written by the Python
// core (tests/web_support.py). DOM-free: Node's test runner and the Chromium test page both
// call `checkModel` with their own way of loading the binary arrays.

import { decodeLattice } from "../src/lattice/codec/index.js";
import { createLatticeMesh } from "../src/lattice/mesh.js";
import { multiplyPoints } from "../src/lattice/sparse.js";
import { LatticeSurface } from "../src/lattice/surface.js";

/** Tolerance relative to the bounding-box diagonal (positions; normals are unit vectors). */
export const TOLERANCE = 1e-6;

/**
 * @typedef {{file: string, dtype: "f8" | "i4", shape: number[]}} ArraySpec
 * @typedef {(spec: ArraySpec) => Promise<Float64Array | Int32Array>} LoadArray
 */

/**
 * Largest |a - b| over two arrays (Infinity when the lengths differ).
 * @param {ArrayLike<number>} a
 * @param {ArrayLike<number>} b
 */
export function maxDifference(a, b) {
  if (a.length !== b.length) return Infinity;
  let worst = 0;
  for (let k = 0; k < a.length; k++) {
    const d = Math.abs(a[k] - b[k]);
    if (!(d <= worst)) worst = d; // NaN propagates as a failure
  }
  return worst;
}

/**
 * Index of the first difference between two integer arrays, -1 when equal.
 * @param {ArrayLike<number>} a
 * @param {ArrayLike<number>} b
 */
export function firstMismatch(a, b) {
  if (a.length !== b.length) return Math.min(a.length, b.length);
  for (let k = 0; k < a.length; k++) if (a[k] !== b[k]) return k;
  return -1;
}

/**
 * Check one golden model at every tessellation level; returns a list of failure messages
 * (empty when the port matches) and the worst relative errors seen.
 * @param {any} model one entry of manifest.models
 * @param {LoadArray} load
 * @returns {Promise<{failures: string[], worstPosition: number, worstNormal: number, levels: number}>}
 */
export async function checkModel(model, load) {
  const failures = [];
  const input = model.input;
  const mesh = createLatticeMesh({
    vertices: input.vertices,
    offsets: input.offsets,
    indices: input.indices,
    vertexWeights: input.vertex_weights,
    edgeWeights: input.edge_weights,
  });
  const surface = new LatticeSurface(mesh);
  const scale = model.diagonal;
  let worstPosition = 0;
  let worstNormal = 0;
  const where = (/** @type {string} */ what) => `${model.name}: ${what}`;
  if (surface.nPatches !== model.n_patches) {
    failures.push(where(`n_patches ${surface.nPatches} != ${model.n_patches}`));
    return { failures, worstPosition, worstNormal, levels: 0 };
  }
  const vp = multiplyPoints(surface.stencil.vertexPoint, mesh.vertices);
  const dv = maxDifference(vp, model.vertex_points) / scale;
  worstPosition = Math.max(worstPosition, dv);
  if (!(dv <= TOLERANCE)) failures.push(where(`vertex points differ by ${dv} diagonals`));
  const s = model.samples;
  const at = surface.evaluate(s.patch, s.u, s.v);
  const ds = maxDifference(at.points, s.points) / scale;
  const dn = maxDifference(at.normals, s.normals);
  worstPosition = Math.max(worstPosition, ds);
  worstNormal = Math.max(worstNormal, dn);
  if (!(ds <= TOLERANCE)) failures.push(where(`evaluate() points differ by ${ds} diagonals`));
  if (!(dn <= TOLERANCE)) failures.push(where(`evaluate() normals differ by ${dn}`));

  for (const level of model.levels) {
    const n = level.n;
    const tri = surface.tessellate(n);
    const a = level.arrays;
    if (tri.nTriangles !== level.n_triangles) {
      failures.push(where(`n=${n}: ${tri.nTriangles} triangles, expected ${level.n_triangles}`));
    }
    for (const [name, got] of /** @type {[string, ArrayLike<number>][]} */ ([
      ["faces", tri.faces],
      ["split_vertices", tri.splitVertices],
      ["split_faces", tri.splitFaces],
    ])) {
      const want = await load(a[name]);
      const k = firstMismatch(got, want);
      if (k >= 0) {
        failures.push(
          where(`n=${n}: ${name} differ at ${k} (${got[k]} vs ${want[k]}; ` +
            `lengths ${got.length}, ${want.length})`),
        );
      }
    }
    for (const [name, got, relative] of /** @type {[string, Float64Array, boolean][]} */ ([
      ["vertices", tri.vertices, true],
      ["normals", tri.normals, false],
      ["split_normals", tri.splitNormals, false],
    ])) {
      const want = /** @type {Float64Array} */ (await load(a[name]));
      const d = maxDifference(got, want) / (relative ? scale : 1);
      if (relative) worstPosition = Math.max(worstPosition, d);
      else worstNormal = Math.max(worstNormal, d);
      if (!(d <= TOLERANCE)) failures.push(where(`n=${n}: ${name} differ by ${d}`));
    }
  }
  return { failures, worstPosition, worstNormal, levels: model.levels.length };
}

/**
 * Decode a little-endian golden array from its bytes.
 * @param {ArrayBuffer} buffer
 * @param {ArraySpec} spec
 */
export function decodeArray(buffer, spec) {
  return spec.dtype === "f8" ? new Float64Array(buffer) : new Int32Array(buffer);
}

/**
 * Decode a .lat stream and compare with the Python decoder's values (exact equality).
 * @param {Uint8Array} bytes
 * @param {any} want the "decoded" map of a NAME.json
 * @param {string} name
 * @returns {string[]} failures
 */
export function checkLat(bytes, want, name) {
  let got;
  try {
    got = decodeLattice(bytes);
  } catch (err) {
    return [`${name}: ${err}`];
  }
  const faces = [];
  for (let f = 0; f + 1 < got.offsets.length; f++) {
    faces.push(Array.from(got.indices.subarray(got.offsets[f], got.offsets[f + 1])));
  }
  // 64-bit integers beyond 2^53 come back as BigInt; the JSON holds them as strings.
  const metadata = Object.entries(got.metadata).map(([k, v]) => [k, typeof v === "bigint" ? String(v) : v]);
  /** @type {[string, unknown, unknown][]} */
  const pairs = [
    ["vertices", Array.from(got.vertices), want.vertices.flat()],
    ["faces", faces, want.faces],
    ["vertex_weights", Array.from(got.vertexWeights), want.vertex_weights],
    ["edges", Array.from(got.topology.edges), want.edges.flat()],
    ["edge_weights", Array.from(got.edgeWeights), want.edge_weights],
    ["units", got.units, want.units],
    ["metadata", Object.fromEntries(metadata), want.metadata],
    ["lossless", got.lossless, want.lossless],
    ["position_bits", got.positionBits, want.position_bits],
  ];
  return pairs
    .filter(([, a, b]) => JSON.stringify(a) !== JSON.stringify(b))
    .map(([field]) => `${name}: ${field} differ`);
}
