// Rounding stencil: a port of lattice_core/rounding.py (design note lattice-surface.md, 2).
//
// One Doo-Sabin corner-point step with rounding weights (M1), a ghost ring on M1's boundary,
// exact limit points and tangent planes at M1 face centroids, one shared cubic per M1 edge and
// one 20-point Gregory sub-patch per non-ghost M1 vertex. Everything is linear in the lattice
// vertices, so the result is a set of CSR matrices; positions only flow through them.
//
// Numbering follows the Python core exactly (same M1 vertices, faces, edges and patches), so
// tessellation indices agree with it: corner points q_{f,v} take the id of the half-edge
// leaving v in f (0..H-1); cut half-edge r (increasing order) adds boundary points H + 2r (near
// its source) and H + 2r + 1 (near its target); ghost vertices follow.

import { INNER_SLOTS } from "./gregory.js";
import { CooBuilder, emptyRows, multiply, selectRows, vstack } from "./sparse.js";
import { LatticeMeshError, buildTopology } from "./topology.js";

/**
 * @typedef {import("./sparse.js").Csr} Csr
 * @typedef {import("./topology.js").Topology} Topology
 * @typedef {import("./mesh.js").LatticeMesh} LatticeMesh
 *
 * @typedef {object} RoundingStencil
 * @property {Csr} m1Point      (nM1, V) M1 vertices, ghosts included
 * @property {Csr} control      (20 P, nM1) Gregory control points from the M1 vertices, slot
 *                              order of gregory.js (two products cost fewer multiply-adds than
 *                              the rows composed over the lattice vertices); rows listed in
 *                              controlCopies are empty
 * @property {Int32Array} controlCopies (row, source row) pairs: control rows that equal an
 *                              earlier computed row (shared corners and edge points, the f_u
 *                              slots of regular sub-patches) and are copied, not multiplied
 * @property {Uint8Array} regular (P) 1 for sub-patches that are bicubic Bezier patches
 * @property {Csr} centroid     (F1, V) M1 face centroids (exact limit points)
 * @property {Csr} fourierCos   (F1, nM1) Fourier tangent T1 of each M1 face, from the M1 vertices
 * @property {Csr} fourierSin   (F1, nM1) Fourier tangent T2 (T1 x T2 = limit normal)
 * @property {Csr} vertexPoint  (V, V) where each lattice vertex lands on the surface
 * @property {number} nPatches  P
 * @property {Int32Array} patchFaces  (4P) M1 faces at corners (0,0), (1,0), (1,1), (0,1)
 * @property {Int32Array} patchEdges  (4P) M1 edges of the sides v=0, u=1, v=1, u=0
 * @property {Topology} m1       M1 with its ghost ring
 * @property {number} nRealM1Faces  M1 faces before the ghost quads
 * @property {Int32Array} ghostKey     (F1) canonical id of ghost faces, -1 for real faces
 * @property {Int32Array} vertexKeyOfM1 (nM1) canonical id of M1 boundary points, -1 elsewhere
 */

/**
 * Doo-Sabin mask alpha^(n)_k (design note 1.1).
 * @param {number} n
 * @param {number} k
 */
export function dsAlpha(n, k) {
  return k === 0 ? 0.25 + 5.0 / (4.0 * n) : (3.0 + 2.0 * Math.cos((2 * Math.PI * k) / n)) / (4 * n);
}

/**
 * Build the rounding stencil of a Lattice mesh (cost O(sum of squared face sizes)).
 * @param {LatticeMesh} mesh
 * @returns {RoundingStencil}
 * @throws {LatticeMeshError} for an interior vertex with fewer than three faces
 */
