"""Positions and weights: quantisation, prediction from decoded neighbours, residual coding.

Vertices are coded in canonical order (their order of first appearance in the connectivity
traversal). Each vertex is predicted from vertices decoded before it, by a rule chosen from where
it was born (:func:`prediction_plan`), and only the residual is coded. Quantised positions are
integers on a per-axis grid over the bounding box; lossless positions are float32 values whose
residual is taken between order-preserving integer images of the float32 bit patterns. The exact
arithmetic is in docs/format.md ("Positions").
"""

from __future__ import annotations

import math
import struct
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from lattice_core.codec.connectivity import Traversal
from lattice_core.codec.errors import CodecError
from lattice_core.codec.rangecoder import PROB_INIT, RangeDecoder, RangeEncoder, SIntModel

# Prediction kinds; operands are vertex ids decoded earlier (docs/format.md, "Prediction").
CENTER, COPY, PARA, TRI, MID, EXTRAP = range(6)
FLT_MAX = float(np.finfo(np.float32).max)
WEIGHT_BITS = 12
WEIGHT_ONE = 1 << WEIGHT_BITS


@dataclass(frozen=True)
class Plan:
    """How each vertex (canonical id v) is predicted from vertices with smaller ids.

    terms: (T, 4) operand rows (x, y, o_a, o_b); term value x + y - mean(o_a, o_b). The terms of
        vertex v are rows term_offsets[v]:term_offsets[v+1]; the prediction is their average.
    fallback: (V, 5) rows (kind, o0..o3) used when a vertex has no term (birth rule).
    """

    term_offsets: np.ndarray
    terms: np.ndarray
    fallback: np.ndarray


def prediction_plan(trav: Traversal) -> Plan:
    """Build the :class:`Plan` from the decoded connectivity (docs/format.md, "Prediction")."""
    return Plan(*_neighbour_terms(trav), _birth_rules(trav))


def _neighbour_terms(trav: Traversal) -> tuple[np.ndarray, np.ndarray]:
    """Parallelogram terms of every vertex over the faces around it (multi-way prediction).

    Quad (v, x, w, y): term x + y - w. Triangle (v, x, y) whose edge x -> y borders a triangle
    or quad g: term x + y - mean(o_a, o_b), o_a following x and o_b preceding y in g. A term
    counts only if all its operands are smaller than v. Ordered by (v, face, corner).
    """
    n_vertices = len(trav.birth)
    sizes = np.fromiter((len(f) for f in trav.faces), dtype=np.int64, count=len(trav.faces))
    offsets = np.zeros(len(sizes) + 1, dtype=np.int64)
    np.cumsum(sizes, out=offsets[1:])
    indices = np.fromiter(
        (v for f in trav.faces for v in f), dtype=np.int64, count=int(offsets[-1])
    )
    face: np.ndarray = np.repeat(np.arange(len(sizes)), sizes)
    corner: np.ndarray = np.arange(len(indices)) - offsets[face]
    k: np.ndarray = sizes[face]

    def at(shift: int) -> np.ndarray:
        return indices[offsets[face] + (corner + shift) % k]

    v, x, y, w = indices, at(1), at(-1), at(2)
    # Twin of the half-edge x -> y: the corner whose half-edge runs y -> x.
    keys = indices * n_vertices + x
    order = np.argsort(keys, kind="stable")
    pos = np.minimum(np.searchsorted(keys[order], y * n_vertices + x), len(keys) - 1)
    twin = np.where(keys[order][pos] == y * n_vertices + x, order[pos], -1)
    g_face: np.ndarray = face[np.maximum(twin, 0)]
    g_size: np.ndarray = sizes[g_face]
    g_corner: np.ndarray = corner[np.maximum(twin, 0)]
    o_a = indices[offsets[g_face] + (g_corner + 2) % g_size]
    o_b = indices[offsets[g_face] + (g_corner - 1) % g_size]
    quad = (k == 4) & (np.maximum(np.maximum(x, y), w) < v)
    tri = (k == 3) & (twin >= 0) & (g_size <= 4)
    tri &= np.maximum(np.maximum(x, y), np.maximum(o_a, o_b)) < v
    o_a = np.where(quad, w, o_a)
    o_b = np.where(quad, w, o_b)
    keep = np.flatnonzero(quad | tri)
    # Corners are already ordered by (face, corner); a stable sort by vertex keeps that order.
    keep = keep[np.argsort(v[keep], kind="stable")]
    terms = np.stack([x[keep], y[keep], o_a[keep], o_b[keep]], axis=1)
    term_offsets = np.zeros(n_vertices + 1, dtype=np.int64)
    np.cumsum(np.bincount(v[keep], minlength=n_vertices), out=term_offsets[1:])
    return term_offsets, terms


