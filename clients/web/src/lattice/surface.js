// The Lattice surface: a rounded Lattice mesh you can tessellate, evaluate and project onto; a
// port of lattice_core/surface.py.
//
// The warm path of a frame: new positions -> M1 points -> control points (two sparse products)
// -> grid evaluation at each plan vertex's home sample (patchgrid.js), into the render arrays.

import { basisAt } from "./gregory.js";
import { evaluatePatchGrid } from "./patchgrid.js";
import { buildStencil } from "./rounding.js";
import { multiplyPoints } from "./sparse.js";
import { buildPlan, weldPlan } from "./tessellate.js";

/**
 * @typedef {import("./rounding.js").RoundingStencil} RoundingStencil
 * @typedef {import("./mesh.js").LatticeMesh} LatticeMesh
 * @typedef {import("./tessellate.js").TessellationPlan} TessellationPlan
 * @typedef {import("./tessellate.js").WeldedPlan} WeldedPlan
 */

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
  /** Welded keyings of the plans, built on first use by `tessellate`. */
  /** @type {Map<number, WeldedPlan>} */
  #welded = new Map();

  /**
   * @param {LatticeMesh} mesh
   * @param {RoundingStencil} [stencil] reuse a stencil of the same topology and weights
   */
  constructor(mesh, stencil = buildStencil(mesh)) {
    this.mesh = mesh;
    this.stencil = stencil;
    /** @type {Map<number, TessellationPlan>} */
    this.plans = new Map();
    /** M1 vertex positions (3 nM1), the first of the warm path's two products. */
    this.m1Points = new Float64Array(3 * stencil.m1Point.nRows);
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
   * New lattice positions (3V), same topology and weights: one sparse product for the M1
   * vertices, and from them one each for the control points and the corner tangents.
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
    multiplyPoints(this.stencil.m1Point, X, this.m1Points);
    const C = multiplyPoints(this.stencil.control, this.m1Points, this.control);
    const copies = this.stencil.controlCopies;
    for (let k = 0; k < copies.length; k += 2) {
      const to = 3 * copies[k];
      const from = 3 * copies[k + 1];
      C[to] = C[from];
      C[to + 1] = C[from + 1];
      C[to + 2] = C[from + 2];
    }
    multiplyPoints(this.stencil.fourierCos, this.m1Points, this.tangent1);
    multiplyPoints(this.stencil.fourierSin, this.m1Points, this.tangent2);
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
    const { homeAt, twist } = plan;
    if (_bad.length < plan.nSplit) _bad = new Int32Array(plan.nSplit);
    let nBad = 0;
    const { nPatches, regular } = this.stencil;
    const floor2 = this.normalFloor * this.normalFloor;
    for (let p = 0; p < nPatches; p++) {
      const corners = regular[p] ? null : twist;
      nBad = evaluatePatchGrid(this.control, p, n, homeAt, corners, positions, normals, _bad, nBad, floor2);
    }
    this.#fixNormals(plan, normals, nBad);
    return plan;
  }

  /**
   * Normals the grid pass could not settle: sub-patch corners take the exact M1-face normal
   * (T1 x T2) where that is usable; the other doubtful du x dv (listed in _bad) are tested
   * exactly, and where they are degenerate take du x dv a small step inside the patch.
   * @param {TessellationPlan} plan
   * @param {Float32Array | Float64Array} normals
   * @param {number} nBad
   */
  #fixNormals(plan, normals, nBad) {
    const T1 = this.tangent1;
    const T2 = this.tangent2;
    const { cornerRows, cornerFaces } = plan;
    if (_settled.length < plan.nSplit) _settled = new Int32Array(plan.nSplit);
    const stamp = ++_stamp;
    for (let k = 0; k < cornerRows.length; k++) {
      const e = 3 * cornerFaces[k];
      if (unitCross(T1[e], T1[e + 1], T1[e + 2], T2[e], T2[e + 1], T2[e + 2], this.normalFloor, normals, 3 * cornerRows[k])) {
        _settled[cornerRows[k]] = stamp;
      }
    }
    for (let k = 0; k < nBad; k++) {
      const r = _bad[k];
      if (_settled[r] === stamp) continue;
      const s = plan.homeSample[r];
      surfaceNormal(this.control, plan.homePatch[r], plan.gridU[s], plan.gridV[s], this.normalFloor, normals, 3 * r);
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
    let welded = this.#welded.get(n);
    if (welded === undefined) {
      welded = weldPlan(this.stencil, plan);
      this.#welded.set(n, welded);
    }
    const { nWelded, weld, faces } = welded;
    const points = new Float64Array(3 * plan.nSplit);
    const splitNormals = new Float64Array(3 * plan.nSplit);
    this.evaluateInto(n, points, splitNormals);
    if (nWelded === plan.nSplit) {
      return {
        vertices: points,
        faces,
        normals: splitNormals,
        splitVertices: weld,
        splitFaces: plan.splitFaces,
        splitNormals,
        nTriangles: plan.nTriangles,
      };
    }
    const vertices = new Float64Array(3 * nWelded);
    const normals = new Float64Array(3 * nWelded);
    for (let r = 0; r < plan.nSplit; r++) {
      const w = 3 * weld[r];
      for (let d = 0; d < 3; d++) {
        vertices[w + d] = points[3 * r + d];
        normals[w + d] += splitNormals[3 * r + d];
      }
    }
    let area = null;
    for (let w = 0; w < nWelded; w++) {
      let len = Math.hypot(normals[3 * w], normals[3 * w + 1], normals[3 * w + 2]);
      if (len <= 1e-300) {
        area ??= areaNormals(vertices, faces, nWelded);
        for (let d = 0; d < 3; d++) normals[3 * w + d] = area[3 * w + d];
        len = Math.hypot(normals[3 * w], normals[3 * w + 1], normals[3 * w + 2]);
      }
      const inv = len > 0 ? 1 / len : 1;
      for (let d = 0; d < 3; d++) normals[3 * w + d] *= inv;
    }
    return {
      vertices,
      faces: faces,
      normals,
      splitVertices: weld,
      splitFaces: plan.splitFaces,
      splitNormals,
      nTriangles: plan.nTriangles,
    };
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
    for (let s = 0; s < S; s++) {
      surfaceNormal(this.control, patch[s], u[s], v[s], this.normalFloor, normals, 3 * s, points);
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

// Module-scope scratch (no allocation per frame) of evaluateInto and the point evaluations.
let _bad = new Int32Array(0);
let _settled = new Int32Array(0);
let _stamp = 0;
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
 * Write the unit a x b into out[o..o+2] if it is usable, and say whether it was: not small
 * against (|a| + |b|)^2 (relative to the sum, so that a vanishing cross-boundary derivative
 * counts as degenerate even when round-off leaves it a direction), and |a| + |b| above `floor`,
 * so that vectors which are pure round-off (both derivatives vanish where a weight-0 corner
 * collapses a face) never fix a normal: `_nondegenerate` with `_FRAME_FLOOR` in the core.
 */
function unitCross(
  /** @type {number} */ ax,
  /** @type {number} */ ay,
  /** @type {number} */ az,
  /** @type {number} */ bx,
  /** @type {number} */ by,
  /** @type {number} */ bz,
  /** @type {number} */ floor,
  /** @type {Float32Array | Float64Array} */ out,
  /** @type {number} */ o,
) {
  const nx = ay * bz - az * by;
  const ny = az * bx - ax * bz;
  const nz = ax * by - ay * bx;
  const scale = Math.sqrt(ax * ax + ay * ay + az * az) + Math.sqrt(bx * bx + by * by + bz * bz);
  const length2 = nx * nx + ny * ny + nz * nz;
  const s2 = scale * scale;
  if (!(length2 > 1e-16 * s2 * s2 && length2 > 0 && scale > floor)) return false;
  const inv = 1 / Math.sqrt(length2);
  out[o] = nx * inv;
  out[o + 1] = ny * inv;
  out[o + 2] = nz * inv;
  return true;
}

/**
 * Point (into points[o..o+2], if given) and unit normal of sub-patch p at (u, v): du x dv, or
 * where that is degenerate du x dv a small step toward the patch centre (note 2.5).
 * @param {Float64Array} C
 * @param {number} p
 * @param {number} u
 * @param {number} v
 * @param {number} floor
 * @param {Float32Array | Float64Array} normals
 * @param {number} o
 * @param {Float64Array} [points]
 */
function surfaceNormal(C, p, u, v, floor, normals, o, points) {
  derivatives(C, p, u, v, _d);
  points?.set(_d.subarray(0, 3), o);
  if (unitCross(_d[3], _d[4], _d[5], _d[6], _d[7], _d[8], floor, normals, o)) return;
  const du = 0.5 - u;
  const dv = 0.5 - v;
  const length = Math.hypot(du, dv) || 1;
  derivatives(C, p, clamp01(u + (1e-3 * du) / length), clamp01(v + (1e-3 * dv) / length), _d);
  const nx = _d[4] * _d[8] - _d[5] * _d[7];
  const ny = _d[5] * _d[6] - _d[3] * _d[8];
  const nz = _d[3] * _d[7] - _d[4] * _d[6];
  const inv = 1 / (Math.sqrt(nx * nx + ny * ny + nz * nz) || 1);
  normals[o] = nx * inv;
  normals[o + 1] = ny * inv;
  normals[o + 2] = nz * inv;
}

/** @param {number} t */
const clamp01 = (t) => Math.min(Math.max(t, 0), 1);

/** Derivative scale below which a normal counts as undefined, relative to the diagonal
 * (`_FRAME_FLOOR` in the core). */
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
    const nu = clamp01(u + stepU);
    const nv = clamp01(v + stepV);
    const moved = Math.abs(nu - u) + Math.abs(nv - v);
    u = nu;
    v = nv;
    if (!(moved > 1e-13)) break;
  }
  return [u, v];
}
