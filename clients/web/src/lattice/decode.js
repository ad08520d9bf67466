// The .lat decoder, written from docs/format.md (version 1). Pure and DOM-free: bytes in, a
// validated mesh description out, or a CodecError(offset, field, reason) at the first problem.
// It must reproduce lattice_core.codec.decode exactly (tests/golden/v1 and fresh encodings).

import { LatticeMeshError } from "./topology.js";
import { createLatticeMesh } from "./mesh.js";
import { headerFloor, remainingFloor, shortfall } from "./budget.js";

/** A malformed, truncated, corrupted or oversized .lat stream. */
export class CodecError extends Error {
  /**
   * @param {number} offset byte offset where the problem was found
   * @param {string} field the field being read, named as in docs/format.md
   * @param {string} reason what is wrong, with the offending value
   */
  constructor(offset, field, reason) {
    super(`offset ${offset}: field '${field}': ${reason}`);
    this.name = "CodecError";
    this.offset = offset;
    this.field = field;
    this.reason = reason;
  }
}

const MAX_VERTICES = 2_000_000;
const MAX_FACES = 4_000_000;
const MAX_FACE_SIZE = 255;
const MAX_CORNERS = 12_000_000;
const MAX_GRID = 2 ** 24 - 1;
const LOSSLESS = 1;
const VERTEX_WEIGHTS = 2;
const EDGE_WEIGHTS = 4;
const METADATA = 8;
const ORDER = 16;
const GRID_F64 = 32;
const FLT_MAX = 3.4028234663852886e38;
const UTF8 = new TextDecoder("utf-8", { fatal: true });

/**
 * Refuse counts that `available` more payload bytes cannot hold (budget.js says why).
 * @param {[number, number]} floor
 * @param {number} available
 * @param {number} offset
 * @param {string} field
 * @param {string} what
 */
function checkRoom(floor, available, offset, field, what) {
  const least = shortfall(floor, available);
  if (least) throw new CodecError(offset, field, `${available} bytes cannot hold ${what} (that needs ${least} or more)`);
}

/** Bounds-checked cursor over the header. */
class Reader {
  /** @param {Uint8Array} data */
  constructor(data) {
    this.data = data;
    this.view = new DataView(data.buffer, data.byteOffset, data.byteLength);
    this.pos = 0;
  }

  /**
   * @param {number} n
   * @param {string} field
   */
  take(n, field) {
    if (n > this.data.length - this.pos) {
      throw new CodecError(this.pos, field, `needs ${n} bytes, only ${Math.max(this.data.length - this.pos, 0)} left`);
    }
    this.pos += n;
    return this.pos - n;
  }

  /** @param {string} field */
  u8(field) {
    return this.data[this.take(1, field)];
  }

  /**
   * Unsigned LEB128 (as BigInt when `big`, for 64-bit metadata integers).
   * @param {string} field
   * @param {number | bigint} limit
   * @param {number} [minimum]
   * @param {boolean} [big]
   */
  varint(field, limit, minimum = 0, big = false) {
    const start = this.pos;
    let value = 0n;
    let shift = 0n;
    let byte;
    for (;;) {
      byte = this.u8(field);
      value |= BigInt(byte & 0x7f) << shift;
      shift += 7n;
      if (!(byte & 0x80)) break;
      if (shift >= 70n) throw new CodecError(start, field, "varint longer than 10 bytes");
    }
    if (shift > 7n && byte === 0) throw new CodecError(start, field, "varint has a redundant trailing zero byte");
    if (value > BigInt(limit)) throw new CodecError(start, field, `${value} exceeds limit ${limit}`);
    if (value < BigInt(minimum)) throw new CodecError(start, field, `${value} is below minimum ${minimum}`);
    return big ? value : Number(value);
  }

  /**
   * @param {number} count
   * @param {boolean} wide
   * @param {string} field
   */
  floats(count, wide, field) {
    const at = this.take(count * (wide ? 8 : 4), field);
    return Array.from({ length: count }, (_, k) =>
      wide ? this.view.getFloat64(at + 8 * k, true) : this.view.getFloat32(at + 4 * k, true));
  }

