// Index-shared tessellation plans and the Lattice surface: a port of lattice_core/tessellate.py
// and the evaluation half of lattice_core/surface.py.
//
// A plan depends only on the stencil (topology and weights) and the tessellation number n, so it
// is built once and reused for every frame: new positions -> control points (one sparse product)
// -> grid evaluation at each plan vertex's home sample. Vertices are keyed as in design note
// 2.8, numbered like the Python core (sorted keys), so indices match it exactly.

import { basisAt, gridBasis } from "./gregory.js";
import { buildStencil } from "./rounding.js";
import { multiplyPoints } from "./sparse.js";

/**
 * @typedef {import("./rounding.js").RoundingStencil} RoundingStencil
 * @typedef {import("./mesh.js").LatticeMesh} LatticeMesh
 *
 * @typedef {object} TessellationPlan
 * @property {number} n
 * @property {number} nSplit       render vertices (crease sheets separate)
 * @property {number} nWelded      welded vertices (closed lattice -> closed 2-manifold)
 * @property {number} nTriangles   2 n^2 P
 * @property {Float64Array} bernstein (8 (n+1)) cubic Bernstein values and derivatives at i/n
 * @property {Float64Array} W      (20 S) Gregory basis at every grid sample, S = (n+1)^2
 * @property {Float64Array} Wu     (20 S) d/du
 * @property {Float64Array} Wv     (20 S) d/dv
 * @property {Int32Array} homeOrder      (nSplit) split vertices grouped by home patch
 * @property {Int32Array} patchHomeStart (P+1) start of each patch's run in homeOrder
 * @property {Int32Array} homeRow    (nSplit) per step of homeOrder: 8 j of its sample
 *   s = j (n+1) + i (into bernstein)
 * @property {Int32Array} homeColumn (nSplit) per step: 24 i (into evaluateInto's column rows)
 * @property {Float64Array} gridU  (S)
 * @property {Float64Array} gridV  (S)
 * @property {Int32Array} homePatch  (nSplit) where each split vertex is evaluated
 * @property {Int32Array} homeSample (nSplit)
 * @property {Int32Array} cornerRows  split vertices that are sub-patch corners (ascending)
 * @property {Int32Array} cornerFaces their M1 faces
 * @property {Uint32Array} splitFaces (3T) triangles over split vertices
 * @property {Int32Array} weld       (nSplit) welded vertex of each split vertex
 * @property {Uint32Array} faces     (3T) triangles over welded vertices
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
  const nReal = stencil.nRealM1Faces;
  const F1 = m1.nFaces;
  const E1 = m1.nEdges;
  const n1 = n + 1;
  const S = n1 * n1;

  // Split keying: faces and edges as they are.
  const identityF = Int32Array.from({ length: F1 }, (_, f) => f);
  const identityE = Int32Array.from({ length: E1 }, (_, e) => e);
  const splitIds = gridIds(stencil, n, identityF, identityE);
  // Welded keying: ghost faces, and the boundary curves between two ghost faces, by canonical
  // key. An edge with one face looks up face -1, which (as numpy indexing does in the core)
  // means the last face.
  const faceKey = Int32Array.from(identityF, (f) => (f >= nReal ? nReal + stencil.ghostKey[f] : f));
  const eFaces = edgeFaces(m1);
  const isGhost = (/** @type {number} */ f) => (f < 0 ? F1 - 1 : f) >= nReal;
  const edgeKey = identityE.slice();
  for (let e = 0; e < E1; e++) {
    if (isGhost(eFaces[2 * e]) && isGhost(eFaces[2 * e + 1])) {
      const a = m1.edges[2 * e];
      const realEnd = a < P ? a : m1.edges[2 * e + 1];
      edgeKey[e] = E1 + stencil.vertexKeyOfM1[realEnd];
    }
  }
  const weldedIds = gridIds(stencil, n, faceKey, edgeKey);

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
  // Welded ids numbered in order of first appearance among split vertices, so that the weld
  // is the identity wherever nothing merges.
  let maxWeld = 0;
  for (let k = 0; k < weldedIds.length; k++) if (weldedIds[k] > maxWeld) maxWeld = weldedIds[k];
  const weldOf = new Int32Array(maxWeld + 1).fill(-1);
  const weld = new Int32Array(nSplit);
  let nWelded = 0;
  for (let r = 0; r < nSplit; r++) {
    const key = weldedIds[first[r]];
    if (weldOf[key] < 0) weldOf[key] = nWelded++;
    weld[r] = weldOf[key];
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
  const faces = new Uint32Array(3 * nTriangles);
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
  for (let k = 0; k < splitFaces.length; k++) faces[k] = weld[splitFaces[k]];

  // Evaluation order: split vertices grouped by home patch (each patch's net is read once).
  const homeAt = new Int32Array(P * S).fill(-1);
  for (let r = 0; r < nSplit; r++) homeAt[first[r]] = r;
  const homeOrder = new Int32Array(nSplit);
  const patchHomeStart = new Int32Array(P + 1);
  for (let flat = 0, h = 0; flat < P * S; flat++) {
    if (homeAt[flat] >= 0) homeOrder[h++] = homeAt[flat];
    if ((flat + 1) % S === 0) patchHomeStart[(flat + 1) / S] = h;
  }
  const basis = gridBasis(n);
  const bernstein = new Float64Array(8 * n1);
  for (let i = 0; i < n1; i++) {
    const t = i / n;
    const c = 1 - t;
    bernstein.set(
      [c * c * c, 3 * t * c * c, 3 * t * t * c, t * t * t],
      8 * i,
    );
    bernstein.set([-3 * c * c, 3 * c * c - 6 * t * c, 6 * t * c - 3 * t * t, 3 * t * t], 8 * i + 4);
  }
  // Per evaluation step h: offsets of its grid row (8 j, into bernstein) and column (24 i).
  const homeRow = new Int32Array(nSplit);
  const homeColumn = new Int32Array(nSplit);
  for (let h = 0; h < nSplit; h++) {
    const s = homeSample[homeOrder[h]];
    homeRow[h] = 8 * Math.floor(s / n1);
    homeColumn[h] = 24 * (s % n1);
  }
  return {
    n,
    nSplit,
    nWelded,
    nTriangles,
    bernstein,
    W: basis.W,
    Wu: basis.Wu,
    Wv: basis.Wv,
    homeOrder,
    patchHomeStart,
    homeRow,
    homeColumn,
    gridU: basis.u,
    gridV: basis.v,
    homePatch,
    homeSample,
    cornerRows,
    cornerFaces,
    splitFaces,
    weld,
    faces,
  };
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
  // (start corner, end corner, first sample, sample stride) of the sides v=0, u=1, v=1, u=0
  const sides = [
    [0, 1, 0, 1],
    [1, 2, n, n1],
    [3, 2, n * n1, 1],
    [0, 3, 0, n1],
  ];
  for (let p = 0; p < P; p++) {
    const row = p * S;
    const f = [0, 1, 2, 3].map((k) => faceKey[stencil.patchFaces[4 * p + k]]);
    for (let k = 0; k < 4; k++) ids[row + corners[k]] = f[k];
    for (let side = 0; side < 4; side++) {
      const [a, b, s0, stride] = sides[side];
      const forward = f[a] < f[b];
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

/**
 * @typedef {object} TriangleMesh
 * @property {Float64Array} vertices      (3N) welded
 * @property {Uint32Array} faces          (3T) over welded vertices, counter-clockwise
 * @property {Float64Array} normals       (3N) unit, averaged over crease sheets
 * @property {Int32Array} splitVertices   (Ns) welded vertex of each render vertex
 * @property {Uint32Array} splitFaces     (3T) over render vertices
 * @property {Float64Array} splitNormals  (3Ns)
 * @property {number} nTriangles
 */

/**
 * The smooth surface of a Lattice mesh: one bicubic Gregory sub-patch per M1 vertex.
 *
 * Holds the stencil and the plans of every n asked for; `setVertices` is the warm path (same
 * topology and weights, new positions).
 */
export class LatticeSurface {
  /** Projection seeds for the current positions, built on first use. */
  /** @type {{xyz: Float64Array, patch: Int32Array, u: Float64Array, v: Float64Array} | null} */
  #seedCache = null;

  /**
   * @param {LatticeMesh} mesh
   * @param {RoundingStencil} [stencil] reuse a stencil of the same topology and weights
   */
  constructor(mesh, stencil = buildStencil(mesh)) {
    this.mesh = mesh;
    this.stencil = stencil;
    /** @type {Map<number, TessellationPlan>} */
    this.plans = new Map();
    this.control = new Float64Array(3 * stencil.control.nRows);
    this.tangent1 = new Float64Array(3 * stencil.fourierCos.nRows);
    this.tangent2 = new Float64Array(3 * stencil.fourierSin.nRows);
    /** Current lattice positions (3V). */
    this.vertices = mesh.vertices;
    /** Bounding-box diagonal of the lattice, the scale of every relative tolerance. */
    this.scale = 0;
    this.normalFloor = 0;
    this.setVertices(mesh.vertices);
  }

  get nPatches() {
    return this.stencil.nPatches;
  }

  /**
   * New lattice positions (3V), same topology and weights: one sparse product each for the
   * control points and the corner tangents.
   * @param {ArrayLike<number>} vertices
   */
  setVertices(vertices) {
    const X = vertices instanceof Float64Array ? vertices : Float64Array.from(vertices);
    if (X.length !== 3 * this.mesh.topology.nVertices) {
      throw new RangeError(`expected ${3 * this.mesh.topology.nVertices} coordinates`);
    }
    this.vertices = X;
    this.#seedCache = null;
    this.scale = diagonal(X);
    this.normalFloor = NORMAL_FLOOR * this.scale;
    multiplyPoints(this.stencil.control, X, this.control);
    multiplyPoints(this.stencil.fourierCos, X, this.tangent1);
    multiplyPoints(this.stencil.fourierSin, X, this.tangent2);
  }

  /**
   * The cached plan of tessellation number n.
   * @param {number} n
   */
  plan(n) {
    let plan = this.plans.get(n);
    if (plan === undefined) {
      plan = buildPlan(this.stencil, n);
      this.plans.set(n, plan);
    }
    return plan;
  }

  /**
   * Render arrays at tessellation number n: positions and unit normals of the split vertices
   * (crease sheets separate), written into the given arrays (Float32Array for the GPU).
   *
   * Normals are du x dv, the exact M1-face normal at sub-patch corners, and du x dv a small
   * step inside the patch where that vanishes (design note 2.5).
   *
   * @param {number} n
   * @param {Float32Array | Float64Array} positions (3 nSplit)
   * @param {Float32Array | Float64Array} normals (3 nSplit)
   */
  evaluateInto(n, positions, normals) {
    const plan = this.plan(n);
    const { bernstein: B, W, Wu, Wv, homeOrder, patchHomeStart, homeSample, homeRow, homeColumn } = plan;
    const n1 = n + 1;
    if (_R.length < 24 * n1) _R = new Float64Array(24 * n1);
    if (_bad.length < plan.nSplit) _bad = new Int32Array(plan.nSplit);
    const R = _R;
    const bad = _bad;
    let nBad = 0;
    const C = this.control;
    const tiny = REGULAR_TOLERANCE * this.scale;
    const floor2 = this.normalFloor * this.normalFloor;
    for (let p = 0, P = this.stencil.nPatches; p < P; p++) {
      const h0 = patchHomeStart[p];
      const h1 = patchHomeStart[p + 1];
      if (h0 === h1) continue;
      const cb = 60 * p;
      // Where f_u == f_v in all four inner slots (every M1 vertex surrounded by quads: most of
      // a quad-dominant lattice) the Gregory patch is the bicubic Bezier patch of its 16-point
      // net, a tensor product: rows R_j(u) once per grid column, then 4 terms per sample.
      let gap = 0;
      for (let k = 0; k < 4; k++) {
        const a = cb + 3 * INNER_SLOTS[k];
        const b = cb + 48 + 3 * k;
        gap = Math.max(gap, Math.abs(C[a] - C[b]), Math.abs(C[a + 1] - C[b + 1]));
        gap = Math.max(gap, Math.abs(C[a + 2] - C[b + 2]));
      }
      if (gap > tiny) {
        nBad = gregorySamples(C, cb, W, Wu, Wv, homeOrder, homeSample, h0, h1, positions, normals, floor2, bad, nBad);
        continue;
      }
      for (let j = 0; j < 4; j++) {
        const s0 = cb + 12 * j;
        for (let c = 0; c < 3; c++) {
          const b0 = C[s0 + c];
          const b1 = C[s0 + 3 + c];
          const b2 = C[s0 + 6 + c];
          const b3 = C[s0 + 9 + c];
          for (let i = 0, o = 3 * j + c; i < n1; i++, o += 24) {
            const q = 8 * i;
            R[o] = B[q] * b0 + B[q + 1] * b1 + B[q + 2] * b2 + B[q + 3] * b3;
            R[o + 12] = B[q + 4] * b0 + B[q + 5] * b1 + B[q + 6] * b2 + B[q + 7] * b3;
          }
        }
      }
      for (let h = h0; h < h1; h++) {
        const r = homeOrder[h];
        const q = homeRow[h];
        const o = homeColumn[h];
        const v0 = B[q];
        const v1 = B[q + 1];
        const v2 = B[q + 2];
        const v3 = B[q + 3];
        const w0 = B[q + 4];
        const w1 = B[q + 5];
        const w2 = B[q + 6];
        const w3 = B[q + 7];
        const ux = v0 * R[o + 12] + v1 * R[o + 15] + v2 * R[o + 18] + v3 * R[o + 21];
        const uy = v0 * R[o + 13] + v1 * R[o + 16] + v2 * R[o + 19] + v3 * R[o + 22];
        const uz = v0 * R[o + 14] + v1 * R[o + 17] + v2 * R[o + 20] + v3 * R[o + 23];
        const vx = w0 * R[o] + w1 * R[o + 3] + w2 * R[o + 6] + w3 * R[o + 9];
        const vy = w0 * R[o + 1] + w1 * R[o + 4] + w2 * R[o + 7] + w3 * R[o + 10];
        const vz = w0 * R[o + 2] + w1 * R[o + 5] + w2 * R[o + 8] + w3 * R[o + 11];
        const out = 3 * r;
        positions[out] = v0 * R[o] + v1 * R[o + 3] + v2 * R[o + 6] + v3 * R[o + 9];
        positions[out + 1] = v0 * R[o + 1] + v1 * R[o + 4] + v2 * R[o + 7] + v3 * R[o + 10];
        positions[out + 2] = v0 * R[o + 2] + v1 * R[o + 5] + v2 * R[o + 8] + v3 * R[o + 11];
        const nx = uy * vz - uz * vy;
        const ny = uz * vx - ux * vz;
        const nz = ux * vy - uy * vx;
        const length2 = nx * nx + ny * ny + nz * nz;
        const sum = ux * ux + uy * uy + uz * uz + vx * vx + vy * vy + vz * vz;
        // The clear-pass half of `usable`, inline; anything doubtful takes the exact test.
        if ((length2 > 4e-16 * sum * sum && sum > floor2) ||
          usable(nx, ny, nz, ux * ux + uy * uy + uz * uz, vx * vx + vy * vy + vz * vz, floor2)) {
          const inv = 1 / Math.sqrt(length2);
          normals[out] = nx * inv;
          normals[out + 1] = ny * inv;
          normals[out + 2] = nz * inv;
        } else {
          bad[nBad++] = r;
        }
      }
    }
    this.#fixNormals(plan, normals, nBad);
    return plan;
  }

  /**
   * Normals the grid pass could not settle: sub-patch corners take the exact M1-face normal
   * (T1 x T2) where that is usable; the rest of the degenerate du x dv (listed in _bad) take
   * du x dv a small step inside the patch.
   * @param {TessellationPlan} plan
   * @param {Float32Array | Float64Array} normals
   * @param {number} nBad
   */
  #fixNormals(plan, normals, nBad) {
    const T1 = this.tangent1;
    const T2 = this.tangent2;
    const floor2 = this.normalFloor * this.normalFloor;
    const { cornerRows, cornerFaces } = plan;
    if (_settled.length < plan.nSplit) _settled = new Int32Array(plan.nSplit);
    const stamp = ++_stamp;
    for (let k = 0; k < cornerRows.length; k++) {
      const e = 3 * cornerFaces[k];
      const ax = T1[e];
      const ay = T1[e + 1];
      const az = T1[e + 2];
      const bx = T2[e];
      const by = T2[e + 1];
      const bz = T2[e + 2];
      const nx = ay * bz - az * by;
      const ny = az * bx - ax * bz;
      const nz = ax * by - ay * bx;
      if (usable(nx, ny, nz, ax * ax + ay * ay + az * az, bx * bx + by * by + bz * bz, floor2)) {
        const o = 3 * cornerRows[k];
        const inv = 1 / Math.sqrt(nx * nx + ny * ny + nz * nz);
        normals[o] = nx * inv;
        normals[o + 1] = ny * inv;
        normals[o + 2] = nz * inv;
        _settled[cornerRows[k]] = stamp;
      }
    }
    for (let k = 0; k < nBad; k++) {
      const r = _bad[k];
      if (_settled[r] === stamp) continue;
      const s = plan.homeSample[r];
      offsetNormal(this.control, plan.homePatch[r], plan.gridU[s], plan.gridV[s], _n);
      const len = Math.sqrt(_n[0] * _n[0] + _n[1] * _n[1] + _n[2] * _n[2]);
      const inv = len > 0 ? 1 / len : 1;
      normals[3 * r] = _n[0] * inv;
      normals[3 * r + 1] = _n[1] * inv;
      normals[3 * r + 2] = _n[2] * inv;
    }
  }

  /**
   * Watertight triangle mesh at tessellation number n >= 1 (2 n^2 triangles per sub-patch),
   * in float64, with the welded and the split (render) keyings of lattice_core's TriangleMesh.
   * @param {number} n
   * @returns {TriangleMesh}
   */
  tessellate(n) {
    const plan = this.plan(n);
    const points = new Float64Array(3 * plan.nSplit);
    const splitNormals = new Float64Array(3 * plan.nSplit);
    this.evaluateInto(n, points, splitNormals);
    if (plan.nWelded === plan.nSplit) {
      return {
        vertices: points,
        faces: plan.faces,
        normals: splitNormals,
        splitVertices: plan.weld,
        splitFaces: plan.splitFaces,
        splitNormals,
        nTriangles: plan.nTriangles,
      };
    }
    const vertices = new Float64Array(3 * plan.nWelded);
    const normals = new Float64Array(3 * plan.nWelded);
    for (let r = 0; r < plan.nSplit; r++) {
      const w = 3 * plan.weld[r];
      for (let d = 0; d < 3; d++) {
        vertices[w + d] = points[3 * r + d];
        normals[w + d] += splitNormals[3 * r + d];
      }
    }
    let area = null;
    for (let w = 0; w < plan.nWelded; w++) {
      let len = Math.hypot(normals[3 * w], normals[3 * w + 1], normals[3 * w + 2]);
      if (len <= 1e-300) {
        area ??= areaNormals(vertices, plan.faces, plan.nWelded);
        for (let d = 0; d < 3; d++) normals[3 * w + d] = area[3 * w + d];
        len = Math.hypot(normals[3 * w], normals[3 * w + 1], normals[3 * w + 2]);
      }
      const inv = len > 0 ? 1 / len : 1;
      for (let d = 0; d < 3; d++) normals[3 * w + d] *= inv;
    }
    return {
      vertices,
      faces: plan.faces,
      normals,
      splitVertices: plan.weld,
      splitFaces: plan.splitFaces,
      splitNormals,
      nTriangles: plan.nTriangles,
    };
  }

  /**
   * Point and first derivatives of sub-patch `patch` at (u, v), into out (9 values:
   * point, d/du, d/dv).
   * @param {number} patch
   * @param {number} u
   * @param {number} v
   * @param {Float64Array} out
   */
  derivativesAt(patch, u, v, out) {
    derivatives(this.control, patch, u, v, out);
    return out;
  }

  /**
   * Points (3S) and unit normals (3S) at sub-patch parameters (batched).
   * @param {ArrayLike<number>} patch (S) sub-patch indices in [0, nPatches)
   * @param {ArrayLike<number>} u (S) in [0, 1]
   * @param {ArrayLike<number>} v (S) in [0, 1]
   * @returns {{points: Float64Array, normals: Float64Array}}
   * @throws {RangeError} naming the first bad index or parameter
   */
  evaluate(patch, u, v) {
    this.checkParams(patch, u, v);
    const S = patch.length;
    const points = new Float64Array(3 * S);
    const normals = new Float64Array(3 * S);
    const d = new Float64Array(9);
    for (let s = 0; s < S; s++) {
      derivatives(this.control, patch[s], u[s], v[s], d);
      let nx = d[4] * d[8] - d[5] * d[7];
      let ny = d[5] * d[6] - d[3] * d[8];
      let nz = d[3] * d[7] - d[4] * d[6];
      if (!nondegenerate(nx, ny, nz, d[3], d[4], d[5], d[6], d[7], d[8], this.normalFloor)) {
        offsetNormal(this.control, patch[s], u[s], v[s], _n);
        [nx, ny, nz] = _n;
      }
      const len = Math.sqrt(nx * nx + ny * ny + nz * nz);
      const inv = len > 0 ? 1 / len : 1;
      points.set([d[0], d[1], d[2]], 3 * s);
      normals.set([nx * inv, ny * inv, nz * inv], 3 * s);
    }
    return { points, normals };
  }

  /**
   * @param {ArrayLike<number>} patch
   * @param {ArrayLike<number>} u
   * @param {ArrayLike<number>} v
   */
  checkParams(patch, u, v) {
    if (patch.length !== u.length || u.length !== v.length) {
      throw new RangeError(`patch, u, v lengths differ: ${patch.length}, ${u.length}, ${v.length}`);
    }
    for (let s = 0; s < patch.length; s++) {
      if (!Number.isInteger(patch[s]) || patch[s] < 0 || patch[s] >= this.nPatches) {
        throw new RangeError(`patch[${s}]=${patch[s]} outside 0..${this.nPatches - 1}`);
      }
      if (!(u[s] >= 0 && u[s] <= 1)) throw new RangeError(`u[${s}]=${u[s]} outside [0, 1]`);
      if (!(v[s] >= 0 && v[s] <= 1)) throw new RangeError(`v[${s}]=${v[s]} outside [0, 1]`);
    }
  }

  /**
   * Closest surface point to each query point (3S values).
   *
   * Seeds at the cell centres of a 6 x 6 grid inside every sub-patch; the `candidates` nearest
   * seeds each run projected Gauss-Newton on (u, v) in their sub-patch (clamped to [0, 1]^2)
   * and the closest result wins, as in lattice_core's LatticeSurface.project.
   *
   * @param {ArrayLike<number>} points (3S)
   * @param {{candidates?: number, iterations?: number}} [options]
   * @returns {{patch: Int32Array, u: Float64Array, v: Float64Array, points: Float64Array,
   *   normals: Float64Array, distance: Float64Array}}
   */
  project(points, { candidates = 8, iterations = 30 } = {}) {
    if (points.length % 3 !== 0) throw new RangeError("points must hold 3 S values");
    for (let k = 0; k < points.length; k++) {
      if (!Number.isFinite(points[k])) throw new RangeError("points contain NaN or inf");
    }
    const seeds = this.#seeds();
    const S = points.length / 3;
    const patch = new Int32Array(S);
    const u = new Float64Array(S);
    const v = new Float64Array(S);
    const distance = new Float64Array(S);
    const k = Math.min(candidates, seeds.patch.length);
    const d = new Float64Array(9);
    for (let s = 0; s < S; s++) {
      const px = points[3 * s];
      const py = points[3 * s + 1];
      const pz = points[3 * s + 2];
      const nearest = nearestSeeds(seeds.xyz, px, py, pz, k);
      let best = Infinity;
      for (const idx of nearest) {
        const p = seeds.patch[idx];
        const [uu, vv] = gaussNewton(this.control, p, seeds.u[idx], seeds.v[idx], px, py, pz, iterations);
        derivatives(this.control, p, uu, vv, d);
        const dist = Math.hypot(d[0] - px, d[1] - py, d[2] - pz);
        if (dist < best) {
          best = dist;
          patch[s] = p;
          u[s] = uu;
          v[s] = vv;
        }
      }
      distance[s] = best;
    }
    const at = this.evaluate(patch, u, v);
    return { patch, u, v, points: at.points, normals: at.normals, distance };
  }

  #seeds() {
    if (this.#seedCache) return this.#seedCache;
    const P = this.nPatches;
    const count = 36 * P;
    const xyz = new Float64Array(3 * count);
    const patch = new Int32Array(count);
    const u = new Float64Array(count);
    const v = new Float64Array(count);
    const d = new Float64Array(9);
    let k = 0;
    for (let p = 0; p < P; p++) {
      for (let j = 0; j < 6; j++) {
        for (let i = 0; i < 6; i++) {
          patch[k] = p;
          u[k] = (i + 0.5) / 6;
          v[k] = (j + 0.5) / 6;
          derivatives(this.control, p, u[k], v[k], d);
          xyz[3 * k] = d[0];
          xyz[3 * k + 1] = d[1];
          xyz[3 * k + 2] = d[2];
          k++;
        }
      }
    }
    this.#seedCache = { xyz, patch, u, v };
    return this.#seedCache;
  }
}

/**
 * Evaluate the home samples h0..h1 of one sub-patch (control points at C[cb..cb+60]) with the
 * full 20-point Gregory basis; degenerate normals are listed in `bad`. Returns the new count.
 * @param {Float64Array} C
 * @param {number} cb
 * @param {Float64Array} W
 * @param {Float64Array} Wu
 * @param {Float64Array} Wv
 * @param {Int32Array} homeOrder
 * @param {Int32Array} homeSample
 * @param {number} h0
 * @param {number} h1
 * @param {Float32Array | Float64Array} positions
 * @param {Float32Array | Float64Array} normals
 * @param {number} floor2
 * @param {Int32Array} bad
 * @param {number} nBad
 */
function gregorySamples(C, cb, W, Wu, Wv, homeOrder, homeSample, h0, h1, positions, normals, floor2, bad, nBad) {
  for (let h = h0; h < h1; h++) {
    const r = homeOrder[h];
    const w = 20 * homeSample[r];
    let x = 0;
    let y = 0;
    let z = 0;
    let ux = 0;
    let uy = 0;
    let uz = 0;
    let vx = 0;
    let vy = 0;
    let vz = 0;
    for (let k = 0; k < 20; k++) {
      const c = cb + 3 * k;
      const cx = C[c];
      const cy = C[c + 1];
      const cz = C[c + 2];
      x += W[w + k] * cx;
      y += W[w + k] * cy;
      z += W[w + k] * cz;
      ux += Wu[w + k] * cx;
      uy += Wu[w + k] * cy;
      uz += Wu[w + k] * cz;
      vx += Wv[w + k] * cx;
      vy += Wv[w + k] * cy;
      vz += Wv[w + k] * cz;
    }
    const out = 3 * r;
    positions[out] = x;
    positions[out + 1] = y;
    positions[out + 2] = z;
    const nx = uy * vz - uz * vy;
    const ny = uz * vx - ux * vz;
    const nz = ux * vy - uy * vx;
    if (usable(nx, ny, nz, ux * ux + uy * uy + uz * uz, vx * vx + vy * vy + vz * vz, floor2)) {
      const inv = 1 / Math.sqrt(nx * nx + ny * ny + nz * nz);
      normals[out] = nx * inv;
      normals[out + 1] = ny * inv;
      normals[out + 2] = nz * inv;
    } else {
      bad[nBad++] = r;
    }
  }
  return nBad;
}

// Module-scope scratch (no allocation in hot loops): grid-column rows of evaluateInto, and the
// rare offset-normal path.
let _R = new Float64Array(24 * 17);
let _bad = new Int32Array(0);
let _settled = new Int32Array(0);
let _stamp = 0;
const _n = new Float64Array(3);
const _d = new Float64Array(9);
const _W = new Float64Array(20);
const _Wu = new Float64Array(20);
const _Wv = new Float64Array(20);

/**
 * Point and derivatives (9 values) of sub-patch p at (u, v) from control points C (60 P).
 * @param {Float64Array} C
 * @param {number} p
 * @param {number} u
 * @param {number} v
 * @param {Float64Array} out
 */
function derivatives(C, p, u, v, out) {
  basisAt(u, v, _W, _Wu, _Wv);
  out.fill(0);
  for (let k = 0; k < 20; k++) {
    const c = 60 * p + 3 * k;
    for (let d = 0; d < 3; d++) {
      out[d] += _W[k] * C[c + d];
      out[3 + d] += _Wu[k] * C[c + d];
      out[6 + d] += _Wv[k] * C[c + d];
    }
  }
}

/**
 * du x dv a small step toward the patch centre, where it vanishes at (u, v) (note 2.5).
 * @param {Float64Array} C
 * @param {number} p
 * @param {number} u
 * @param {number} v
 * @param {Float64Array} out (3)
 */
function offsetNormal(C, p, u, v, out, step = 1e-3) {
  const du = 0.5 - u;
  const dv = 0.5 - v;
  let length = Math.hypot(du, dv);
  if (!(length > 0)) length = 1;
  const uu = Math.min(Math.max(u + (step * du) / length, 0), 1);
  const vv = Math.min(Math.max(v + (step * dv) / length, 0), 1);
  derivatives(C, p, uu, vv, _d);
  out[0] = _d[4] * _d[8] - _d[5] * _d[7];
  out[1] = _d[5] * _d[6] - _d[3] * _d[8];
  out[2] = _d[3] * _d[7] - _d[4] * _d[6];
}

/**
 * n = a x b is usable: not small against (|a| + |b|)^2 (relative to the sum, so that a
 * vanishing cross-boundary derivative counts as degenerate even when round-off leaves it a
 * direction), and |a| + |b| above `floor`, so that vectors which are pure round-off (both
 * derivatives vanish where a weight-0 corner collapses a face) never fix a normal. The Python
 * core lacks the floor and takes such round-off directions; the golden tests leave those
 * vertices out of the normal comparison.
 */
function nondegenerate(
  /** @type {number} */ nx,
  /** @type {number} */ ny,
  /** @type {number} */ nz,
  /** @type {number} */ ax,
  /** @type {number} */ ay,
  /** @type {number} */ az,
  /** @type {number} */ bx,
  /** @type {number} */ by,
  /** @type {number} */ bz,
  /** @type {number} */ floor,
) {
  const scale = Math.sqrt(ax * ax + ay * ay + az * az) + Math.sqrt(bx * bx + by * by + bz * bz);
  const length2 = nx * nx + ny * ny + nz * nz;
  const s2 = scale * scale;
  return length2 > 1e-16 * s2 * s2 && length2 > 0 && scale > floor;
}

/**
 * `nondegenerate` from squared lengths a2 = |a|^2, b2 = |b|^2 and floor2 = floor^2, without
 * square roots on the common path: since a2 + b2 <= (|a| + |b|)^2 <= 2 (a2 + b2), a clear
 * pass or fail is decided from a2 + b2 and only the narrow band in between takes the roots.
 */
function usable(
  /** @type {number} */ nx,
  /** @type {number} */ ny,
  /** @type {number} */ nz,
  /** @type {number} */ a2,
  /** @type {number} */ b2,
  /** @type {number} */ floor2,
) {
  const length2 = nx * nx + ny * ny + nz * nz;
  const sum = a2 + b2;
  if (length2 > 4e-16 * sum * sum && sum > floor2) return true;
  if (!(length2 > 1e-16 * sum * sum) || !(2 * sum > floor2)) return false;
  const scale = Math.sqrt(a2) + Math.sqrt(b2);
  const s2 = scale * scale;
  return length2 > 1e-16 * s2 * s2 && scale > Math.sqrt(floor2);
}

/** Inner slots (1,1), (2,1), (2,2), (1,2) whose f_u partners are slots 16..19. */
const INNER_SLOTS = [5, 6, 10, 9];

/**
 * Largest |f_v - f_u|, relative to the diagonal, up to which a sub-patch is evaluated as the
 * bicubic Bezier patch of its net: the difference is round-off there, and the position error
 * it leaves is at most 4 times this (the inner basis weights are at most 1).
 */
const REGULAR_TOLERANCE = 1e-12;

/** Derivative scale below which a normal counts as undefined, relative to the diagonal. */
const NORMAL_FLOOR = 1e-9;

/**
 * Bounding-box diagonal of points (3N).
 * @param {Float64Array} X
 */
function diagonal(X) {
  const lo = [Infinity, Infinity, Infinity];
  const hi = [-Infinity, -Infinity, -Infinity];
  for (let k = 0; k < X.length; k++) {
    const d = k % 3;
    if (X[k] < lo[d]) lo[d] = X[k];
    if (X[k] > hi[d]) hi[d] = X[k];
  }
  return X.length ? Math.hypot(hi[0] - lo[0], hi[1] - lo[1], hi[2] - lo[2]) : 0;
}

/**
 * Area-weighted vertex normals of a triangle mesh (the last-resort normal).
 * @param {Float64Array} X
 * @param {Uint32Array} faces
 * @param {number} count
 */
function areaNormals(X, faces, count) {
  const out = new Float64Array(3 * count);
  for (let t = 0; t < faces.length; t += 3) {
    const a = 3 * faces[t];
    const b = 3 * faces[t + 1];
    const c = 3 * faces[t + 2];
    const e1x = X[b] - X[a];
    const e1y = X[b + 1] - X[a + 1];
    const e1z = X[b + 2] - X[a + 2];
    const e2x = X[c] - X[a];
    const e2y = X[c + 1] - X[a + 1];
    const e2z = X[c + 2] - X[a + 2];
    const nx = e1y * e2z - e1z * e2y;
    const ny = e1z * e2x - e1x * e2z;
    const nz = e1x * e2y - e1y * e2x;
    for (const v of [a, b, c]) {
      out[v] += nx;
      out[v + 1] += ny;
      out[v + 2] += nz;
    }
  }
  return out;
}

/**
 * Indices of the k seeds nearest to (x, y, z), nearest first.
 * @param {Float64Array} xyz
 * @param {number} x
 * @param {number} y
 * @param {number} z
 * @param {number} k
 */
function nearestSeeds(xyz, x, y, z, k) {
  const best = new Float64Array(k).fill(Infinity);
  const index = new Int32Array(k).fill(-1);
  for (let s = 0, count = xyz.length / 3; s < count; s++) {
    const dx = xyz[3 * s] - x;
    const dy = xyz[3 * s + 1] - y;
    const dz = xyz[3 * s + 2] - z;
    const d = dx * dx + dy * dy + dz * dz;
    if (d >= best[k - 1]) continue;
    let m = k - 1;
    while (m > 0 && best[m - 1] > d) {
      best[m] = best[m - 1];
      index[m] = index[m - 1];
      m--;
    }
    best[m] = d;
    index[m] = s;
  }
  return Array.from(index).filter((i) => i >= 0);
}

/**
 * Projected Gauss-Newton on |S(u, v) - target|^2 within one sub-patch.
 * @param {Float64Array} C
 * @param {number} p
 * @param {number} u
 * @param {number} v
 * @param {number} x
 * @param {number} y
 * @param {number} z
 * @param {number} iterations
 * @returns {[number, number]}
 */
function gaussNewton(C, p, u, v, x, y, z, iterations) {
  const d = new Float64Array(9);
  for (let it = 0; it < iterations; it++) {
    derivatives(C, p, u, v, d);
    const rx = x - d[0];
    const ry = y - d[1];
    const rz = z - d[2];
    const a = d[3] * d[3] + d[4] * d[4] + d[5] * d[5];
    const b = d[3] * d[6] + d[4] * d[7] + d[5] * d[8];
    const c = d[6] * d[6] + d[7] * d[7] + d[8] * d[8];
    const gu = d[3] * rx + d[4] * ry + d[5] * rz;
    const gv = d[6] * rx + d[7] * ry + d[8] * rz;
    const det = a * c - b * b;
    const scale = Math.max(a + c, 1e-300);
    const ok = det > 1e-14 * scale * scale;
    const stepU = ok ? (c * gu - b * gv) / det : gu / scale;
    const stepV = ok ? (a * gv - b * gu) / det : gv / scale;
    const nu = Math.min(Math.max(u + stepU, 0), 1);
    const nv = Math.min(Math.max(v + stepV, 0), 1);
    const moved = Math.abs(nu - u) + Math.abs(nv - v);
    u = nu;
    v = nv;
    if (!(moved > 1e-13)) break;
  }
  return [u, v];
}
