// Positions and weights: prediction from decoded neighbours and residual decoding, the decoding
// half of lattice_core/codec/geometry.py (format section 6, "Positions").
//
// Vertices come in canonical order (first appearance in the connectivity traversal). Each is
// predicted from vertices decoded before it, by a rule chosen from where it was born
// (predictionPlan), and only the residual is coded. Quantised positions are integers on a
// per-axis grid over the bounding box; lossless positions are float32 values whose residual is
// taken between order-preserving integer images of the float32 bit patterns.

import { SIntModel, probabilities } from "./rangecoder.js";

// Prediction kinds; operands are vertex ids decoded earlier (docs/format.md, "Prediction").
export const CENTER = 0;
export const COPY = 1;
export const PARA = 2;
export const TRI = 3;
export const MID = 4;
export const EXTRAP = 5;
export const FLT_MAX = 3.4028234663852886e38;
export const WEIGHT_BITS = 12;
export const WEIGHT_ONE = 1 << WEIGHT_BITS;

/**
 * @typedef {import("./rangecoder.js").RangeDecoder} RangeDecoder
 * @typedef {import("./connectivity.js").Traversal} Traversal
 * @typedef {(reason: string) => Error} Fail
 *
 * @typedef {object} Plan  how each vertex v is predicted from vertices with smaller ids
 * @property {Int32Array} termOffsets (V+1) the terms of vertex v are rows termOffsets[v]..[v+1]
 * @property {Int32Array} terms (4T) operand rows (x, y, o_a, o_b): value x + y - mean(o_a, o_b);
 *   the prediction is the average of a vertex's terms
 * @property {Int32Array} fallback (5V) rows (kind, o0..o3) used when a vertex has no term
 *
 * @typedef {object} Grid  the quantisation grid of a lossy stream
 * @property {number[]} origin  (3)
 * @property {number} step
 * @property {number[]} counts  (3) largest grid index per axis
 * @property {number} bits  bit length of the largest count (at least 1)
 */

/** @param {number} n */
export const bitLength = (n) => (n > 0 ? Math.floor(Math.log2(n)) + 1 : 0);

/**
 * Build the Plan from the decoded connectivity (docs/format.md, "Prediction").
 * @param {Traversal} trav
 * @returns {Plan}
 */
export function predictionPlan(trav) {
  return { ...neighbourTerms(trav), fallback: birthRules(trav) };
}

/**
 * Parallelogram terms of every vertex over the faces around it (multi-way prediction).
 *
 * Quad (v, x, w, y): term x + y - w. Triangle (v, x, y) whose edge x -> y borders a triangle
 * or quad g: term x + y - mean(o_a, o_b), o_a following x and o_b preceding y in g. A term
 * counts only if all its operands are smaller than v. Ordered by (v, face, corner).
 * @param {Traversal} trav
 */
function neighbourTerms(trav) {
  const { faces, birth } = trav;
  const n = birth.length;
  /** @type {Map<number, [number, number]>} directed edge -> (face, corner of its source) */
  const edgeAt = new Map();
  faces.forEach((face, f) => face.forEach((u, c) => edgeAt.set(u * n + face[(c + 1) % face.length], [f, c])));
  /** @type {number[][]} per vertex, its terms' operands, flat */
  const mine = Array.from({ length: n }, () => []);
  for (const face of faces) {
    const k = face.length;
    face.forEach((v, c) => {
      const x = face[(c + 1) % k];
      const y = face[(c - 1 + k) % k];
      if (k === 4) {
        const w = face[(c + 2) % 4];
        if (x < v && y < v && w < v) mine[v].push(x, y, w, w);
      } else if (k === 3) {
        // Twin of the half-edge x -> y: the corner whose half-edge runs y -> x.
        const twin = edgeAt.get(y * n + x);
        if (!twin) return;
        const g = faces[twin[0]];
        const m = twin[1];
        if (g.length > 4) return;
        const oA = g[(m + 2) % g.length];
        const oB = g[(m - 1 + g.length) % g.length];
        if (x < v && y < v && oA < v && oB < v) mine[v].push(x, y, oA, oB);
      }
    });
  }
  const termOffsets = new Int32Array(n + 1);
  for (let v = 0; v < n; v++) termOffsets[v + 1] = termOffsets[v] + mine[v].length / 4;
  const terms = new Int32Array(4 * termOffsets[n]);
  for (let v = 0; v < n; v++) terms.set(mine[v], 4 * termOffsets[v]);
  return { termOffsets, terms };
}

