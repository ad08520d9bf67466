// The cold path of a model, from its .lat bytes to what its first frame draws: hash check,
// decode, rounding stencil, the plan of the first tessellation number and the render arrays at
// it. Pure and DOM-free, so that it runs in the worker (worker.js) as well as on the page.

import { decodeLattice } from "../lattice/codec/index.js";
import { createLatticeMesh } from "../lattice/mesh.js";
import { buildStencil } from "../lattice/rounding.js";
import { LatticeSurface } from "../lattice/surface.js";
import { sha256Hex } from "./sha256.js";

/** The tessellation number of the first frame (the level of detail chooses later). */
export const FIRST_N = 4;

/**
 * @typedef {import("../lattice/codec/lat.js").DecodedLattice} DecodedLattice
 * @typedef {import("../lattice/rounding.js").RoundingStencil} RoundingStencil
 * @typedef {import("../lattice/tessellate.js").TessellationPlan} TessellationPlan
 * @typedef {object} FirstTessellation  the model, unedited, at one tessellation number
 * @property {number} n
 * @property {TessellationPlan} plan
 * @property {Float32Array} positions (3 nSplit)
 * @property {Float32Array} normals (3 nSplit)
 * @typedef {object} PreparedModel  structured-cloneable: it crosses from the worker
 * @property {string} sha
 * @property {DecodedLattice} decoded
 * @property {RoundingStencil} stencil  of the model's own weights
 * @property {FirstTessellation} first
 */

/**
 * Check, decode and round a model, and tessellate it at `n`. Accepts untrusted bytes: throws
 * an Error naming the model when they do not hash to `sha`, CodecError when they do not
 * decode, LatticeMeshError when the mesh cannot be rounded.
 * @param {string} sha the model's name: sha256 of its bytes, hex
 * @param {Uint8Array} bytes
 * @param {number} [n]
 * @returns {PreparedModel}
 */
export function prepareModel(sha, bytes, n = FIRST_N) {
  if (sha256Hex(bytes) !== sha) throw new Error(`model ${sha.slice(0, 8)}: the bytes do not match its sha256`);
  const decoded = decodeLattice(bytes);
  const mesh = createLatticeMesh(decoded);
  const stencil = buildStencil(mesh);
  const surface = new LatticeSurface(mesh, stencil);
  const plan = surface.plan(n);
  const positions = new Float32Array(3 * plan.nSplit);
  const normals = new Float32Array(3 * plan.nSplit);
  surface.evaluateInto(n, positions, normals);
  return { sha, decoded, stencil, first: { n, plan, positions, normals } };
}
