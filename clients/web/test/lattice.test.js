// Invariants of the JavaScript rounding and tessellation that need no Python: validation
// messages, sparse algebra, affine invariance, watertightness, the triangle-count formula and
// the warm path (new positions through a cached plan equal a cold rebuild).

import assert from "node:assert/strict";
import { test } from "node:test";

import { createLatticeMesh, edgeIndex, withVertices } from "../src/lattice/mesh.js";
import { buildStencil } from "../src/lattice/rounding.js";
import { CooBuilder, multiply, multiplyPoints, selectRows, vstack } from "../src/lattice/sparse.js";
import { LatticeSurface } from "../src/lattice/surface.js";
import { LatticeMeshError, buildTopology } from "../src/lattice/topology.js";

/** @param {number[][]} faces */
function csr(faces) {
  const offsets = [0];
  const indices = [];
  for (const f of faces) {
    indices.push(...f);
    offsets.push(indices.length);
  }
  return { offsets, indices };
}

const CUBE_V = [
  [-1, -1, -1], [1, -1, -1], [-1, 1, -1], [1, 1, -1],
  [-1, -1, 1], [1, -1, 1], [-1, 1, 1], [1, 1, 1],
].flat(); // prettier-ignore
const CUBE_F = [[0, 2, 3, 1], [4, 5, 7, 6], [0, 1, 5, 4], [1, 3, 7, 5], [3, 2, 6, 7], [2, 0, 4, 6]];

/** @param {object} [weights] */
function cube(weights = {}) {
  return createLatticeMesh({ vertices: CUBE_V, ...csr(CUBE_F), ...weights });
}

/** Open quad grid nx x ny with a height field (has boundary and corners). */
function grid(nx = 5, ny = 4) {
  const vertices = [];
  for (let i = 0; i < nx; i++) {
    for (let j = 0; j < ny; j++) vertices.push(i, j, 0.3 * Math.sin(i * 0.9) * Math.cos(j * 0.7));
  }
  const faces = [];
  for (let i = 0; i < nx - 1; i++) {
    for (let j = 0; j < ny - 1; j++) {
      faces.push([i * ny + j, (i + 1) * ny + j, (i + 1) * ny + j + 1, i * ny + j + 1]);
    }
  }
  return createLatticeMesh({ vertices, ...csr(faces) });
}

test("bad topology is rejected with the element named", () => {
  const cases = [
    [[[0, 1]], 2, /face 0 has 2 vertices/],
    [[[0, 1, 5]], 3, /face 0 refers to vertex 5, outside 0..2/],
    [[[0, 1, 1]], 3, /face 0 repeats vertex 1/],
    [[[0, 1, 2], [0, 1, 3]], 4, /inconsistent orientation: faces 0 and 1/],
    [[[0, 1, 2], [1, 0, 3], [0, 1, 4]], 5, /edge \(0, 1\) is non-manifold: it has 3 faces \[0, 1, 2\]/],
    [[[0, 1, 2]], 4, /vertex 3 is not used by any face/],
    [[[0, 1, 2], [0, 3, 4]], 5, /vertex 0 is non-manifold: its faces form 2 separate fans/],
    [[[0, 1.5, 2]], 3, /face 0 refers to vertex 1.5/],
  ];
  for (const [faces, nv, message] of cases) {
    const { offsets, indices } = csr(/** @type {number[][]} */ (faces));
    assert.throws(() => buildTopology(offsets, indices, /** @type {number} */ (nv)), (err) => {
      assert.ok(err instanceof LatticeMeshError);
      assert.match(err.message, /** @type {RegExp} */ (message));
      return true;
    });
  }
  assert.throws(() => buildTopology([0], [], 0), /mesh has no faces/);
  assert.throws(() => buildTopology([0, 4], [0, 1, 2], 3), /not a valid CSR layout/);
});

