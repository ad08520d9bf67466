// Byte-level reading of the .lat header fields (varints, floats, metadata): the decoding half
// of lattice_core/codec/header.py.

import {
  CodecError,
  MAX_METADATA_ENTRIES,
  MAX_METADATA_KEY_BYTES,
  MAX_METADATA_VALUE_BYTES,
} from "./errors.js";

export const META_STR = 0;
export const META_INT = 1;
export const META_FLOAT = 2;
const UTF8 = new TextDecoder("utf-8", { fatal: true });

/**
 * @typedef {string | number | bigint} MetadataValue  64-bit integers beyond 2^53 as BigInt
 */

/**
 * @param {bigint} z
 */
const unzigzag = (z) => (z >> 1n) ^ -(z & 1n);

/** Bounds-checked cursor over the stream; every failure is a CodecError at the cursor. */
export class Reader {
  /** @param {Uint8Array} data */
  constructor(data) {
    this.data = data;
    this.view = new DataView(data.buffer, data.byteOffset, data.byteLength);
    this.pos = 0;
  }

  /**
   * Advance by n bytes; returns where they start.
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
   * @param {boolean} wide float64 (else float32)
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

  /** @returns {Record<string, MetadataValue>} */
  metadata() {
    const start = this.pos;
    const count = this.u8("metadata_count");
    if (count < 1 || count > MAX_METADATA_ENTRIES) {
      throw new CodecError(start, "metadata_count", `${count} outside 1..${MAX_METADATA_ENTRIES}`);
    }
    /** @type {Record<string, MetadataValue>} */
    const out = {};
    /** @type {Uint8Array} */
    let previous = new Uint8Array(0);
    for (let index = 0; index < count; index++) {
      const keyStart = this.pos;
      const n = this.u8(`metadata[${index}].key_length`);
      if (n < 1 || n > MAX_METADATA_KEY_BYTES) {
        throw new CodecError(keyStart, `metadata[${index}].key_length`, `${n} outside 1..${MAX_METADATA_KEY_BYTES}`);
      }
      const rawStart = this.pos;
      const key = this.utf8(n, `metadata[${index}].key`);
      const raw = this.data.subarray(rawStart, rawStart + n);
      if (compareBytes(raw, previous) <= 0) {
        throw new CodecError(rawStart, `metadata[${index}].key`, `'${key}' is not after the previous key (keys must be sorted and unique)`);
      }
      previous = raw;
      const kindStart = this.pos;
      const kind = this.u8(`metadata[${key}].type`);
      if (kind === META_STR) {
        const length = this.varint(`metadata[${key}].length`, MAX_METADATA_VALUE_BYTES);
        out[key] = this.utf8(/** @type {number} */ (length), `metadata[${key}].value`);
      } else if (kind === META_INT) {
        const value = unzigzag(/** @type {bigint} */ (this.varint(`metadata[${key}].value`, 2n ** 64n - 1n, 0, true)));
        out[key] = Number.isSafeInteger(Number(value)) ? Number(value) : value;
      } else if (kind === META_FLOAT) {
        const value = this.floats(1, true, `metadata[${key}].value`)[0];
        if (!Number.isFinite(value)) throw new CodecError(kindStart + 1, `metadata[${key}].value`, `${value} is not finite`);
        out[key] = value;
      } else throw new CodecError(kindStart, `metadata[${key}].type`, `unknown type ${kind}`);
    }
    return out;
  }
}

/**
 * Byte-wise comparison (Python's bytes ordering).
 * @param {Uint8Array} a
 * @param {Uint8Array} b
 */
function compareBytes(a, b) {
  for (let k = 0; k < Math.min(a.length, b.length); k++) if (a[k] !== b[k]) return a[k] - b[k];
  return a.length - b.length;
}