  /**
   * @param {number} n
   * @param {string} field
   */
  utf8(n, field) {
    const at = this.take(n, field);
    try {
      return UTF8.decode(this.data.subarray(at, at + n));
    } catch {
      throw new CodecError(at, field, "not valid UTF-8");
    }
  }

  /** @returns {Record<string, string | number | bigint>} */
  metadata() {
    const start = this.pos;
    const count = this.u8("metadata_count");
    if (count < 1 || count > 64) throw new CodecError(start, "metadata_count", `${count} outside 1..64`);
    /** @type {Record<string, string | number | bigint>} */
    const out = {};
    /** @type {Uint8Array} */
    let previous = new Uint8Array(0);
    for (let index = 0; index < count; index++) {
      const keyStart = this.pos;
      const n = this.u8(`metadata[${index}].key_length`);
      if (n < 1 || n > 64) throw new CodecError(keyStart, `metadata[${index}].key_length`, `${n} outside 1..64`);
      const rawStart = this.pos;
      const key = this.utf8(n, `metadata[${index}].key`);
      const raw = this.data.subarray(rawStart, rawStart + n);
      if (compareBytes(raw, previous) <= 0) {
        throw new CodecError(rawStart, `metadata[${index}].key`, `'${key}' is not after the previous key (keys must be sorted and unique)`);
      }
      previous = raw;
      const kindStart = this.pos;
      const kind = this.u8(`metadata[${key}].type`);
      if (kind === 0) {
        const length = this.varint(`metadata[${key}].length`, 1024);
        out[key] = this.utf8(/** @type {number} */ (length), `metadata[${key}].value`);
      } else if (kind === 1) {
        const z = /** @type {bigint} */ (this.varint(`metadata[${key}].value`, 2n ** 64n - 1n, 0, true));
        const value = (z >> 1n) ^ -(z & 1n);
        out[key] = Number.isSafeInteger(Number(value)) ? Number(value) : value;
      } else if (kind === 2) {
        const value = this.floats(1, true, `metadata[${key}].value`)[0];
        if (!Number.isFinite(value)) throw new CodecError(kindStart + 1, `metadata[${key}].value`, `${value} is not finite`);
        out[key] = value;
      } else throw new CodecError(kindStart, `metadata[${key}].type`, `unknown type ${kind}`);
    }
    return out;
  }
}

/**
 * @param {Uint8Array} a
 * @param {Uint8Array} b
 */
function compareBytes(a, b) {
  for (let k = 0; k < Math.min(a.length, b.length); k++) if (a[k] !== b[k]) return a[k] - b[k];
  return a.length - b.length;
}

let crcTable = /** @type {Uint32Array | null} */ (null);

/** @param {Uint8Array} data */
function crc32(data) {
  if (!crcTable) {
    crcTable = new Uint32Array(256);
    for (let n = 0; n < 256; n++) {
      let c = n;
      for (let k = 0; k < 8; k++) c = c & 1 ? 0xedb88320 ^ (c >>> 1) : c >>> 1;
      crcTable[n] = c >>> 0;
    }
  }
  let c = 0xffffffff;
  for (let i = 0; i < data.length; i++) c = crcTable[(c ^ data[i]) & 0xff] ^ (c >>> 8);
  return (c ^ 0xffffffff) >>> 0;
}

/** LZMA-style binary range decoder with 12-bit probabilities (format section 4). */
class RangeDecoder {
  /**
   * @param {Uint8Array} data
   * @param {number} start
   * @param {number} end
   * @param {{section: string}} where
   */
  constructor(data, start, end, where) {
    this.data = data;
    this.pos = start;
    this.end = end;
    this.padding = 0;
    this.where = where;
    this.range = 0xffffffff;
    this.code = 0;
    for (let k = 0; k < 4; k++) this.code = ((this.code << 8) | this.byte()) >>> 0;
  }

  /** Bytes the decoder may still read: the rest of the payload and the padding left. */
  available() {
    return this.end - this.pos + 4 - this.padding;
  }

  byte() {
    if (this.pos < this.end) return this.data[this.pos++];
    if (++this.padding > 4) {
      throw new CodecError(this.end, this.where.section, "range coder ran past the end of the payload (truncated?)");
    }
    return 0;
  }

