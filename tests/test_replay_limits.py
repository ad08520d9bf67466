""".lrec keyframe bombs and oversized frames (issue 18 item 6): refused within RecordingLimits.

The probe's file is built byte for byte (a 261 kB recording whose start keyframe inflates to
2^28 msgpack nils) and run through ``lattice replay --info --verify`` in a subprocess, whose peak
memory is compared with the same command on a tiny valid recording. The bombs that fit inside
the inflate limit (containers by the million, over-long arrays and strings, big frames) are run
with lowered limits in one measured worker process, one row each.
"""

from __future__ import annotations

import hashlib
import io
import json
import re
import struct
import sys
import zlib
from pathlib import Path

import msgpack
import pytest

import replay.format
from replay.format import (
    DEFAULT_LIMITS,
    KIND_HEADER,
    KIND_INDEX,
    KIND_KEYFRAME,
    KIND_MODEL,
    KIND_OP,
    PRELUDE,
    Recording,
    RecordingError,
    RecordingLimits,
    RecordingWriter,
    encode_frame,
)
from replay.player import verify
from session.scene import EMPTY_SCENE, apply, encode_scene
from tests.memory import MB, python_command, run_measured

MEMORY_MARGIN = 40 * MB
ADDRESS_SPACE = 3 << 30


def _header(start_seq: int) -> bytes:
    header = {"v": 1, "session": "s", "created": 1.0, "meta": {}, "t0": 1.0,
              "start_seq": start_seq, "recorder": "test", "keyframe_ops": 10,
              "keyframe_seconds": 60.0}  # fmt: skip
    return encode_frame(KIND_HEADER, msgpack.packb(header))


def _keyframe(seq: int, compressed: bytes, digest: str) -> bytes:
    payload = {"seq": seq, "ts": 1.0, "hash": digest, "scene": compressed}
    return encode_frame(KIND_KEYFRAME, msgpack.packb(payload))


def starting_with(canonical_chunks, *, seq: int = 5) -> bytes:
    """A recording starting at ``seq`` whose start keyframe holds the concatenated chunks
    (zlib-compressed, with their true sha256), then its index: readers must inflate and unpack
    the keyframe to play it at all."""
    digest, deflate, parts = hashlib.sha256(), zlib.compressobj(9), []
    for chunk in canonical_chunks:
        digest.update(chunk)
        parts.append(deflate.compress(chunk))
    parts.append(deflate.flush())
    index = {"ops": 0, "first_seq": None, "last_seq": None, "op_ts": b"", "op_offsets": b"",
             "keyframes": [], "models": []}  # fmt: skip
    frames = [_header(seq), _keyframe(seq, b"".join(parts), digest.hexdigest())]
    body = PRELUDE.pack(b"LREC", 1, 0) + b"".join(frames)
    index["keyframes"] = [[seq, 1.0, len(PRELUDE.pack(b"LREC", 1, 0)) + len(frames[0])]]
    return body + encode_frame(KIND_INDEX, msgpack.packb(index))


def nil_bomb(count: int) -> list[bytes]:
    """A msgpack array of ``count`` nils, in 1 MiB chunks: 8 bytes of Python per input byte."""
    head = b"\xdd" + struct.pack(">I", count)
    return [head] + [b"\xc0" * (1 << 20)] * (count >> 20) + [b"\xc0" * (count & 0xFFFFF)]


def probe_file() -> bytes:
    """The probe's recording: 261 kB whose start keyframe inflates to 2^28 nils (256 MiB, then
    2 GiB of list slots when unpacked)."""
    data = starting_with(nil_bomb(1 << 28))
    assert 250_000 < len(data) < 270_000
    return data


def test_the_probes_keyframe_bomb_is_refused_when_the_keyframe_is_read():
    recording = Recording.from_bytes(probe_file())  # the file itself is well formed
    with pytest.raises(RecordingError, match=r"keyframe seq 5 \(byte \d+\): the scene inflates "
                       r"to more than 8388608 bytes \(scene_bytes\)"):  # fmt: skip
        verify(recording)


def test_lattice_replay_info_verify_refuses_it_in_bounded_memory(tmp_path):
    tiny = tmp_path / "tiny.lrec"
    out = io.BytesIO()
    writer = RecordingWriter(out)
    writer.header(replay.format.Header("s", 1.0, {}, 1.0, 5, "test", 10, 60.0))
    writer.keyframe(5, 1.0, EMPTY_SCENE)
    writer.index()
    tiny.write_bytes(out.getvalue())
    bomb = tmp_path / "bomb.lrec"
    bomb.write_bytes(probe_file())

    def command(path: Path):
        argv = python_command("lattice_cli", "replay", str(path), "--info", "--verify")
        return run_measured(argv, max_address_space=ADDRESS_SPACE)

    baseline = command(tiny)
    assert baseline.returncode == 0, baseline.stderr
    run = command(bomb)
    assert run.returncode == 2, run.stderr
    assert run.stderr.startswith("lattice replay: error: keyframe seq 5")
    assert "more than 8388608 bytes (scene_bytes)" in run.stderr and "Traceback" not in run.stderr
    assert run.peak_rss < baseline.peak_rss + MEMORY_MARGIN, (
        f"peak {run.peak_mb:.0f} MB vs {baseline.peak_mb:.0f} MB for a tiny recording"
    )