export function buildStencil(mesh) {
  const top = mesh.topology;
  const nv = top.nVertices;
  const H = top.nHalfedges;
  rejectInteriorValenceTwo(top);
  const wv = mesh.vertexWeights;
  const we = mesh.edgeWeights;
  const cutEdge = new Uint8Array(top.nEdges);
  const cutCount = new Int32Array(nv);
  for (let e = 0; e < top.nEdges; e++) {
    if (top.edgeBoundary[e] || we[e] === 0) {
      cutEdge[e] = 1;
      cutCount[top.edges[2 * e]]++;
      cutCount[top.edges[2 * e + 1]]++;
    }
  }
  const tau = new Float64Array(nv);
  for (let v = 0; v < nv; v++) tau[v] = cutCount[v] >= 3 || wv[v] === 0 ? 0 : wv[v] / 4;

  // ---- level-1 points --------------------------------------------------------------------
  const cutHeList = [];
  for (let h = 0; h < H; h++) if (cutEdge[top.heEdge[h]]) cutHeList.push(h);
  const cutHe = Int32Array.from(cutHeList);
  const nCut = cutHe.length;
  const nPoints = H + 2 * nCut;
  const betaOf = new Int32Array(H).fill(-1);
  for (let r = 0; r < nCut; r++) betaOf[cutHe[r]] = r;

  const w1 = new CooBuilder(nPoints, nv, 8 * H + 4 * nCut);
  for (let h = 0; h < H; h++) {
    const src = top.heSrc[h];
    const ea = top.heEdge[top.hePrev[h]];
    const eb = top.heEdge[h];
    const s = 0.5 * wv[src] * (cutEdge[ea] ? 1.0 : we[ea]);
    const t = 0.5 * wv[src] * (cutEdge[eb] ? 1.0 : we[eb]);
    w1.push(h, src, (1 - s) * (1 - t) + 0.5 * s * (1 - t) + 0.5 * (1 - s) * t - 2 * s * t);
    w1.push(h, top.heDst[h], 0.5 * s * (1 - t) - 0.5 * s * t);
    w1.push(h, top.heSrc[top.hePrev[h]], 0.5 * (1 - s) * t - 0.5 * s * t);
    const cds = 4 * s * t;
    const f = top.heFace[h];
    const size = top.faceSizes[f];
    const start = top.offsets[f];
    const corner = top.heCorner[h];
    for (let k = 0; k < size; k++) {
      w1.push(h, top.indices[start + ((corner + k) % size)], cds * dsAlpha(size, k));
    }
  }
  for (let r = 0; r < nCut; r++) {
    const a = top.heSrc[cutHe[r]];
    const b = top.heDst[cutHe[r]];
    w1.push(H + 2 * r, a, 1 - tau[a]);
    w1.push(H + 2 * r, b, tau[a]);
    w1.push(H + 2 * r + 1, b, 1 - tau[b]);
    w1.push(H + 2 * r + 1, a, tau[b]);
  }
  const w1Csr = w1.toCsr();

  // ---- M1 faces ----------------------------------------------------------------------------
  /** @type {number[]} */
  const m1Indices = [];
  /** @type {number[]} */
  const m1Sizes = [];
  // F-faces: the corner points of each lattice face, in face order.
  for (let h = 0; h < H; h++) m1Indices.push(h);
  for (let f = 0; f < top.nFaces; f++) m1Sizes.push(top.faceSizes[f]);
  // E-faces of uncut edges (once per edge, from the half-edge with the smaller id).
  const tw = top.heTwin;
  for (let h = 0; h < H; h++) {
    if (tw[h] > h && !cutEdge[top.heEdge[h]]) {
      m1Indices.push(top.heNext[h], h, top.heNext[tw[h]], tw[h]);
      m1Sizes.push(4);
    }
  }
  // E-faces of cut half-edges.
  for (let r = 0; r < nCut; r++) {
    m1Indices.push(top.heNext[cutHe[r]], cutHe[r], H + 2 * r, H + 2 * r + 1);
    m1Sizes.push(4);
  }
  // V-faces, one per sector.
  const sectors = vertexFaces(top, cutEdge, betaOf);
  for (const list of sectors.lists) {
    for (const x of list) m1Indices.push(x);
    m1Sizes.push(list.length);
  }
  const nRealFaces = m1Sizes.length;
  const nSectors = sectors.lists.length;
  const offsets = new Int32Array(nRealFaces + 1);
  for (let f = 0; f < nRealFaces; f++) offsets[f + 1] = offsets[f] + m1Sizes[f];

  // Ghost ring: for every M1 boundary edge a->b, ghost quad (b, a, g_a, g_b) with g_a at a.
  const real = buildTopology(offsets, m1Indices, nPoints);
  const bndList = [];
  for (let h = 0; h < real.nHalfedges; h++) if (real.heTwin[h] < 0) bndList.push(h);
  const bnd = Int32Array.from(bndList);
  const ghostOf = new Int32Array(nPoints).fill(-1);
  const bndVertices = new Int32Array(bnd.length);
  for (let k = 0; k < bnd.length; k++) {
    bndVertices[k] = real.heSrc[bnd[k]];
    ghostOf[bndVertices[k]] = nPoints + k;
  }
  const nM1 = nPoints + bnd.length;
  const allIndices = new Int32Array(m1Indices.length + 4 * bnd.length);
  allIndices.set(m1Indices);
  const allOffsets = new Int32Array(nRealFaces + bnd.length + 1);
  allOffsets.set(offsets);
  for (let k = 0; k < bnd.length; k++) {
    const ga = real.heSrc[bnd[k]];
    const gb = real.heDst[bnd[k]];
    allIndices.set([gb, ga, ghostOf[ga], ghostOf[gb]], m1Indices.length + 4 * k);
    allOffsets[nRealFaces + k + 1] = allOffsets[nRealFaces + k] + 4;
  }
  const m1 = buildTopology(allOffsets, allIndices, nM1);
  const w1Full = vstack(w1Csr, selectRows(w1Csr, bndVertices));

  // Canonical keys of M1 boundary points: (lattice edge, which endpoint), equal on both sheets.
  const vertexKey = new Int32Array(nM1).fill(-1);
  for (let r = 0; r < nCut; r++) {
    const c = cutHe[r];
    const e = top.heEdge[c];
    vertexKey[H + 2 * r] = 2 * e + (top.heSrc[c] === top.edges[2 * e + 1] ? 1 : 0);
    vertexKey[H + 2 * r + 1] = 2 * e + (top.heDst[c] === top.edges[2 * e + 1] ? 1 : 0);
  }
  // A ghost across the M1 edge between the two betas of one lattice edge is keyed by that edge;
  // one across a V-face's closing edge (both betas near one lattice vertex) by the vertex, so
  // that all sheets meeting at a crease corner share it.
  const ghostKey = new Int32Array(m1.nFaces).fill(-1);
  const canonical = new Float64Array(bnd.length);
  for (let k = 0; k < bnd.length; k++) {
    const ka = vertexKey[real.heSrc[bnd[k]]];
    const kb = vertexKey[real.heDst[bnd[k]]];
    const alongEdge = ka >> 1 === kb >> 1 && ka !== kb;
    canonical[k] = alongEdge ? ka >> 1 : top.nEdges + top.edges[2 * (ka >> 1) + (ka & 1)];
  }
  const ranks = uniqueRanks(canonical);
  for (let k = 0; k < bnd.length; k++) ghostKey[nRealFaces + k] = ranks[k];

  // ---- per-M1-face data, sub-patches -------------------------------------------------------
  const data = faceData(m1);
  const patchVertexCount = nPoints; // every non-ghost M1 vertex has a sub-patch
  const c0 = firstCorner(m1, patchVertexCount);
  const patches = patchControls(m1, c0);
  const composed = multiply(patches.control, vstack(vstack(data.centroid, data.handle), data.nu));
  const regular = regularPatches(composed, patchVertexCount);
  const shared = new Uint8Array(composed.nRows);
  const copies = Array.from(patches.copies);
  for (let p = 0; p < patchVertexCount; p++) {
    if (!regular[p]) continue;
    for (let k = 0; k < 4; k++) {
      shared[20 * p + 16 + k] = 1;
      copies.push(20 * p + 16 + k, 20 * p + INNER_SLOTS[k]);
    }
  }
  const control = emptyRows(composed, shared);
  const centroid = multiply(data.centroid, w1Full);

  // Where lattice vertices land (2.6): V-face centroid, or the crease/boundary point: the
  // ghost centroid across the closing edge of its first open V-face.
  const bndIndex = new Int32Array(real.nHalfedges).fill(-1);
  for (let k = 0; k < bnd.length; k++) bndIndex[bnd[k]] = k;
  const vertexFace = new Int32Array(nv).fill(-1);
  for (let s = nSectors - 1; s >= 0; s--) {
    const vface = nRealFaces - nSectors + s;
    const face = sectors.open[s]
      ? nRealFaces + bndIndex[real.offsets[vface + 1] - 1]
      : vface;
    vertexFace[sectors.vertex[s]] = face;
  }
  const vertexPoint = selectRows(centroid, vertexFace);

  return {
    control,
    controlCopies: Int32Array.from(copies),
    regular,
    m1Point: w1Full,
    centroid,
    fourierCos: data.cos,
    fourierSin: data.sin,
    vertexPoint,
    nPatches: patchVertexCount,
    patchFaces: patches.faces,
    patchEdges: patches.edges,
    m1,
    nRealM1Faces: nRealFaces,
    ghostKey,
    vertexKeyOfM1: vertexKey,
  };
}

