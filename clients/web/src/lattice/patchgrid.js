// Grid evaluation of one sub-patch at tessellation number n: the warm path's inner kernel.
//
// A Gregory sub-patch is the bicubic Bezier patch of its 16-point net (inner slots holding the
// f_v face points) plus, at each corner c, the basis of the f_u partner times (f_u - f_v):
// W_v f_v + W_u f_u = (W_v + W_u) f_v + W_u (f_u - f_v), with W_v + W_u the Bernstein product.
// The Bezier part is evaluated along each grid row by forward differences (the row is a cubic
// in u, its d/du a quadratic, its d/dv a cubic), so a sample costs 24 additions instead of
// 180 multiply-adds over the 20-point basis; the corner terms (zero on regular sub-patches,
// where f_u == f_v) add 36 multiply-adds from a per-n table.

import { INNER_SLOTS } from "./gregory.js";

/** Forward-difference states in u of the net's four rows, 7 per row and coordinate. */
const _net = new Float64Array(84);
/** f_u - f_v at the four corners (12). */
const _twist = new Float64Array(12);

/**
 * Per-n table of the corner terms: at sample s = j (n+1) + i, the f_u partners' basis values,
 * then d/du, then d/dv (12 per sample), from gregory.js's grid basis.
 * @param {{W: Float64Array, Wu: Float64Array, Wv: Float64Array}} basis (20 S each)
 * @param {number} S samples
 */
export function twistTable(basis, S) {
  const table = new Float64Array(12 * S);
  for (let s = 0; s < S; s++) {
    for (let c = 0; c < 4; c++) {
      table[12 * s + c] = basis.W[20 * s + 16 + c];
      table[12 * s + 4 + c] = basis.Wu[20 * s + 16 + c];
      table[12 * s + 8 + c] = basis.Wv[20 * s + 16 + c];
    }
  }
  return table;
}

/**
 * Positions and unit normals du x dv of sub-patch p's home samples (those whose homeAt row is
 * >= 0), written at 3 r. Samples whose du x dv is doubtful are appended to `bad` for the
 * caller's exact fallback; returns the new count.
 *
 * @param {Float64Array} C control points (60 per sub-patch)
 * @param {number} p sub-patch
 * @param {number} n tessellation number
 * @param {Int32Array} homeAt (P S) render vertex of each grid sample, -1 where not home
 * @param {Float64Array | null} twist twistTable of n, or null for a regular sub-patch
 * @param {Float32Array | Float64Array} positions
 * @param {Float32Array | Float64Array} normals
 * @param {Int32Array} bad
 * @param {number} nBad
 * @param {number} floor2 squared derivative scale below which a normal is undefined
 */
