// The Lattice mesh: coarse polygon control mesh plus rounding weights (lattice_core/mesh.py).

import { LatticeMeshError, buildTopology } from "./topology.js";

/**
 * @typedef {import("./topology.js").Topology} Topology
 * @typedef {object} LatticeMesh
 * @property {Float64Array} vertices      (3V) positions, row-major
 * @property {Topology} topology
 * @property {Float64Array} vertexWeights (V) in [0, 1]
 * @property {Float64Array} edgeWeights   (E) in [0, 1], aligned with topology.edges
 */

/**
 * Build and validate a Lattice mesh. Accepts untrusted input.
 *
 * @param {object} spec
 * @param {ArrayLike<number>} spec.vertices (3V) finite positions
 * @param {ArrayLike<number>} spec.offsets (F+1) face starts in `indices`
 * @param {ArrayLike<number>} spec.indices (H) corner vertices, faces counter-clockwise
 * @param {ArrayLike<number>} [spec.vertexWeights] (V) in [0, 1], default 1
 * @param {ArrayLike<number>} [spec.edgeWeights] (E) in [0, 1] in sorted-edge order, default 1
 * @param {Topology} [spec.topology] an already built topology of the same faces (warm rebuild)
 * @returns {LatticeMesh}
 * @throws {LatticeMeshError} naming the element at fault
 */
export function createLatticeMesh(spec) {
  if (spec.vertices.length % 3 !== 0) {
    throw new LatticeMeshError(`vertices must have 3 V values, got ${spec.vertices.length}`);
  }
  const vertices = Float64Array.from(spec.vertices);
  const nv = vertices.length / 3;
  for (let v = 0; v < nv; v++) {
    const x = vertices[3 * v];
    const y = vertices[3 * v + 1];
    const z = vertices[3 * v + 2];
    if (!Number.isFinite(x) || !Number.isFinite(y) || !Number.isFinite(z)) {
      throw new LatticeMeshError(`vertex ${v} is not finite: [${x}, ${y}, ${z}]`);
    }
  }
  const topology = spec.topology ?? buildTopology(spec.offsets, spec.indices, nv);
  if (topology.nVertices !== nv) {
    throw new LatticeMeshError(
      `topology has ${topology.nVertices} vertices but ${nv} positions given`,
    );
  }
  const vertexWeights = checkWeights(spec.vertexWeights, nv, "vertex_weights");
  const edgeWeights = checkWeights(spec.edgeWeights, topology.nEdges, "edge_weights");
  checkDegenerateFaces(vertices, topology);
  return { vertices, topology, vertexWeights, edgeWeights };
}

/**
 * @param {ArrayLike<number> | undefined} weights
 * @param {number} n
 * @param {string} name
 */
function checkWeights(weights, n, name) {
  if (weights === undefined) return new Float64Array(n).fill(1);
  if (weights.length !== n) {
    throw new LatticeMeshError(`${name} must have shape (${n},), got (${weights.length},)`);
  }
  const out = Float64Array.from(weights);
  for (let i = 0; i < n; i++) {
    if (!(out[i] >= 0 && out[i] <= 1)) {
      throw new LatticeMeshError(`${name}[${i}]=${out[i]} is outside [0, 1]`);
    }
  }
  return out;
}

/**
 * Reject faces whose vector area vanishes (collinear or coincident corners).
 * @param {Float64Array} X
 * @param {Topology} top
 */
function checkDegenerateFaces(X, top) {
  for (let f = 0; f < top.nFaces; f++) {
    const a0 = top.offsets[f];
    const b0 = top.offsets[f + 1];
    const o = 3 * top.indices[a0];
    let ax = 0;
    let ay = 0;
    let az = 0;
    let longest = 0;
    for (let h = a0; h < b0; h++) {
      const s = 3 * top.heSrc[h];
      const d = 3 * top.heDst[h];
      const sx = X[s] - X[o];
      const sy = X[s + 1] - X[o + 1];
      const sz = X[s + 2] - X[o + 2];
      const dx = X[d] - X[o];
      const dy = X[d + 1] - X[o + 1];
      const dz = X[d + 2] - X[o + 2];
      ax += sy * dz - sz * dy;
      ay += sz * dx - sx * dz;
      az += sx * dy - sy * dx;
      longest = Math.max(longest, Math.hypot(dx - sx, dy - sy, dz - sz));
    }
    if (Math.hypot(ax, ay, az) <= 1e-12 * Math.max(longest, 1e-300) ** 2) {
      const face = Array.from(top.indices.subarray(a0, b0));
      throw new LatticeMeshError(`face ${f} [${face.join(", ")}] is degenerate (zero area)`);
    }
  }
}

/**
 * Same topology and weights, new positions (no re-validation of connectivity).
 * @param {LatticeMesh} mesh
 * @param {ArrayLike<number>} vertices (3V)
 * @returns {LatticeMesh}
 */
export function withVertices(mesh, vertices) {
  return createLatticeMesh({
    vertices,
    offsets: mesh.topology.offsets,
    indices: mesh.topology.indices,
    topology: mesh.topology,
    vertexWeights: mesh.vertexWeights,
    edgeWeights: mesh.edgeWeights,
  });
}

/**
 * Index of the undirected edge {a, b} in topology.edges, or -1.
 * @param {Topology} top
 * @param {number} a
 * @param {number} b
 */
export function edgeIndex(top, a, b) {
  const lo = Math.min(a, b);
  const hi = Math.max(a, b);
  let l = 0;
  let r = top.nEdges;
  while (l < r) {
    const m = (l + r) >> 1;
    const el = top.edges[2 * m];
    const eh = top.edges[2 * m + 1];
    if (el < lo || (el === lo && eh < hi)) l = m + 1;
    else r = m;
  }
  return l < top.nEdges && top.edges[2 * l] === lo && top.edges[2 * l + 1] === hi ? l : -1;
}
