"""The .lrec file: round trip, damaged files (every frame boundary, inside frames, flipped bytes),
unusable beginnings (one table of rejections), the writer's own checks, and determinism."""

from __future__ import annotations

import asyncio
import hashlib
import io
import random
import re
import struct
import zlib

import msgpack
import pytest

from lattice_testkit.synthetic import SESSION, synthetic_log
from replay.format import (
    FRAME,
    KIND_HEADER,
    KIND_INDEX,
    KIND_KEYFRAME,
    KIND_MODEL,
    KIND_OP,
    PRELUDE,
    Recording,
    RecordingError,
    crc_of_frame,
    encode_frame,
)
from replay.player import Player, verify
from replay.recorder import Recorder, export_store
from session.ops import IDENTITY
from session.scene import EMPTY_SCENE, apply, encode_scene, scene_hash


@pytest.fixture(scope="module")
def session_log():
    """A small synthetic session: its records and models."""
    store, models = asyncio.run(synthetic_log(120, 60.0, seed=3))
    records = asyncio.run(store.read(SESSION, 0))
    return store, models, records


@pytest.fixture(scope="module")
def data(session_log) -> bytes:
    store, models, _ = session_log
    out = io.BytesIO()
    asyncio.run(export_store(store, SESSION, out, models.get, keyframe_ops=10))
    return out.getvalue()


@pytest.fixture(scope="module")
def hashes(session_log) -> dict[int, str]:
    """Scene hash after every seq, by applying the logged records independently."""
    scene, out = EMPTY_SCENE, {0: scene_hash(EMPTY_SCENE)}
    for record in session_log[2]:
        scene = apply(scene, msgpack.unpackb(record.data))
        out[record.seq] = scene_hash(scene)
    return out


def frames(data: bytes) -> list[tuple[int, int, int]]:
    """(kind, frame offset, frame end) of every frame of an intact file."""
    out, pos = [], PRELUDE.size
    while pos < len(data):
        kind, length, _ = FRAME.unpack_from(data, pos)
        out.append((kind, pos, pos + FRAME.size + length))
        pos += FRAME.size + length
    return out


def ops_before(data: bytes, offset: int) -> int:
    return sum(1 for kind, _, end in frames(data) if kind == KIND_OP and end <= offset)


def test_round_trip_keeps_the_logged_bytes(data, session_log, hashes):
    _, models, records = session_log
    rec = Recording.from_bytes(data)
    assert rec.damage is None
    assert rec.n_ops == len(records) == 120
    assert [rec.op_bytes(i) for i in range(rec.n_ops)] == [r.data for r in records]
    assert rec.op_ts.tolist() == [r.ts for r in records]
    assert rec.t0 == records[0].ts and rec.duration == records[-1].ts - records[0].ts
    assert rec.models == models
    assert [k.seq for k in rec.keyframes] == list(range(10, 121, 10))
    assert all(k.hash == hashes[k.seq] for k in rec.keyframes)
    assert verify(rec).hash == hashes[120]
    kinds = [k for k, _, _ in frames(data)]
    assert kinds[0] == KIND_HEADER and kinds[-1] == KIND_INDEX
    # The model comes just before the first op that uses it (seq 4, after three joins).
    assert kinds.index(KIND_MODEL) == 4 and kinds[1:4] == [KIND_OP] * 3


def test_writing_is_deterministic(session_log, data):
    store, models, _ = session_log
    again = io.BytesIO()
    asyncio.run(export_store(store, SESSION, again, models.get, keyframe_ops=10))
    assert again.getvalue() == data


def _check_damaged(cut: bytes, full: bytes, hashes: dict[int, str]) -> Recording:
    rec = Recording.from_bytes(cut)
    assert rec.damage is not None, len(cut)
    n = ops_before(full, len(cut))
    assert rec.n_ops == n == rec.damage.ops
    assert rec.damage.last_seq == n and f"byte {rec.damage.offset}" in str(rec.damage)
    assert f"up to seq {n}" in str(rec.damage)
    return rec