export function evaluatePatchGrid(C, p, n, homeAt, twist, positions, normals, bad, nBad, floor2) {
  const cb = 60 * p;
  const h = 1 / n;
  const h2 = h * h;
  const h3 = h2 * h;
  // Each net row l (4 points along u, per coordinate d): power-basis coefficients, then the
  // forward-difference states of the cubic (value, 1st, 2nd, 3rd difference) and of its d/du.
  const F = _net;
  for (let l = 0; l < 4; l++) {
    for (let d = 0; d < 3; d++) {
      const c = cb + 12 * l + d;
      const b0 = C[c];
      const b1 = C[c + 3];
      const b2 = C[c + 6];
      const b3 = C[c + 9];
      const c1 = 3 * (b1 - b0);
      const c2 = 3 * (b2 - 2 * b1 + b0);
      const c3 = b3 - 3 * (b2 - b1) - b0;
      const o = 7 * (3 * l + d);
      F[o] = b0;
      F[o + 1] = (c1 + (c2 + c3 * h) * h) * h;
      F[o + 2] = (2 * c2 + 6 * c3 * h) * h2;
      F[o + 3] = 6 * c3 * h3;
      F[o + 4] = c1;
      F[o + 5] = (2 * c2 + 3 * c3 * h) * h;
      F[o + 6] = 6 * c3 * h2;
    }
  }
  const D = _twist;
  if (twist !== null) {
    for (let k = 0; k < 4; k++) {
      const a = cb + 3 * INNER_SLOTS[k];
      const b = cb + 48 + 3 * k;
      D[k] = C[b] - C[a];
      D[4 + k] = C[b + 1] - C[a + 1];
      D[8 + k] = C[b + 2] - C[a + 2];
    }
  }
  const n1 = n + 1;
  for (let j = 0, home = p * n1 * n1; j <= n; j++, home += n1) {
    // Row j (v = j/n): the states are sums of the net rows' states with the cubic Bernstein
    // weights in v (a) and their derivatives (e, for d/dv).
    const t = j * h;
    const s = 1 - t;
    const a0 = s * s * s;
    const a1 = 3 * t * s * s;
    const a2 = 3 * t * t * s;
    const a3 = t * t * t;
    const e0 = -3 * s * s;
    const e1 = 3 * s * (s - 2 * t);
    const e2 = 3 * t * (2 * s - t);
    const e3 = 3 * t * t;
    let px0 = a0 * F[0] + a1 * F[21] + a2 * F[42] + a3 * F[63];
    let px1 = a0 * F[1] + a1 * F[22] + a2 * F[43] + a3 * F[64];
    let px2 = a0 * F[2] + a1 * F[23] + a2 * F[44] + a3 * F[65];
    const px3 = a0 * F[3] + a1 * F[24] + a2 * F[45] + a3 * F[66];
    let ux0 = a0 * F[4] + a1 * F[25] + a2 * F[46] + a3 * F[67];
    let ux1 = a0 * F[5] + a1 * F[26] + a2 * F[47] + a3 * F[68];
    const ux2 = a0 * F[6] + a1 * F[27] + a2 * F[48] + a3 * F[69];
    let vx0 = e0 * F[0] + e1 * F[21] + e2 * F[42] + e3 * F[63];
    let vx1 = e0 * F[1] + e1 * F[22] + e2 * F[43] + e3 * F[64];
    let vx2 = e0 * F[2] + e1 * F[23] + e2 * F[44] + e3 * F[65];
    const vx3 = e0 * F[3] + e1 * F[24] + e2 * F[45] + e3 * F[66];
    let py0 = a0 * F[7] + a1 * F[28] + a2 * F[49] + a3 * F[70];
    let py1 = a0 * F[8] + a1 * F[29] + a2 * F[50] + a3 * F[71];
    let py2 = a0 * F[9] + a1 * F[30] + a2 * F[51] + a3 * F[72];
    const py3 = a0 * F[10] + a1 * F[31] + a2 * F[52] + a3 * F[73];
    let uy0 = a0 * F[11] + a1 * F[32] + a2 * F[53] + a3 * F[74];
    let uy1 = a0 * F[12] + a1 * F[33] + a2 * F[54] + a3 * F[75];
    const uy2 = a0 * F[13] + a1 * F[34] + a2 * F[55] + a3 * F[76];
    let vy0 = e0 * F[7] + e1 * F[28] + e2 * F[49] + e3 * F[70];
    let vy1 = e0 * F[8] + e1 * F[29] + e2 * F[50] + e3 * F[71];
    let vy2 = e0 * F[9] + e1 * F[30] + e2 * F[51] + e3 * F[72];
    const vy3 = e0 * F[10] + e1 * F[31] + e2 * F[52] + e3 * F[73];
    let pz0 = a0 * F[14] + a1 * F[35] + a2 * F[56] + a3 * F[77];
    let pz1 = a0 * F[15] + a1 * F[36] + a2 * F[57] + a3 * F[78];
    let pz2 = a0 * F[16] + a1 * F[37] + a2 * F[58] + a3 * F[79];
    const pz3 = a0 * F[17] + a1 * F[38] + a2 * F[59] + a3 * F[80];
    let uz0 = a0 * F[18] + a1 * F[39] + a2 * F[60] + a3 * F[81];
    let uz1 = a0 * F[19] + a1 * F[40] + a2 * F[61] + a3 * F[82];
    const uz2 = a0 * F[20] + a1 * F[41] + a2 * F[62] + a3 * F[83];
    let vz0 = e0 * F[14] + e1 * F[35] + e2 * F[56] + e3 * F[77];
    let vz1 = e0 * F[15] + e1 * F[36] + e2 * F[57] + e3 * F[78];
    let vz2 = e0 * F[16] + e1 * F[37] + e2 * F[58] + e3 * F[79];
    const vz3 = e0 * F[17] + e1 * F[38] + e2 * F[59] + e3 * F[80];
    for (let i = 0; i <= n; i++) {
      const r = homeAt[home + i];
      if (r >= 0) {
        let x = px0;
        let y = py0;
        let z = pz0;
        let ux = ux0;
        let uy = uy0;
        let uz = uz0;
        let vx = vx0;
        let vy = vy0;
        let vz = vz0;
        if (twist !== null) {
          const o = 12 * (j * n1 + i);
          for (let k = 0; k < 4; k++) {
            const g = twist[o + k];
            const gu = twist[o + 4 + k];
            const gv = twist[o + 8 + k];
            const dx = D[k];
            const dy = D[4 + k];
            const dz = D[8 + k];
            x += g * dx;
            y += g * dy;
            z += g * dz;
            ux += gu * dx;
            uy += gu * dy;
            uz += gu * dz;
            vx += gv * dx;
            vy += gv * dy;
            vz += gv * dz;
          }
        }
        const out = 3 * r;
        positions[out] = x;
        positions[out + 1] = y;
        positions[out + 2] = z;
        const nx = uy * vz - uz * vy;
        const ny = uz * vx - ux * vz;
        const nz = ux * vy - uy * vx;
        const length2 = nx * nx + ny * ny + nz * nz;
        const sum = ux * ux + uy * uy + uz * uz + vx * vx + vy * vy + vz * vz;
        // The clear pass of `unitCross` without square roots (a2 + b2 <= (|a| + |b|)^2 <=
        // 2 (a2 + b2)); anything doubtful is settled by the caller.
        if (length2 > 4e-16 * sum * sum && sum > floor2) {
          const inv = 1 / Math.sqrt(length2);
          normals[out] = nx * inv;
          normals[out + 1] = ny * inv;
          normals[out + 2] = nz * inv;
        } else {
          bad[nBad++] = r;
        }
      }
      px0 += px1;
      px1 += px2;
      px2 += px3;
      ux0 += ux1;
      ux1 += ux2;
      vx0 += vx1;
      vx1 += vx2;
      vx2 += vx3;
      py0 += py1;
      py1 += py2;
      py2 += py3;
      uy0 += uy1;
      uy1 += uy2;
      vy0 += vy1;
      vy1 += vy2;
      vy2 += vy3;
      pz0 += pz1;
      pz1 += pz2;
      pz2 += pz3;
      uz0 += uz1;
      uz1 += uz2;
      vz0 += vz1;
      vz1 += vz2;
      vz2 += vz3;
    }
  }
  return nBad;
}
