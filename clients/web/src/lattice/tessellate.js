// Index-shared tessellation plans: which sub-patch sample becomes which output vertex; a port of
// lattice_core/tessellate.py.
//
// A plan depends only on the stencil (topology and weights) and the tessellation number n, never
// on positions, so it is built once and reused for every frame (surface.js evaluates it). Output
// vertices are keyed as in design note 2.8: sub-patch corners by their M1 face, side samples by
// (M1 edge, index counted from the lower-id end face), inner samples by (patch, i, j), and
// numbered like the Python core (sorted keys), so indices match it exactly. Two keyings:
//
// * the split keying (buildPlan), where the two sheets of a crease have their own vertices (for
//   rendering with the normal jump), and
// * the welded keying (weldPlan), where crease and boundary keys are canonical (lattice edge or
//   lattice vertex), so a closed lattice gives a closed 2-manifold triangle mesh.

import { gridBasis } from "./gregory.js";
import { twistTable } from "./patchgrid.js";

/**
 * @typedef {import("./rounding.js").RoundingStencil} RoundingStencil
 *
 * @typedef {object} TessellationPlan
 * @property {number} n
 * @property {number} nSplit       render vertices (crease sheets separate)
 * @property {number} nTriangles   2 n^2 P
 * @property {Float64Array} twist  (12 S) the f_u corner terms at every grid sample, S = (n+1)^2
 *                                (patchgrid.js)
 * @property {Int32Array} homeAt (P S) split vertex whose home each grid sample is, or -1
 * @property {Float64Array} gridU  (S)
 * @property {Float64Array} gridV  (S)
 * @property {Int32Array} homePatch  (nSplit) where each split vertex is evaluated
 * @property {Int32Array} homeSample (nSplit)
 * @property {Int32Array} cornerRows  split vertices that are sub-patch corners (ascending)
 * @property {Int32Array} cornerFaces their M1 faces
 * @property {Uint32Array} splitFaces (3T) triangles over split vertices
 *
 * @typedef {object} WeldedPlan
 * @property {number} nWelded      welded vertices (closed lattice -> closed 2-manifold)
 * @property {Int32Array} weld     (nSplit) welded vertex of each split vertex
 * @property {Uint32Array} faces   (3T) triangles over welded vertices
 */

/**
 * Build the tessellation plan of tessellation number n >= 1.
 * @param {RoundingStencil} stencil
 * @param {number} n
 * @returns {TessellationPlan}
 */
