"""The .lat codec: round trips, determinism, prefix and corruption rejection, fuzzing, goldens."""

from __future__ import annotations

import json
import random
import struct
import time
import zlib
from pathlib import Path

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from lattice_core import LatticeMesh, codec
from lattice_core.codec import CodecError
from lattice_core.codec.rangecoder import PROB_INIT, RangeDecoder, RangeEncoder, UIntModel
from lattice_core.files import load
from lattice_testkit import shapes

GOLDEN = Path(__file__).resolve().parent / "golden" / "v1"


# -- shapes -------------------------------------------------------------------------------------


def closed_mix() -> LatticeMesh:
    """Pentagonal prism with one quad split into triangles: closed, face sizes 3, 4 and 5."""
    prism = shapes.prism(5)
    faces = [f.tolist() for f in prism.faces]
    a, b, c, d = faces.pop(3)
    return LatticeMesh(prism.vertices, [*faces, [a, b, c], [a, c, d]])


def scrambled(mesh: LatticeMesh, seed: int = 3) -> LatticeMesh:
    """Same mesh with vertices, faces and face rotations shuffled (non-canonical order)."""
    rng = np.random.default_rng(seed)
    perm = rng.permutation(mesh.n_vertices)
    inverse = np.argsort(perm)
    faces = [np.roll(inverse[f], int(rng.integers(len(f)))).tolist() for f in mesh.faces]
    faces = [faces[i] for i in rng.permutation(len(faces))]
    weights = {
        (int(inverse[a]), int(inverse[b])): w
        for (a, b), w in zip(mesh.edges, mesh.edge_weights, strict=True)
    }
    return LatticeMesh(mesh.vertices[perm], faces, mesh.vertex_weights[perm], weights)