/** @param {Traversal} trav */
function birthRules(trav) {
  const { faces, birth } = trav;
  const plan = new Int32Array(5 * birth.length);
  birth.forEach(([d, i], v) => {
    const face = faces[d];
    const k = face.length;
    const gate = trav.gateOf[d];
    /** @type {number[]} */
    let row;
    if (i === 0) row = v === 0 ? [CENTER] : [COPY, v - 1];
    else if (i === 1) row = [COPY, face[0]];
    else {
      const prev = face[i - 1];
      const next = face[(i + 1) % k];
      if (gate === null) {
        if (next < v) row = k === 3 ? [MID, prev, next] : [PARA, prev, next, face[i - 2]];
        else row = [COPY, prev];
      } else {
        const g = faces[gate[0]];
        const oA = g[(gate[1] + 2) % g.length];
        const oB = g[(gate[1] - 1 + g.length) % g.length];
        if (next < v) row = k === 3 ? [TRI, face[0], face[1], oA, oB] : [PARA, prev, next, face[i - 2]];
        else if (i === 2) row = [EXTRAP, face[1], oB];
        else row = [COPY, prev];
      }
    }
    plan.set(row, 5 * v);
  });
  return plan;
}

// -- quantised positions ------------------------------------------------------------------------

// Largest grid index per axis (24-bit grids).
export const MAX_GRID = 2 ** 24 - 1;

/**
 * Grid indices (3V) back to positions.
 * @param {Float64Array} q
 * @param {Grid} grid
 */
export function dequantise(q, grid) {
  const out = new Float64Array(q.length);
  for (let k = 0; k < q.length; k++) out[k] = grid.origin[k % 3] + q[k] * grid.step;
  return out;
}

/**
 * The birth-rule prediction of one axis, on integers.
 * @param {number} kind
 * @param {number} a @param {number} b @param {number} c @param {number} d  operand values
 * @param {number} centre
 */
function fallbackInt(kind, a, b, c, d, centre) {
  if (kind === CENTER) return centre;
  if (kind === COPY) return a;
  if (kind === PARA) return a + b - c;
  if (kind === TRI) return a + b - Math.floor((c + d) / 2);
  if (kind === MID) return Math.floor((a + b) / 2);
  return a + a - b;
}

/**
 * Grid indices (3V, canonical order) of a lossy stream.
 * @param {RangeDecoder} dec
 * @param {Plan} plan
 * @param {Grid} grid
 * @param {Fail} fail
 */
export function decodeQuantised(dec, plan, grid, fail) {
  const { termOffsets, terms, fallback } = plan;
  const n = termOffsets.length - 1;
  const q = new Float64Array(3 * n);
  const model = new SIntModel(grid.bits);
  for (let v = 0; v < n; v++) {
    const t0 = termOffsets[v];
    const count = termOffsets[v + 1] - t0;
    const f = 5 * v;
    for (let axis = 0; axis < 3; axis++) {
      const top = grid.counts[axis];
      const at = (/** @type {number} */ w) => q[3 * w + axis];
      let p;
      if (count) {
        let total = 0;
        for (let t = 4 * t0; t < 4 * (t0 + count); t += 4) {
          total += at(terms[t]) + at(terms[t + 1]) - Math.floor((at(terms[t + 2]) + at(terms[t + 3])) / 2);
        }
        p = Math.floor((total + (count >> 1)) / count);
      } else {
        const o = fallback;
        p = fallbackInt(o[f], at(o[f + 1]), at(o[f + 2]), at(o[f + 3]), at(o[f + 4]), Math.floor(top / 2));
      }
      const value = Math.min(Math.max(p, 0), top) + model.decode(dec);
      if (!(value >= 0 && value <= top)) throw fail(`vertex ${v} axis ${axis}: grid index ${value} outside 0..${top}`);
      q[3 * v + axis] = value;
    }
  }
  return q;
}

