// Polygon-mesh connectivity with half-edge tables: a port of lattice_core/topology.py.
//
// Half-edge h of face f at corner i runs f[i] -> f[i+1]; next/prev stay in the face; twin is
// the opposite half-edge in the neighbouring face, -1 on a boundary. Edges are the undirected
// pairs (a, b), a < b, sorted lexicographically, exactly as the Python core numbers them, so
// edge weights and every derived index agree between the two.

/** Invalid mesh input; the message names the element at fault. */
export class LatticeMeshError extends Error {
  /** @param {string} message */
  constructor(message) {
    super(message);
    this.name = "LatticeMeshError";
  }
}

/**
 * @typedef {object} Topology
 * @property {number} nVertices
 * @property {number} nFaces
 * @property {number} nEdges
 * @property {number} nHalfedges
 * @property {Int32Array} offsets   (F+1) start of each face in indices
 * @property {Int32Array} indices   (H) vertex of every face corner
 * @property {Int32Array} faceSizes (F)
 * @property {Int32Array} heFace
 * @property {Int32Array} heCorner
 * @property {Int32Array} heSrc
 * @property {Int32Array} heDst
 * @property {Int32Array} heNext
 * @property {Int32Array} hePrev
 * @property {Int32Array} heTwin    -1 on a boundary
 * @property {Int32Array} heEdge
 * @property {Int32Array} edges     (2E) pairs a < b, sorted
 * @property {Uint8Array} edgeBoundary   (E) edge has one face
 * @property {Uint8Array} vertexBoundary (V) vertex on a boundary edge
 */

/**
 * Validate polygon faces (CSR) and build their half-edge tables.
 *
 * Accepts untrusted input: throws LatticeMeshError naming the first offending face, edge or
 * vertex (bad CSR layout, face with < 3 vertices, index out of range, repeated vertex, edge
 * with > 2 faces, inconsistent orientation, unused vertex, non-manifold vertex, no faces).
 *
 * @param {ArrayLike<number>} offsets (F+1) integer face starts
 * @param {ArrayLike<number>} indices (H) vertex indices
 * @param {number} nVertices
 * @returns {Topology}
 */
export function buildTopology(offsets, indices, nVertices) {
  const nFaces = offsets.length - 1;
  if (nFaces < 1) throw new LatticeMeshError("mesh has no faces");
  const H = indices.length;
  if (offsets[0] !== 0 || offsets[nFaces] !== H || !Array.from(offsets).every(Number.isInteger)) {
    throw new LatticeMeshError("face offsets are not a valid CSR layout");
  }
  const off = Int32Array.from(offsets);
  const idx = Int32Array.from(indices);
  const faceSizes = new Int32Array(nFaces);
  for (let f = 0; f < nFaces; f++) {
    const size = off[f + 1] - off[f];
    if (size < 0) throw new LatticeMeshError("face offsets are not a valid CSR layout");
    if (size < 3) throw new LatticeMeshError(`face ${f} has ${size} vertices; faces need >= 3`);
    faceSizes[f] = size;
  }
  for (let h = 0; h < H; h++) {
    const v = indices[h];
    if (!Number.isInteger(v) || v < 0 || v >= nVertices) {
      const f = faceOf(off, h);
      throw new LatticeMeshError(
        `face ${f} refers to vertex ${indices[h]}, outside 0..${nVertices - 1}`,
      );
    }
  }

  const heFace = new Int32Array(H);
  const heCorner = new Int32Array(H);
  const heNext = new Int32Array(H);
  const hePrev = new Int32Array(H);
  const heDst = new Int32Array(H);
  const stamp = new Int32Array(nVertices).fill(-1);
  for (let f = 0; f < nFaces; f++) {
    const a = off[f];
    const b = off[f + 1];
    for (let h = a; h < b; h++) {
      heFace[h] = f;
      heCorner[h] = h - a;
      heNext[h] = h + 1 < b ? h + 1 : a;
      hePrev[h] = h > a ? h - 1 : b - 1;
      if (stamp[idx[h]] === f) throw new LatticeMeshError(`face ${f} repeats vertex ${idx[h]}`);
      stamp[idx[h]] = f;
    }
  }
  for (let h = 0; h < H; h++) heDst[h] = idx[heNext[h]];

  // Undirected edges sorted by (lo, hi): bucket half-edges by lo, then sort each bucket by hi.
  const bucket = new Int32Array(nVertices + 1);
  for (let h = 0; h < H; h++) bucket[Math.min(idx[h], heDst[h]) + 1]++;
  for (let v = 0; v < nVertices; v++) bucket[v + 1] += bucket[v];
  const fill = bucket.slice(0, nVertices);
  const keys = new Float64Array(H);
  for (let h = 0; h < H; h++) {
    const lo = Math.min(idx[h], heDst[h]);
    const hi = Math.max(idx[h], heDst[h]);
    keys[fill[lo]++] = hi * H + h;
  }
  const heEdge = new Int32Array(H);
  const heTwin = new Int32Array(H).fill(-1);
  const edgeList = [];
  const edgeCount = [];
  for (let lo = 0; lo < nVertices; lo++) {
    const run = keys.subarray(bucket[lo], bucket[lo + 1]).sort();
    let k = 0;
    while (k < run.length) {
      const hi = Math.floor(run[k] / H);
      let m = k + 1;
      while (m < run.length && Math.floor(run[m] / H) === hi) m++;
      const e = edgeList.length / 2;
      edgeList.push(lo, hi);
      edgeCount.push(m - k);
      if (m - k > 2) {
        const faces = [];
        for (let q = k; q < m; q++) faces.push(heFace[run[q] - hi * H]);
        faces.sort((x, y) => x - y);
        throw new LatticeMeshError(
          `edge (${lo}, ${hi}) is non-manifold: it has ${m - k} faces [${faces.join(", ")}]`,
        );
      }
      const h1 = run[k] - hi * H;
      heEdge[h1] = e;
      if (m - k === 2) {
        const h2 = run[k + 1] - hi * H;
        heEdge[h2] = e;
        if (idx[h1] === idx[h2]) {
          throw new LatticeMeshError(
            `inconsistent orientation: faces ${heFace[h1]} and ${heFace[h2]} both run edge ` +
              `${idx[h1]} -> ${heDst[h1]} in the same direction ` +
              "(pass fix_orientation=True to re-orient the faces)",
          );
        }
        heTwin[h1] = h2;
        heTwin[h2] = h1;
      }
      k = m;
    }
  }
  for (let v = 0; v < nVertices; v++) {
    if (stamp[v] < 0) {
      throw new LatticeMeshError(`vertex ${v} is not used by any face`);
    }
  }
  checkVertexManifold(idx, heNext, hePrev, heTwin, nVertices);

  const nEdges = edgeCount.length;
  const edges = Int32Array.from(edgeList);
  const edgeBoundary = new Uint8Array(nEdges);
  const vertexBoundary = new Uint8Array(nVertices);
  for (let e = 0; e < nEdges; e++) {
    if (edgeCount[e] === 1) {
      edgeBoundary[e] = 1;
      vertexBoundary[edges[2 * e]] = 1;
      vertexBoundary[edges[2 * e + 1]] = 1;
    }
  }
  return {
    nVertices,
    nFaces,
    nEdges,
    nHalfedges: H,
    offsets: off,
    indices: idx,
    faceSizes,
    heFace,
    heCorner,
    heSrc: idx,
    heDst,
    heNext,
    hePrev,
    heTwin,
    heEdge,
    edges,
    edgeBoundary,
    vertexBoundary,
  };
}