  normalise() {
    while (this.range < 0x1000000) {
      this.range = (this.range << 8) >>> 0;
      this.code = ((this.code << 8) | this.byte()) >>> 0;
    }
  }

  /**
   * @param {Uint16Array} probs
   * @param {number} index
   */
  bit(probs, index) {
    const p = probs[index];
    const bound = (this.range >>> 12) * p;
    let bit;
    if (this.code < bound) {
      this.range = bound;
      probs[index] = p + ((4096 - p) >> 4);
      bit = 0;
    } else {
      this.code -= bound;
      this.range -= bound;
      probs[index] = p - (p >> 4);
      bit = 1;
    }
    this.normalise();
    return bit;
  }

  /** @param {number} n up to 32 bits, most significant first */
  direct(n) {
    let value = 0;
    for (let k = 0; k < n; k++) {
      this.range = this.range >>> 1;
      if (this.code >= this.range) {
        this.code -= this.range;
        value = value * 2 + 1;
      } else value *= 2;
      this.normalise();
    }
    return value;
  }
}

/** @param {number} n */
const cells = (n) => new Uint16Array(n).fill(2048);

/** UInt(C) of format section 4. */
class UInt {
  /** @param {number} c */
  constructor(c) {
    this.c = c;
    this.unary = cells(c);
    this.top = cells(c + 1);
  }

  /** @param {RangeDecoder} dec */
  decode(dec) {
    let c = 0;
    while (c < this.c && dec.bit(this.unary, c)) c++;
    if (c < 2) return c;
    return 2 ** (c - 1) + dec.bit(this.top, c) * 2 ** (c - 2) + dec.direct(c - 2);
  }
}

/** SInt(C): magnitude, then a sign bit if nonzero. */
class SInt {
  /** @param {number} c */
  constructor(c) {
    this.magnitude = new UInt(c);
    this.sign = cells(1);
  }

  /** @param {RangeDecoder} dec */
  decode(dec) {
    const n = this.magnitude.decode(dec);
    return n && dec.bit(this.sign, 0) ? -n : n;
  }
}

/** @param {number} k */
const sizeClass = (k) => (k === 3 ? 0 : k === 4 ? 1 : 2);

/** @param {number} n */
const bitlen = (n) => (n > 0 ? Math.floor(Math.log2(n)) + 1 : 0);

/**
 * Connectivity (format section 5): faces in canonical order, gates and births.
 * @param {RangeDecoder} dec
 * @param {number} nVertices
 * @param {number} nFaces
 * @param {(reason: string) => CodecError} fail
 */
