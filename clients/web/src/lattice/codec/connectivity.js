// Polygon connectivity: the region-growing traversal of lattice_core/codec/connectivity.py,
// driven by the decoder's answers (format section 5, "Connectivity").
//
// The mesh grows face by face from a stack of gates (half-edges of decoded faces; a new face
// pushes its corners last to first, so the edge after the gate is popped first). Popping a
// gate whose far side is still undecoded costs one symbol: "boundary", or the size k of the
// face across it. That face starts with the gate's two vertices; each further corner is N (a
// new vertex), P (the vertex x of the most recent open border half-edge x -> previous corner),
// S (the vertex y of the most recent open border half-edge first corner -> y) or X (any decoded
// vertex, by reference). The traversal fixes the canonical numbering: vertices by first
// appearance, faces in decoding order, each face rotated to start at its gate.

import { MAX_CORNERS, MAX_FACE_SIZE } from "./errors.js";
import { UIntModel, probabilities } from "./rangecoder.js";

export const SYM_N = 0;
export const SYM_P = 1;
export const SYM_S = 2;
export const SYM_X = 3;
const SIZE_TREE_LEAVES = 8; // face sizes 3..9 coded in the tree, 10+ escape (leaf 7)

/**
 * @typedef {import("./rangecoder.js").RangeDecoder} RangeDecoder
 * @typedef {(reason: string) => Error} Fail
 *
 * @typedef {object} Traversal  the decoded connectivity in canonical order
 * @property {number[][]} faces  canonical faces in decoding order
 * @property {([number, number] | null)[]} gateOf  per face, the decoded face and corner of the
 *   gate it was reached through, or null for the first face of a component
 * @property {[number, number][]} birth  per vertex id, (face, corner) where it first appeared
 */

/** @param {number} k */
const sizeClass = (k) => (k === 3 ? 0 : k === 4 ? 1 : 2);

/** Adaptive probabilities of the connectivity symbols (docs/format.md lists the contexts). */
class Models {
  constructor() {
    this.boundary = probabilities(2);
    // Size tree per context: 0..2 = class of the previous face, 3 = first face of a component.
    this.size = [0, 1, 2, 3].map(() => probabilities(SIZE_TREE_LEAVES));
    this.sizeEscape = new UIntModel(8);
    this.isNew = probabilities(12);
    this.isP = probabilities(12);
    this.isS = probabilities(12);
    this.ref = new UIntModel(21);
  }
}

/**
 * @param {RangeDecoder} dec
 * @param {Models} m
 * @param {number} ctx
 */
function decodeSize(dec, m, ctx) {
  const probs = m.size[ctx];
  let node = 1;
  for (let k = 0; k < 3; k++) node = node * 2 + dec.bit(probs, node);
  const leaf = node - SIZE_TREE_LEAVES;
  if (leaf === SIZE_TREE_LEAVES - 1) return 3 + leaf + m.sizeEscape.decode(dec);
  return 3 + leaf;
}

/**
 * @param {number} k
 * @param {number} i
 * @param {number} lastSymbol
 */
const symbolContext = (k, i, lastSymbol) => (sizeClass(k) * 2 + (i === k - 1 ? 1 : 0)) * 2 + (lastSymbol === SYM_N ? 1 : 0);

/** Reads the answers to `traverse` from the range decoder. */
export class DecoderIO {
  /**
   * @param {RangeDecoder} dec
   * @param {Fail} fail
   */
  constructor(dec, fail) {
    this.dec = dec;
    this.m = new Models();
    this.fail = fail;
  }

  /** @param {number} ctx */
  size(ctx) {
    const k = decodeSize(this.dec, this.m, ctx);
    if (k > MAX_FACE_SIZE) throw this.fail(`face size ${k} exceeds limit ${MAX_FACE_SIZE}`);
    return k;
  }

  /** @param {number} ctx */
  startFace(ctx) {
    return this.size(ctx);
  }

  /**
   * The size of the face across a gate, or 0 for a boundary.
   * @param {number} boundaryCtx
   * @param {number} sizeCtx
   */
  gate(boundaryCtx, sizeCtx) {
    if (this.dec.bit(this.m.boundary, boundaryCtx)) return 0;
    return this.size(sizeCtx);
  }

  /**
   * The symbol of a corner, and the vertex an X symbol refers to (else -1).
   * @param {number} ctx
   * @param {number} nDecoded
   * @returns {[number, number]}
   */
  corner(ctx, nDecoded) {
    const { m, dec } = this;
    if (!dec.bit(m.isNew, ctx)) return [SYM_N, -1];
    if (!dec.bit(m.isP, ctx)) return [SYM_P, -1];
    if (!dec.bit(m.isS, ctx)) return [SYM_S, -1];
    const delta = m.ref.decode(dec);
    if (delta >= nDecoded) throw this.fail(`vertex reference ${nDecoded - 1 - delta} is negative`);
    return [SYM_X, nDecoded - 1 - delta];
  }
}