def test_truncated_at_every_frame_boundary_plays_up_to_it(data, hashes):
    boundaries = [end for _, _, end in frames(data)][:-1]
    first_op = next(offset for kind, offset, _ in frames(data) if kind == KIND_OP)
    for b in boundaries:
        if b < first_op:
            continue
        rec = _check_damaged(data[:b], data, hashes)
        assert rec.damage.offset == b
        assert "ends without an index" in rec.damage.reason
        player = Player(rec)
        player.seek(player.duration)
        assert player.seq == rec.n_ops and player.scene_hash() == hashes[rec.n_ops]
        assert player.duration == (rec.op_ts[-1] - rec.t0 if rec.n_ops else 0.0)


def test_truncated_inside_a_frame_stops_at_that_frame(data, hashes):
    rng = random.Random(11)
    header_end = frames(data)[0][2]
    for _, offset, end in frames(data)[1:]:
        for cut in {offset + 1, offset + FRAME.size - 1, offset + FRAME.size, end - 1} | {
            rng.randrange(offset + 1, end)
        }:
            rec = _check_damaged(data[:cut], data, hashes)
            assert rec.damage.offset == offset >= header_end
            assert rec.damage.reason.startswith("truncated"), rec.damage.reason
    rec = Recording.from_bytes(data[: frames(data)[-2][1] + 20])
    assert "truncated op frame: needs" in rec.damage.reason or "truncated keyframe" in (
        rec.damage.reason
    )


def test_every_prefix_of_the_header_is_refused_with_a_reason():
    data = _tiny_recording()
    header_end = frames(data)[0][2]
    for n in range(header_end):
        with pytest.raises(RecordingError, match=r"file is \d+ bytes|no usable header"):
            Recording.from_bytes(data[:n])
    assert Recording.from_bytes(data[:header_end]).n_ops == 0


def test_flipped_bytes_stop_reading_at_the_frame_they_hit(data, hashes):
    rng = random.Random(5)
    all_frames = frames(data)
    for kind, offset, end in all_frames[1:]:
        for at in (offset, offset + 2, offset + 6, rng.randrange(offset + FRAME.size, end)):
            damaged = bytearray(data)
            damaged[at] ^= 0x5A
            rec = Recording.from_bytes(bytes(damaged))
            assert rec.damage is not None
            assert rec.damage.offset == offset, (kind, at)
            if kind == KIND_INDEX:
                assert rec.n_ops == 120  # every record is intact: all of them play
            else:
                assert rec.n_ops == ops_before(data, offset)
            reason = rec.damage.reason
            assert "checksum" in reason or "truncated" in reason, reason


def test_a_bad_index_falls_back_to_the_records(data):
    kind, offset, end = frames(data)[-1]
    assert kind == KIND_INDEX
    index = msgpack.unpackb(data[offset + FRAME.size : end])
    index["op_ts"] = index["op_ts"][:-8]
    rewritten = data[:offset] + encode_frame(KIND_INDEX, msgpack.packb(index))
    rec = Recording.from_bytes(rewritten)
    assert rec.n_ops == 120 and rec.damage is not None
    assert "index does not match" in rec.damage.reason
    assert rec.op_ts.tolist() == Recording.from_bytes(data).op_ts.tolist()
    trailing = Recording.from_bytes(data + b"\x00\x01")
    assert trailing.n_ops == 120 and "2 unexpected bytes after the index" in str(trailing.damage)


# -- crafted frames: each row is a file whose beginning is unusable --------------------------


def _header(**changes) -> dict:
    header = {
        "v": 1,
        "session": "s",
        "created": 1.0,
        "meta": {},
        "t0": 1.0,
        "start_seq": 0,
        "recorder": "test",
        "keyframe_ops": 10,
        "keyframe_seconds": 60.0,
    }
    header.update(changes)
    return {k: v for k, v in header.items() if v is not None}


def _raw(kind: int, payload: bytes) -> bytes:
    """A frame of any kind (encode_frame refuses unknown ones)."""
    return FRAME.pack(kind, len(payload), crc_of_frame(kind, payload)) + payload


def _file(*frames_: bytes, prelude: bytes = PRELUDE.pack(b"LREC", 1, 0)) -> bytes:
    return prelude + b"".join(frames_)