/**
 * Rank of every value among the sorted distinct values (np.unique's return_inverse).
 * @param {Float64Array} values
 * @returns {Int32Array}
 */
function uniqueRanks(values) {
  const sorted = values.slice().sort();
  /** @type {Map<number, number>} */
  const rank = new Map();
  for (const x of sorted) if (!rank.has(x)) rank.set(x, rank.size);
  return Int32Array.from(values, (x) => /** @type {number} */ (rank.get(x)));
}

/** @param {Topology} top */
function rejectInteriorValenceTwo(top) {
  const facesAt = new Int32Array(top.nVertices);
  for (let h = 0; h < top.nHalfedges; h++) facesAt[top.heSrc[h]]++;
  for (let v = 0; v < top.nVertices; v++) {
    if (facesAt[v] < 3 && !top.vertexBoundary[v]) {
      throw new LatticeMeshError(
        `vertex ${v} is interior with only ${facesAt[v]} faces around it; ` +
          "rounding needs at least 3",
      );
    }
  }
}

/**
 * V-faces: corner points around each vertex sector in ccw order, betas closing open ones.
 * @param {Topology} top
 * @param {Uint8Array} cutEdge
 * @param {Int32Array} betaOf
 * @returns {{lists: number[][], vertex: Int32Array, open: Uint8Array}}
 */