def _birth_rules(trav: Traversal) -> np.ndarray:
    faces, plan = trav.faces, np.zeros((len(trav.birth), 5), dtype=np.int64)
    for v, (d, i) in enumerate(trav.birth):
        face = faces[d]
        k = len(face)
        gate = trav.gate_of[d]
        if i == 0:
            row = (CENTER, 0, 0, 0, 0) if v == 0 else (COPY, v - 1, 0, 0, 0)
        elif i == 1:
            row = (COPY, face[0], 0, 0, 0)
        else:
            prev, nxt = face[i - 1], face[(i + 1) % k]
            if gate is None:
                if nxt < v:
                    row = (MID, prev, nxt, 0, 0) if k == 3 else (PARA, prev, nxt, face[i - 2], 0)
                else:
                    row = (COPY, prev, 0, 0, 0)
            else:
                g_face = faces[gate[0]]
                o_a = g_face[(gate[1] + 2) % len(g_face)]
                o_b = g_face[(gate[1] - 1) % len(g_face)]
                if nxt < v:
                    row = (
                        (TRI, face[0], face[1], o_a, o_b)
                        if k == 3
                        else (PARA, prev, nxt, face[i - 2], 0)
                    )
                elif i == 2:
                    row = (EXTRAP, face[1], o_b, 0, 0)
                else:
                    row = (COPY, prev, 0, 0, 0)
        plan[v] = row
    return plan


# -- quantised positions ------------------------------------------------------------------------


#: Largest grid index per axis (24-bit grids).
MAX_GRID = (1 << 24) - 1


@dataclass(frozen=True)
class Grid:
    """Uniform quantisation grid: position = origin + q * step, q in 0..counts per axis.

    origin, step hold float32 values (float64 when ``wide``: coordinates beyond float32).
    """

    origin: np.ndarray
    step: float
    counts: np.ndarray
    wide: bool = False

    @property
    def max_error(self) -> float:
        """Bound on |vertex - decoded vertex|: half the cell diagonal."""
        return 0.5 * math.sqrt(3.0) * self.step

    @property
    def bits(self) -> int:
        """Bit length of the largest index: the residual coder's class bound."""
        return max(1, int(self.counts.max()).bit_length())


def _float32(value: float, direction: float) -> float:
    """``value`` rounded to float32, then moved one float32 step towards ``direction`` if the
    rounding went the other way (so the result is <= or >= value as asked)."""
    with np.errstate(over="ignore"):
        f = np.float32(value)
    if (direction < 0 and float(f) > value) or (direction > 0 and float(f) < value):
        f = np.nextafter(f, np.float32(direction))
    return float(f)