export function buildPlan(stencil, n) {
  if (!Number.isInteger(n) || n < 1) {
    throw new RangeError(`tessellation number n=${n} must be an integer >= 1`);
  }
  const { m1, nPatches: P } = stencil;
  const n1 = n + 1;
  const S = n1 * n1;

  // Split keying: faces and edges as they are.
  const identityF = Int32Array.from({ length: m1.nFaces }, (_, f) => f);
  const identityE = Int32Array.from({ length: m1.nEdges }, (_, e) => e);
  const splitIds = gridIds(stencil, n, identityF, identityE);
  // np.unique over split keys: rank = position among sorted distinct keys; first occurrence.
  let maxKey = 0;
  for (let k = 0; k < splitIds.length; k++) if (splitIds[k] > maxKey) maxKey = splitIds[k];
  const rank = new Int32Array(maxKey + 1).fill(-1);
  for (let k = 0; k < splitIds.length; k++) rank[splitIds[k]] = 0;
  let nSplit = 0;
  for (let key = 0; key <= maxKey; key++) if (rank[key] === 0) rank[key] = ++nSplit;
  const split = new Int32Array(splitIds.length);
  const first = new Int32Array(nSplit).fill(-1);
  for (let k = 0; k < splitIds.length; k++) {
    const r = rank[splitIds[k]] - 1;
    split[k] = r;
    if (first[r] < 0) first[r] = k;
  }
  const homePatch = new Int32Array(nSplit);
  const homeSample = new Int32Array(nSplit);
  for (let r = 0; r < nSplit; r++) {
    homePatch[r] = Math.floor(first[r] / S);
    homeSample[r] = first[r] - homePatch[r] * S;
  }
  const cornerFace = new Int32Array(nSplit).fill(-1); // M1 face of sub-patch corner vertices
  const cornerSamples = [0, n, S - 1, S - 1 - n]; // (0,0), (n,0), (n,n), (0,n)
  for (let k = 0; k < 4; k++) {
    for (let p = 0; p < P; p++) {
      cornerFace[split[p * S + cornerSamples[k]]] = stencil.patchFaces[4 * p + k];
    }
  }

  let nCorners = 0;
  for (let r = 0; r < nSplit; r++) if (cornerFace[r] >= 0) nCorners++;
  const cornerRows = new Int32Array(nCorners);
  const cornerFaces = new Int32Array(nCorners);
  for (let r = 0, k = 0; r < nSplit; r++) {
    if (cornerFace[r] >= 0) {
      cornerRows[k] = r;
      cornerFaces[k++] = cornerFace[r];
    }
  }

  const nTriangles = 2 * n * n * P;
  const splitFaces = new Uint32Array(3 * nTriangles);
  let t = 0;
  for (let p = 0; p < P; p++) {
    const row = p * S;
    for (let j = 0; j < n; j++) {
      for (let i = 0; i < n; i++) {
        const s00 = row + j * n1 + i;
        const q0 = split[s00];
        const q1 = split[s00 + 1];
        const q2 = split[s00 + n1 + 1];
        const q3 = split[s00 + n1];
        splitFaces[t++] = q0;
        splitFaces[t++] = q1;
        splitFaces[t++] = q2;
        splitFaces[t++] = q0;
        splitFaces[t++] = q2;
        splitFaces[t++] = q3;
      }
    }
  }

  // The split vertex whose home each grid sample is, -1 where none (evaluated once each).
  const homeAt = new Int32Array(P * S).fill(-1);
  for (let r = 0; r < nSplit; r++) homeAt[first[r]] = r;
  const basis = gridBasis(n);
  return {
    n,
    nSplit,
    nTriangles,
    twist: twistTable(basis, S),
    homeAt,
    gridU: basis.u,
    gridV: basis.v,
    homePatch,
    homeSample,
    cornerRows,
    cornerFaces,
    splitFaces,
  };
}

/**
 * The welded keying of a plan, for `tessellate` (rendering needs only the split one): ghost
 * faces, and the boundary curves between two ghost faces, by canonical key.
 * @param {RoundingStencil} stencil
 * @param {TessellationPlan} plan
 * @returns {WeldedPlan}
 */
export function weldPlan(stencil, plan) {
  const { m1, nPatches: P } = stencil;
  const { n, nSplit } = plan;
  const nReal = stencil.nRealM1Faces;
  const F1 = m1.nFaces;
  const E1 = m1.nEdges;
  const faceKey = Int32Array.from({ length: F1 }, (_, f) => (f >= nReal ? nReal + stencil.ghostKey[f] : f));
  // An edge with one face looks up face -1, which (as numpy indexing does in the core) means
  // the last face.
  const eFaces = edgeFaces(m1);
  const isGhost = (/** @type {number} */ f) => (f < 0 ? F1 - 1 : f) >= nReal;
  const edgeKey = Int32Array.from({ length: E1 }, (_, e) => e);
  for (let e = 0; e < E1; e++) {
    if (isGhost(eFaces[2 * e]) && isGhost(eFaces[2 * e + 1])) {
      const a = m1.edges[2 * e];
      const realEnd = a < P ? a : m1.edges[2 * e + 1];
      edgeKey[e] = E1 + stencil.vertexKeyOfM1[realEnd];
    }
  }
  const weldedIds = gridIds(stencil, n, faceKey, edgeKey);
  // Numbered in order of first appearance among split vertices, so that the weld is the
  // identity wherever nothing merges.
  let maxWeld = 0;
  for (let k = 0; k < weldedIds.length; k++) if (weldedIds[k] > maxWeld) maxWeld = weldedIds[k];
  const weldOf = new Int32Array(maxWeld + 1).fill(-1);
  const weld = new Int32Array(nSplit);
  const S = (n + 1) * (n + 1);
  let nWelded = 0;
  for (let r = 0; r < nSplit; r++) {
    const key = weldedIds[plan.homePatch[r] * S + plan.homeSample[r]];
    if (weldOf[key] < 0) weldOf[key] = nWelded++;
    weld[r] = weldOf[key];
  }
  const faces = new Uint32Array(plan.splitFaces.length);
  for (let k = 0; k < faces.length; k++) faces[k] = weld[plan.splitFaces[k]];
  return { nWelded, weld, faces };
}