function vertexFaces(top, cutEdge, betaOf) {
  const H = top.nHalfedges;
  // Corner c (half-edge leaving v) is followed ccw by twin(prev(c)), unless prev(c) is cut.
  const succ = new Int32Array(H);
  for (let c = 0; c < H; c++) {
    succ[c] = cutEdge[top.heEdge[top.hePrev[c]]] ? -1 : top.heTwin[top.hePrev[c]];
  }
  const hasCut = new Uint8Array(top.nVertices);
  const first = new Int32Array(top.nVertices).fill(-1);
  const startList = [];
  for (let c = 0; c < H; c++) {
    const v = top.heSrc[c];
    if (first[v] < 0) first[v] = c;
    if (cutEdge[top.heEdge[c]]) {
      hasCut[v] = 1;
      startList.push(c);
    }
  }
  // Sector starts: corners whose outgoing edge is cut; closed fans start at their first corner.
  for (let v = 0; v < top.nVertices; v++) if (!hasCut[v]) startList.push(first[v]);
  const starts = Int32Array.from(startList).sort();
  const lists = [];
  const vertex = new Int32Array(starts.length);
  const open = new Uint8Array(starts.length);
  for (let s = 0; s < starts.length; s++) {
    const start = starts[s];
    const isOpen = cutEdge[top.heEdge[start]];
    const list = isOpen ? [H + 2 * betaOf[start]] : [];
    let cur = start;
    list.push(cur);
    for (;;) {
      const next = succ[cur];
      if (next < 0 || next === start) break;
      cur = next;
      list.push(cur);
    }
    if (isOpen) list.push(H + 2 * betaOf[top.hePrev[cur]] + 1);
    lists.push(list);
    vertex[s] = top.heSrc[start];
    open[s] = isOpen;
  }
  return { lists, vertex, open };
}

