"""Writing recordings: export a session from an op log, or record it live while it happens.

:class:`Recorder` turns a session's sequenced records into a .lrec file: it applies each record
with the same :func:`session.scene.apply` as the server (so a record that does not apply is
refused, naming its seq), embeds every model the first time an op needs it, and writes a
keyframe snapshot every ``keyframe_ops`` ops or ``keyframe_seconds`` of server time, whichever
comes first, plus one after the last op.

- :func:`export_store` / :func:`export_data_dir`: everything the store holds for a session, from
  seq 1. This works on a running server's data dir too: SQLite in WAL mode lets another process
  read while the server writes, and only durable records are visible.
- :func:`record_live`: tail the store and write records as they become durable, flushing after
  every batch, until told to stop. If the recorder dies, the file still plays up to its last
  complete record (it then lacks its index, which the reader reports).
"""

from __future__ import annotations

import asyncio
import contextlib
import io
import math
from collections.abc import Callable, Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any, BinaryIO

import msgpack

from lattice_core.atomic import atomic_write
from replay.format import Header, RecordingError, RecordingWriter
from session.ops import OpRejected
from session.scene import EMPTY_SCENE, Scene, apply, scene_from_wire
from session.store import OpLog, SqliteOpLog

DEFAULT_KEYFRAME_OPS = 1000
DEFAULT_KEYFRAME_SECONDS = 60.0
READ_BATCH = 5000  # records per store read
RECORDER_NAME = "lattice-session replay 1"

#: sha256 -> the model's .lat bytes, or None when unknown.
ModelSource = Callable[[str], bytes | None]


@dataclass(frozen=True, slots=True)
class RecordingSummary:
    """What a recorder wrote."""

    session: str
    ops: int
    first_seq: int  # seq of the first op (start_seq + 1)
    last_seq: int  # seq of the last op (start_seq when there are none)
    keyframes: int
    models: int
    bytes: int
    duration: float  # s from t0 to the last op


