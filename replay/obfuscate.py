"""Obfuscating a recording for a bug report: same structure, ids and timing, other words.

:func:`obfuscate` rewrites a recording so that it can be attached to an issue without the
conference's content: chat messages, annotation texts, node names (labels), participant names,
the session's metadata and the string values of each model's .lat metadata map are replaced.
Everything a bug could depend on stays: op types and order, seqs, server timestamps and
playback times, every id (nodes, annotations, participants, clients), transforms, lattice edits,
anchors, incision points, roles, the models' geometry. A replaced text keeps its length in
characters, its spaces and its ASCII punctuation; letters become random letters of the same case
and digits random digits, so a layout or length bug still reproduces.

The replacement is keyed: the same text always maps to the same replacement within one output
(a name that recurs stays recognisable as the same name), and with the default random key the
mapping cannot be reversed by trying likely texts. Ids are kept as they are: they must not
carry patient information in the first place.

A model whose metadata changes gets new bytes, hence a new sha256; node.add ops and the start
keyframe follow the new hash. Keyframes are rebuilt by replaying the rewritten ops, so the
output is a valid recording that ``verify`` accepts.
"""

from __future__ import annotations

import hashlib
import hmac
import os
import random
import string
import zlib
from collections.abc import Mapping
from dataclasses import replace
from pathlib import Path
from typing import Any, BinaryIO

import msgpack

from lattice_core.atomic import atomic_write
from replay.format import Recording, RecordingError
from replay.recorder import Recorder, RecordingSummary
from session.scene import Annotation, ChatMessage, Scene

_TEXT_FIELDS = {
    "chat.post": ("text",),
    "annotation.add": ("text",),
    "annotation.edit": ("text",),
    "node.add": ("name",),
    "participant.join": ("name",),
}


class Scrambler:
    """Keyed, deterministic, length-preserving replacement of texts.

    Args:
        key: secret of the mapping (32 random bytes when None).
    """

    def __init__(self, key: bytes | None = None) -> None:
        self._key = os.urandom(32) if key is None else bytes(key)
        self._memo: dict[str, str] = {}

    def text(self, text: str) -> str:
        out = self._memo.get(text)
        if out is None:
            seed = hmac.new(self._key, text.encode("utf-8"), hashlib.sha256).digest()
            rng = random.Random(seed)
            chars = []
            for ch in text:
                if ch.isspace() or (ch.isascii() and ch in string.punctuation):
                    chars.append(ch)
                elif ch.isdigit():
                    chars.append(rng.choice(string.digits))
                elif ch.isupper():
                    chars.append(rng.choice(string.ascii_uppercase))
                else:
                    chars.append(rng.choice(string.ascii_lowercase))
            out = self._memo[text] = "".join(chars)
        return out

    def value(self, value: Any) -> Any:
        """Strings replaced inside any msgpack-like value (maps keep their keys)."""
        if isinstance(value, str):
            return self.text(value)
        if isinstance(value, Mapping):
            return {k: self.value(v) for k, v in value.items()}
        if isinstance(value, list | tuple):
            return [self.value(v) for v in value]
        return value


def obfuscate_lat(data: bytes, scrambler: Scrambler) -> bytes:
    """The .lat bytes with the string values of their metadata map replaced (geometry, units
    and numeric values untouched). Raises RecordingError if the stream is not a valid .lat."""
    from lattice_core.codec import CodecError, decode
    from lattice_core.codec.header import Reader, check_metadata, write_metadata
    from lattice_core.codec.lat import FLAG_GRID_F64, FLAG_LOSSLESS, FLAG_METADATA

    try:
        r = Reader(data, len(data))
        r.take(4, "magic")
        r.u8("version")
        flags = r.u8("flags")
        if not flags & FLAG_METADATA:
            return data
        r.varint("vertex_count", 1 << 63)
        r.varint("face_count", 1 << 63)
        r.take(r.u8("units_length"), "units")
        if not flags & FLAG_LOSSLESS:
            r.take(32 if flags & FLAG_GRID_F64 else 16, "grid")
            for _ in range(3):
                r.varint("grid_size", 1 << 63)
        start = r.pos
        metadata = r.metadata()
        end = r.pos
        out = bytearray(data[:start])
        write_metadata(out, check_metadata({k: scrambler.value(v) for k, v in metadata.items()}))
        out += data[end:-4]
        out += zlib.crc32(out).to_bytes(4, "little")
        decode(bytes(out))  # the rewrite must still be a valid stream
    except (CodecError, ValueError) as exc:
        raise RecordingError(f"embedded model is not a valid .lat stream: {exc}") from exc
    return bytes(out)


