"""Adaptive binary range coder (LZMA-style) and the integer binarisations built on it.

The coder is the one LZMA uses (Pavlov), with 12-bit probabilities: every decision is a bit coded
with an adaptive probability ``p`` (chance of a 0, out of 4096) that moves towards the coded bit
by ``1/2**MOVE_BITS`` of the distance. It reaches the entropy of skewed symbol streams of a few
hundred symbols, where zlib and lzma pay tens of bytes of header and table overhead. Exact
arithmetic is specified in docs/format.md ("Range coder") so that other decoders match bit for
bit; the decoder here is deliberately written as plain integer steps that port one to one.

Decoding is sequential by nature; the loops below are per coded bit and are the codec's cost,
not a per-frame path.
"""

from __future__ import annotations

from collections.abc import Callable

PROB_BITS = 12
PROB_ONE = 1 << PROB_BITS
PROB_INIT = PROB_ONE // 2
MOVE_BITS = 4
TOP = 1 << 24
MASK32 = 0xFFFFFFFF
#: Zero bytes the decoder may read past the end of the payload: the encoder drops up to this
#: many trailing zero bytes of its final flush.
MAX_PADDING = 4
#: Largest class (bit length) an unsigned integer coded by :func:`encode_uint` may have.
MAX_CLASS = 40


class RangeEncoder:
    """Encoder half; ``finish()`` returns the payload bytes."""

    def __init__(self) -> None:
        self.low = 0
        self.range = MASK32
        self.cache = 0
        self.cache_size = 1
        self.out = bytearray()

    def _shift_low(self) -> None:
        if self.low < 0xFF000000 or self.low >= 1 << 32:
            carry = self.low >> 32
            temp = self.cache
            while True:
                self.out.append((temp + carry) & 0xFF)
                temp = 0xFF
                self.cache_size -= 1
                if self.cache_size == 0:
                    break
            self.cache = (self.low >> 24) & 0xFF
        self.cache_size += 1
        self.low = (self.low & 0x00FFFFFF) << 8

    def bit(self, probs: list[int], index: int, bit: int) -> None:
        """Code ``bit`` with the adaptive probability ``probs[index]`` (updated in place)."""
        p = probs[index]
        bound = (self.range >> PROB_BITS) * p
        if bit:
            self.low += bound
            self.range -= bound
            probs[index] = p - (p >> MOVE_BITS)
        else:
            self.range = bound
            probs[index] = p + ((PROB_ONE - p) >> MOVE_BITS)
        while self.range < TOP:
            self.range <<= 8
            self._shift_low()

    def direct(self, value: int, n_bits: int) -> None:
        """Code the low ``n_bits`` of ``value`` (most significant first) at probability 1/2."""
        for k in range(n_bits - 1, -1, -1):
            self.range >>= 1
            if (value >> k) & 1:
                self.low += self.range
            while self.range < TOP:
                self.range <<= 8
                self._shift_low()

    def finish(self) -> bytes:
        """Flush and return the payload: LZMA's flush, minus bytes the decoder can infer.

        The first output byte of an LZMA range coder is always 0 and is not stored. The flushed
        value is chosen with as many trailing zero bits as the final interval allows, and up to
        :data:`MAX_PADDING` trailing zero bytes are dropped (the decoder reads them as 0).
        """
        for k in range(32, -1, -1):
            mask = (1 << k) - 1
            value = (self.low + mask) & ~mask
            if value < self.low + self.range:
                self.low = value
                break
        for _ in range(5):
            self._shift_low()
        out = bytes(self.out[1:])
        trimmed = 0
        while trimmed < MAX_PADDING and out and out[-1] == 0:
            out = out[:-1]
            trimmed += 1
        return out