# -- bombs inside the inflate limit, with lowered limits ------------------------------------

LOW = {"scene_bytes": 4 * MB, "scene_objects": 100_000, "op_bytes": 64 << 10,
       "model_bytes": 64 << 10, "header_bytes": 16 << 10, "array_len": 1_000_000}  # fmt: skip


def _array_of(item: bytes, count: int) -> list[bytes]:
    return [b"\xdd" + struct.pack(">I", count), item * count]


def _three_arrays_of(item: bytes, count: int) -> list[bytes]:
    return [b"\x93", *_array_of(item, count) * 3]


def _ops_file(*ops: bytes) -> bytes:
    return (
        PRELUDE.pack(b"LREC", 1, 0) + _header(0) + b"".join(encode_frame(KIND_OP, o) for o in ops)
    )


def _join(seq: int) -> bytes:
    return msgpack.packb({"type": "participant.join", "participant": f"p{seq}", "name": "P",
                          "role": "host", "seq": seq, "ts": float(seq), "by": "@server",
                          "client": None, "cseq": None})  # fmt: skip


# name -> (file bytes, where the refusal shows: "verify" raises / "damage" / "open" raises,
#          the message). Unbounded, the scene bombs take 40 to 190 MB of Python objects each
#          (1 to 9 MB here); the frames are refused by their size before they are unpacked.
BOMBS = {
    "empty-arrays": (starting_with(_three_arrays_of(b"\x90", 900_000)), "verify",
                     r"the scene holds more than 100000 msgpack objects"),
    "empty-maps": (starting_with(_three_arrays_of(b"\x80", 900_000)), "verify",
                   r"the scene holds more than 100000 msgpack objects"),
    "nested-arrays": (starting_with([b"\xdc\xff\xff"] + [b"\xdc\x00\x20" + b"\x90" * 32] * 65535),
                      "verify", r"the scene holds more than 100000 msgpack objects"),
    "long-array": (starting_with(nil_bomb(3_500_000)), "verify",
                   r"3500000 exceeds max_array_len\(1000000\)"),
    "long-string": (starting_with([b"\xdb" + struct.pack(">I", 3 << 20), b"x" * (3 << 20)]),
                    "verify", r"3145728 exceeds max_str_len\(16384\)"),
    "big-op": (_ops_file(_join(1), msgpack.packb({"seq": 2, "pad": b"x" * (1 << 20)})), "damage",
               r"op frame of 10485\d\d bytes is over the 65536-byte limit \(op_bytes\)"),
    "op-objects": (_ops_file(_join(1), b"\x82\xa3seq\x02\xa1x" + b"".join(_array_of(b"\x90",
                                                                                 60_000))),
                   "damage", r"op seq 2 holds more than 32768 msgpack objects"),
    "big-header": (PRELUDE.pack(b"LREC", 1, 0) + encode_frame(KIND_HEADER, b"\xc0" * (1 << 20)),
                   "open", r"header frame of 1048576 bytes is over the 16384-byte limit"),
    "big-model": (_ops_file(_join(1)) + encode_frame(KIND_MODEL, msgpack.packb(
                      {"sha256": "0" * 64, "lat": bytes(1 << 20)})),
                  "damage", r"model frame of 10486\d\d bytes is over the 66560-byte limit "
                            r"\(model_bytes\)"),
}  # fmt: skip


def _outcome(data: bytes, limits: RecordingLimits) -> tuple[str, str]:
    try:
        recording = Recording.from_bytes(data, limits=limits)
    except RecordingError as exc:
        return "open", str(exc)
    if recording.damage is not None:
        return "damage", str(recording.damage)
    try:
        verify(recording)
    except RecordingError as exc:
        return "verify", str(exc)
    return "played", ""


@pytest.mark.parametrize("bomb", BOMBS)
def test_bombs_within_the_inflate_limit_are_refused_naming_the_limit(bomb):
    data, where, message = BOMBS[bomb]
    seen, text = _outcome(data, RecordingLimits(**LOW))
    assert seen == where and re.search(message, text), text


# One process plays every file with the lowered limits, its high-water mark restarted before
# each, and reports each one's peak above the RSS it started from.
_WORKER = """
import gc, json, os, sys
from pathlib import Path
from replay.format import RecordingLimits
from tests.memory import current_rss, peak_rss, reset_peak_rss
from tests.test_replay_limits import _outcome
limits = RecordingLimits(**json.loads(sys.argv[1]))
for path in sys.argv[2:]:
    data = Path(path).read_bytes()
    gc.collect()
    reset_peak_rss(os.getpid())
    before = current_rss(os.getpid())
    where, text = _outcome(data, limits)
    print(json.dumps([Path(path).stem, where, text, peak_rss(os.getpid()) - before]), flush=True)
    del data
"""


