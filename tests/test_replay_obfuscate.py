"""Obfuscation: no text of the conference survives (ops, keyframes, header, model metadata), and
everything else does (op types, seqs, timestamps, ids, transforms, geometry, keyframe seqs)."""

from __future__ import annotations

import asyncio
import hashlib
import io
import zlib

import numpy as np
import pytest

from lattice_cli import main
from lattice_testkit.synthetic import demo_model_bytes
from replay.format import Recording
from replay.obfuscate import Scrambler, obfuscate, obfuscate_lat
from replay.player import Player, verify
from replay.recorder import Recorder, export_store
from session.clock import ManualClock
from session.ops import IDENTITY
from session.room import Room
from session.store import MemoryOpLog

SECRETS = ("Jane", "Doe", "88231", "Smith", "tumour", "Moreau", "Élodie")


def _lat_with_metadata() -> bytes:
    from lattice_core.codec import encode
    from lattice_core.demo import demo_model

    return encode(demo_model(), metadata={"source": "Jane_Doe_CT.stl", "slices": 212})


async def _sensitive_log() -> tuple[MemoryOpLog, dict[str, bytes]]:
    lat = _lat_with_metadata()
    sha = hashlib.sha256(lat).hexdigest()
    counts = demo_model_bytes()[1]
    clock = ManualClock()
    store = MemoryOpLog()
    meta = {"name": "Doe, Jane - jaw", "patient": {"mrn": "88231", "age": 54}}
    await store.create_session("s1", created=clock.now(), meta=meta)
    room = await Room.open("s1", store, clock, lambda kind, s: counts if s == sha else None)

    def server(op):
        clock.advance(0.5)
        room.submit_system(op)

    def by(pid, op):
        clock.advance(0.5)
        room.sequence(op, pid)

    server(
        {"type": "participant.join", "participant": "p1", "name": "Dr. Jane Smith", "role": "host"}
    )
    server(
        {"type": "participant.join", "participant": "p2", "name": "Élodie Moreau", "role": "editor"}
    )
    by("p1", {"type": "node.add", "node": "jaw", "model": sha, "name": "Jane Doe mandible"})
    by("p1", {"type": "chat.post", "text": "Patient Jane Doe, 54, MRN 88231."})
    anchor = ["jaw", 2, 0.5, 0.5]
    by("p2", {"type": "annotation.add", "annotation": "a1", "anchor": anchor, "text": "tumour"})
    by("p2", {"type": "annotation.edit", "annotation": "a1", "text": "tumour margin, 5 mm"})
    transform = list(IDENTITY)
    transform[3] = 12.5
    by("p1", {"type": "node.transform", "node": "jaw", "transform": transform})
    server({"type": "participant.leave", "participant": "p1"})
    server(
        {"type": "participant.join", "participant": "p1", "name": "Dr. Jane Smith", "role": "host"}
    )
    by("p2", {"type": "chat.post", "text": "Doe?"})
    await room.wait_committed(room.head)
    await room.close()
    return store, {sha: lat}


@pytest.fixture(scope="module")
def source() -> Recording:
    store, models = asyncio.run(_sensitive_log())
    out = io.BytesIO()
    asyncio.run(export_store(store, "s1", out, models.get, keyframe_ops=4))
    return Recording.from_bytes(out.getvalue())


def _texts_of(recording: Recording, data: bytes) -> str:
    """Everything a reader could see: raw bytes, decompressed keyframes, models' metadata."""
    from lattice_core.codec import decode_with_info

    parts = [data.decode("utf-8", "replace"), repr(dict(recording.header.meta))]
    for keyframe in recording.keyframes:
        parts.append(zlib.decompress(keyframe.compressed).decode("utf-8", "replace"))
    for lat in recording.models.values():
        parts.append(repr(decode_with_info(lat)[1]))
    return "\n".join(parts)