function traverse(dec, nVertices, nFaces, fail) {
  /** @type {number[][]} */
  const faces = [];
  /** @type {(number[] | null)[]} */
  const gateOf = [];
  /** @type {number[][]} */
  const birth = [];
  const half = new Set();
  const closed = new Set();
  /** @type {Map<number, number[]>} */
  const openIn = new Map();
  /** @type {Map<number, number[]>} */
  const openOut = new Map();
  /** @type {number[]} */
  const stack = [];
  let corners = 0;
  let lastBoundary = 0;
  let lastClass = 0;
  let lastNew = true;
  const boundary = cells(2);
  const size = [cells(8), cells(8), cells(8), cells(8)];
  const sizeEscape = new UInt(8);
  const isNew = cells(12);
  const isP = cells(12);
  const isS = cells(12);
  const ref = new UInt(21);
  const key = (/** @type {number} */ u, /** @type {number} */ v) => u * nVertices + v;
  const remove = (/** @type {Map<number, number[]>} */ map, /** @type {number} */ at, /** @type {number} */ x) => {
    const list = /** @type {number[]} */ (map.get(at));
    list.splice(list.indexOf(x), 1);
  };
  const faceSize = (/** @type {number} */ ctx) => {
    let node = 1;
    for (let k = 0; k < 3; k++) node = 2 * node + dec.bit(size[ctx], node);
    const leaf = node - 8;
    const k = leaf < 7 ? 3 + leaf : 10 + sizeEscape.decode(dec);
    if (k > MAX_FACE_SIZE) throw fail(`face size ${k} exceeds limit ${MAX_FACE_SIZE}`);
    return k;
  };
  const newVertex = (/** @type {number} */ f, /** @type {number} */ i) => {
    if (birth.length >= nVertices) throw fail(`a new vertex would exceed vertex_count=${nVertices}`);
    birth.push([f, i]);
    return birth.length - 1;
  };
  const addFace = (/** @type {number[]} */ face, /** @type {number[] | null} */ gate) => {
    const k = face.length;
    if (new Set(face).size !== k) throw fail(`face ${faces.length} [${face}] repeats a vertex`);
    for (let c = 0; c < k; c++) {
      const u = face[c];
      const v = face[(c + 1) % k];
      if (half.has(key(u, v))) throw fail(`face ${faces.length} reuses directed edge ${u} -> ${v}`);
      if (closed.has(key(v, u))) throw fail(`face ${faces.length} is glued to boundary edge ${v} -> ${u}`);
    }
    corners += k;
    if (corners > MAX_CORNERS) throw fail(`more than ${MAX_CORNERS} face corners`);
    const f = faces.length;
    for (let c = 0; c < k; c++) {
      const u = face[c];
      const v = face[(c + 1) % k];
      half.add(key(u, v));
      if (half.has(key(v, u))) {
        remove(openOut, v, u);
        remove(openIn, u, v);
      } else {
        if (!openOut.has(u)) openOut.set(u, []);
        if (!openIn.has(v)) openIn.set(v, []);
        /** @type {number[]} */ (openOut.get(u)).push(v);
        /** @type {number[]} */ (openIn.get(v)).push(u);
      }
    }
    faces.push(face);
    gateOf.push(gate);
    for (let c = k - 1; c >= 0; c--) stack.push(f, c);
  };
  while (faces.length < nFaces) {
    if (!stack.length) {
      const k = faceSize(3);
      const f = faces.length;
      addFace(Array.from({ length: k }, (_, c) => newVertex(f, c)), null);
      lastClass = sizeClass(k);
      continue;
    }
    const j = /** @type {number} */ (stack.pop());
    const g = /** @type {number} */ (stack.pop());
    const gate = faces[g];
    const u = gate[j];
    const v = gate[(j + 1) % gate.length];
    if (half.has(key(v, u)) || closed.has(key(u, v))) continue;
    if (dec.bit(boundary, lastBoundary)) {
      closed.add(key(u, v));
      remove(openOut, u, v);
      remove(openIn, v, u);
      lastBoundary = 1;
      continue;
    }
    lastBoundary = 0;
    const k = faceSize(lastClass);
    lastClass = sizeClass(k);
    const f = faces.length;
    const face = [v, u];
    for (let i = 2; i < k; i++) {
      const into = openIn.get(face[i - 1]);
      const outOf = openOut.get(v);
      const P = into?.length ? into[into.length - 1] : -1;
      const S = outOf?.length ? outOf[outOf.length - 1] : -1;
      const ctx = (sizeClass(k) * 2 + (i === k - 1 ? 1 : 0)) * 2 + (lastNew ? 1 : 0);
      let vertex;
      if (!dec.bit(isNew, ctx)) {
        vertex = newVertex(f, i);
        lastNew = true;
      } else {
        lastNew = false;
        if (!dec.bit(isP, ctx)) vertex = P;
        else if (!dec.bit(isS, ctx)) vertex = S;
        else {
          const delta = ref.decode(dec);
          if (delta >= birth.length) throw fail(`vertex reference ${birth.length - 1 - delta} is negative`);
          vertex = birth.length - 1 - delta;
        }
        if (vertex < 0) throw fail(`face ${f} corner ${i}: symbol has no candidate`);
      }
      face.push(vertex);
    }
    addFace(face, [g, j]);
  }
  if (birth.length !== nVertices) throw fail(`connectivity uses ${birth.length} vertices, header says ${nVertices}`);
  return { faces, gateOf, birth };
}

/**
 * Prediction plan (format section 6): parallelogram terms per vertex, else a birth rule.
 * @param {{faces: number[][], gateOf: (number[] | null)[], birth: number[][]}} trav
 * @returns {{terms: number[][][], fallback: (string | number)[][]}}
 */