def _h(**changes) -> bytes:
    return encode_frame(KIND_HEADER, msgpack.packb(_header(**changes)))


def _tiny_recording() -> bytes:
    out = io.BytesIO()
    rec = Recorder(out, session="s", created=1.0, models={}.get, keyframe_ops=2)
    rec.start(1.0)
    rec.add(1, 1.0, _join(1, 1.0))
    rec.close()
    return out.getvalue()


def _join(seq: int, ts: float, pid: str = "p1") -> bytes:
    return msgpack.packb(
        {
            "type": "participant.join",
            "participant": pid,
            "name": "P",
            "role": "host",
            "seq": seq,
            "ts": ts,
            "by": "@server",
            "client": None,
            "cseq": None,
        }
    )


UNUSABLE = [
    ("empty", b"", r"file is 0 bytes"),
    ("short prelude", b"LRE", r"file is 3 bytes"),
    ("wrong magic", _file(_h(), prelude=b"LATM\x01\x00\x00\x00"), r"not a \.lrec file"),
    ("version 2", _file(_h(), prelude=PRELUDE.pack(b"LREC", 2, 0)), r"format version 2"),
    ("reserved flags", _file(_h(), prelude=PRELUDE.pack(b"LREC", 1, 4)), r"reserved flags"),
    ("no frames", _file(), r"no usable header \(the file ends without an index"),
    ("op first", _file(encode_frame(KIND_OP, _join(1, 1.0))), r"first frame is a op frame"),
    ("unknown kind first", _file(_raw(0x5A, b"x")), r"first frame is a 0x5a frame"),
    ("header not a map", _file(encode_frame(KIND_HEADER, msgpack.packb([1]))), r"not a map"),
    ("header not msgpack", _file(encode_frame(KIND_HEADER, b"\xc1")), r"header frame is malformed"),
    ("header v2", _file(_h(v=2)), r"header says version 2"),
    ("header no session", _file(_h(session=None)), r"'session'=None is not str"),
    ("header t0 text", _file(_h(t0="x")), r"'t0'='x' is not int/float"),
    ("header t0 inf", _file(_h(t0=float("inf"))), r"'t0'=inf is not finite"),
    ("header negative start", _file(_h(start_seq=-1)), r"'start_seq'=-1 is negative"),
    ("header bool start", _file(_h(start_seq=True)), r"'start_seq'=True is not int"),
    ("header meta list", _file(_h(meta=[])), r"'meta'=\[\] is not a map"),
    ("header crc", _file(_h()[:-1] + b"?"), r"header frame fails its checksum"),
    (
        "no start keyframe",
        _file(_h(start_seq=5), encode_frame(KIND_OP, _join(6, 1.0))),
        r"starts at seq 5 and its start keyframe is missing or damaged \(op frame before",
    ),
]


@pytest.mark.parametrize(
    ("data", "message"), [r[1:] for r in UNUSABLE], ids=[r[0] for r in UNUSABLE]
)
def test_unusable_beginnings_raise_naming_the_problem(data, message):
    with pytest.raises(RecordingError, match=message):
        Recording.from_bytes(data)


def _keyframe(seq: int, scene=EMPTY_SCENE) -> bytes:
    canonical = encode_scene(scene)
    payload = {
        "seq": seq,
        "ts": 1.0,
        "hash": hashlib.sha256(canonical).hexdigest(),
        "scene": zlib.compress(canonical),
    }
    return encode_frame(KIND_KEYFRAME, msgpack.packb(payload))