def test_no_text_survives_and_the_structure_does(source):
    out = io.BytesIO()
    summary = obfuscate(source, out, key=b"k1")
    data = out.getvalue()
    result = Recording.from_bytes(data)
    assert all(s in _texts_of(source, b"") for s in SECRETS)  # the check below can fail
    for secret in SECRETS:
        assert secret not in _texts_of(result, data), secret
    assert summary.ops == result.n_ops == source.n_ops == 10
    assert result.op_ts.tolist() == source.op_ts.tolist() and result.t0 == source.t0
    assert [k.seq for k in result.keyframes] == [k.seq for k in source.keyframes]
    assert verify(result).ops == 10
    (old_sha,), (new_sha,) = source.models, result.models
    assert old_sha != new_sha
    for i in range(source.n_ops):
        a, b = source.op(i), result.op(i)
        assert a.keys() == b.keys() and a["type"] == b["type"]
        for key in a:
            if key in ("text", "name"):
                assert len(a[key]) == len(b[key]) and a[key] != b[key]
                assert [c.isspace() for c in a[key]] == [c.isspace() for c in b[key]]
            elif key == "model":
                assert (a[key], b[key]) == (old_sha, new_sha)
            else:
                assert a[key] == b[key], key
    joins = [result.op(i)["name"] for i in range(10) if result.op(i)["type"] == "participant.join"]
    assert joins[0] == joins[2] != joins[1]  # one name, one replacement
    assert result.header.meta["obfuscated"] is True
    assert result.header.meta["patient"]["age"] == 54  # numbers are kept, strings replaced
    assert len(result.header.meta["name"]) == len("Doe, Jane - jaw")


def test_models_keep_their_geometry(source):
    from lattice_core.codec import decode, decode_with_info

    (lat,) = source.models.values()
    rewritten = obfuscate_lat(lat, Scrambler(b"k"))
    a, b = decode(lat), decode(rewritten)
    assert np.array_equal(a.vertices, b.vertices) and np.array_equal(a.edges, b.edges)
    meta = decode_with_info(rewritten)[1].metadata
    assert meta["slices"] == 212 and len(meta["source"]) == len("Jane_Doe_CT.stl")
    assert meta["source"][-4] == "." and meta["source"].count("_") == 2  # punctuation stays
    assert "Jane" not in meta["source"]
    plain = demo_model_bytes()[0]
    assert obfuscate_lat(plain, Scrambler()) == plain  # no metadata: the same bytes


def test_the_mapping_is_keyed(source):
    outputs = []
    for key in (b"a", b"a", b"b", None):
        out = io.BytesIO()
        obfuscate(source, out, key=key)
        outputs.append(out.getvalue())
    assert outputs[0] == outputs[1]
    assert outputs[0] != outputs[2] and outputs[0] != outputs[3]
    scrambler = Scrambler(b"x")
    assert scrambler.text("Dr. Jane 42") == scrambler.text("Dr. Jane 42")
    assert scrambler.text("Dr. Jane 42")[2:4] == ". " and scrambler.text("") == ""


def test_a_recording_that_starts_later_has_its_keyframe_obfuscated(source):
    base = Player(source)
    base.seek_seq(6)
    out = io.BytesIO()
    recorder = Recorder(out, session="s1", created=0.0, models=source.models.get)
    recorder.start(float(source.op_ts[5]), base.scene, 6)
    for i in range(6, source.n_ops):
        recorder.add(i + 1, float(source.op_ts[i]), source.op_bytes(i))
    recorder.close()
    later = Recording.from_bytes(out.getvalue())
    result_bytes = io.BytesIO()
    obfuscate(later, result_bytes)
    result = Recording.from_bytes(result_bytes.getvalue())
    assert result.start_seq == 6 and verify(result).ops == 4
    for secret in SECRETS:
        assert secret not in _texts_of(result, result_bytes.getvalue()), secret
    player = Player(result)
    assert sorted(player.scene.annotations) == ["a1"] and sorted(player.scene.nodes) == ["jaw"]
    assert player.scene.nodes["jaw"].model in result.models


def test_lattice_obfuscate_command(tmp_path, source, capsys):
    src = tmp_path / "in.lrec"
    out = tmp_path / "out.lrec"
    src.write_bytes(source.data)
    assert main(["obfuscate", str(src), "-o", str(out), "--key", "k1"]) == 0
    assert "wrote" in capsys.readouterr().out
    expected = io.BytesIO()
    obfuscate(source, expected, key=b"k1")
    assert out.read_bytes() == expected.getvalue()
    assert main(["obfuscate", str(src), "-o", str(src)]) == 2
    assert "must not be the input" in capsys.readouterr().err
    src.write_bytes(source.data[:-25])
    assert main(["obfuscate", str(src), "-o", str(out)]) == 0
    assert "warning: recording stops at byte" in capsys.readouterr().err
    assert Recording.read(out).damage is None  # the copy of the valid part is complete