function predictionPlan(trav) {
  const { faces, gateOf, birth } = trav;
  const n = birth.length;
  /** @type {Map<number, [number, number]>} directed edge -> (face, corner of its source) */
  const edgeAt = new Map();
  faces.forEach((face, f) => face.forEach((u, c) => edgeAt.set(u * n + face[(c + 1) % face.length], [f, c])));
  /** @type {number[][][]} */
  const terms = Array.from({ length: n }, () => []);
  faces.forEach((face) => {
    const k = face.length;
    face.forEach((v, c) => {
      const x = face[(c + 1) % k];
      const y = face[(c - 1 + k) % k];
      if (k === 4) {
        const w = face[(c + 2) % 4];
        if (x < v && y < v && w < v) terms[v].push([x, y, w, w]);
      } else if (k === 3) {
        const twin = edgeAt.get(y * n + x);
        if (!twin) return;
        const g = faces[twin[0]];
        const m = twin[1];
        if (g.length > 4) return;
        const a = g[(m + 2) % g.length];
        const b = g[(m - 1 + g.length) % g.length];
        if (x < v && y < v && a < v && b < v) terms[v].push([x, y, a, b]);
      }
    });
  });
  const fallback = birth.map(([d, i], v) => {
    const face = faces[d];
    const k = face.length;
    if (i === 0) return v === 0 ? ["center"] : ["copy", v - 1];
    if (i === 1) return ["copy", face[0]];
    const prev = face[i - 1];
    const next = face[(i + 1) % k];
    const gate = gateOf[d];
    if (gate === null) {
      if (next < v) return k === 3 ? ["mid", prev, next] : ["para", prev, next, face[i - 2]];
      return ["copy", prev];
    }
    const g = faces[gate[0]];
    const a = g[(gate[1] + 2) % g.length];
    const b = g[(gate[1] - 1 + g.length) % g.length];
    if (next < v) return k === 3 ? ["tri", face[0], face[1], a, b] : ["para", prev, next, face[i - 2]];
    if (i === 2) return ["extrap", face[1], b];
    return ["copy", prev];
  });
  return { terms, fallback };
}

/**
 * Decode positions (canonical order) into q (3V): grid indices or float32 values.
 * @param {RangeDecoder} dec
 * @param {ReturnType<typeof predictionPlan>} plan
 * @param {number[] | null} counts grid sizes per axis, null when lossless
 * @param {(reason: string) => CodecError} fail
 */
function decodePositions(dec, plan, counts, fail) {
  const n = plan.terms.length;
  const q = new Float64Array(3 * n);
  const lossless = counts === null;
  const model = new SInt(lossless ? 32 : Math.max(1, bitlen(Math.max(.../** @type {number[]} */ (counts)))));
  const f32 = new Float32Array(1);
  const u32 = new Uint32Array(f32.buffer);
  for (let v = 0; v < n; v++) {
    const mine = plan.terms[v];
    const [kind, a, b, c, d] = /** @type {[string, number, number, number, number]} */ (plan.fallback[v]);
    for (let axis = 0; axis < 3; axis++) {
      const at = (/** @type {number} */ w) => q[3 * w + axis];
      let p;
      if (lossless) {
        if (mine.length) {
          let total = 0.0;
          for (const [x, y, oa, ob] of mine) total += (at(x) + at(y)) - (at(oa) + at(ob)) * 0.5;
          p = total / mine.length;
        } else if (kind === "center") p = 0.0;
        else if (kind === "copy") p = at(a);
        else if (kind === "para") p = (at(a) + at(b)) - at(c);
        else if (kind === "tri") p = (at(a) + at(b)) - (at(c) + at(d)) * 0.5;
        else if (kind === "mid") p = (at(a) + at(b)) * 0.5;
        else p = (at(a) + at(a)) - at(b);
        f32[0] = Math.min(Math.max(p, -FLT_MAX), FLT_MAX);
        const bits = u32[0];
        const t = (bits >= 2 ** 31 ? 0xffffffff - bits : bits + 2 ** 31) + model.decode(dec);
        if (!(t >= 0 && t <= 0xffffffff)) throw fail(`vertex ${v} axis ${axis}: float32 image ${t} out of range`);
        u32[0] = t < 2 ** 31 ? 0xffffffff - t : t - 2 ** 31;
        if (!Number.isFinite(f32[0])) throw fail(`vertex ${v} axis ${axis}: decoded value ${f32[0]} is not finite`);
        q[3 * v + axis] = f32[0];
      } else {
        const top = /** @type {number[]} */ (counts)[axis];
        if (mine.length) {
          let total = 0;
          for (const [x, y, oa, ob] of mine) total += at(x) + at(y) - Math.floor((at(oa) + at(ob)) / 2);
          p = Math.floor((total + (mine.length >> 1)) / mine.length);
        } else if (kind === "center") p = Math.floor(top / 2);
        else if (kind === "copy") p = at(a);
        else if (kind === "para") p = at(a) + at(b) - at(c);
        else if (kind === "tri") p = at(a) + at(b) - Math.floor((at(c) + at(d)) / 2);
        else if (kind === "mid") p = Math.floor((at(a) + at(b)) / 2);
        else p = at(a) + at(a) - at(b);
        const value = Math.min(Math.max(p, 0), top) + model.decode(dec);
        if (!(value >= 0 && value <= top)) throw fail(`vertex ${v} axis ${axis}: grid index ${value} outside 0..${top}`);
        q[3 * v + axis] = value;
      }
    }
  }
  return q;
}

