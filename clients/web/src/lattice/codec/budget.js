// The least payload a .lat stream can have: a port of lattice_core/codec/budget.py (the
// argument that makes the bound sound is written there and in docs/format.md, section 3).
// Counts that the bytes present cannot hold are refused before any of the work they claim.

import { CodecError } from "./errors.js";

// Adaptive decisions at most per payload byte (each costs more than 1/189 bit), and the weight
// of one direct bit in decisions; SLACK_BYTES covers the coder's lookahead.
export const DECISIONS_PER_BYTE = 1512;
export const DIRECT_BIT_DECISIONS = 189;
export const SLACK_BYTES = 2;
const MAX_FIRST_FACE = 255; // corners of a face (a component's first face brings that many vertices)

/**
 * @typedef {{vertexWeights: boolean, edgeWeights: boolean, order: boolean}} Sections
 */

/** @param {number} n */
const bitLength = (n) => (n > 0 ? Math.floor(Math.log2(n)) + 1 : 0);

/**
 * Direct bits of one entry of a permutation of `count` elements (docs/format.md, 8).
 * @param {number} count
 */
const width = (count) => Math.max(1, bitLength(count - 1));

/**
 * [adaptive decisions, direct bits] that every decodable stream with these header counts and
 * flags codes at least.
 * @param {number} nVertices
 * @param {number} nFaces
 * @param {Sections} sections
 * @returns {[number, number]}
 */
export function headerFloor(nVertices, nFaces, { vertexWeights, edgeWeights, order }) {
  const components = Math.min(nFaces, Math.floor(nVertices / 3));
  const laterFaces = nFaces - components;
  const corners = Math.max(laterFaces, nVertices - MAX_FIRST_FACE * components);
  let decisions = 3 * nFaces + laterFaces + corners + 3 * nVertices;
  if (vertexWeights) decisions += nVertices;
  if (edgeWeights) decisions += Math.max(Math.ceil((3 * nFaces) / 2), nVertices - components);
  const direct = order ? nVertices * width(nVertices) + nFaces * (width(nFaces) + 2) : 0;
  return [decisions, direct];
}

/**
 * [adaptive decisions, direct bits] the sections after the connectivity still code at least,
 * now that the faces (`faceSizes`) and the number of edges are known.
 * @param {number} nVertices
 * @param {number[]} faceSizes
 * @param {number} nEdges
 * @param {Sections} sections
 * @returns {[number, number]}
 */
export function remainingFloor(nVertices, faceSizes, nEdges, { vertexWeights, edgeWeights, order }) {
  let decisions = 3 * nVertices;
  if (vertexWeights) decisions += nVertices;
  if (edgeWeights) decisions += nEdges;
  let direct = 0;
  if (order) {
    direct = nVertices * width(nVertices) + faceSizes.length * width(faceSizes.length);
    for (const k of faceSizes) direct += bitLength(k - 1);
  }
  return [decisions, direct];
}

/**
 * Throw CodecError(offset, field, ...) unless `available` more bytes can hold `decisions`
 * adaptive decisions and `direct` direct bits; the message says how many bytes they need.
 * @param {[number, number]} floor [decisions, direct bits]
 * @param {number} available
 * @param {{offset: number, field: string, what: string}} where
 */
export function checkRoom([decisions, direct], available, { offset, field, what }) {
  const need = decisions + DIRECT_BIT_DECISIONS * direct;
  if (need > DECISIONS_PER_BYTE * (available + SLACK_BYTES)) {
    const least = Math.ceil(need / DECISIONS_PER_BYTE) - SLACK_BYTES;
    throw new CodecError(offset, field, `${available} bytes cannot hold ${what} (that needs ${least} or more)`);
  }
}