/**
 * Centroid, handle, nu and Fourier-tangent rows of every M1 face, over M1 points.
 * @param {Topology} m1
 */
function faceData(m1) {
  const F = m1.nFaces;
  const Hm = m1.nHalfedges;
  const n = m1.nVertices;
  const cen = new CooBuilder(F, n, Hm);
  const cos = new CooBuilder(F, n, Hm);
  const sin = new CooBuilder(F, n, Hm);
  const handle = new CooBuilder(Hm, n, 12 * Hm);
  const nu = new CooBuilder(Hm, n, 12 * Hm);
  for (let h = 0; h < Hm; h++) {
    const f = m1.heFace[h];
    const k = m1.faceSizes[f];
    const angle = (2 * Math.PI * m1.heCorner[h]) / k;
    cen.push(f, m1.heSrc[h], 1.0 / k);
    cos.push(f, m1.heSrc[h], Math.cos(angle));
    sin.push(f, m1.heSrc[h], Math.sin(angle));
  }
  for (let h = 0; h < Hm; h++) {
    const f = m1.heFace[h];
    const k = m1.faceSizes[f];
    const start = m1.offsets[f];
    const corner = m1.heCorner[h];
    // h_j = (2/k) sum_l cos(2 pi (l - j)/k) (mu_l - c), mu_l = (y_l + y_{l+1})/2
    let rowSum = 0;
    for (let off = 0; off < k; off++) {
      const l = start + ((corner + off) % k);
      const w = (2.0 / k) * Math.cos((2 * Math.PI * off) / k);
      handle.push(h, m1.heSrc[l], 0.5 * w);
      handle.push(h, m1.heDst[l], 0.5 * w);
      rowSum += w;
    }
    for (let l = start; l < start + k; l++) {
      handle.push(h, m1.heSrc[l], -rowSum * (1.0 / k));
      nu.push(h, m1.heSrc[l], 1.0 / k / 9.0);
    }
    // nu(z, Phi) = c/9 + 2/9 (mu_z + mu_prev(z)) + 4/9 z
    const p = m1.hePrev[h];
    nu.push(h, m1.heSrc[h], (2.0 / 9.0) * 0.5);
    nu.push(h, m1.heDst[h], (2.0 / 9.0) * 0.5);
    nu.push(h, m1.heSrc[p], (2.0 / 9.0) * 0.5);
    nu.push(h, m1.heDst[p], (2.0 / 9.0) * 0.5);
    nu.push(h, m1.heSrc[h], 4.0 / 9.0);
  }
  return {
    centroid: cen.toCsr(),
    handle: handle.toCsr(),
    nu: nu.toCsr(),
    cos: cos.toCsr(),
    sin: sin.toCsr(),
  };
}

/**
 * Half-edge leaving each patch vertex in its face Phi_0: the one in its lowest-numbered face
 * (corner points start in their F-face, so corner (0,0) is the lattice face centre; boundary
 * points start in their real E-face).
 * @param {Topology} m1
 * @param {number} count
 */
function firstCorner(m1, count) {
  const c0 = new Int32Array(count).fill(-1);
  for (let h = 0; h < m1.nHalfedges; h++) {
    const y = m1.heSrc[h];
    if (y < count && c0[y] < 0) c0[y] = h;
  }
  return c0;
}

/** Slot of Bezier point b_ij (gregory.js). */
const slot = (/** @type {number} */ i, /** @type {number} */ j) => 4 * j + i;

/**
 * Sparse (20 P, F1 + 2 H1) map from [centroids; handles; nus] to control points.
 * @param {Topology} m1
 * @param {Int32Array} c0
 */
