// The .lat stream: header, payload sections and checksum, the decoding half of
// lattice_core/codec/lat.py (docs/format.md, version 1). Pure and DOM-free: bytes in, a
// validated mesh description out, or a CodecError(offset, field, reason) at the first problem.
// It reproduces lattice_core.codec.decode exactly (tests/golden/v1).

import { createLatticeMesh } from "../mesh.js";
import { LatticeMeshError } from "../topology.js";
import { DecoderIO, traverse } from "./connectivity.js";
import { CodecError, MAX_FACES, MAX_UNITS_BYTES, MAX_VERTICES } from "./errors.js";
import { MAX_GRID, bitLength, decodeLossless, decodeQuantised, decodeWeights, dequantise, predictionPlan } from "./geometry.js";
import { Reader } from "./header.js";
import { RangeDecoder } from "./rangecoder.js";

export const MAGIC = "LATM";
export const VERSION = 1;
export const FLAG_LOSSLESS = 1 << 0;
export const FLAG_VERTEX_WEIGHTS = 1 << 1;
export const FLAG_EDGE_WEIGHTS = 1 << 2;
export const FLAG_METADATA = 1 << 3;
export const FLAG_ORDER = 1 << 4;
export const FLAG_GRID_F64 = 1 << 5;
const KNOWN_FLAGS = 0x3f;
// A valid stream satisfies 3 * vertex_count + face_count <= this * (payload_length + 16): every
// vertex costs at least three coded decisions and every face one, and no decision costs less
// than -log2(4081/4096) bits. The decoder rejects headers that break it before decoding.
export const ELEMENTS_PER_PAYLOAD_BYTE = 1600;

/**
 * @typedef {import("./header.js").MetadataValue} MetadataValue
 * @typedef {import("./geometry.js").Grid} Grid
 *
 * @typedef {object} DecodedLattice  the mesh and what the stream says besides (DecodeInfo)
 * @property {Float64Array} vertices (3V)
 * @property {Int32Array} offsets (F+1)
 * @property {Int32Array} indices (H)
 * @property {Float64Array} vertexWeights (V)
 * @property {Float64Array} edgeWeights (E), in sorted-edge order
 * @property {import("../topology.js").Topology} topology
 * @property {string} units
 * @property {Record<string, MetadataValue>} metadata
 * @property {boolean} lossless
 * @property {number | null} gridStep  null when lossless
 * @property {number | null} positionBits  bit length of the largest grid index, null when lossless
 */

// -- decoder ------------------------------------------------------------------------------------

/**
 * Decode a .lat stream (lattice_core.codec.decode_with_info). Accepts untrusted input: anything
 * malformed, truncated, corrupted or over a limit throws CodecError before large allocations,
 * and the mesh is validated as LatticeMesh validates it (its errors become CodecError(payload
 * start, "mesh", ...)).
 * @param {Uint8Array} data
 * @param {{maxVertices?: number, maxFaces?: number}} [limits] at most the format's limits
 * @returns {DecodedLattice}
 */