def with_weights(mesh: LatticeMesh, seed: int = 5) -> LatticeMesh:
    """Some creases (edge weight 0), partial edge weights and vertex weights."""
    rng = np.random.default_rng(seed)
    ew = np.ones(mesh.n_edges)
    ew[rng.choice(mesh.n_edges, max(1, mesh.n_edges // 5), replace=False)] = 0.0
    ew[rng.choice(mesh.n_edges, max(1, mesh.n_edges // 8), replace=False)] = 0.37
    vw = np.ones(mesh.n_vertices)
    vw[rng.choice(mesh.n_vertices, max(1, mesh.n_vertices // 4), replace=False)] = 0.5
    vw[0] = 0.0
    vw[-1] = 0.123456
    return mesh.with_weights(vw, ew)


SHAPES = {
    "cube": shapes.cube,
    "open_grid": lambda: shapes.open_grid(7, 6),
    "mixed_polygons": shapes.mixed_polygons,
    "closed_mix": closed_mix,
    "icosphere": lambda: shapes.jittered(shapes.icosphere(2), 0.03),
    "torus": lambda: shapes.jittered(shapes.torus(12, 8), 0.02),
    "icosahedron_with_hole": shapes.icosahedron_with_hole,
    "two_components": shapes.two_components,
    "scrambled_torus": lambda: scrambled(shapes.torus(6, 5)),
}


def assert_same_connectivity(a: LatticeMesh, b: LatticeMesh) -> None:
    assert np.array_equal(a.topology.offsets, b.topology.offsets)
    assert np.array_equal(a.topology.indices, b.topology.indices)


# -- round trips --------------------------------------------------------------------------------


@pytest.mark.parametrize("name", SHAPES)
def test_lossless_round_trip_is_exact_float32(name):
    mesh = with_weights(SHAPES[name]())
    out, info = codec.decode_with_info(codec.encode(mesh, lossless=True))
    assert_same_connectivity(out, mesh)
    assert np.array_equal(out.vertices, mesh.vertices.astype(np.float32).astype(np.float64))
    assert np.array_equal(out.vertex_weights, mesh.vertex_weights.astype(np.float32))
    assert np.array_equal(out.edge_weights, mesh.edge_weights.astype(np.float32))
    assert info.lossless and info.position_bits is None and info.max_position_error == 0.0


@pytest.mark.parametrize("bits", [8, 12, 24])
@pytest.mark.parametrize("name", SHAPES)
def test_quantised_round_trip_within_stated_bound(name, bits):
    mesh = SHAPES[name]()
    out, info = codec.decode_with_info(codec.encode(mesh, position_bits=bits))
    assert_same_connectivity(out, mesh)
    error = np.linalg.norm(out.vertices - mesh.vertices, axis=1).max()
    assert info.position_bits == bits
    assert info.max_position_error == codec.position_error(mesh, position_bits=bits)
    assert info.grid_step == pytest.approx(np.ptp(mesh.vertices, axis=0).max() / (2**bits - 1))
    assert error <= info.max_position_error * (1 + 1e-9)
    assert np.all(out.vertex_weights == 1) and np.all(out.edge_weights == 1)


@pytest.mark.parametrize("tolerance", [1e-1, 1e-3, 1e-5])
def test_tolerance_is_met_and_used_up(tolerance):
    mesh = SHAPES["icosphere"]()
    out, info = codec.decode_with_info(codec.encode(mesh, tolerance=tolerance))
    assert np.linalg.norm(out.vertices - mesh.vertices, axis=1).max() <= tolerance
    # The step is 2 tolerance / sqrt(3), rounded down to float32: the budget is spent.
    assert tolerance * (1 - 1e-6) <= info.max_position_error <= tolerance
    assert info.max_position_error == codec.position_error(mesh, tolerance=tolerance)


def test_weights_creases_and_metadata_round_trip():
    mesh = with_weights(SHAPES["torus"]())
    metadata = {"patient": "anon-17", "structure": "mandible", "slices": 212, "spacing": 0.625}
    data = codec.encode(mesh, metadata=metadata, units="mm")
    out, info = codec.decode_with_info(data)
    assert info.metadata == metadata and info.units == "mm" and info.version == 1
    assert np.abs(out.vertex_weights - mesh.vertex_weights).max() <= 0.5 / 4096
    assert np.abs(out.edge_weights - mesh.edge_weights).max() <= 0.5 / 4096
    assert np.array_equal(out.edge_weights == 0, mesh.edge_weights == 0)  # creases stay exact
    assert np.array_equal(out.vertex_weights == 1, mesh.vertex_weights == 1)


def test_default_weights_cost_nothing():
    mesh = SHAPES["torus"]()
    plain = codec.encode(mesh)
    one_crease = codec.encode(mesh.with_weights(edge_weights={tuple(mesh.edges[0]): 0.0}))
    assert plain[5] & 0b110 == 0 and one_crease[5] & 0b110 == 0b100
    assert len(one_crease) > len(plain)


def test_canonical_order_is_idempotent_and_stores_no_permutation():
    mesh = with_weights(scrambled(SHAPES["icosphere"]()))
    canon = codec.canonical_order(mesh)
    again = codec.canonical_order(canon)
    assert_same_connectivity(again, canon)
    assert np.array_equal(again.vertices, canon.vertices)
    assert np.array_equal(again.edge_weights, canon.edge_weights)
    ordered, compact = codec.encode(mesh), codec.encode(canon)
    assert compact[5] & 0x10 == 0 and ordered[5] & 0x10
    assert len(compact) < len(ordered)
    assert codec.encode(mesh, reorder=True) == compact
    restored = codec.decode(ordered)
    assert_same_connectivity(restored, mesh)
    lossy_canon = codec.decode(compact)
    assert_same_connectivity(lossy_canon, canon)
    # Weights follow their vertices and edges through the renumbering.
    for a, b in canon.edges[:: max(1, canon.n_edges // 20)]:
        e = lossy_canon.edge_index(a, b)
        assert lossy_canon.edge_weights[e] == pytest.approx(canon.edge_weights[e], abs=1 / 8192)


def test_encoding_is_deterministic():
    mesh = with_weights(SHAPES["closed_mix"]())
    kwargs = {"position_bits": 11, "metadata": {"b": 1, "a": "x"}}
    first = codec.encode(mesh, **kwargs)
    rebuilt = LatticeMesh(
        mesh.vertices.copy(),
        [f.tolist() for f in mesh.faces],
        mesh.vertex_weights.copy(),
        mesh.edge_weights.copy(),
    )
    assert codec.encode(rebuilt, **kwargs) == first
    assert codec.encode(mesh, position_bits=11, metadata={"a": "x", "b": 1}) == first


def test_files_and_io_dispatch(tmp_path):
    mesh = with_weights(SHAPES["cube"]())
    path = codec.save(mesh, tmp_path / "cube.lat", lossless=True)
    assert path.read_bytes() == codec.encode(mesh, lossless=True)
    for loaded in (codec.load_lat(path), load(path)):
        assert_same_connectivity(loaded, mesh)
        assert np.array_equal(loaded.vertices, mesh.vertices)
    (tmp_path / "bad.lat").write_bytes(b"LATM\x02")
    with pytest.raises(CodecError, match="version"):
        load(tmp_path / "bad.lat")


def test_large_face_and_far_coordinates():
    n = 40
    t = 2 * np.pi * np.arange(n) / n
    ring = np.stack([np.cos(t), np.sin(t), np.zeros(n)], 1)
    v = np.concatenate([ring, ring * 0.5 + [0, 0, 1]]) * 3.0 + 1e7  # 10 km away, in mm
    faces = [list(range(n))[::-1], list(range(n, 2 * n))]
    faces += [[i, (i + 1) % n, n + (i + 1) % n, n + i] for i in range(n)]
    mesh = LatticeMesh(v, faces)
    out, info = codec.decode_with_info(codec.encode(mesh, position_bits=24))
    assert_same_connectivity(out, mesh)
    assert np.abs(out.vertices - mesh.vertices).max() <= info.max_position_error


def test_huge_coordinates_use_a_float64_box():
    mesh = shapes.cube().with_vertices(shapes.cube().vertices * 1e40)
    data = codec.encode(mesh, position_bits=16)
    assert data[5] & 0x20
    out, info = codec.decode_with_info(data)
    assert np.abs(out.vertices - mesh.vertices).max() <= info.max_position_error
    with pytest.raises(ValueError, match="overflows float32"):
        codec.encode(mesh, lossless=True)


# -- bad arguments (one table) ------------------------------------------------------------------

BAD_ARGUMENTS = [
    ({"position_bits": 7}, "position_bits=7 outside 8..24"),
    ({"position_bits": 25}, "position_bits=25 outside 8..24"),
    ({"position_bits": 10.0}, "must be an int"),
    ({"position_bits": True}, "must be an int"),
    ({"tolerance": 0.0}, "must be a finite number > 0"),
    ({"tolerance": float("nan")}, "must be a finite number > 0"),
    ({"tolerance": 1e-30}, "use lossless=True"),
    ({"tolerance": 0.1, "position_bits": 10}, "not both"),
    ({"lossless": True, "position_bits": 10}, "lossless=True excludes position_bits"),
    ({"units": "x" * 17}, "units="),
    ({"metadata": {"": 1}}, "need 1..64"),
    ({"metadata": {"k" * 65: 1}}, "need 1..64"),
    ({"metadata": {"flag": True}}, "is not str, int or float"),
    ({"metadata": {"list": [1]}}, "is not str, int or float"),
    ({"metadata": {"big": 1 << 63}}, "signed 64-bit"),
    ({"metadata": {"nan": float("inf")}}, "not finite"),
    ({"metadata": {"long": "x" * 1025}}, "limit 1024"),
    ({"metadata": {f"k{i}": i for i in range(65)}}, "limit 64"),
    ({"metadata": [("a", 1)]}, "must be a mapping"),
]


@pytest.mark.parametrize(
    ("kwargs", "message"), BAD_ARGUMENTS, ids=[repr(k)[:50] for k, _ in BAD_ARGUMENTS]
)
def test_bad_arguments_are_rejected(kwargs, message):
    with pytest.raises(ValueError, match=message.replace("(", r"\(").replace(".", r"\.")):
        codec.encode(SHAPES["cube"](), **kwargs)


def test_encode_rejects_non_mesh():
    with pytest.raises(ValueError, match="must be a LatticeMesh"):
        codec.encode(np.zeros((3, 3)))


# -- truncation and corruption ------------------------------------------------------------------


def _streams() -> dict[str, bytes]:
    return {
        "lossy_weights_meta": codec.encode(
            with_weights(SHAPES["closed_mix"]()), position_bits=10, metadata={"who": "me", "n": -3}
        ),
        "lossless_ordered": codec.encode(with_weights(scrambled(shapes.cube())), lossless=True),
        "open_grid": codec.encode(SHAPES["open_grid"](), position_bits=9),
    }


STREAMS = _streams()


@pytest.mark.parametrize("name", STREAMS)
def test_every_strict_prefix_fails_and_the_whole_stream_passes(name):
    data = STREAMS[name]
    codec.decode(data)
    for n in range(len(data)):
        with pytest.raises(CodecError):
            codec.decode(data[:n])


@pytest.mark.parametrize("name", STREAMS)
def test_one_extra_byte_fails(name):
    for extra in (b"\x00", b"\xff"):
        with pytest.raises(CodecError, match="unexpected bytes"):
            codec.decode(STREAMS[name] + extra)


@pytest.mark.parametrize("name", STREAMS)
def test_any_flipped_byte_fails(name):
    data = STREAMS[name]
    for i in range(len(data)):
        for mask in (0x01, 0x80, 0xFF):
            corrupted = bytearray(data)
            corrupted[i] ^= mask
            with pytest.raises(CodecError):
                codec.decode(bytes(corrupted))


def test_header_errors_name_field_and_offset():
    data = STREAMS["open_grid"]
    cases = {
        0: ("magic", "offset 0: field 'magic'"),
        4: ("version", "offset 4: field 'version': unsupported version"),
        5: ("flags", "offset 5: field 'flags'"),
    }
    for index, (field, prefix) in cases.items():
        corrupted = bytearray(data)
        corrupted[index] ^= 0xC0
        with pytest.raises(CodecError, match=f"^{prefix}") as err:
            codec.decode(bytes(corrupted))
        assert err.value.field == field and err.value.offset == index


def _header(n_vertices: int, n_faces: int, payload: bytes = b"\x00" * 8) -> bytes:
    """A well-formed header + payload + checksum with chosen counts (to probe the limits)."""

    def varint(n: int) -> bytes:
        out = bytearray()
        while True:
            out.append((n & 0x7F) | (0x80 if n > 0x7F else 0))
            n >>= 7
            if not n:
                return bytes(out)

    body = b"LATM\x01\x00" + varint(n_vertices) + varint(n_faces) + b"\x02mm"
    body += struct.pack("<4f", 0, 0, 0, 1 / 4095) + varint(4095) * 3
    body += varint(len(payload)) + payload
    return body + zlib.crc32(body).to_bytes(4, "little")


def test_huge_counts_fail_fast_before_allocating():
    start = time.perf_counter()
    with pytest.raises(CodecError) as err:
        codec.decode(_header(4294967295, 1))
    assert str(err.value) == "offset 6: field 'vertex_count': 4294967295 exceeds limit 2000000"
    with pytest.raises(CodecError, match="'face_count': 4000001 exceeds limit 4000000"):
        codec.decode(_header(8, 4_000_001))
    with pytest.raises(CodecError, match="cannot hold 1999999 vertices"):
        codec.decode(_header(1_999_999, 10))
    assert time.perf_counter() - start < 1.0


def test_callers_can_lower_the_limits():
    data = codec.encode(SHAPES["icosphere"]())
    assert codec.decode(data, max_vertices=162, max_faces=320).n_vertices == 162
    with pytest.raises(CodecError, match="'vertex_count': 162 exceeds limit 100"):
        codec.decode(data, max_vertices=100)
    with pytest.raises(CodecError, match="'face_count': 320 exceeds limit 319"):
        codec.decode_with_info(data, max_faces=319)
    with pytest.raises(ValueError, match="max_vertices=0"):
        codec.decode(data, max_vertices=0)


def test_overlong_varint_is_rejected():
    data = _header(8, 6)
    corrupted = data[:6] + b"\x88\x00" + data[7:-4]
    corrupted += zlib.crc32(corrupted).to_bytes(4, "little")
    with pytest.raises(CodecError, match="redundant trailing zero"):
        codec.decode(corrupted)


def test_decoded_invalid_mesh_becomes_codec_error():
    # A far origin and a tiny step put every vertex on one point: zero-area faces.
    data = bytearray(codec.encode(SHAPES["cube"](), position_bits=12))
    grid_at = 4 + 1 + 1 + 1 + 1 + 3  # magic, version, flags, two 1-byte varints, units "mm"
    data[grid_at : grid_at + 16] = struct.pack("<4f", 1e6, 1e6, 1e6, 1e-30)
    data[-4:] = zlib.crc32(data[:-4]).to_bytes(4, "little")
    with pytest.raises(CodecError, match="field 'mesh': decoded mesh is invalid: face 0"):
        codec.decode(bytes(data))


def test_grid_fields_are_checked():
    data = bytearray(codec.encode(SHAPES["cube"](), position_bits=12))
    grid_at = 11
    for origin_and_step, message in [
        ((0, 0, 0, 0), "not finite and > 0"),
        ((0, float("inf"), 0, 1), "not finite and > 0"),
    ]:
        corrupted = bytearray(data)
        corrupted[grid_at : grid_at + 16] = struct.pack("<4f", *origin_and_step)
        corrupted[-4:] = zlib.crc32(corrupted[:-4]).to_bytes(4, "little")
        with pytest.raises(CodecError, match=message) as err:
            codec.decode(bytes(corrupted))
        assert err.value.field == "grid" and err.value.offset == grid_at
    # A float64 grid (coordinates beyond float32) whose far corner overflows.
    wide = bytearray(codec.encode(shapes.cube().with_vertices(shapes.cube().vertices * 1e40)))
    wide[grid_at + 24 : grid_at + 32] = struct.pack("<d", 1e306)
    wide[-4:] = zlib.crc32(wide[:-4]).to_bytes(4, "little")
    with pytest.raises(CodecError, match="far corner overflows"):
        codec.decode(bytes(wide))


def test_non_bytes_input():
    with pytest.raises(CodecError, match="expected bytes"):
        codec.decode("LATM")


# -- fuzzing ------------------------------------------------------------------------------------

FUZZ = settings(
    derandomize=True,
    max_examples=150,
    deadline=None,
    suppress_health_check=[HealthCheck.too_slow],
    database=None,
)


def _decode_or_codec_error(data: bytes) -> None:
    try:
        mesh = codec.decode(data)
    except CodecError:
        return
    assert isinstance(mesh, LatticeMesh)


@FUZZ
@given(st.binary(max_size=200))
def test_fuzz_arbitrary_bytes(data):
    _decode_or_codec_error(data)
    _decode_or_codec_error(b"LATM\x01" + data)


@FUZZ
@given(
    st.sampled_from(sorted(STREAMS)),
    st.lists(st.tuples(st.integers(0, 10_000), st.integers(0, 255)), min_size=1, max_size=4),
    st.booleans(),
)
def test_fuzz_mutated_valid_streams(name, edits, fix_checksum):
    """Byte edits anywhere; with the checksum recomputed, they reach the payload decoder."""
    data = bytearray(STREAMS[name])
    for position, value in edits:
        data[position % (len(data) - 4)] = value
    if fix_checksum:
        data[-4:] = zlib.crc32(data[:-4]).to_bytes(4, "little")
    _decode_or_codec_error(bytes(data))


@FUZZ
@given(st.binary(min_size=1, max_size=64), st.integers(1, 3000), st.integers(1, 3000))
def test_fuzz_random_payloads_behind_valid_headers(payload, n_vertices, n_faces):
    start = time.perf_counter()
    _decode_or_codec_error(_header(n_vertices, n_faces, payload))
    assert time.perf_counter() - start < 2.0


# -- range coder --------------------------------------------------------------------------------


def test_range_coder_round_trips_random_decisions():
    rng = random.Random(11)
    for _ in range(60):
        ops = []
        skew = rng.random()
        for _ in range(rng.randint(0, 1500)):
            kind = rng.random()
            if kind < 0.6:
                ops.append(("bit", rng.randrange(4), int(rng.random() < skew)))
            elif kind < 0.8:
                width = rng.randint(0, 24)
                ops.append(("direct", rng.getrandbits(width) if width else 0, width))
            else:
                ops.append(("uint", rng.randint(0, 1 << rng.randint(0, 30)), 0))
        enc, probs, model = RangeEncoder(), [PROB_INIT] * 4, UIntModel(32)
        for op, a, b in ops:
            if op == "bit":
                enc.bit(probs, a, b)
            elif op == "direct":
                enc.direct(a, b)
            else:
                model.encode(enc, a)
        data = enc.finish()

        def fail(offset, reason):
            return CodecError(offset, "test", reason)

        dec, probs, model = RangeDecoder(data, 0, len(data), fail), [PROB_INIT] * 4, UIntModel(32)
        for op, a, b in ops:
            if op == "bit":
                assert dec.bit(probs, a) == b
            elif op == "direct":
                assert dec.direct(b) == a
            else:
                assert model.decode(dec) == a
        dec.check_end()


# -- sizes --------------------------------------------------------------------------------------


def test_compact_sizes_on_smooth_meshes():
    """Regression guard: bytes of a 1280-triangle sphere and of a 384-quad torus at 10 bits."""
    sphere = codec.canonical_order(shapes.icosphere(3))
    torus = codec.canonical_order(shapes.torus(24, 16))
    sphere_bytes = len(codec.encode(sphere, position_bits=10))
    torus_bytes = len(codec.encode(torus, position_bits=10))
    # about 2 bits per face of connectivity plus about 0.6 * 3 * 10 bits per vertex
    assert sphere_bytes < (2.2 * 1280 + 0.7 * 30 * 642) / 8 + 48
    assert torus_bytes < (2.0 * 384 + 0.7 * 30 * 384) / 8 + 48


# -- golden vectors -----------------------------------------------------------------------------


def _golden_cases() -> list[str]:
    return sorted(p.stem for p in GOLDEN.glob("*.lat"))


def test_golden_folder_is_complete():
    names = _golden_cases()
    assert len(names) >= 5
    assert {p.stem for p in GOLDEN.glob("*.json")} == set(names)


@pytest.mark.parametrize("name", _golden_cases())
def test_golden_vectors_decode_to_expected(name):
    expected = json.loads((GOLDEN / f"{name}.json").read_text())
    mesh, info = codec.decode_with_info((GOLDEN / f"{name}.lat").read_bytes())
    want = expected["decoded"]
    assert mesh.vertices.tolist() == want["vertices"]
    assert [f.tolist() for f in mesh.faces] == want["faces"]
    assert mesh.vertex_weights.tolist() == want["vertex_weights"]
    assert mesh.edges.tolist() == want["edges"]
    assert mesh.edge_weights.tolist() == want["edge_weights"]
    assert info.units == want["units"] and info.metadata == want["metadata"]
    assert info.position_bits == want["position_bits"]


@pytest.mark.parametrize("name", _golden_cases())
def test_golden_inputs_re_encode_to_the_same_bytes(name):
    case = json.loads((GOLDEN / f"{name}.json").read_text())
    source = case["input"]
    mesh = LatticeMesh(
        np.array([[float.fromhex(x) for x in row] for row in source["vertices"]]),
        source["faces"],
        [float.fromhex(w) for w in source["vertex_weights"]],
        {tuple(e): float.fromhex(w) for e, w in source["edge_weights"]},
    )
    assert codec.encode(mesh, **case["options"]) == (GOLDEN / f"{name}.lat").read_bytes()