/**
 * Weights section (format section 7).
 * @param {RangeDecoder} dec
 * @param {number} count
 * @param {boolean} lossless
 */
function decodeWeights(dec, count, lossless) {
  const flag = cells(2);
  const zero = cells(1);
  const out = new Float64Array(count);
  const f32 = new Float32Array(1);
  const u32 = new Uint32Array(f32.buffer);
  let last = 0;
  for (let k = 0; k < count; k++) {
    last = dec.bit(flag, last);
    if (!last) out[k] = 1.0;
    else if (!dec.bit(zero, 0)) out[k] = 0.0;
    else if (lossless) {
      u32[0] = dec.direct(32);
      out[k] = f32[0];
    } else out[k] = dec.direct(12) / 4096;
  }
  return out;
}

/**
 * Sorted undirected edges (a < b) of faces over n vertices, as keys a * n + b.
 * @param {number[][]} faces
 * @param {number} n
 */
function sortedEdgeKeys(faces, n) {
  const keys = new Set();
  for (const face of faces) {
    face.forEach((u, c) => {
      const v = face[(c + 1) % face.length];
      keys.add(Math.min(u, v) * n + Math.max(u, v));
    });
  }
  return Float64Array.from(keys).sort();
}

/**
 * @typedef {object} DecodedLattice
 * @property {Float64Array} vertices (3V)
 * @property {Int32Array} offsets (F+1)
 * @property {Int32Array} indices (H)
 * @property {Float64Array} vertexWeights (V)
 * @property {Float64Array} edgeWeights (E), in sorted-edge order
 * @property {import("./topology.js").Topology} topology
 * @property {string} units
 * @property {Record<string, string | number | bigint>} metadata
 * @property {boolean} lossless
 * @property {number | null} gridStep
 * @property {number | null} positionBits
 */

/**
 * Decode a .lat stream. Accepts untrusted input: anything malformed, truncated, corrupted or
 * over a limit throws CodecError before large allocations, and the mesh is validated as
 * LatticeMesh validates it (its errors become CodecError(payload start, "mesh", ...)).
 * @param {Uint8Array} data
 * @param {{maxVertices?: number, maxFaces?: number}} [limits]
 * @returns {DecodedLattice}
 */