test("bad positions and weights are rejected", () => {
  const spec = { vertices: CUBE_V, ...csr(CUBE_F) };
  const nan = CUBE_V.slice();
  nan[7] = NaN;
  assert.throws(() => createLatticeMesh({ ...spec, vertices: nan }), /vertex 2 is not finite/);
  const w = new Array(8).fill(1);
  w[3] = 1.5;
  assert.throws(() => createLatticeMesh({ ...spec, vertexWeights: w }), /vertex_weights\[3\]=1.5/);
  assert.throws(() => createLatticeMesh({ ...spec, edgeWeights: [1] }), /edge_weights must have/);
  const collinear = { vertices: [0, 0, 0, 1, 0, 0, 2, 0, 0, 1, 1, 0], ...csr([[0, 1, 2], [0, 2, 3]]) };
  assert.throws(() => createLatticeMesh(collinear), /face 0 \[0, 1, 2\] is degenerate/);
  const valence2 = createLatticeMesh({
    vertices: [0, 0, 0, 1, 0, 0, 0, 1, 0],
    ...csr([[0, 1, 2], [0, 2, 1]]),
  });
  assert.throws(() => buildStencil(valence2), /vertex 0 is interior with only 2 faces/);
});

test("edges are numbered like the Python core (sorted pairs)", () => {
  const top = cube().topology;
  const pairs = [];
  for (let e = 0; e < top.nEdges; e++) pairs.push([top.edges[2 * e], top.edges[2 * e + 1]]);
  const sorted = pairs.slice().sort((a, b) => a[0] - b[0] || a[1] - b[1]);
  assert.deepEqual(pairs, sorted);
  assert.equal(top.nEdges, 12);
  assert.equal(edgeIndex(top, 3, 1), pairs.findIndex(([a, b]) => a === 1 && b === 3));
  assert.equal(edgeIndex(top, 0, 7), -1);
  for (let h = 0; h < top.nHalfedges; h++) {
    assert.equal(top.heTwin[top.heTwin[h]], h);
    assert.equal(top.heSrc[top.heTwin[h]], top.heDst[h]);
  }
});

test("sparse products, row selection and stacking", () => {
  const a = new CooBuilder(2, 3);
  a.push(0, 2, 1);
  a.push(0, 0, 2);
  a.push(0, 2, 3); // duplicate: summed
  a.push(1, 1, -1);
  const A = a.toCsr();
  assert.deepEqual(Array.from(A.indptr), [0, 2, 3]);
  assert.deepEqual(Array.from(A.indices), [0, 2, 1]);
  assert.deepEqual(Array.from(A.data), [2, 4, -1]);
  const b = new CooBuilder(3, 2);
  b.push(0, 0, 1);
  b.push(1, 1, 2);
  b.push(2, 0, 0.5);
  b.push(2, 1, 1);
  const AB = multiply(A, b.toCsr()); // [[2*1 + 4*0.5, 4], [0, -2]]
  assert.deepEqual(Array.from(AB.data), [4, 4, -2]);
  assert.deepEqual(Array.from(AB.indices), [0, 1, 1]);
  const S = selectRows(A, [1, 1, 0]);
  assert.deepEqual(Array.from(S.data), [-1, -1, 2, 4]);
  const V = vstack(A, S);
  assert.equal(V.nRows, 5);
  assert.deepEqual(Array.from(multiplyPoints(A, new Float64Array([1, 0, 0, 0, 1, 0, 0, 0, 1]))), [
    2, 0, 4, 0, -1, 0,
  ]);
  assert.throws(() => multiply(A, A), /shapes \(2, 3\) @ \(2, 3\)/);
});

test("every stencil row sums to one (affine invariance)", () => {
  for (const mesh of [cube(), grid(), cube({ vertexWeights: [1, 0.5, 0, 1, 0.25, 1, 0.75, 1] })]) {
    const st = buildStencil(mesh);
    const copied = new Set();
    for (let k = 0; k < st.controlCopies.length; k += 2) copied.add(st.controlCopies[k]);
    for (const M of [st.control, st.centroid, st.vertexPoint, st.m1Point]) {
      for (let r = 0; r < M.nRows; r++) {
        let sum = 0;
        for (let k = M.indptr[r]; k < M.indptr[r + 1]; k++) sum += M.data[k];
        const want = M === st.control && copied.has(r) ? 0 : 1; // copied rows are empty
        assert.ok(Math.abs(sum - want) < 1e-12, `row ${r} sums to ${sum}`);
      }
    }
  }
});