function patchControls(m1, c0) {
  const F = m1.nFaces;
  const Hm = m1.nHalfedges;
  const P = c0.length;
  const { heNext: nxt, hePrev: prv, heTwin: tw } = m1;
  const out = new CooBuilder(20 * P, F + 2 * Hm, 64 * P);
  const faces = new Int32Array(4 * P);
  const edges = new Int32Array(4 * P);
  const Nc = (/** @type {number} */ h) => F + Hm + h;
  // The 12 boundary points: their face (centroid) column, and for edge points the handle
  // column (coefficient 2/3), -1 at corners. Filled per patch; no allocation in the loop.
  const faceCol = new Int32Array(12);
  const handleCol = new Int32Array(12);
  const c = new Int32Array(4);
  const cosk = new Float64Array(4);
  const firstOfFace = new Int32Array(F).fill(-1);
  const firstOfHandle = new Int32Array(Hm).fill(-1);
  const copies = new Int32Array(2 * 12 * P);
  let nCopies = 0;
  // f = e_X (1 - c_Y/3 - 2 c_X/3) + X c_Y/3 + e_Y 2 c_X/3 + (nu_self - nu_other)/2
  const pushPoint = (/** @type {number} */ row, /** @type {number} */ point, /** @type {number} */ scale) => {
    out.push(row, faceCol[point], scale);
    if (handleCol[point] >= 0) out.push(row, handleCol[point], (2 / 3) * scale);
  };
  for (let p = 0; p < P; p++) {
    c[0] = c0[p];
    for (let k = 1; k < 4; k++) c[k] = c[k - 1] >= 0 ? tw[prv[c[k - 1]]] : -1;
    if (c[0] < 0 || c[1] < 0 || c[2] < 0 || c[3] < 0 || tw[prv[c[3]]] !== c[0]) {
      throw new Error("M1 vertex without four faces: ghost ring is broken");
    }
    for (let k = 0; k < 4; k++) {
      const face = m1.heFace[c[k]];
      faces[4 * p + k] = face;
      cosk[k] = Math.cos((2 * Math.PI) / m1.faceSizes[face]);
      faceCol[k] = face; // corners b00, b30, b33, b03
      handleCol[k] = -1;
      // Sides v=0, u=1, v=1, u=0 lie over the M1 edges (y, p_0), (y, p_1), (y, p_2), (y, p_3).
      edges[4 * p + k] = m1.heEdge[prv[c[k]]];
    }
    // Edge points b10, b20, b31, b32, b13, b23, b01, b02: a corner's face and a handle.
    for (let k = 0; k < 8; k++) {
      faceCol[4 + k] = faceCol[EDGE_POINT_CORNER[k]];
      handleCol[4 + k] = F + nuHalfedge(EDGE_POINT_HANDLE[k], c, nxt, prv);
    }
    const base = 20 * p;
    // Corners are M1 face centroids and edge points belong to one M1 half-edge: each is
    // computed in the first sub-patch that has it and copied into the others.
    for (let point = 0; point < 12; point++) {
      const row = base + BOUNDARY_SLOTS[point];
      const first = point < 4 ? firstOfFace : firstOfHandle;
      const key = point < 4 ? faceCol[point] : handleCol[point] - F;
      if (first[key] >= 0) {
        copies[nCopies++] = row;
        copies[nCopies++] = first[key];
      } else {
        first[key] = row;
        pushPoint(row, point, 1);
      }
    }
    for (const [target, X, eX, eY, kx, ky, self, other] of FACE_POINTS) {
      const row = base + target;
      pushPoint(row, eX, 1 - cosk[ky] / 3 - (2 * cosk[kx]) / 3);
      pushPoint(row, X, cosk[ky] / 3);
      pushPoint(row, eY, (2 * cosk[kx]) / 3);
      out.push(row, Nc(nuHalfedge(self, c, nxt, prv)), 0.5);
      out.push(row, Nc(nuHalfedge(other, c, nxt, prv)), -0.5);
    }
  }
  return { control: out.toCsr(), copies: copies.slice(0, nCopies), faces, edges };
}

/**
 * Sub-patches whose f_u and f_v rows agree in all four inner slots (every M1 vertex around is
 * surrounded by quads: most of a quad-dominant lattice). Such a patch is the bicubic Bezier
 * patch of its 16-point net; its f_u slots are copies of the f_v slots, not products.
 * @param {Csr} control (20 P, nM1)
 * @param {number} P
 * @returns {Uint8Array} (P) 1 where regular
 */
