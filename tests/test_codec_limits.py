""".lat decode cost before refusal (issue 18 item 5): counts the payload cannot hold fail at once.

The bound (lattice_core/codec/budget.py) must never refuse a valid stream: the first tests count
the decisions the real decoder makes on valid streams, from ordinary to extremely compressible
ones, and check both halves of the argument against them. The attacks of the issue are then
built byte for byte and refused with their CodecError, in process and through ``lattice info``
in a subprocess whose peak memory is compared with a tiny valid file's.
"""

from __future__ import annotations

import re
import struct
import zlib

import numpy as np
import pytest

from lattice_core import LatticeMesh, codec
from lattice_core.codec import CodecError, budget
from lattice_core.codec.budget import DECISIONS_PER_BYTE, DIRECT_BIT_DECISIONS, header_floor
from lattice_core.codec.connectivity import EncoderIO, traverse
from lattice_core.codec.rangecoder import RangeDecoder, RangeEncoder
from lattice_testkit import shapes
from tests.memory import MB, python_command, run_measured
from tests.test_codec import SHAPES, scrambled, with_weights

MEMORY_MARGIN = 40 * MB
ADDRESS_SPACE = 3 << 30


def quad_grid(nx: int, ny: int) -> LatticeMesh:
    """A flat nx x ny grid of unit quads: the most compressible mesh there is (parallelogram
    prediction is exact, every connectivity symbol repeats)."""
    xs, ys = np.meshgrid(np.arange(nx + 1.0), np.arange(ny + 1.0), indexing="xy")
    vertices = np.stack([xs.ravel(), ys.ravel(), np.zeros(xs.size)], axis=1)
    a = (np.arange(ny)[:, None] * (nx + 1) + np.arange(nx)[None, :]).ravel()
    faces = np.stack([a, a + 1, a + nx + 2, a + nx + 1], axis=1)
    return LatticeMesh(vertices, faces)