test("shared control rows: copies come from computed rows; quad regions are regular", () => {
  const st = buildStencil(grid(7, 6));
  const copied = new Set();
  for (let k = 0; k < st.controlCopies.length; k += 2) copied.add(st.controlCopies[k]);
  for (let k = 1; k < st.controlCopies.length; k += 2) {
    const source = st.controlCopies[k];
    assert.ok(!copied.has(source), `row ${source} is a copy and a source`);
    assert.ok(st.control.indptr[source + 1] > st.control.indptr[source], `source ${source} is empty`);
  }
  // Away from the grid's rim every M1 vertex is surrounded by quads; on a cube none is.
  const nRegular = st.regular.reduce((a, b) => a + b, 0);
  assert.ok(nRegular > 0 && nRegular < st.nPatches, `${nRegular} of ${st.nPatches} regular`);
  assert.equal(buildStencil(cube()).regular.reduce((a, b) => a + b, 0), 0);
  // The grid kernel (forward differences plus corner terms) against the 20-point Gregory
  // basis, on regular and irregular sub-patches, weights and creases included.
  const creased = cube({ vertexWeights: [1, 0.5, 0, 1, 0.25, 1, 0.75, 1], edgeWeights: [0, 1, 1, 0.5, 1, 1, 0, 1, 1, 1, 1, 1] });
  for (const mesh of [grid(7, 6), creased]) {
    const surface = new LatticeSurface(mesh);
    for (const n of [1, 3, 6]) {
      const plan = surface.plan(n);
      const positions = new Float64Array(3 * plan.nSplit);
      const normals = new Float64Array(3 * plan.nSplit);
      surface.evaluateInto(n, positions, normals);
      const u = Float64Array.from(plan.homeSample, (s) => plan.gridU[s]);
      const v = Float64Array.from(plan.homeSample, (s) => plan.gridV[s]);
      const direct = surface.evaluate(plan.homePatch, u, v);
      for (let k = 0; k < positions.length; k++) {
        assert.ok(Math.abs(positions[k] - direct.points[k]) < 1e-12 * surface.scale, `n=${n} position ${k}`);
        assert.ok(Math.abs(normals[k] - direct.normals[k]) < 1e-9, `n=${n} normal ${k}`);
      }
    }
  }
});

test("welded tessellation of a closed lattice is a closed oriented 2-manifold", () => {
  const surface = new LatticeSurface(cube({ edgeWeights: [0, 1, 1, 0.5, 1, 1, 0, 1, 1, 1, 1, 1] }));
  for (const n of [1, 2, 5]) {
    const tri = surface.tessellate(n);
    /** @type {Map<string, number>} */
    const directed = new Map();
    for (let t = 0; t < tri.faces.length; t += 3) {
      for (let k = 0; k < 3; k++) {
        const key = `${tri.faces[t + k]},${tri.faces[t + ((k + 1) % 3)]}`;
        directed.set(key, (directed.get(key) ?? 0) + 1);
      }
    }
    for (const [key, count] of directed) {
      const [a, b] = key.split(",");
      assert.equal(count, 1, `edge ${key} used ${count} times in one direction`);
      assert.equal(directed.get(`${b},${a}`), 1, `edge ${key} has no opposite`);
    }
    const nEdges = directed.size / 2;
    assert.equal(tri.vertices.length / 3 - nEdges + tri.faces.length / 3, 2); // sphere
  }
});

test("triangle count is 2 n^2 (sum of face sizes + 2 cut half-edges)", () => {
  const cases = [
    [cube(), 24],
    [grid(5, 4), 4 * 12 + 2 * 14], // 12 quads; 14 boundary half-edges
    [cube({ edgeWeights: [0, 1, 1, 1, 1, 1, 1, 1, 1, 1, 1, 1] }), 24 + 2 * 2], // one crease
  ];
  for (const [mesh, patches] of /** @type {[any, number][]} */ (cases)) {
    const surface = new LatticeSurface(/** @type {any} */ (mesh));
    assert.equal(surface.nPatches, patches);
    for (const n of [1, 3, 4]) assert.equal(surface.tessellate(n).nTriangles, 2 * n * n * patches);
  }
});