class Recorder:
    """Write one recording to a binary file.

    Call :meth:`start` once with the scene the recording begins from, then :meth:`add` for each
    following record in seq order, then :meth:`close`. Nothing is buffered beyond the file
    object's own buffer; :meth:`flush` pushes it to the OS.

    Args:
        fh: binary file opened for writing.
        session: id of the recorded session.
        created: server time the session was created.
        models: where the .lat bytes of each model come from.
        meta: the session's metadata (name, ...), copied into the header.
        keyframe_ops: a keyframe after at most this many ops (>= 1; default 1000).
        keyframe_seconds: ... or after this much server time with at least one op (> 0; 60).
    """

    def __init__(
        self,
        fh: BinaryIO,
        *,
        session: str,
        created: float,
        models: ModelSource,
        meta: Mapping[str, Any] | None = None,
        keyframe_ops: int = DEFAULT_KEYFRAME_OPS,
        keyframe_seconds: float = DEFAULT_KEYFRAME_SECONDS,
        recorder: str = RECORDER_NAME,
    ) -> None:
        if isinstance(keyframe_ops, bool) or not isinstance(keyframe_ops, int) or keyframe_ops < 1:
            raise ValueError(f"keyframe_ops={keyframe_ops!r} must be an integer >= 1")
        if not (isinstance(keyframe_seconds, int | float) and math.isfinite(keyframe_seconds)):
            raise ValueError(f"keyframe_seconds={keyframe_seconds!r} must be a finite number")
        if keyframe_seconds <= 0:
            raise ValueError(f"keyframe_seconds={keyframe_seconds} must be > 0")
        self._writer = RecordingWriter(fh)
        self._session = session
        self._created = float(created)
        self._meta = dict(meta or {})
        self._models = models
        self._keyframe_ops = keyframe_ops
        self._keyframe_seconds = float(keyframe_seconds)
        self._recorder = recorder
        self._embedded: set[str] = set()
        self.scene: Scene = EMPTY_SCENE
        self.seq = 0
        self.started = False
        self._start_seq = 0
        self._t0 = 0.0
        self._since_keyframe = 0
        self._keyframe_ts = 0.0
        self._last_ts = 0.0
        self.keyframes = 0

    @property
    def ops(self) -> int:
        return self.seq - self._start_seq

    def start(self, t0: float, scene: Scene = EMPTY_SCENE, seq: int = 0) -> None:
        """Write the header (position 0 is server time ``t0``) and, when the recording does not
        start from the empty scene, the models of ``scene`` and its keyframe at ``seq``."""
        if self.started:
            raise RuntimeError("the recorder has started already")
        if seq < 0 or (seq == 0 and scene is not EMPTY_SCENE):
            raise ValueError(f"seq={seq}: a recording starts from the empty scene or a seq >= 1")
        header = Header(
            session=self._session,
            created=self._created,
            meta=self._meta,
            t0=float(t0),
            start_seq=seq,
            recorder=self._recorder,
            keyframe_ops=self._keyframe_ops,
            keyframe_seconds=self._keyframe_seconds,
        )
        self._writer.header(header)
        self.started = True
        self.scene, self.seq, self._start_seq = scene, seq, seq
        self._t0 = self._keyframe_ts = self._last_ts = float(t0)
        for sha in sorted(scene.models):
            self._embed(sha, seq)
        if seq:
            self._writer.keyframe(seq, float(t0), scene)
            self.keyframes += 1

    def _embed(self, sha: str, seq: int) -> None:
        if sha in self._embedded:
            return
        data = self._models(sha)
        if data is None:
            raise RecordingError(f"model {sha} (used at seq {seq}) is not available to embed")
        self._writer.model(sha, data)
        self._embedded.add(sha)

    def add(self, seq: int, ts: float, data: bytes) -> None:
        """Append one logged record (its bytes as stored). Raises RecordingError, writing
        nothing, if it is not the next seq or does not apply to the recorded scene."""
        if not self.started:
            raise RuntimeError("call start() before add()")
        if seq != self.seq + 1:
            raise RecordingError(f"record seq {seq} does not follow seq {self.seq}")
        try:
            record = msgpack.unpackb(data, raw=False)
            scene = apply(self.scene, record)
        except OpRejected as exc:
            raise RecordingError(f"logged op seq {seq} does not apply: {exc}") from exc
        except (ValueError, TypeError, msgpack.UnpackException) as exc:
            raise RecordingError(f"logged op seq {seq} is not a msgpack record: {exc}") from exc
        if record["seq"] != seq or record["ts"] != ts:
            raise RecordingError(
                f"logged op seq {seq} says seq {record['seq']} / ts {record['ts']}, "
                f"its log row says seq {seq} / ts {ts}"
            )
        if record["type"] == "node.add":
            self._embed(record["model"], seq)
        self._writer.op(seq, ts, data)
        self.scene, self.seq, self._last_ts = scene, seq, ts
        self._since_keyframe += 1
        if (
            self._since_keyframe >= self._keyframe_ops
            or ts - self._keyframe_ts >= self._keyframe_seconds
        ):
            self._keyframe()

    def _keyframe(self) -> None:
        self._writer.keyframe(self.seq, self._last_ts, self.scene)
        self.keyframes += 1
        self._since_keyframe = 0
        self._keyframe_ts = self._last_ts

    def flush(self) -> None:
        self._writer.flush()

    def close(self) -> RecordingSummary:
        """Write a last keyframe (if ops followed the previous one) and the index."""
        if not self.started:
            raise RuntimeError("call start() before close()")
        if not self._writer.closed:
            if self._since_keyframe:
                self._keyframe()
            self._writer.index()
            self._writer.flush()
        return RecordingSummary(
            session=self._session,
            ops=self.ops,
            first_seq=self._start_seq + 1,
            last_seq=self.seq,
            keyframes=self.keyframes,
            models=len(self._embedded),
            bytes=self._writer.offset,
            duration=self._last_ts - self._t0,
        )


# -- from a store -------------------------------------------------------------------------------


async def export_store(
    store: OpLog,
    session: str,
    fh: BinaryIO,
    models: ModelSource,
    *,
    keyframe_ops: int = DEFAULT_KEYFRAME_OPS,
    keyframe_seconds: float = DEFAULT_KEYFRAME_SECONDS,
) -> RecordingSummary:
    """Write every record the store holds for ``session`` (from seq 1) to ``fh``.

    Position 0 is the first record's server time (the session's creation time if it has none).
    Raises RecordingError for an unknown session, a missing model or a record that does not
    apply.
    """
    info = await store.get_session(session)
    if info is None:
        raise RecordingError(f"session {session!r} is not in the store")
    recorder = Recorder(
        fh,
        session=session,
        created=info.created,
        meta=info.meta,
        models=models,
        keyframe_ops=keyframe_ops,
        keyframe_seconds=keyframe_seconds,
    )
    records = await store.read(session, 0, READ_BATCH)
    recorder.start(records[0].ts if records else info.created)
    while records:
        for record in records:
            recorder.add(record.seq, record.ts, record.data)
        records = await store.read(session, recorder.seq, READ_BATCH)
    return recorder.close()


def _data_dir_store(data_dir: str | Path) -> tuple[SqliteOpLog, ModelSource]:
    from session.models import ModelStore

    data_dir = Path(data_dir)
    db = data_dir / "session.db"
    if not db.is_file():
        # Checked first: opening a store would create an empty database at a mistyped path.
        raise RecordingError(f"{db} does not exist: --data must be a server's data dir")
    return SqliteOpLog(db), ModelStore(data_dir / "models").read