export function decodeLattice(data, { maxVertices = MAX_VERTICES, maxFaces = MAX_FACES } = {}) {
  const r = new Reader(data);
  const magicAt = r.take(4, "magic");
  if (String.fromCharCode(...data.subarray(magicAt, magicAt + 4)) !== MAGIC) {
    throw new CodecError(0, "magic", `not '${MAGIC}' (not a .lat stream)`);
  }
  const version = r.u8("version");
  if (version !== VERSION) throw new CodecError(4, "version", `unsupported version ${version}; this decoder reads ${VERSION}`);
  const flags = r.u8("flags");
  if (flags & ~KNOWN_FLAGS) throw new CodecError(5, "flags", `reserved bits set in 0x${flags.toString(16).padStart(2, "0")}`);
  const lossless = Boolean(flags & FLAG_LOSSLESS);
  const wide = Boolean(flags & FLAG_GRID_F64);
  if (lossless && wide) throw new CodecError(5, "flags", "lossless streams have no grid (GRID_F64 set)");
  const nVertices = /** @type {number} */ (r.varint("vertex_count", maxVertices, 1));
  const nFaces = /** @type {number} */ (r.varint("face_count", maxFaces, 1));
  const unitsAt = r.pos;
  const nUnits = r.u8("units_length");
  if (nUnits > MAX_UNITS_BYTES) throw new CodecError(unitsAt, "units_length", `${nUnits} exceeds limit ${MAX_UNITS_BYTES}`);
  const units = r.utf8(nUnits, "units");
  /** @type {Grid | null} */
  let grid = null;
  if (!lossless) {
    const gridAt = r.pos;
    const [ox, oy, oz, step] = r.floats(4, wide, "grid");
    if (![ox, oy, oz, step].every(Number.isFinite) || !(step > 0)) {
      throw new CodecError(gridAt, "grid", `origin [${ox}, ${oy}, ${oz}] / step ${step} not finite and > 0`);
    }
    const counts = [0, 1, 2].map(() => /** @type {number} */ (r.varint("grid_size", MAX_GRID)));
    const origin = [ox, oy, oz];
    if (!origin.every((o, a) => Number.isFinite(o + counts[a] * step))) {
      throw new CodecError(gridAt, "grid", "the grid's far corner overflows");
    }
    grid = { origin, step, counts, bits: Math.max(1, bitLength(Math.max(...counts))) };
  }
  const metadata = flags & FLAG_METADATA ? r.metadata() : {};
  const payloadLength = /** @type {number} */ (r.varint("payload_length", data.length));
  const start = r.pos;
  const end = start + payloadLength;
  if (data.length < end + 4) {
    throw new CodecError(data.length, "payload", `stream has ${data.length} bytes, header says ${end + 4} (truncated)`);
  }
  if (data.length > end + 4) throw new CodecError(end + 4, "checksum", `${data.length - end - 4} unexpected bytes after it`);
  const stored = r.view.getUint32(end, true);
  const computed = crc32(data.subarray(0, end));
  if (stored !== computed) {
    const hex = (/** @type {number} */ x) => `0x${x.toString(16).padStart(8, "0")}`;
    throw new CodecError(end, "checksum", `crc32 is ${hex(computed)}, stream says ${hex(stored)} (corrupted)`);
  }
  if (3 * nVertices + nFaces > ELEMENTS_PER_PAYLOAD_BYTE * (payloadLength + 16)) {
    throw new CodecError(start, "payload_length", `${payloadLength} bytes cannot hold ${nVertices} vertices and ${nFaces} faces`);
  }

  let section = "connectivity";
  const dec = new RangeDecoder(data, start, end, (offset, reason) => new CodecError(offset, section, reason));
  const fail = (/** @type {string} */ reason) => new CodecError(dec.pos, section, reason);
  const trav = traverse(new DecoderIO(dec, fail), nVertices, nFaces, fail);
  const plan = predictionPlan(trav);
  section = "positions";
  let positions = grid ? dequantise(decodeQuantised(dec, plan, grid, fail), grid) : decodeLossless(dec, plan, fail);
  let vertexWeights = new Float64Array(nVertices).fill(1);
  if (flags & FLAG_VERTEX_WEIGHTS) {
    section = "vertex_weights";
    vertexWeights = decodeWeights(dec, nVertices, lossless);
  }
  let canonEdges = canonicalEdges(trav.faces, nVertices);
  /** @type {Float64Array | null} */
  let edgeWeights = null;
  if (flags & FLAG_EDGE_WEIGHTS) {
    section = "edge_weights";
    edgeWeights = decodeWeights(dec, canonEdges.length / 2, lossless);
  }
  let { offsets, indices } = csr(trav.faces);
  if (flags & FLAG_ORDER) {
    section = "order";
    const order = decodeOrder(dec, trav.faces, nVertices, fail);
    ({ positions, vertexWeights, offsets, indices, edges: canonEdges } = applyOrder(
      positions, vertexWeights, offsets, indices, canonEdges, order,
    ));
  }
  section = "payload";
  dec.checkEnd();
  let mesh;
  try {
    mesh = createLatticeMesh({ vertices: positions, offsets, indices, vertexWeights });
  } catch (err) {
    if (err instanceof LatticeMeshError) throw new CodecError(start, "mesh", `decoded mesh is invalid: ${err.message}`);
    throw err;
  }
  const weights = new Float64Array(mesh.topology.nEdges).fill(1);
  if (edgeWeights) {
    const at = edgeLookup(mesh.topology, canonEdges);
    for (let e = 0; e < at.length; e++) weights[at[e]] = edgeWeights[e];
    for (let e = 0; e < weights.length; e++) {
      if (!(weights[e] >= 0 && weights[e] <= 1)) {
        throw new CodecError(start, "mesh", `decoded mesh is invalid: edge_weights[${e}]=${weights[e]} is outside [0, 1]`);
      }
    }
  }
  return {
    vertices: mesh.vertices,
    offsets,
    indices,
    vertexWeights: mesh.vertexWeights,
    edgeWeights: weights,
    topology: mesh.topology,
    units,
    metadata,
    lossless,
    gridStep: grid ? grid.step : null,
    positionBits: grid ? grid.bits : null,
  };
}

/**
 * The ORDER section: the vertex and face permutations and each face's rotation.
 * @param {RangeDecoder} dec
 * @param {number[][]} faces
 * @param {number} nVertices
 * @param {(reason: string) => CodecError} fail
 */
