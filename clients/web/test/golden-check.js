// Compare the JavaScript rounding and tessellation with the frozen golden vectors the Python
// core wrote (tests/golden/v1/surfaces, tests/golden/make_golden.py), and the .lat decoder with
// the frozen streams. DOM-free: Node's test runner and the Chromium test page both call these,
// each with its own way of reading (and gunzipping) the files.

import { sha256Hex } from "../src/app/sha256.js";
import { decodeLattice } from "../src/lattice/codec/index.js";
import { createLatticeMesh } from "../src/lattice/mesh.js";
import { multiplyPoints } from "../src/lattice/sparse.js";
import { LatticeSurface } from "../src/lattice/surface.js";

/** Tolerance relative to the bounding-box diagonal (positions; normals are unit vectors). */
export const TOLERANCE = 1e-6;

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
 * sha256 of an index array's int32 little-endian bytes (the manifest's digests).
 * @param {Int32Array | Uint32Array} array values below 2^31
 */
const digest = (array) => sha256Hex(new Uint8Array(array.buffer, array.byteOffset, array.byteLength));

/**
 * Check one golden model at every frozen tessellation level; returns a list of failure
 * messages (empty when the port matches) and the worst relative errors seen.
 * @param {any} model one entry of the surfaces manifest's models
 * @param {Float32Array} floats the model's float arrays (its NAME.f4.gz, decompressed)
 * @returns {{failures: string[], worstPosition: number, worstNormal: number, levels: number}}
 */
export function checkModel(model, floats) {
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
    if (tri.nTriangles !== level.n_triangles) {
      failures.push(where(`n=${n}: ${tri.nTriangles} triangles, expected ${level.n_triangles}`));
    }
    const counts = [tri.vertices.length / 3, tri.splitVertices.length];
    if (counts[0] !== level.n_vertices || counts[1] !== level.n_split) {
      failures.push(where(`n=${n}: ${counts[0]} vertices, ${counts[1]} split, expected ${level.n_vertices}, ${level.n_split}`));
    }
    for (const [name, got] of /** @type {[string, Int32Array | Uint32Array][]} */ ([
      ["faces", tri.faces],
      ["split_vertices", tri.splitVertices],
      ["split_faces", tri.splitFaces],
    ])) {
      if (digest(got) !== level.sha256[name]) failures.push(where(`n=${n}: ${name} differ (sha256 of ${got.length} indices)`));
    }
    for (const [name, got, relative] of /** @type {[string, Float64Array, boolean][]} */ ([
      ["vertices", tri.vertices, true],
      ["normals", tri.normals, false],
      ["split_normals", tri.splitNormals, false],
    ])) {
      const [offset, count] = level.floats[name];
      const d = maxDifference(got, floats.subarray(offset, offset + count)) / (relative ? scale : 1);
      if (relative) worstPosition = Math.max(worstPosition, d);
      else worstNormal = Math.max(worstNormal, d);
      if (!(d <= TOLERANCE)) failures.push(where(`n=${n}: ${name} differ by ${d}`));
    }
  }
  return { failures, worstPosition, worstNormal, levels: model.levels.length };
}

/**
 * A frozen NAME.f4.gz's bytes, decompressed, as float32 values (copied: a view may be
 * unaligned).
 * @param {Uint8Array} bytes decompressed
 */
export const floatArray = (bytes) => new Float32Array(new Uint8Array(bytes).buffer);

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