function regularPatches(control, P) {
  const { indptr, indices, data } = control;
  const difference = new Float64Array(control.nCols);
  const regular = new Uint8Array(P);
  for (let p = 0; p < P; p++) {
    let worst = 0;
    for (let k = 0; k < 4 && worst <= REGULAR_ROW_TOLERANCE; k++) {
      const a = 20 * p + INNER_SLOTS[k];
      const b = 20 * p + 16 + k;
      for (let q = indptr[a]; q < indptr[a + 1]; q++) difference[indices[q]] += data[q];
      for (let q = indptr[b]; q < indptr[b + 1]; q++) difference[indices[q]] -= data[q];
      let sum = 0;
      for (const r of [a, b]) {
        for (let q = indptr[r]; q < indptr[r + 1]; q++) {
          sum += Math.abs(difference[indices[q]]);
          difference[indices[q]] = 0;
        }
      }
      worst = Math.max(worst, sum);
    }
    regular[p] = worst <= REGULAR_ROW_TOLERANCE ? 1 : 0;
  }
  return regular;
}

/**
 * Largest sum of |f_u - f_v| row coefficients of a regular sub-patch: round-off. The rows sum
 * to one, so the position difference this allows is at most the tolerance times the extent
 * of the row's M1 points.
 */
const REGULAR_ROW_TOLERANCE = 1e-12;

// Boundary points in push order: corners b00, b30, b33, b03, then the edge points b10, b20,
// b31, b32, b13, b23, b01, b02 (the order of the core's dictionary).
const BOUNDARY_SLOTS = [
  slot(0, 0), slot(3, 0), slot(3, 3), slot(0, 3),
  slot(1, 0), slot(2, 0), slot(3, 1), slot(3, 2), slot(1, 3), slot(2, 3), slot(0, 1), slot(0, 2),
]; // prettier-ignore
const [B00, B30, B33, B03, B10, B20, B31, B32, B13, B23, B01, B02] = BOUNDARY_SLOTS.keys();
// The corner (0..3) whose face each edge point takes, and its handle half-edge (nuHalfedge
// code): b10 (p_0, prev c_0), b20 (p_1, c_1), b31 (p_1, prev c_1), b32 (p_2, c_2),
// b13 (p_3, c_3), b23 (p_2, prev c_2), b01 (p_0, c_0), b02 (p_3, prev c_3).
const EDGE_POINT_CORNER = [0, 1, 1, 2, 3, 2, 0, 3];
const EDGE_POINT_HANDLE = [2, 4, 6, 8, 12, 10, 0, 14];

/**
 * A half-edge named by code: corner k's half-edge c_k itself (code 4 k), its next (4 k + 1)
 * or its previous (4 k + 2).
 * @param {number} code @param {Int32Array} c @param {Int32Array} nxt @param {Int32Array} prv
 */
function nuHalfedge(code, c, nxt, prv) {
  const h = c[code >> 2];
  const which = code & 3;
  return which === 0 ? h : which === 1 ? nxt[h] : prv[h];
}

// Face points: (slot, corner X, edge point e_X, edge point e_Y, k_X, k_Y, nu_self, nu_other),
// the nu half-edges as nuHalfedge codes.
const FACE_POINTS = [
  [slot(1, 1), B00, B10, B20, 0, 1, 0, 2], // f00_v
  [16, B00, B01, B02, 0, 3, 0, 1], // f00_u
  [slot(2, 1), B30, B20, B10, 1, 0, 4, 5], // f30_v
  [17, B30, B31, B32, 1, 2, 4, 6], // f30_u
  [18, B33, B32, B31, 2, 1, 8, 9], // f33_u
  [slot(2, 2), B33, B23, B13, 2, 3, 8, 10], // f33_v
  [slot(1, 2), B03, B13, B23, 3, 2, 12, 13], // f03_v
  [19, B03, B02, B01, 3, 0, 12, 14], // f03_u
];