class RangeDecoder:
    """Decoder half, reading ``data[start:end]``.

    ``fail(offset, reason)`` must raise; it is called when the coder needs more than
    :data:`MAX_PADDING` bytes past ``end``. After the last symbol, :meth:`check_end` verifies
    that every payload byte was consumed.
    """

    def __init__(
        self, data: bytes, start: int, end: int, fail: Callable[[int, str], Exception]
    ) -> None:
        self.data = data
        self.pos = start
        self.end = end
        self.padding = 0
        self.fail = fail
        self.range = MASK32
        self.code = 0
        for _ in range(4):
            self.code = (self.code << 8) | self._byte()

    def _byte(self) -> int:
        if self.pos < self.end:
            value = self.data[self.pos]
            self.pos += 1
            return value
        self.padding += 1
        if self.padding > MAX_PADDING:
            raise self.fail(self.end, "range coder ran past the end of the payload (truncated?)")
        return 0

    def bit(self, probs: list[int], index: int) -> int:
        p = probs[index]
        bound = (self.range >> PROB_BITS) * p
        if self.code < bound:
            self.range = bound
            probs[index] = p + ((PROB_ONE - p) >> MOVE_BITS)
            bit = 0
        else:
            self.code -= bound
            self.range -= bound
            probs[index] = p - (p >> MOVE_BITS)
            bit = 1
        while self.range < TOP:
            self.range = (self.range << 8) & MASK32
            self.code = ((self.code << 8) | self._byte()) & MASK32
        return bit

    def direct(self, n_bits: int) -> int:
        value = 0
        for _ in range(n_bits):
            self.range >>= 1
            if self.code >= self.range:
                self.code -= self.range
                value = (value << 1) | 1
            else:
                value <<= 1
            while self.range < TOP:
                self.range = (self.range << 8) & MASK32
                self.code = ((self.code << 8) | self._byte()) & MASK32
        return value

    def available(self) -> int:
        """Bytes the decoder may still read: the rest of the payload and the padding left."""
        return self.end - self.pos + MAX_PADDING - self.padding

    def check_end(self) -> None:
        if self.pos != self.end:
            raise self.fail(
                self.pos, f"{self.end - self.pos} payload bytes left after the last symbol"
            )


# -- integer binarisations ----------------------------------------------------------------------


class UIntModel:
    """Adaptive Elias-gamma style coder for unsigned integers up to ``max_class`` bits.

    ``n`` is sent as its class ``c = bit_length(n)`` in unary (bit ``c > t`` for t = 0, 1, ...,
    each with its own probability, stopping early at ``max_class``), then the ``c - 1`` bits below
    the leading one: the highest with a probability per class, the rest direct.
    """

    def __init__(self, max_class: int) -> None:
        if not 1 <= max_class <= MAX_CLASS:
            raise ValueError(f"max_class={max_class} outside 1..{MAX_CLASS}")
        self.max_class = max_class
        self.unary = [PROB_INIT] * max_class
        self.top = [PROB_INIT] * (max_class + 1)

    def encode(self, enc: RangeEncoder, n: int) -> None:
        c = n.bit_length()
        for t in range(self.max_class):
            more = int(c > t)
            enc.bit(self.unary, t, more)
            if not more:
                break
        if c >= 2:
            rest = n - (1 << (c - 1))
            enc.bit(self.top, c, (rest >> (c - 2)) & 1)
            enc.direct(rest, c - 2)

    def decode(self, dec: RangeDecoder) -> int:
        c = 0
        while c < self.max_class and dec.bit(self.unary, c):
            c += 1
        if c == 0:
            return 0
        if c == 1:
            return 1
        high = dec.bit(self.top, c)
        return (1 << (c - 1)) | (high << (c - 2)) | dec.direct(c - 2)


class SIntModel:
    """Signed integers: magnitude through a :class:`UIntModel`, then a sign bit if nonzero."""

    def __init__(self, max_class: int) -> None:
        self.magnitude = UIntModel(max_class)
        self.sign = [PROB_INIT]

    def encode(self, enc: RangeEncoder, n: int) -> None:
        self.magnitude.encode(enc, abs(n))
        if n:
            enc.bit(self.sign, 0, int(n < 0))

    def decode(self, dec: RangeDecoder) -> int:
        n = self.magnitude.decode(dec)
        if n and dec.bit(self.sign, 0):
            return -n
        return n
