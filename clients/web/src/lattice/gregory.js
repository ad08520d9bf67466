// Bicubic Gregory patch basis (20 control points) with analytic first derivatives: a port of
// lattice_core/gregory.py.
//
// Slot 4 j + i holds Bezier point b_ij; the inner slots (1,1), (2,1), (2,2), (1,2) hold the face
// points of the v boundaries (f00_v, f30_v, f33_v, f03_v) and slots 16..19 their partners on the
// u boundaries (f00_u, f30_u, f33_u, f03_u).

export const N_CONTROL = 20;

/** Inner slots (1,1), (2,1), (2,2), (1,2) whose f_u partners are slots 16..19. */
export const INNER_SLOTS = [5, 6, 10, 9];

// (inner slot, partner slot, p(u,v), q(u,v), dp/du, dp/dv, dq/du, dq/dv): the _v face point
// gets weight p / (p + q), its _u partner q / (p + q).
/** @type {[number, number, (u: number, v: number) => number, (u: number, v: number) => number, number, number, number, number][]} */
const BLENDS = [
  [5, 16, (u) => u, (_u, v) => v, 1, 0, 0, 1],
  [6, 17, (u) => 1 - u, (_u, v) => v, -1, 0, 0, 1],
  [10, 18, (u) => 1 - u, (_u, v) => 1 - v, -1, 0, 0, -1],
  [9, 19, (u) => u, (_u, v) => 1 - v, 1, 0, 0, -1],
];

/**
 * Gregory basis at one parameter pair, written into three 20-value rows.
 *
 * S(u,v) = sum_k W[k] C[k], dS/du = sum_k Wu[k] C[k], dS/dv = sum_k Wv[k] C[k].
 *
 * @param {number} u
 * @param {number} v
 * @param {Float64Array} W  (>= off + 20)
 * @param {Float64Array} Wu
 * @param {Float64Array} Wv
 * @param {number} [off] first slot to write
 */
export function basisAt(u, v, W, Wu, Wv, off = 0) {
  const su = 1 - u;
  const sv = 1 - v;
  const bu = [su * su * su, 3 * u * su * su, 3 * u * u * su, u * u * u];
  const dbu = [-3 * su * su, 3 * su * su - 6 * u * su, 6 * u * su - 3 * u * u, 3 * u * u];
  const bv = [sv * sv * sv, 3 * v * sv * sv, 3 * v * v * sv, v * v * v];
  const dbv = [-3 * sv * sv, 3 * sv * sv - 6 * v * sv, 6 * v * sv - 3 * v * v, 3 * v * v];
  for (let j = 0; j < 4; j++) {
    for (let i = 0; i < 4; i++) {
      const k = off + 4 * j + i;
      W[k] = bu[i] * bv[j];
      Wu[k] = dbu[i] * bv[j];
      Wv[k] = bu[i] * dbv[j];
    }
  }
  for (const [inner, partner, pf, qf, pu, pv, qu, qv] of BLENDS) {
    const a = off + inner;
    const b = off + partner;
    const w = W[a];
    const wu = Wu[a];
    const wv = Wv[a];
    const p = pf(u, v);
    const q = qf(u, v);
    // lambda = p / (p + q); 1/2 (and flat) at the corner where p + q == 0, where the blended
    // point's Bernstein weight vanishes too, so the value only has to stay finite.
    const total = p + q;
    let lam = 0.5;
    let lamU = 0;
    let lamV = 0;
    if (total > 1e-100) {
      lam = p / total;
      lamU = (pu * q - p * qu) / (total * total);
      lamV = (pv * q - p * qv) / (total * total);
    }
    W[a] = w * lam;
    W[b] = w * (1 - lam);
    Wu[a] = wu * lam + w * lamU;
    Wu[b] = wu * (1 - lam) - w * lamU;
    Wv[a] = wv * lam + w * lamV;
    Wv[b] = wv * (1 - lam) - w * lamV;
  }
}

/**
 * Basis on the (n+1) x (n+1) tessellation grid, sample s = j (n + 1) + i at (i/n, j/n).
 * @param {number} n
 * @returns {{W: Float64Array, Wu: Float64Array, Wv: Float64Array, u: Float64Array, v: Float64Array}}
 *   each basis array (S * 20) row-major, S = (n+1)^2
 */
export function gridBasis(n) {
  const n1 = n + 1;
  const S = n1 * n1;
  const W = new Float64Array(20 * S);
  const Wu = new Float64Array(20 * S);
  const Wv = new Float64Array(20 * S);
  const u = new Float64Array(S);
  const v = new Float64Array(S);
  for (let j = 0; j < n1; j++) {
    for (let i = 0; i < n1; i++) {
      const s = j * n1 + i;
      u[s] = i / n;
      v[s] = j / n;
      basisAt(u[s], v[s], W, Wu, Wv, 20 * s);
    }
  }
  return { W, Wu, Wv, u, v };
}