def make_grid(
    lo: np.ndarray, hi: np.ndarray, *, bits: int | None = None, tolerance: float | None = None
) -> Grid:
    """The grid over the box [lo, hi] for ``bits`` (largest axis spans 2**bits - 1 cells) or
    for ``tolerance`` (max vertex displacement; step = 2 tolerance / sqrt(3)).

    Raises ValueError when the tolerance needs more than 2**24 - 1 cells on an axis.
    """
    origin = np.array([_float32(x, -np.inf) for x in lo])
    wide = not np.isfinite(origin).all()
    if wide:
        origin = lo.astype(np.float64)
    extent = hi - origin
    if not np.isfinite(extent).all():
        raise ValueError(f"bounding box {lo.tolist()}..{hi.tolist()} is too large to quantise")
    if bits is not None:
        step = float(extent.max()) / ((1 << bits) - 1)
        step = step if wide else _float32(step, np.inf)
        while math.ceil(float(extent.max()) / step) > (1 << bits) - 1:  # rounding at the edge
            step = (
                float(np.nextafter(step, np.inf)) if wide else _float32(step * (1 + 1e-7), np.inf)
            )
    else:
        assert tolerance is not None, "give bits or tolerance"
        step = 2.0 * tolerance / math.sqrt(3.0)
        step = step if wide else _float32(step, -np.inf)
    if not step > 0 or not math.isfinite(step):
        raise ValueError(f"grid step {step} for box {lo.tolist()}..{hi.tolist()} is unusable")
    cells = np.ceil(extent / step)
    if cells.max() > MAX_GRID:
        raise ValueError(
            f"tolerance={tolerance} needs {cells.max():.3g} grid cells on an axis; "
            f"limit {MAX_GRID} (use lossless=True)"
        )
    return Grid(origin, step, cells.astype(np.int64), wide)


def quantise(vertices: np.ndarray, grid: Grid) -> np.ndarray:
    q = np.rint((vertices - grid.origin) / grid.step)
    return np.clip(q, 0, grid.counts).astype(np.int64)


def dequantise(q: np.ndarray, grid: Grid) -> np.ndarray:
    return grid.origin + q.astype(np.float64) * grid.step


def _sum_terms(plan: Plan, values: np.ndarray, exact_int: bool) -> tuple[np.ndarray, np.ndarray]:
    """Per-vertex sum of term values, added in term order; and the term counts."""
    count = np.diff(plan.term_offsets)
    total = np.zeros((len(count), 3), dtype=values.dtype)
    x, y, o_a, o_b = (values[plan.terms[:, c]] for c in range(4))
    # Same operation order as the sequential decoder (it matters for lossless floats).
    term = x + y - ((o_a + o_b) >> 1) if exact_int else (x + y) - (o_a + o_b) * 0.5
    for rank in range(int(count.max(initial=0))):
        has = np.flatnonzero(count > rank)
        total[has] += term[plan.term_offsets[has] + rank]
    return total, count