DAMAGED = [
    ("second header", [_h(), _h()], r"a second header frame"),
    ("unknown kind", [_h(), _raw(0x5A, b"")], r"unknown frame kind 0x5a"),
    ("keyframe seq", [_h(), encode_frame(KIND_OP, _join(1, 1.0)), _keyframe(2)], r"says seq 2"),
    (
        "model hash",
        [_h(), encode_frame(KIND_MODEL, msgpack.packb({"sha256": "0" * 64, "lat": b"x"}))],
        r"do not hash to its sha256",
    ),
    ("model shape", [_h(), encode_frame(KIND_MODEL, msgpack.packb([1]))], r"model frame is"),
    ("op seq", [_h(), encode_frame(KIND_OP, _join(2, 1.0))], r"op has seq 2, expected 1"),
    ("op not msgpack", [_h(), encode_frame(KIND_OP, b"\xc1")], r"op frame is not msgpack"),
    (
        "ts backwards",
        [_h(), encode_frame(KIND_OP, _join(1, 5.0)), encode_frame(KIND_OP, _join(2, 4.0, "p2"))],
        r"op seq 2 has ts=4.0, before the previous op",
    ),
    ("short header", [_h(), b"\x4f\x00"], r"truncated: 2 of the 9 frame-header bytes"),
]


@pytest.mark.parametrize(
    ("frames_", "message"), [r[1:] for r in DAMAGED], ids=[r[0] for r in DAMAGED]
)
def test_damage_after_the_header_is_reported_and_the_rest_plays(frames_, message):
    rec = Recording.from_bytes(_file(*frames_))
    assert rec.damage is not None
    assert pytest.approx(rec.damage.position) == rec.duration
    assert re.search(message, rec.damage.reason), rec.damage.reason


def test_a_record_that_passes_its_checksum_but_does_not_apply_names_its_seq():
    bad = msgpack.packb(
        {
            "type": "node.transform",
            "node": "ghost",
            "transform": list(IDENTITY),
            "seq": 2,
            "ts": 2.0,
            "by": "@server",
            "client": None,
            "cseq": None,
        }
    )
    data = _file(_h(), encode_frame(KIND_OP, _join(1, 1.0)), encode_frame(KIND_OP, bad))
    rec = Recording.from_bytes(data)
    assert rec.n_ops == 2
    with pytest.raises(RecordingError, match=r"recorded op seq 2 does not apply: not_found"):
        verify(rec)
    player = Player(rec)
    player.seek_seq(1)
    with pytest.raises(RecordingError, match="seq 2"):
        player.step()
    assert player.seq == 1  # nothing half-applied


def test_keyframe_scene_checks_its_hash_and_size():
    payload = msgpack.unpackb(_keyframe(1)[FRAME.size :])

    def recording_with(keyframe: dict) -> Recording:
        frame = encode_frame(KIND_KEYFRAME, msgpack.packb(keyframe))
        return Recording.from_bytes(_file(_h(), encode_frame(KIND_OP, _join(1, 1.0)), frame))

    rec = recording_with(payload)
    assert rec.keyframe_scene(rec.keyframes[0]) == EMPTY_SCENE
    rec = recording_with({**payload, "hash": "f" * 64})
    with pytest.raises(RecordingError, match=r"keyframe seq 1 \(byte \d+\): the scene hashes to"):
        rec.keyframe_scene(rec.keyframes[0])
    rec = recording_with({**payload, "scene": zlib.compress(b"x" * 100)[:-6]})
    with pytest.raises(RecordingError, match=r"cut short"):
        rec.keyframe_scene(rec.keyframes[0])
    rec = recording_with({**payload, "scene": b"not zlib"})
    with pytest.raises(RecordingError, match=r"does not decompress"):
        rec.keyframe_scene(rec.keyframes[0])


# -- the writer's own checks ----------------------------------------------------------------


def _recorder(**kw) -> Recorder:
    return Recorder(io.BytesIO(), session="s", created=1.0, models={}.get, **kw)


BAD_RECORDER_ARGS = [
    ({"keyframe_ops": 0}, r"keyframe_ops=0 must be an integer >= 1"),
    ({"keyframe_ops": 2.5}, r"keyframe_ops=2.5 must be an integer"),
    ({"keyframe_ops": True}, r"keyframe_ops=True"),
    ({"keyframe_seconds": 0}, r"keyframe_seconds=0 must be > 0"),
    ({"keyframe_seconds": float("nan")}, r"keyframe_seconds=nan must be a finite number"),
]