test("all-zero weights reproduce the polygon mesh; rotation commutes with rounding", () => {
  const flat = new LatticeSurface(cube({ vertexWeights: new Array(8).fill(0) }));
  const tri = flat.tessellate(3);
  for (let k = 0; k < tri.vertices.length; k++) {
    assert.ok(Math.abs(Math.abs(tri.vertices[k]) - 1) < 1e-12 || Math.abs(tri.vertices[k]) <= 1);
  }
  // every vertex lies on a face plane of the cube: one coordinate is +-1
  for (let v = 0; v < tri.vertices.length / 3; v++) {
    const on = [0, 1, 2].some((d) => Math.abs(Math.abs(tri.vertices[3 * v + d]) - 1) < 1e-12);
    assert.ok(on, `vertex ${v} is off the cube`);
  }
  const mesh = grid();
  const c = Math.cos(0.7);
  const s = Math.sin(0.7);
  const rotated = new Float64Array(mesh.vertices.length);
  const rotate = (/** @type {ArrayLike<number>} */ X, /** @type {Float64Array} */ out) => {
    for (let i = 0; i < X.length; i += 3) {
      out[i] = c * X[i] - s * X[i + 1] + 2;
      out[i + 1] = s * X[i] + c * X[i + 1] - 1;
      out[i + 2] = X[i + 2] + 0.5;
    }
    return out;
  };
  rotate(mesh.vertices, rotated);
  const a = new LatticeSurface(mesh).tessellate(4);
  const b = new LatticeSurface(withVertices(mesh, rotated)).tessellate(4);
  const ra = rotate(a.vertices, new Float64Array(a.vertices.length));
  for (let k = 0; k < ra.length; k++) assert.ok(Math.abs(ra[k] - b.vertices[k]) < 1e-12);
});

test("warm path: new positions through the cached plan equal a cold rebuild", () => {
  const mesh = grid(6, 5);
  const surface = new LatticeSurface(mesh);
  const n = 4;
  const plan = surface.plan(n);
  const positions = new Float32Array(3 * plan.nSplit);
  const normals = new Float32Array(3 * plan.nSplit);
  const moved = mesh.vertices.slice();
  moved[3 * 7 + 2] += 0.8; // lift an interior vertex
  surface.setVertices(moved);
  surface.evaluateInto(n, positions, normals);
  assert.equal(surface.plan(n), plan, "the plan is reused");
  const cold = new LatticeSurface(withVertices(mesh, moved)).tessellate(n);
  for (let r = 0; r < plan.nSplit; r++) {
    const w = cold.splitVertices[r];
    for (let d = 0; d < 3; d++) {
      assert.ok(Math.abs(positions[3 * r + d] - cold.vertices[3 * w + d]) < 1e-5);
      assert.ok(Math.abs(normals[3 * r + d] - cold.splitNormals[3 * r + d]) < 1e-5);
    }
  }
});

test("evaluate and project find points back on the surface", () => {
  const surface = new LatticeSurface(cube({ edgeWeights: [0, 1, 1, 1, 1, 1, 1, 1, 1, 1, 1, 1] }));
  const patch = [0, 5, 17, 26];
  const u = [0.2, 0.9, 0.5, 0.01];
  const v = [0.7, 0.1, 0.5, 0.99];
  const at = surface.evaluate(patch, u, v);
  const found = surface.project(at.points);
  for (let k = 0; k < patch.length; k++) assert.ok(found.distance[k] < 1e-9, `point ${k}`);
  for (let k = 0; k < at.normals.length; k += 3) {
    assert.ok(Math.abs(Math.hypot(at.normals[k], at.normals[k + 1], at.normals[k + 2]) - 1) < 1e-12);
  }
  assert.throws(() => surface.evaluate([99], [0], [0]), /patch\[0\]=99 outside 0..27/);
  assert.throws(() => surface.evaluate([0], [1.5], [0]), /u\[0\]=1.5 outside \[0, 1\]/);
  assert.throws(() => surface.project([0, NaN, 0]), /NaN or inf/);
  assert.throws(() => surface.tessellate(0), /tessellation number n=0/);
});