export function decodeLattice(data, { maxVertices = MAX_VERTICES, maxFaces = MAX_FACES } = {}) {
  const r = new Reader(data);
  const magicAt = r.take(4, "magic");
  if (String.fromCharCode(...data.subarray(magicAt, magicAt + 4)) !== "LATM") {
    throw new CodecError(0, "magic", "not 'LATM' (not a .lat stream)");
  }
  const version = r.u8("version");
  if (version !== 1) throw new CodecError(4, "version", `unsupported version ${version}; this decoder reads 1`);
  const flags = r.u8("flags");
  if (flags & 0xc0) throw new CodecError(5, "flags", `reserved bits set in 0x${flags.toString(16).padStart(2, "0")}`);
  const lossless = Boolean(flags & LOSSLESS);
  const wide = Boolean(flags & GRID_F64);
  if (lossless && wide) throw new CodecError(5, "flags", "lossless streams have no grid (GRID_F64 set)");
  const nVertices = /** @type {number} */ (r.varint("vertex_count", maxVertices, 1));
  const nFaces = /** @type {number} */ (r.varint("face_count", maxFaces, 1));
  const unitsAt = r.pos;
  const nUnits = r.u8("units_length");
  if (nUnits > 16) throw new CodecError(unitsAt, "units_length", `${nUnits} exceeds limit 16`);
  const units = r.utf8(nUnits, "units");
  /** @type {{origin: number[], step: number, counts: number[]} | null} */
  let grid = null;
  if (!lossless) {
    const gridAt = r.pos;
    const [ox, oy, oz, step] = r.floats(4, wide, "grid");
    if (![ox, oy, oz, step].every(Number.isFinite) || !(step > 0)) {
      throw new CodecError(gridAt, "grid", `origin [${ox}, ${oy}, ${oz}] / step ${step} not finite and > 0`);
    }
    const counts = [0, 1, 2].map(() => /** @type {number} */ (r.varint("grid_size", MAX_GRID)));
    const origin = [ox, oy, oz];
    if (!origin.every((o, a) => Number.isFinite(o + counts[a] * step))) {
      throw new CodecError(gridAt, "grid", "the grid's far corner overflows");
    }
    grid = { origin, step, counts };
  }
  const metadata = flags & METADATA ? r.metadata() : {};
  const payloadLength = /** @type {number} */ (r.varint("payload_length", data.length));
  const start = r.pos;
  const end = start + payloadLength;
  if (data.length < end + 4) {
    throw new CodecError(data.length, "payload", `stream has ${data.length} bytes, header says ${end + 4} (truncated)`);
  }
  if (data.length > end + 4) throw new CodecError(end + 4, "checksum", `${data.length - end - 4} unexpected bytes after it`);
  const stored = r.view.getUint32(end, true);
  const computed = crc32(data.subarray(0, end));
  if (stored !== computed) {
    const hex = (/** @type {number} */ x) => `0x${x.toString(16).padStart(8, "0")}`;
    throw new CodecError(end, "checksum", `crc32 is ${hex(computed)}, stream says ${hex(stored)} (corrupted)`);
  }
  const sections = {
    vertexWeights: Boolean(flags & VERTEX_WEIGHTS),
    edgeWeights: Boolean(flags & EDGE_WEIGHTS),
    order: Boolean(flags & ORDER),
  };
  checkRoom(headerFloor(nVertices, nFaces, sections), payloadLength, start, "payload_length", `${nVertices} vertices and ${nFaces} faces`);

  const where = { section: "connectivity" };
  const dec = new RangeDecoder(data, start, end, where);
  const fail = (/** @type {string} */ reason) => new CodecError(dec.pos, where.section, reason);
  const trav = traverse(dec, nVertices, nFaces, fail);
  const canonEdges = sortedEdgeKeys(trav.faces, nVertices);
  const names = ["positions", ...[["vertex_weights", sections.vertexWeights], ["edge_weights", sections.edgeWeights], ["order", sections.order]].filter(([, on]) => on).map(([name]) => name)];
  checkRoom(
    remainingFloor(nVertices, trav.faces, canonEdges.length, sections),
    dec.available(),
    dec.pos,
    "positions",
    `${names.join(" + ")} of ${nVertices} vertices and ${nFaces} faces`,
  );
  const plan = predictionPlan(trav);
  where.section = "positions";
  const q = decodePositions(dec, plan, grid ? grid.counts : null, fail);
  let positions = q;
  if (grid) {
    positions = new Float64Array(q.length);
    for (let k = 0; k < q.length; k++) positions[k] = grid.origin[k % 3] + q[k] * grid.step;
  }
  let vertexWeights = new Float64Array(nVertices).fill(1);
  if (flags & VERTEX_WEIGHTS) {
    where.section = "vertex_weights";
    vertexWeights = decodeWeights(dec, nVertices, lossless);
  }
  /** @type {Float64Array | null} */
  let canonEdgeWeights = null;
  if (flags & EDGE_WEIGHTS) {
    where.section = "edge_weights";
    canonEdgeWeights = decodeWeights(dec, canonEdges.length, lossless);
  }
  let faces = trav.faces;
  /** @type {number[] | null} */
  let vertexOrder = null;
  if (flags & ORDER) {
    where.section = "order";
    /** @type {number[][]} */
    const perms = [];
    for (const [name, count] of /** @type {[string, number][]} */ ([["vertex", nVertices], ["face", faces.length]])) {
      const width = Math.max(1, bitlen(count - 1));
      const perm = Array.from({ length: count }, () => dec.direct(width));
      const seen = new Uint8Array(count);
      for (const x of perm) {
        if (x >= count || seen[x]) throw fail(`${name} order is not a permutation of 0..${count - 1}`);
        seen[x] = 1;
      }
      perms.push(perm);
    }
    const rotation = faces.map((face, d) => {
      const rot = dec.direct(bitlen(face.length - 1));
      if (rot >= face.length) throw fail(`face ${d}: rotation ${rot} >= face size ${face.length}`);
      return rot;
    });
    vertexOrder = perms[0];
    const vo = vertexOrder;
    const moved = new Float64Array(positions.length);
    const movedWeights = new Float64Array(nVertices);
    for (let c = 0; c < nVertices; c++) {
      moved.set(positions.subarray(3 * c, 3 * c + 3), 3 * vo[c]);
      movedWeights[vo[c]] = vertexWeights[c];
    }
    positions = moved;
    vertexWeights = movedWeights;
    /** @type {number[][]} */
    const reordered = new Array(faces.length);
    faces.forEach((face, d) => {
      const out = new Array(face.length);
      face.forEach((v, j) => (out[(j + rotation[d]) % face.length] = vo[v]));
      reordered[perms[1][d]] = out;
    });
    faces = reordered;
  }
  where.section = "payload";
  if (dec.pos !== dec.end) throw new CodecError(dec.pos, "payload", `${dec.end - dec.pos} payload bytes left after the last symbol`);

  const offsets = new Int32Array(faces.length + 1);
  faces.forEach((face, f) => (offsets[f + 1] = offsets[f] + face.length));
  const indices = Int32Array.from(faces.flat());
  let mesh;
  try {
    mesh = createLatticeMesh({ vertices: positions, offsets, indices, vertexWeights });
  } catch (err) {
    if (err instanceof LatticeMeshError) throw new CodecError(start, "mesh", `decoded mesh is invalid: ${err.message}`);
    throw err;
  }
  const edgeWeights = new Float64Array(mesh.topology.nEdges).fill(1);
  if (canonEdgeWeights) {
    // Canonical edge e = (a, b) is the final mesh's edge (order[a], order[b]).
    const top = mesh.topology;
    /** @type {Map<number, number>} */
    const index = new Map();
    for (let e = 0; e < top.nEdges; e++) index.set(top.edges[2 * e] * nVertices + top.edges[2 * e + 1], e);
    canonEdges.forEach((k, e) => {
      let a = Math.floor(k / nVertices);
      let b = k - a * nVertices;
      if (vertexOrder) [a, b] = [vertexOrder[a], vertexOrder[b]];
      edgeWeights[/** @type {number} */ (index.get(Math.min(a, b) * nVertices + Math.max(a, b)))] = /** @type {Float64Array} */ (canonEdgeWeights)[e];
    });
    for (let e = 0; e < edgeWeights.length; e++) {
      if (!(edgeWeights[e] >= 0 && edgeWeights[e] <= 1)) {
        throw new CodecError(start, "mesh", `decoded mesh is invalid: edge_weights[${e}]=${edgeWeights[e]} is outside [0, 1]`);
      }
    }
  }
  return {
    vertices: mesh.vertices,
    offsets,
    indices,
    vertexWeights: mesh.vertexWeights,
    edgeWeights,
    topology: mesh.topology,
    units,
    metadata,
    lossless,
    gridStep: grid ? grid.step : null,
    positionBits: grid ? Math.max(1, bitlen(Math.max(...grid.counts))) : null,
  };
}