/**
 * @param {Int32Array} off
 * @param {number} h
 */
function faceOf(off, h) {
  let lo = 0;
  let hi = off.length - 1;
  while (hi - lo > 1) {
    const mid = (lo + hi) >> 1;
    if (off[mid] <= h) lo = mid;
    else hi = mid;
  }
  return lo;
}

/**
 * Faces around each vertex must form a single fan (one cycle or one open chain).
 * @param {Int32Array} heSrc
 * @param {Int32Array} heNext
 * @param {Int32Array} hePrev
 * @param {Int32Array} heTwin
 * @param {number} nVertices
 */
function checkVertexManifold(heSrc, heNext, hePrev, heTwin, nVertices) {
  const H = heSrc.length;
  const cornersAt = new Int32Array(nVertices);
  const reached = new Int32Array(nVertices);
  const visited = new Uint8Array(H);
  for (let h = 0; h < H; h++) cornersAt[heSrc[h]]++;
  for (let h = 0; h < H; h++) {
    const v = heSrc[h];
    if (reached[v] > 0) continue;
    // Walk the fan of corner h both ways: across the outgoing edge to next(twin(h)), across
    // the incoming edge to twin(prev(h)).
    let count = 0;
    for (let c = h; c >= 0 && !visited[c]; c = heTwin[c] >= 0 ? heNext[heTwin[c]] : -1) {
      visited[c] = 1;
      count++;
    }
    for (let c = h; ; ) {
      const t = heTwin[hePrev[c]];
      if (t < 0 || visited[t]) break;
      visited[t] = 1;
      count++;
      c = t;
    }
    reached[v] = count;
    if (count !== cornersAt[v]) {
      const fans = countFans(v, heSrc, heNext, hePrev, heTwin);
      throw new LatticeMeshError(
        `vertex ${v} is non-manifold: its faces form ${fans} separate fans`,
      );
    }
  }
}

/**
 * Number of fans around v (only for the error message).
 * @param {number} v
 * @param {Int32Array} heSrc
 * @param {Int32Array} heNext
 * @param {Int32Array} hePrev
 * @param {Int32Array} heTwin
 */
function countFans(v, heSrc, heNext, hePrev, heTwin) {
  const corners = [];
  for (let h = 0; h < heSrc.length; h++) if (heSrc[h] === v) corners.push(h);
  const seen = new Set();
  let fans = 0;
  for (const h of corners) {
    if (seen.has(h)) continue;
    fans++;
    const stack = [h];
    while (stack.length) {
      const c = /** @type {number} */ (stack.pop());
      if (seen.has(c)) continue;
      seen.add(c);
      if (heTwin[c] >= 0) stack.push(heNext[heTwin[c]]);
      if (heTwin[hePrev[c]] >= 0) stack.push(heTwin[hePrev[c]]);
    }
  }
  return fans;
}