function decodeOrder(dec, faces, nVertices, fail) {
  /** @type {Int32Array[]} */
  const perms = [];
  for (const [name, n] of /** @type {[string, number][]} */ ([["vertex", nVertices], ["face", faces.length]])) {
    const width = Math.max(1, bitLength(n - 1));
    const perm = new Int32Array(n);
    const seen = new Uint8Array(n);
    for (let k = 0; k < n; k++) {
      const x = dec.direct(width);
      perm[k] = x;
      if (x >= n || seen[x]) throw fail(`${name} order is not a permutation of 0..${n - 1}`);
      seen[x] = 1;
    }
    perms.push(perm);
  }
  const rotation = new Int32Array(faces.length);
  faces.forEach((face, d) => {
    const rot = dec.direct(bitLength(face.length - 1));
    if (rot >= face.length) throw fail(`face ${d}: rotation ${rot} >= face size ${face.length}`);
    rotation[d] = rot;
  });
  return { vertexOrder: perms[0], faceOrder: perms[1], rotation };
}

/**
 * Move canonical arrays into the order the encoder was given.
 * @param {Float64Array} positions (3V)
 * @param {Float64Array} vertexWeights (V)
 * @param {Int32Array} offsets (F+1)
 * @param {Int32Array} indices (H)
 * @param {Int32Array} edges (2E) canonical edges
 * @param {ReturnType<typeof decodeOrder>} order
 */
function applyOrder(positions, vertexWeights, offsets, indices, edges, { vertexOrder, faceOrder, rotation }) {
  const nV = vertexWeights.length;
  const outPositions = new Float64Array(positions.length);
  const outWeights = new Float64Array(nV);
  for (let c = 0; c < nV; c++) {
    outPositions.set(positions.subarray(3 * c, 3 * c + 3), 3 * vertexOrder[c]);
    outWeights[vertexOrder[c]] = vertexWeights[c];
  }
  const nF = offsets.length - 1;
  const outSizes = new Int32Array(nF);
  for (let d = 0; d < nF; d++) outSizes[faceOrder[d]] = offsets[d + 1] - offsets[d];
  const outOffsets = new Int32Array(nF + 1);
  for (let d = 0; d < nF; d++) outOffsets[d + 1] = outOffsets[d] + outSizes[d];
  const outIndices = new Int32Array(indices.length);
  for (let d = 0; d < nF; d++) {
    const k = offsets[d + 1] - offsets[d];
    for (let j = 0; j < k; j++) outIndices[outOffsets[faceOrder[d]] + ((j + rotation[d]) % k)] = vertexOrder[indices[offsets[d] + j]];
  }
  const outEdges = edges.map((v) => vertexOrder[v]);
  return { positions: outPositions, vertexWeights: outWeights, offsets: outOffsets, indices: outIndices, edges: outEdges };
}

// -- shared helpers -----------------------------------------------------------------------------

/** @param {number[][]} faces */
function csr(faces) {
  const offsets = new Int32Array(faces.length + 1);
  faces.forEach((face, f) => (offsets[f + 1] = offsets[f] + face.length));
  return { offsets, indices: Int32Array.from(faces.flat()) };
}

/**
 * (2E) undirected edges (a < b) of `faces`, sorted: the order of LatticeMesh.edges.
 * @param {number[][]} faces
 * @param {number} n vertices
 */
function canonicalEdges(faces, n) {
  const keys = new Set();
  for (const face of faces) {
    face.forEach((u, c) => {
      const v = face[(c + 1) % face.length];
      keys.add(Math.min(u, v) * n + Math.max(u, v));
    });
  }
  const sorted = Float64Array.from(keys).sort();
  const out = new Int32Array(2 * sorted.length);
  sorted.forEach((k, e) => {
    out[2 * e] = Math.floor(k / n);
    out[2 * e + 1] = k - out[2 * e] * n;
  });
  return out;
}

/**
 * Indices into topology.edges of the undirected vertex pairs (2E, all edges of the mesh).
 * @param {import("../topology.js").Topology} topology
 * @param {Int32Array} pairs
 */
function edgeLookup(topology, pairs) {
  const n = topology.nVertices;
  /** @type {Map<number, number>} */
  const index = new Map();
  for (let e = 0; e < topology.nEdges; e++) index.set(topology.edges[2 * e] * n + topology.edges[2 * e + 1], e);
  const out = new Int32Array(pairs.length / 2);
  for (let e = 0; e < out.length; e++) {
    const a = pairs[2 * e];
    const b = pairs[2 * e + 1];
    out[e] = /** @type {number} */ (index.get(Math.min(a, b) * n + Math.max(a, b)));
  }
  return out;
}

let crcTable = /** @type {Uint32Array | null} */ (null);

/**
 * CRC-32 of the header and payload (zlib.crc32 in the core).
 * @param {Uint8Array} data
 */
function crc32(data) {
  if (!crcTable) {
    crcTable = new Uint32Array(256);
    for (let n = 0; n < 256; n++) {
      let c = n;
      for (let k = 0; k < 8; k++) c = c & 1 ? 0xedb88320 ^ (c >>> 1) : c >>> 1;
      crcTable[n] = c >>> 0;
    }
  }
  let c = 0xffffffff;
  for (let i = 0; i < data.length; i++) c = crcTable[(c ^ data[i]) & 0xff] ^ (c >>> 8);
  return (c ^ 0xffffffff) >>> 0;
}