def _scene(scene: Scene, scrambler: Scrambler, models: Mapping[str, str]) -> Scene:
    """The start keyframe's scene with the same replacements the ops get."""
    return replace(
        scene,
        models={models.get(k, k): m for k, m in scene.models.items()},
        nodes={
            k: replace(n, name=scrambler.text(n.name), model=models.get(n.model, n.model))
            for k, n in scene.nodes.items()
        },
        annotations={
            k: Annotation(a.anchor, scrambler.text(a.text), a.by, a.created, a.edited)
            for k, a in scene.annotations.items()
        },
        chat=tuple(ChatMessage(m.by, scrambler.text(m.text), m.ts) for m in scene.chat),
        participants={
            k: replace(p, name=scrambler.text(p.name)) for k, p in scene.participants.items()
        },
    )


def _record(record: dict, scrambler: Scrambler, models: Mapping[str, str]) -> dict:
    out = dict(record)
    for name in _TEXT_FIELDS.get(record["type"], ()):
        if isinstance(out.get(name), str):
            out[name] = scrambler.text(out[name])
    if record["type"] == "node.add" and record.get("model") in models:
        out["model"] = models[record["model"]]
    return out


def obfuscate(recording: Recording, fh: BinaryIO, *, key: bytes | None = None) -> RecordingSummary:
    """Write the obfuscated copy of ``recording`` to ``fh`` (up to its damage, if any).

    Args:
        recording: the source.
        fh: binary file to write.
        key: secret of the text mapping (random when None; give one for reproducible output).

    Raises RecordingError if a record of the source does not replay.
    """
    scrambler = Scrambler(key)
    new_models: dict[str, bytes] = {}
    renamed: dict[str, str] = {}
    for sha, lat in recording.models.items():
        data = obfuscate_lat(lat, scrambler)
        new_sha = hashlib.sha256(data).hexdigest()
        new_models[new_sha] = data
        if new_sha != sha:
            renamed[sha] = new_sha
    header = recording.header
    meta = scrambler.value(dict(header.meta))
    meta["obfuscated"] = True
    recorder = Recorder(
        fh,
        session=header.session,
        created=header.created,
        meta=meta,
        models=new_models.get,
        keyframe_ops=header.keyframe_ops,
        keyframe_seconds=header.keyframe_seconds,
        recorder=header.recorder,
    )
    if header.start_seq:
        base = recording.keyframe_scene(recording.keyframes[0])
        recorder.start(header.t0, _scene(base, scrambler, renamed), header.start_seq)
    else:
        recorder.start(header.t0)
    for i in range(recording.n_ops):
        record = _record(recording.op(i), scrambler, renamed)
        recorder.add(record["seq"], float(recording.op_ts[i]), msgpack.packb(record))
    return recorder.close()


def obfuscate_file(
    source: str | Path, out: str | Path, *, key: bytes | None = None
) -> tuple[RecordingSummary, Recording]:
    """Obfuscate the file ``source`` into ``out`` (written atomically).
    Returns the summary and the parsed source (its ``damage`` tells what was left out)."""
    recording = Recording.read(source)
    summaries: list[RecordingSummary] = []
    atomic_write(out, lambda fh: summaries.append(obfuscate(recording, fh, key=key)))
    return summaries[0], recording