// -- lossless (float32) positions ---------------------------------------------------------------

/**
 * The birth-rule prediction of one axis, on floats.
 * @param {number} kind
 * @param {number} a @param {number} b @param {number} c @param {number} d  operand values
 */
function fallbackFloat(kind, a, b, c, d) {
  if (kind === CENTER) return 0.0;
  if (kind === COPY) return a;
  if (kind === PARA) return (a + b) - c;
  if (kind === TRI) return (a + b) - (c + d) * 0.5;
  if (kind === MID) return (a + b) * 0.5;
  return (a + a) - b;
}

/**
 * Float32 positions (3V, canonical order) of a lossless stream.
 * @param {RangeDecoder} dec
 * @param {Plan} plan
 * @param {Fail} fail
 */
export function decodeLossless(dec, plan, fail) {
  const { termOffsets, terms, fallback } = plan;
  const n = termOffsets.length - 1;
  const x = new Float64Array(3 * n);
  const model = new SIntModel(32);
  const f32 = new Float32Array(1);
  const u32 = new Uint32Array(f32.buffer);
  for (let v = 0; v < n; v++) {
    const t0 = termOffsets[v];
    const count = termOffsets[v + 1] - t0;
    const f = 5 * v;
    for (let axis = 0; axis < 3; axis++) {
      const at = (/** @type {number} */ w) => x[3 * w + axis];
      let p;
      if (count) {
        let total = 0.0;
        for (let t = 4 * t0; t < 4 * (t0 + count); t += 4) {
          total += (at(terms[t]) + at(terms[t + 1])) - (at(terms[t + 2]) + at(terms[t + 3])) * 0.5;
        }
        p = total / count;
      } else {
        const o = fallback;
        p = fallbackFloat(o[f], at(o[f + 1]), at(o[f + 2]), at(o[f + 3]), at(o[f + 4]));
      }
      // Clamping keeps the float32 rounding finite.
      f32[0] = Math.min(Math.max(p, -FLT_MAX), FLT_MAX);
      const bits = u32[0];
      const value = (bits >= 2 ** 31 ? 0xffffffff - bits : bits + 2 ** 31) + model.decode(dec);
      if (!(value >= 0 && value <= 0xffffffff)) throw fail(`vertex ${v} axis ${axis}: float32 image ${value} out of range`);
      u32[0] = value < 2 ** 31 ? 0xffffffff - value : value - 2 ** 31;
      if (!Number.isFinite(f32[0])) throw fail(`vertex ${v} axis ${axis}: decoded position ${f32[0]} is not finite`);
      x[3 * v + axis] = f32[0];
    }
  }
  return x;
}

// -- weights ------------------------------------------------------------------------------------

/**
 * Sparse weights in canonical element order: a flag per element, a value per non-default one;
 * float64 weights (their range is checked by the mesh).
 * @param {RangeDecoder} dec
 * @param {number} count
 * @param {boolean} lossless
 */
export function decodeWeights(dec, count, lossless) {
  const flag = probabilities(2);
  const zero = probabilities(1);
  const out = new Float64Array(count);
  const f32 = new Float32Array(1);
  const u32 = new Uint32Array(f32.buffer);
  let last = 0;
  for (let k = 0; k < count; k++) {
    last = dec.bit(flag, last);
    if (!last) out[k] = 1.0;
    else if (!dec.bit(zero, 0)) out[k] = 0.0;
    else if (lossless) {
      u32[0] = dec.direct(32);
      out[k] = f32[0];
    } else out[k] = dec.direct(WEIGHT_BITS) / WEIGHT_ONE;
  }
  return out;
}