/**
 * (2 E1) the faces on either side of every M1 edge (-1 where there is none), first in
 * half-edge order.
 * @param {import("./topology.js").Topology} m1
 */
function edgeFaces(m1) {
  const out = new Int32Array(2 * m1.nEdges).fill(-1);
  for (let h = 0; h < m1.nHalfedges; h++) {
    const e = m1.heEdge[h];
    if (out[2 * e] < 0) out[2 * e] = m1.heFace[h];
    else out[2 * e + 1] = m1.heFace[h];
  }
  return out;
}

/**
 * (P (n+1)^2) vertex key of every grid sample of every patch (not yet compacted).
 * @param {RoundingStencil} stencil
 * @param {number} n
 * @param {Int32Array} faceKey
 * @param {Int32Array} edgeKey
 */
function gridIds(stencil, n, faceKey, edgeKey) {
  const P = stencil.nPatches;
  const n1 = n + 1;
  const S = n1 * n1;
  const ids = new Int32Array(P * S);
  let nFaceKeys = 0;
  for (const k of faceKey) nFaceKeys = Math.max(nFaceKeys, k + 1);
  let nEdgeKeys = 0;
  for (const k of edgeKey) nEdgeKeys = Math.max(nEdgeKeys, k + 1);
  const curveBase = nFaceKeys;
  const innerBase = curveBase + nEdgeKeys * Math.max(n - 1, 0);
  if (innerBase + P * (n - 1) ** 2 > 2 ** 31 - 1) {
    throw new RangeError(`tessellation number n=${n} is too large for ${P} sub-patches`);
  }
  const corners = [0, n, S - 1, S - 1 - n];
  // (start corner, end corner, first sample, sample stride) of the sides v=0, u=1, v=1, u=0,
  // flat: indexed rather than destructured, since this runs once per patch before the JIT
  // has optimised it.
  const sides = [0, 1, 0, 1, 1, 2, n, n1, 3, 2, n * n1, 1, 0, 3, 0, n1];
  const f = new Int32Array(4);
  for (let p = 0; p < P; p++) {
    const row = p * S;
    for (let k = 0; k < 4; k++) {
      f[k] = faceKey[stencil.patchFaces[4 * p + k]];
      ids[row + corners[k]] = f[k];
    }
    for (let side = 0; side < 4; side++) {
      const s0 = sides[4 * side + 2];
      const stride = sides[4 * side + 3];
      const forward = f[sides[4 * side]] < f[sides[4 * side + 1]];
      const base = curveBase + edgeKey[stencil.patchEdges[4 * p + side]] * (n - 1) - 1;
      for (let t = 1; t < n; t++) ids[row + s0 + t * stride] = base + (forward ? t : n - t);
    }
    const inner = innerBase + p * (n - 1) ** 2;
    for (let j = 1; j < n; j++) {
      for (let i = 1; i < n; i++) ids[row + j * n1 + i] = inner + (j - 1) * (n - 1) + (i - 1);
    }
  }
  return ids;
}