def triangle_strip(n: int) -> LatticeMesh:
    """A zigzag strip of n triangles (no interior vertex: every vertex on the boundary)."""
    i = np.arange(n + 2)
    vertices = np.stack([i // 2 + 0.5 * (i % 2), i % 2, np.zeros(n + 2)], axis=1).astype(float)
    k = np.arange(n)
    faces = np.where((k % 2 == 0)[:, None], np.stack([k, k + 1, k + 2], 1),
                     np.stack([k + 1, k, k + 2], 1))  # fmt: skip
    return LatticeMesh(vertices, faces)


def _valid_streams() -> dict[str, bytes]:
    out = {}
    for name, make in SHAPES.items():
        mesh = make()
        out[f"{name}"] = codec.encode(mesh)
        out[f"{name}-weights-ordered"] = codec.encode(with_weights(scrambled(mesh)))
        out[f"{name}-lossless"] = codec.encode(with_weights(mesh), lossless=True)
    out["tetrahedron"] = codec.encode(shapes.tetrahedron(), position_bits=8)
    out["quad-grid-120x90"] = codec.encode(quad_grid(120, 90), reorder=True, position_bits=16)
    out["strip-3000"] = codec.encode(triangle_strip(3000), reorder=True, position_bits=16)
    return out


VALID = _valid_streams()


class _Counting(RangeDecoder):
    """The real decoder, counting what it decodes."""

    decisions = 0
    direct_bits = 0

    def bit(self, probs, index):
        _Counting.decisions += 1
        return super().bit(probs, index)

    def direct(self, n_bits):
        _Counting.direct_bits += n_bits
        return super().direct(n_bits)


@pytest.mark.parametrize("name", VALID)
def test_valid_streams_code_at_least_the_floor_in_at_most_the_bytes_allowed(name, monkeypatch):
    """Both halves of the argument on the real decoder: from each check on (the header's, and
    the one after the connectivity), the stream codes at least the floor's decisions and direct
    bits; and all it codes fits its payload at DECISIONS_PER_BYTE."""
    data = VALID[name]
    checks = []

    def check_room(decisions, direct, available, **where):
        checks.append((decisions, direct, _Counting.decisions, _Counting.direct_bits))
        return budget.check_room(decisions, direct, available, **where)

    monkeypatch.setattr("lattice_core.codec.lat.RangeDecoder", _Counting)
    monkeypatch.setattr("lattice_core.codec.lat.check_room", check_room)
    _Counting.decisions = _Counting.direct_bits = 0
    _, info = codec.decode_with_info(data)
    assert len(checks) == 2
    for floor_decisions, floor_direct, decisions_before, direct_before in checks:
        assert _Counting.decisions - decisions_before >= floor_decisions
        assert _Counting.direct_bits - direct_before >= floor_direct
    used = _Counting.decisions + DIRECT_BIT_DECISIONS * _Counting.direct_bits
    assert used <= DECISIONS_PER_BYTE * (info.payload_bytes + 1)


def test_the_floor_is_within_ten_times_the_most_compressible_grid():
    """How tight the bound is: a 120 x 90 quad grid (11,011 vertices) takes 425 payload bytes,
    0.31 bit per vertex; the floor says at least an eighth of that."""
    data = VALID["quad-grid-120x90"]
    mesh, info = codec.decode_with_info(data)
    decisions, _ = header_floor(mesh.n_vertices, mesh.n_faces, vertex_weights=False,
                                edge_weights=False, order=False)  # fmt: skip
    assert info.payload_bytes * 8 < 0.35 * mesh.n_vertices
    assert 0.1 * info.payload_bytes < decisions / DECISIONS_PER_BYTE < info.payload_bytes


# -- attacks ------------------------------------------------------------------------------------


def _varint(n: int) -> bytes:
    out = bytearray()
    while True:
        out.append((n & 0x7F) | (0x80 if n > 0x7F else 0))
        n >>= 7
        if not n:
            return bytes(out)


def forged(n_vertices: int, n_faces: int, *, total: int | None = None, payload: bytes = b"",
           flags: int = 0) -> bytes:  # fmt: skip
    """A well-formed, checksummed stream with chosen counts and payload (zeros up to ``total``
    bytes when given: an all-zero payload decodes as the cheapest symbols forever)."""
    head = b"LATM\x01" + bytes([flags]) + _varint(n_vertices) + _varint(n_faces) + b"\x02mm"
    head += struct.pack("<4f", 0, 0, 0, 1 / 4095) + _varint(4095) * 3
    if total is not None:
        size = total - len(head) - 4 - 2
        payload = bytes(size)
        assert len(_varint(size)) == 2
    body = head + _varint(len(payload)) + payload
    data = body + zlib.crc32(body).to_bytes(4, "little")
    assert total is None or len(data) == total
    return data


ATTACKS = {
    # The probe's upload: 587 bytes claiming 100,000 vertices (and the 200,000 faces of a closed
    # triangle mesh). The old rule, 3 V + F <= 1600 (payload + 16), let it through.
    "587-bytes-100k": (forged(100_000, 200_000, total=587), "payload_length",
                       r"544 bytes cannot hold 100000 vertices and 200000 faces \(that needs "
                       r"814 or more\)"),
    # The probe's lattice info file: 10.7 kB claiming 2M vertices and 4M faces.
    "10.7kB-2M": (forged(2_000_000, 4_000_000, total=10_700), "payload_length",
                  r"cannot hold 2000000 vertices and 4000000 faces"),
    # ORDER streams spend exact direct bits: 2M vertices need 5 MB of permutation alone.
    "order-2M": (forged(2_000_000, 2_000_000, total=16_000, flags=16), "payload_length",
                 r"cannot hold 2000000 vertices and 2000000 faces \(that needs 1\d{7} or more"),
}  # fmt: skip


@pytest.mark.parametrize("attack", ATTACKS)
def test_counts_the_payload_cannot_hold_are_refused_at_once(attack, monkeypatch):
    data, field, message = ATTACKS[attack]
    started = []
    monkeypatch.setattr("lattice_core.codec.lat.traverse", lambda *a: started.append(a))
    with pytest.raises(CodecError, match=message) as err:
        codec.decode(data)
    assert err.value.field == field
    assert started == []  # refused before the first symbol was decoded


def connectivity_only(mesh: LatticeMesh) -> bytes:
    """The real connectivity of ``mesh`` behind a valid header, and nothing after it: the header
    floor passes (the connectivity alone is far larger), the positions cannot fit."""
    enc = RangeEncoder()
    traverse(EncoderIO(enc, mesh.topology), mesh.n_vertices, mesh.n_faces, AssertionError)
    return forged(mesh.n_vertices, mesh.n_faces, payload=enc.finish())


def test_positions_the_rest_cannot_hold_are_refused_before_they_are_decoded(monkeypatch):
    mesh = shapes.jittered(shapes.icosphere(4), 0.02)  # 2,562 vertices, irregular positions
    data = connectivity_only(mesh)
    payload_at = len(data) - 4 - int.from_bytes(data[-6:-4], "little")
    plans = []
    monkeypatch.setattr("lattice_core.codec.geometry.prediction_plan", plans.append)
    with pytest.raises(CodecError, match=r"cannot hold positions of 2562 vertices") as err:
        codec.decode(data)
    assert err.value.field == "positions" and err.value.offset > payload_at
    assert plans == []  # refused before the position work began


def test_the_servers_explicit_limits_still_apply():
    data = codec.encode(quad_grid(20, 10))
    assert codec.decode(data, max_vertices=231, max_faces=200).n_vertices == 231
    with pytest.raises(CodecError, match="'vertex_count': 231 exceeds limit 230"):
        codec.decode(data, max_vertices=230)


# -- lattice info, measured ---------------------------------------------------------------------


def test_lattice_info_refuses_the_forged_files_in_bounded_memory(tmp_path):
    tiny = tmp_path / "tiny.lat"
    tiny.write_bytes(codec.encode(shapes.cube()))
    baseline = run_measured(python_command("lattice_cli", "info", str(tiny)),
                            max_address_space=ADDRESS_SPACE)  # fmt: skip
    assert baseline.returncode == 0, baseline.stderr
    for name in ("587-bytes-100k", "10.7kB-2M"):
        data, _, message = ATTACKS[name]
        path = tmp_path / f"{name}.lat"
        path.write_bytes(data)
        run = run_measured(python_command("lattice_cli", "info", str(path)),
                           max_address_space=ADDRESS_SPACE)  # fmt: skip
        assert run.returncode == 2, run.stderr
        assert run.stderr.startswith("lattice: error: ") and re.search(message, run.stderr)
        assert run.peak_rss < baseline.peak_rss + MEMORY_MARGIN, (
            f"{name}: peak {run.peak_mb:.0f} MB vs {baseline.peak_mb:.0f} MB for a cube"
        )