async def export_data_dir(
    data_dir: str | Path,
    session: str,
    out: str | Path,
    *,
    keyframe_ops: int = DEFAULT_KEYFRAME_OPS,
    keyframe_seconds: float = DEFAULT_KEYFRAME_SECONDS,
) -> RecordingSummary:
    """Export a session of a server's data dir (running or stopped) to the file ``out``.

    The file is written under a temporary name and renamed when complete, so a failed export
    leaves nothing behind at ``out``.
    """
    store, models = _data_dir_store(data_dir)
    # The store is read asynchronously while the file is written, and atomic_write takes a
    # synchronous writer: the recording is built in memory (as open_replay holds it) first.
    buffer = io.BytesIO()
    try:
        summary = await export_store(
            store,
            session,
            buffer,
            models,
            keyframe_ops=keyframe_ops,
            keyframe_seconds=keyframe_seconds,
        )
    finally:
        await store.close()
    atomic_write(out, buffer.getvalue())
    return summary


# -- live ---------------------------------------------------------------------------------------


async def _scene_at_head(store: OpLog, session: str) -> tuple[Scene, int, float]:
    """The committed scene at the store's head, from the latest snapshot and the records after
    it (docs/protocol.md §12 gives the snapshot format)."""
    scene, seq, ts = EMPTY_SCENE, 0, 0.0
    snap = await store.latest_snapshot(session)
    if snap is not None:
        blob = msgpack.unpackb(snap.data, raw=False)
        if not isinstance(blob, dict) or blob.get("v") != 1:
            raise RecordingError(f"snapshot at seq {snap.seq} has an unknown format")
        scene, seq, ts = scene_from_wire(blob["scene"]), snap.seq, float(blob["ts"])
    while records := await store.read(session, seq, READ_BATCH):
        for record in records:
            try:
                scene = apply(scene, msgpack.unpackb(record.data, raw=False))
            except OpRejected as exc:
                raise RecordingError(f"logged op seq {record.seq} does not apply: {exc}") from exc
            seq, ts = record.seq, record.ts
    return scene, seq, ts


async def record_live(
    store: OpLog,
    session: str,
    fh: BinaryIO,
    models: ModelSource,
    stop: asyncio.Event,
    *,
    from_head: bool = False,
    poll: float = 0.25,
    keyframe_ops: int = DEFAULT_KEYFRAME_OPS,
    keyframe_seconds: float = DEFAULT_KEYFRAME_SECONDS,
    on_batch: Callable[[Recorder], None] | None = None,
) -> RecordingSummary:
    """Record a session while it happens, until ``stop`` is set; then write the index.

    Args:
        store: the session's op log (e.g. a running server's data dir store).
        session: session id.
        fh: binary file for the recording; flushed after every batch of records.
        models: .lat bytes by sha256.
        stop: set it to finish: records durable by then are written, then the index.
        from_head: start at the store's current head (a keyframe of the scene there) instead of
            at seq 1.
        poll: seconds between reads of the store when nothing new arrived.
        on_batch: called after each flushed batch (progress reports, tests).
    """
    info = await store.get_session(session)
    if info is None:
        raise RecordingError(f"session {session!r} is not in the store")
    recorder = Recorder(
        fh,
        session=session,
        created=info.created,
        meta=info.meta,
        models=models,
        keyframe_ops=keyframe_ops,
        keyframe_seconds=keyframe_seconds,
    )
    if from_head:
        scene, seq, ts = await _scene_at_head(store, session)
        recorder.start(ts if seq else info.created, scene, seq)
        recorder.flush()
    while True:
        finishing = stop.is_set()
        records = await store.read(session, recorder.seq, READ_BATCH)
        if records:
            if not recorder.started:
                recorder.start(records[0].ts)
            for record in records:
                recorder.add(record.seq, record.ts, record.data)
            recorder.flush()
            if on_batch is not None:
                on_batch(recorder)
            continue
        if finishing:
            break
        with contextlib.suppress(TimeoutError):
            await asyncio.wait_for(stop.wait(), poll)
    if not recorder.started:
        recorder.start(info.created)
    return recorder.close()


async def record_live_data_dir(
    data_dir: str | Path, session: str, out: str | Path, stop: asyncio.Event, **options: Any
) -> RecordingSummary:
    """:func:`record_live` on a server's data dir, writing ``out`` in place (so a recording cut
    short by a crash is still readable up to its last complete record)."""
    store, models = _data_dir_store(data_dir)
    try:
        with Path(out).open("wb") as fh:
            return await record_live(store, session, fh, models, stop, **options)
    finally:
        await store.close()
