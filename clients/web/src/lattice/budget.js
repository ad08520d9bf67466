// The least payload a .lat stream can have: a port of lattice_core/codec/budget.py (the
// argument that makes the bound sound is written there and in docs/format.md, section 3). Counts
// that the bytes present cannot hold are refused before any of the work they claim (decode.js).

// Adaptive decisions at most per payload byte (each costs more than 1/189 bit), and the weight
// of one direct bit in decisions; SLACK_BYTES covers the coder's lookahead.
const DECISIONS_PER_BYTE = 1512;
const DIRECT_BIT_DECISIONS = 189;
const SLACK_BYTES = 2;
const MAX_FIRST_FACE = 255;

/** @param {number} n */
const bitlen = (n) => (n > 0 ? Math.floor(Math.log2(n)) + 1 : 0);
/** Direct bits of one entry of a permutation of `count` elements (format section 8). */
const width = (/** @type {number} */ count) => Math.max(1, bitlen(count - 1));

/**
 * [adaptive decisions, direct bits] every decodable stream with these header counts and flags
 * codes at least.
 * @param {number} nVertices
 * @param {number} nFaces
 * @param {{vertexWeights: boolean, edgeWeights: boolean, order: boolean}} sections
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
 * [adaptive decisions, direct bits] the sections after the connectivity still code at least.
 * @param {number} nVertices
 * @param {number[][]} faces the decoded faces
 * @param {number} nEdges
 * @param {{vertexWeights: boolean, edgeWeights: boolean, order: boolean}} sections
 * @returns {[number, number]}
 */
export function remainingFloor(nVertices, faces, nEdges, { vertexWeights, edgeWeights, order }) {
  let decisions = 3 * nVertices;
  if (vertexWeights) decisions += nVertices;
  if (edgeWeights) decisions += nEdges;
  let direct = 0;
  if (order) {
    direct = nVertices * width(nVertices) + faces.length * width(faces.length);
    for (const face of faces) direct += bitlen(face.length - 1);
  }
  return [decisions, direct];
}

/**
 * 0 when `available` more bytes can hold the decisions, else the fewest bytes that could.
 * @param {[number, number]} floor [adaptive decisions, direct bits]
 * @param {number} available
 * @returns {number}
 */
export function shortfall([decisions, direct], available) {
  const need = decisions + DIRECT_BIT_DECISIONS * direct;
  if (need <= DECISIONS_PER_BYTE * (available + SLACK_BYTES)) return 0;
  return Math.ceil(need / DECISIONS_PER_BYTE) - SLACK_BYTES;
}