@pytest.mark.parametrize(
    ("kw", "message"), BAD_RECORDER_ARGS, ids=[str(k) for k, _ in BAD_RECORDER_ARGS]
)
def test_recorder_arguments(kw, message):
    with pytest.raises(ValueError, match=message):
        _recorder(**kw)


def test_recorder_refuses_records_that_do_not_follow_or_apply():
    rec = _recorder()
    with pytest.raises(RuntimeError, match="start"):
        rec.add(1, 1.0, _join(1, 1.0))
    rec.start(1.0)
    with pytest.raises(RecordingError, match="record seq 2 does not follow seq 0"):
        rec.add(2, 1.0, _join(2, 1.0))
    with pytest.raises(RecordingError, match="logged op seq 1 does not apply: missing_field"):
        rec.add(1, 1.0, msgpack.packb({"type": "chat.post", "seq": 1, "ts": 1.0}))
    with pytest.raises(
        RecordingError, match=r"says seq 1 / ts 1\.0, its log row says seq 1 / ts 9"
    ):
        rec.add(1, 9.0, _join(1, 1.0))
    add = {
        "type": "node.add",
        "node": "n",
        "model": "a" * 64,
        "model_info": {"n_vertices": 4, "n_edges": 6, "n_patches": 4},
        "seq": 1,
        "ts": 1.0,
        "by": "@server",
        "client": None,
        "cseq": None,
    }
    with pytest.raises(RecordingError, match=f"model {'a' * 64} .used at seq 1. is not available"):
        rec.add(1, 1.0, msgpack.packb(add))
    rec.add(1, 1.0, _join(1, 1.0))  # nothing of the refused records was kept
    summary = rec.close()
    assert (summary.ops, summary.last_seq, summary.keyframes) == (1, 1, 1)


def test_keyframes_every_n_ops_or_seconds_and_after_the_last_op():
    out = io.BytesIO()
    rec = Recorder(
        out, session="s", created=0.0, models={}.get, keyframe_ops=3, keyframe_seconds=10
    )
    rec.start(0.0)
    times = [0.0, 1.0, 2.0, 3.0, 20.0, 21.0, 22.0]
    for seq, ts in enumerate(times, 1):
        rec.add(seq, ts, _join(seq, ts, f"p{seq}"))
    rec.close()
    recording = Recording.from_bytes(out.getvalue())
    # after 3 ops (seq 3), after 10 s (seq 5, ts 20), after the last op (seq 7)
    assert [k.seq for k in recording.keyframes] == [3, 5, 7]
    assert recording.duration == 22.0 and verify(recording).keyframes == 3


def test_a_recording_from_a_later_seq_starts_with_its_keyframe():
    out = io.BytesIO()
    base = apply(EMPTY_SCENE, msgpack.unpackb(_join(1, 1.0)))
    rec = Recorder(out, session="s", created=0.0, models={}.get)
    rec.start(1.0, base, 1)
    rec.add(2, 2.0, _join(2, 2.0, "p2"))
    rec.close()
    recording = Recording.from_bytes(out.getvalue())
    assert recording.start_seq == 1 and recording.last_seq == 2
    assert [k.seq for k in recording.keyframes] == [1, 2]
    player = Player(recording)
    assert player.seq == 1 and player.scene_hash() == scene_hash(base)
    player.step()
    assert set(player.scene.participants) == {"p1", "p2"}
    with pytest.raises(ValueError, match=r"seq=0 is outside 1..2"):
        player.seek_seq(0)
    cut = out.getvalue()
    first_keyframe = next(o for k, o, _ in frames(cut) if k == KIND_KEYFRAME)
    with pytest.raises(RecordingError, match="start keyframe is missing or damaged"):
        Recording.from_bytes(cut[: first_keyframe + 3])


def test_frame_layout_is_the_documented_one():
    frame = encode_frame(KIND_OP, b"abc")
    kind, length, crc = struct.unpack("<BII", frame[:9])
    assert (kind, length) == (0x4F, 3)
    assert crc == zlib.crc32(b"abc", zlib.crc32(frame[:5]))
    with pytest.raises(ValueError, match="kind=0x00 is not a frame kind"):
        encode_frame(0, b"")