/**
 * Run the traversal state machine until `nFaces` faces exist. Throws (through `fail`) when the
 * symbols describe something impossible: more than `nVertices` vertices, a repeated vertex in a
 * face, a directed edge used twice, a reference to a missing candidate, or too many corners.
 * @param {DecoderIO} io
 * @param {number} nVertices
 * @param {number} nFaces
 * @param {Fail} fail
 * @returns {Traversal}
 */
export function traverse(io, nVertices, nFaces, fail) {
  /** @type {Traversal} */
  const out = { faces: [], gateOf: [], birth: [] };
  const { faces, birth } = out;
  // Directed edges u -> v as the number u * nVertices + v.
  const halfEdges = new Set();
  const closed = new Set();
  /** @type {Map<number, number[]>} */
  const openIn = new Map();
  /** @type {Map<number, number[]>} */
  const openOut = new Map();
  /** @type {number[]} (face, corner) pairs, flat */
  const stack = [];
  let nCorners = 0;
  let lastBoundary = 0;
  let lastSizeClass = 0;
  let lastSymbol = SYM_N;
  const key = (/** @type {number} */ u, /** @type {number} */ v) => u * nVertices + v;
  const remove = (/** @type {Map<number, number[]>} */ map, /** @type {number} */ at, /** @type {number} */ x) => {
    const list = /** @type {number[]} */ (map.get(at));
    list.splice(list.indexOf(x), 1);
  };
  const newVertex = (/** @type {number} */ faceId, /** @type {number} */ corner) => {
    if (birth.length >= nVertices) throw fail(`a new vertex would exceed vertex_count=${nVertices}`);
    birth.push([faceId, corner]);
    return birth.length - 1;
  };
  const addFace = (/** @type {number[]} */ face, /** @type {[number, number] | null} */ gate) => {
    const k = face.length;
    if (new Set(face).size !== k) throw fail(`face ${faces.length} [${face}] repeats a vertex`);
    for (let c = 0; c < k; c++) {
      const u = face[c];
      const v = face[(c + 1) % k];
      if (halfEdges.has(key(u, v))) throw fail(`face ${faces.length} reuses directed edge ${u} -> ${v}`);
      if (closed.has(key(v, u))) throw fail(`face ${faces.length} is glued to boundary edge ${v} -> ${u}`);
    }
    nCorners += k;
    if (nCorners > MAX_CORNERS) throw fail(`more than ${MAX_CORNERS} face corners`);
    const fid = faces.length;
    for (let c = 0; c < k; c++) {
      const u = face[c];
      const v = face[(c + 1) % k];
      halfEdges.add(key(u, v));
      if (halfEdges.has(key(v, u))) {
        remove(openOut, v, u);
        remove(openIn, u, v);
      } else {
        if (!openOut.has(u)) openOut.set(u, []);
        if (!openIn.has(v)) openIn.set(v, []);
        /** @type {number[]} */ (openOut.get(u)).push(v);
        /** @type {number[]} */ (openIn.get(v)).push(u);
      }
    }
    faces.push(face);
    out.gateOf.push(gate);
    for (let c = k - 1; c >= 0; c--) stack.push(fid, c);
  };

  while (faces.length < nFaces) {
    if (!stack.length) {
      const k = io.startFace(3);
      const fid = faces.length;
      addFace(Array.from({ length: k }, (_, c) => newVertex(fid, c)), null);
      lastSizeClass = sizeClass(k);
      continue;
    }
    const j = /** @type {number} */ (stack.pop());
    const g = /** @type {number} */ (stack.pop());
    const gateFace = faces[g];
    const u = gateFace[j];
    const v = gateFace[(j + 1) % gateFace.length];
    if (halfEdges.has(key(v, u)) || closed.has(key(u, v))) continue;
    const k = io.gate(lastBoundary, lastSizeClass);
    if (k === 0) {
      closed.add(key(u, v));
      remove(openOut, u, v);
      remove(openIn, v, u);
      lastBoundary = 1;
      continue;
    }
    lastBoundary = 0;
    lastSizeClass = sizeClass(k);
    const fid = faces.length;
    const face = [v, u];
    for (let i = 2; i < k; i++) {
      const into = openIn.get(face[i - 1]);
      const outOf = openOut.get(v);
      const candidates = [into?.length ? into[into.length - 1] : -1, outOf?.length ? outOf[outOf.length - 1] : -1];
      const [symbol, ref] = io.corner(symbolContext(k, i, lastSymbol), birth.length);
      lastSymbol = symbol;
      if (symbol === SYM_N) face.push(newVertex(fid, i));
      else if (symbol === SYM_X) face.push(ref);
      else {
        const vid = candidates[symbol - SYM_P];
        if (vid < 0) throw fail(`face ${fid} corner ${i}: symbol ${"PS"[symbol - SYM_P]} has no candidate`);
        face.push(vid);
      }
    }
    addFace(face, [g, j]);
  }
  if (birth.length !== nVertices) throw fail(`connectivity uses ${birth.length} vertices, header says ${nVertices}`);
  return out;
}
