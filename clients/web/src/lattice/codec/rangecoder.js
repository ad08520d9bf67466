// Adaptive binary range coder (LZMA-style) and the integer binarisations built on it: the
// decoding half of lattice_core/codec/rangecoder.py. Exact arithmetic in docs/format.md
// ("Range coder"); every step is an unsigned 32-bit integer step, as in the core.

export const PROB_BITS = 12;
export const PROB_ONE = 1 << PROB_BITS;
export const PROB_INIT = PROB_ONE >> 1;
export const MOVE_BITS = 4;
export const TOP = 2 ** 24;
// Zero bytes the decoder may read past the end of the payload: the encoder drops up to this
// many trailing zero bytes of its final flush.
export const MAX_PADDING = 4;

/**
 * `count` adaptive probabilities at their initial value.
 * @param {number} count
 */
export const probabilities = (count) => new Uint16Array(count).fill(PROB_INIT);

/** Decoder half, reading data[start:end]. */
export class RangeDecoder {
  /**
   * @param {Uint8Array} data
   * @param {number} start
   * @param {number} end
   * @param {(offset: number, reason: string) => Error} fail  called (and thrown) when the coder
   *   needs more than MAX_PADDING bytes past `end` or bytes are left after the last symbol
   */
  constructor(data, start, end, fail) {
    this.data = data;
    this.pos = start;
    this.end = end;
    this.padding = 0;
    this.fail = fail;
    this.range = 0xffffffff;
    this.code = 0;
    for (let k = 0; k < 4; k++) this.code = ((this.code << 8) | this.byte()) >>> 0;
  }

  byte() {
    if (this.pos < this.end) return this.data[this.pos++];
    if (++this.padding > MAX_PADDING) {
      throw this.fail(this.end, "range coder ran past the end of the payload (truncated?)");
    }
    return 0;
  }

  normalise() {
    while (this.range < TOP) {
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
    const bound = (this.range >>> PROB_BITS) * p;
    let bit;
    if (this.code < bound) {
      this.range = bound;
      probs[index] = p + ((PROB_ONE - p) >> MOVE_BITS);
      bit = 0;
    } else {
      this.code -= bound;
      this.range -= bound;
      probs[index] = p - (p >> MOVE_BITS);
      bit = 1;
    }
    this.normalise();
    return bit;
  }

  /** @param {number} nBits up to 32 bits, most significant first */
  direct(nBits) {
    let value = 0;
    for (let k = 0; k < nBits; k++) {
      this.range = this.range >>> 1;
      if (this.code >= this.range) {
        this.code -= this.range;
        value = value * 2 + 1;
      } else value *= 2;
      this.normalise();
    }
    return value;
  }

  checkEnd() {
    if (this.pos !== this.end) throw this.fail(this.pos, `${this.end - this.pos} payload bytes left after the last symbol`);
  }
}

// -- integer binarisations ----------------------------------------------------------------------

/**
 * Adaptive Elias-gamma style coder for unsigned integers up to `maxClass` bits: the class
 * c = bit length in unary, then the bit below the leading one with a probability per class,
 * the rest direct.
 */
export class UIntModel {
  /** @param {number} maxClass */
  constructor(maxClass) {
    this.maxClass = maxClass;
    this.unary = probabilities(maxClass);
    this.top = probabilities(maxClass + 1);
  }

  /** @param {RangeDecoder} dec */
  decode(dec) {
    let c = 0;
    while (c < this.maxClass && dec.bit(this.unary, c)) c++;
    if (c < 2) return c;
    return 2 ** (c - 1) + dec.bit(this.top, c) * 2 ** (c - 2) + dec.direct(c - 2);
  }
}

/** Signed integers: magnitude through a UIntModel, then a sign bit if nonzero. */
export class SIntModel {
  /** @param {number} maxClass */
  constructor(maxClass) {
    this.magnitude = new UIntModel(maxClass);
    this.sign = probabilities(1);
  }

  /** @param {RangeDecoder} dec */
  decode(dec) {
    const n = this.magnitude.decode(dec);
    return n && dec.bit(this.sign, 0) ? -n : n;
  }
}