def test_each_bomb_costs_no_more_than_a_valid_recording(tmp_path):
    paths = []
    valid = io.BytesIO()
    writer = RecordingWriter(valid)
    writer.header(replay.format.Header("s", 1.0, {}, 1.0, 0, "test", 10, 60.0))
    scene = EMPTY_SCENE
    for seq in range(1, 201):
        writer.op(seq, float(seq), _join(seq))
        scene = apply(scene, msgpack.unpackb(_join(seq)))
    writer.keyframe(200, 200.0, scene)
    writer.index()
    assert len(encode_scene(scene)) > 5000
    for name, data in [("valid-0", valid.getvalue()), ("valid-1", valid.getvalue())] + [
        (name, row[0]) for name, row in BOMBS.items()
    ]:
        (tmp_path / f"{name}.lrec").write_bytes(data)
        paths.append(str(tmp_path / f"{name}.lrec"))
    run = run_measured(
        [sys.executable, "-c", _WORKER, json.dumps(LOW), *paths],
        cwd=Path(__file__).resolve().parents[1],
        max_address_space=ADDRESS_SPACE,
    )
    assert run.returncode == 0, run.stderr
    results = {
        name: (where, extra) for name, where, _, extra in map(json.loads, run.stdout.splitlines())
    }
    assert results["valid-1"][0] == "played"
    baseline = results["valid-1"][1]
    for name, (where, extra) in results.items():
        if name.startswith("valid"):
            continue
        assert where == BOMBS[name][1], name
        assert extra < baseline + MEMORY_MARGIN, (
            f"{name}: took {extra / MB:.1f} MB above its resting size, a valid recording "
            f"{baseline / MB:.1f} MB"
        )


# -- the limits themselves -----------------------------------------------------------------------


def test_limits_are_checked_and_writers_keep_to_the_scene_limit(monkeypatch):
    with pytest.raises(ValueError, match=r"RecordingLimits.scene_bytes=0 must be an integer >= 1"):
        RecordingLimits(scene_bytes=0)
    with pytest.raises(ValueError, match=r"RecordingLimits.op_bytes=True"):
        RecordingLimits(op_bytes=True)
    assert DEFAULT_LIMITS.scene_bytes == 8 << 20 and DEFAULT_LIMITS.scene_objects == 4_000_000
    scene = apply(EMPTY_SCENE, msgpack.unpackb(_join(1)))
    size = len(encode_scene(scene))
    monkeypatch.setattr(replay.format, "DEFAULT_LIMITS", RecordingLimits(scene_bytes=size - 1))
    writer = RecordingWriter(io.BytesIO())
    with pytest.raises(RecordingError, match=rf"the scene after seq 1 is {size} bytes; a keyframe "
                       rf"holds at most {size - 1} \(scene_bytes\)"):  # fmt: skip
        writer.keyframe(1, 1.0, scene)


def test_a_scene_exactly_at_the_limit_plays_and_one_byte_more_does_not():
    scene = apply(EMPTY_SCENE, msgpack.unpackb(_join(1)))
    canonical = encode_scene(scene)
    data = starting_with([canonical], seq=1)
    exact = Recording.from_bytes(data, limits=RecordingLimits(scene_bytes=len(canonical)))
    assert exact.keyframe_scene(exact.keyframes[0]) == scene
    short = Recording.from_bytes(data, limits=RecordingLimits(scene_bytes=len(canonical) - 1))
    with pytest.raises(RecordingError, match=rf"more than {len(canonical) - 1} bytes"):
        short.keyframe_scene(short.keyframes[0])


def test_trailing_bytes_after_the_compressed_scene_are_refused():
    canonical = encode_scene(EMPTY_SCENE)
    frame = _keyframe(3, zlib.compress(canonical) + b"junk", hashlib.sha256(canonical).hexdigest())
    recording = Recording.from_bytes(PRELUDE.pack(b"LREC", 1, 0) + _header(3) + frame)
    with pytest.raises(RecordingError, match=r"4 bytes follow the compressed scene"):
        recording.keyframe_scene(recording.keyframes[0])


def test_the_densest_canonical_scene_fits_scene_objects_when_it_fits_scene_bytes():
    """Readers and writers agree: a writer checks only scene_bytes, so no canonical scene may
    count more than one object per 2.75 bytes. The densest parts are rows of small-index weight
    edits ([index, weight]: 11 bytes, 4 counted) and participants."""
    from replay.format import _ObjectBudget, _unpack
    from session.ops import IDENTITY
    from session.scene import Node, Participant, Scene

    rows = {i: 0.5 for i in range(128)}
    node = Node("0" * 64, "", IDENTITY, 1.0, True, (1.0, 1.0, 1.0), None, {}, rows, rows)
    people = {f"p{i}": Participant("", "viewer", False, False) for i in range(10_000)}
    scene = Scene(nodes={f"n{i}": node for i in range(256)}, participants=people)
    canonical = encode_scene(scene)
    budget = _ObjectBudget(10**9, "the scene")
    _unpack(canonical, DEFAULT_LIMITS, objects=budget)
    counted = 10**9 - budget.left
    assert len(canonical) / counted >= 2.75
    assert DEFAULT_LIMITS.scene_bytes / 2.75 <= DEFAULT_LIMITS.scene_objects