def _predict_int(plan: Plan, q: np.ndarray, counts: np.ndarray) -> np.ndarray:
    """Vectorised predictions for all vertices at once (the encoder knows every q)."""
    kind = plan.fallback[:, 0:1]
    o = [q[plan.fallback[:, c]] for c in range(1, 5)]
    centre = np.broadcast_to(counts >> 1, q.shape)
    fallback = np.select(
        [kind == CENTER, kind == COPY, kind == PARA, kind == TRI, kind == MID],
        [
            centre,
            o[0],
            o[0] + o[1] - o[2],
            o[0] + o[1] - ((o[2] + o[3]) >> 1),
            (o[0] + o[1]) >> 1,
        ],
        default=o[0] + o[0] - o[1],
    )
    total, count = _sum_terms(plan, q, exact_int=True)
    n = np.maximum(count, 1)[:, None]
    pred = np.where(count[:, None] > 0, (total + n // 2) // n, fallback)
    return np.clip(pred, 0, counts)


def encode_quantised(enc: RangeEncoder, plan: Plan, q: np.ndarray, grid: Grid) -> None:
    model = SIntModel(grid.bits)
    for value in (q - _predict_int(plan, q, grid.counts)).ravel().tolist():
        model.encode(enc, value)


def _fallback_int(
    kind: int, a: list[int], b: list[int], c: list[int], d: list[int], axis: int, centre: int
) -> int:
    if kind == CENTER:
        return centre
    if kind == COPY:
        return a[axis]
    if kind == PARA:
        return a[axis] + b[axis] - c[axis]
    if kind == TRI:
        return a[axis] + b[axis] - ((c[axis] + d[axis]) >> 1)
    if kind == MID:
        return (a[axis] + b[axis]) >> 1
    return a[axis] + a[axis] - b[axis]


def decode_quantised(
    dec: RangeDecoder, plan: Plan, grid: Grid, fail: Callable[[str], CodecError]
) -> np.ndarray:
    counts = grid.counts.tolist()
    centres = [c >> 1 for c in counts]
    model = SIntModel(grid.bits)
    offsets = plan.term_offsets.tolist()
    terms = plan.terms.tolist()
    q: list[list[int]] = []
    for v, (kind, i0, i1, i2, i3) in enumerate(plan.fallback.tolist()):
        mine = terms[offsets[v] : offsets[v + 1]]
        row = []
        for axis in range(3):
            if mine:
                total = 0
                for x, y, o_a, o_b in mine:
                    total += q[x][axis] + q[y][axis] - ((q[o_a][axis] + q[o_b][axis]) >> 1)
                p = (total + len(mine) // 2) // len(mine)
            elif v == 0:
                p = centres[axis]
            else:
                p = _fallback_int(kind, q[i0], q[i1], q[i2], q[i3], axis, centres[axis])
            p = min(max(p, 0), counts[axis])
            value = p + model.decode(dec)
            if not 0 <= value <= counts[axis]:
                raise fail(f"vertex {v} axis {axis}: grid index {value} outside 0..{counts[axis]}")
            row.append(value)
        q.append(row)
    return np.asarray(q, dtype=np.int64).reshape(-1, 3)


# -- lossless (float32) positions ---------------------------------------------------------------


def _ordered(bits: np.ndarray) -> np.ndarray:
    """Order-preserving map of float32 bit patterns (uint32 as int64) onto 0..2**32-1."""
    return np.where(bits >= 1 << 31, 0xFFFFFFFF - bits, bits + (1 << 31))


def _ordered_scalar(bits: int) -> int:
    return 0xFFFFFFFF - bits if bits >= 1 << 31 else bits + (1 << 31)


def _float32_bits(values: np.ndarray) -> np.ndarray:
    return values.astype(np.float32).view(np.uint32).astype(np.int64)


def _predict_float(plan: Plan, x: np.ndarray) -> np.ndarray:
    kind = plan.fallback[:, 0:1]
    o = [x[plan.fallback[:, c]] for c in range(1, 5)]
    fallback = np.select(
        [kind == CENTER, kind == COPY, kind == PARA, kind == TRI, kind == MID],
        [
            np.zeros_like(x),
            o[0],
            (o[0] + o[1]) - o[2],
            (o[0] + o[1]) - (o[2] + o[3]) * 0.5,
            (o[0] + o[1]) * 0.5,
        ],
        default=(o[0] + o[0]) - o[1],
    )
    total, count = _sum_terms(plan, x, exact_int=False)
    pred = np.where(count[:, None] > 0, total / np.maximum(count, 1)[:, None], fallback)
    return np.clip(pred, -FLT_MAX, FLT_MAX)


def encode_lossless(enc: RangeEncoder, plan: Plan, x32: np.ndarray) -> None:
    """``x32``: (V, 3) float64 holding float32 values, canonical order."""
    with np.errstate(over="ignore", invalid="ignore"):
        pred = _predict_float(plan, x32)
    residual = _ordered(_float32_bits(x32)) - _ordered(_float32_bits(pred))
    model = SIntModel(32)
    for value in residual.ravel().tolist():
        model.encode(enc, value)


def _fallback_float(
    kind: int, a: list[float], b: list[float], c: list[float], d: list[float], axis: int
) -> float:
    if kind == CENTER:
        return 0.0
    if kind == COPY:
        return a[axis]
    if kind == PARA:
        return (a[axis] + b[axis]) - c[axis]
    if kind == TRI:
        return (a[axis] + b[axis]) - (c[axis] + d[axis]) * 0.5
    if kind == MID:
        return (a[axis] + b[axis]) * 0.5
    return (a[axis] + a[axis]) - b[axis]


def decode_lossless(dec: RangeDecoder, plan: Plan, fail: Callable[[str], CodecError]) -> np.ndarray:
    model = SIntModel(32)
    offsets = plan.term_offsets.tolist()
    terms = plan.terms.tolist()
    x: list[list[float]] = []
    for v, (kind, i0, i1, i2, i3) in enumerate(plan.fallback.tolist()):
        mine = terms[offsets[v] : offsets[v + 1]]
        row = []
        for axis in range(3):
            if mine:
                total = 0.0
                for a, b, o_a, o_b in mine:
                    total += (x[a][axis] + x[b][axis]) - (x[o_a][axis] + x[o_b][axis]) * 0.5
                p = total / len(mine)
            elif v == 0:
                p = 0.0
            else:
                p = _fallback_float(kind, x[i0], x[i1], x[i2], x[i3], axis)
            # Clamping keeps the float32 rounding finite.
            p = min(max(p, -FLT_MAX), FLT_MAX)
            p_bits = struct.unpack("<I", struct.pack("<f", p))[0]
            value = _ordered_scalar(p_bits) + model.decode(dec)
            if not 0 <= value <= 0xFFFFFFFF:
                raise fail(f"vertex {v} axis {axis}: float32 image {value} out of range")
            bits = 0xFFFFFFFF - value if value < 1 << 31 else value - (1 << 31)
            decoded = struct.unpack("<f", struct.pack("<I", bits))[0]
            if not math.isfinite(decoded):
                raise fail(f"vertex {v} axis {axis}: decoded position {decoded} is not finite")
            row.append(decoded)
        x.append(row)
    return np.asarray(x, dtype=np.float64).reshape(-1, 3)


# -- weights ------------------------------------------------------------------------------------


def quantise_weights(weights: np.ndarray) -> np.ndarray:
    """Weights in [0, 1] onto the 12-bit grid q / 4096 (q = 4096 is the default 1)."""
    return np.rint(weights * WEIGHT_ONE).astype(np.int64)


def encode_weights(enc: RangeEncoder, weights: np.ndarray, lossless: bool) -> None:
    """Sparse weights in canonical element order: a flag per element, a value per non-default.

    ``weights``: quantised ints (lossy) or float32-valued floats (lossless).
    """
    flag = [PROB_INIT] * 2
    zero = [PROB_INIT]
    default = 1.0 if lossless else WEIGHT_ONE
    last = 0
    for w in weights.tolist():
        nondefault = int(w != default)
        enc.bit(flag, last, nondefault)
        last = nondefault
        if not nondefault:
            continue
        enc.bit(zero, 0, int(w != 0))
        if w == 0:
            continue
        if lossless:
            enc.direct(struct.unpack("<I", struct.pack("<f", w))[0], 32)
        else:
            enc.direct(int(w), WEIGHT_BITS)


def decode_weights(dec: RangeDecoder, count: int, lossless: bool) -> np.ndarray:
    """Inverse of :func:`encode_weights`; returns float64 weights (range checked by the mesh)."""
    flag = [PROB_INIT] * 2
    zero = [PROB_INIT]
    out = []
    last = 0
    for _ in range(count):
        last = dec.bit(flag, last)
        if not last:
            out.append(1.0)
        elif not dec.bit(zero, 0):
            out.append(0.0)
        elif lossless:
            out.append(struct.unpack("<f", struct.pack("<I", dec.direct(32)))[0])
        else:
            out.append(dec.direct(WEIGHT_BITS) / WEIGHT_ONE)
    return np.asarray(out, dtype=np.float64)
