"""A live session ("room"): the sequencer, the group committer and the fan-out.

Life of a client op (all on the event loop, no await until the commit):
1. ``ops.validate`` (shape), ``scene.authorize`` (role from the scene), exactly-once check on
   (participant, client id, client seq);
2. stamp: ``seq`` = head + 1, ``ts`` = server clock (never decreasing), ``by``, ``client``,
   ``cseq``, plus server-derived fields from the op type's stamp hook (``model_info`` for
   node.add, ``at`` for playback);
3. ``scene.apply_validated`` on the head scene; a rejection goes back to the sender as an error
   naming its cseq and changes nothing;
4. the record is encoded once and queued for the committer.

The committer appends everything queued since its last commit in one store call (group commit;
the SQLite store also merges concurrent rooms into one transaction), then publishes: the records
go out in ``ops`` frames whose bytes are shared by all connections, then the acks. Nothing is
sent to any client before it is durable, so every client only ever sees ops that survive a crash,
and a resend after reconnect is acked with the original seq.
"""

from __future__ import annotations

import asyncio
import contextlib
import itertools
import logging
from collections import deque
from collections.abc import Callable, Mapping
from dataclasses import dataclass, field

import msgpack

from session import ops as ops_mod
from session.clock import Clock
from session.connection import Connection
from session.ops import SERVER_AUTHOR, OpRejected
from session.optype import EPHEMERAL_KINDS, OP_TYPES, StampContext, permissions
from session.protocol import (
    CLOSE_FORBIDDEN,
    CLOSE_GOING_AWAY,
    FATAL_CLOSE_CODES,
    PROTOCOL_VERSION,
    encode_frame,
    encode_record,
    error_frame,
    ops_frame,
    snapshot_frame,
)
from session.scene import (
    EMPTY_SCENE,
    Scene,
    apply,
    apply_validated,
    authorize,
    encode_scene,
    role_of,
    scene_from_wire,
    scene_to_wire,
)
from session.store import LogRecord, OpLog, OrderError, StoreError, StoreUnavailable

log = logging.getLogger("lattice.session")

DEDUP_WINDOW = 1024  # client seqs remembered per client; clients keep fewer unacked ops
OPS_FRAME_BYTES = 128 * 1024  # split published batches into ops frames of about this size
SNAPSHOT_VERSION = 1


@dataclass(frozen=True)
class RoomConfig:
    """snapshot_every_ops / snapshot_every_s: write a snapshot after this many committed ops, or
    this long after the last one if anything changed. ring_ops: committed records kept in memory
    for resume; an older resume point gets a snapshot instead."""

    snapshot_every_ops: int = 2000
    snapshot_every_s: float = 10.0
    ring_ops: int = 10_000
    play_lead: float = ops_mod.PLAY_LEAD


@dataclass(frozen=True, slots=True)
class RoomStatistics:
    session: str
    epoch: int
    head: int
    committed: int
    connections: int
    online: int
    ops_sequenced: int
    ops_rejected: int
    commits: int
    largest_batch: int
    pending: int
    peak_pending: int
    ring: int
    snapshots_written: int
    last_snapshot_seq: int


@dataclass(slots=True)
class _Window:
    """Exactly-once state of one (participant, client id): accepted cseq -> seq, newest last."""

    last: int = 0
    committed_last: int = 0
    accepted: dict[int, int] = field(default_factory=dict)

    def accept(self, cseq: int, seq: int) -> None:
        self.accepted[cseq] = seq
        if cseq > self.last:
            self.last = cseq
        floor = self.last - DEDUP_WINDOW
        while self.accepted:
            oldest = next(iter(self.accepted))
            if oldest > floor:
                break
            del self.accepted[oldest]


@dataclass(slots=True)
class _Pending:
    record: LogRecord
    scene: Scene
    kind: str
    key: tuple[str, str, int] | None
    ack: tuple[Connection, int] | None
    target: str | None  # participant of a kick


#: A server resource an op refers to, by kind and id: ``resource("model", sha256)`` -> the
#: model's counts, or None when the server does not have it.
Resources = Callable[[str, str], "Mapping | None"]


class RoomClosed(Exception):
    """The room stopped (shutdown or store failure); the client should reconnect."""


class Room:
    """The authoritative state of one session and its connections.

    Create with :meth:`open`, which loads the latest snapshot and the log tail and takes the
    writer epoch (fencing any older writer of the session).

    Args:
        session: session id.
        store: the op log.
        clock: server clock (op timestamps, playback scheduling).
        resource: looks up what ops refer to for their stamp hooks (:data:`Resources`), e.g.
            ``("model", sha256)`` -> ``{"n_vertices", "n_edges", "n_patches"}`` or None.
        config: snapshot and ring settings.
    """

    def __init__(
        self,
        session: str,
        store: OpLog,
        clock: Clock,
        resource: Resources,
        config: RoomConfig,
    ) -> None:
        self.session = session
        self.store = store
        self.clock = clock
        self.config = config
        self._resource = resource
        self.epoch = 0
        self.scene: Scene = EMPTY_SCENE  # head: includes sequenced, not yet durable ops
        self.committed_scene: Scene = EMPTY_SCENE
        self.head = 0
        self.committed = 0
        self.connections: set[Connection] = set()
        # Who is connected, per participant: (node, connection key) pairs, so that a room that
        # sequences for several processes (session.cluster) counts theirs too.
        self._presence: dict[str, set[tuple[str, str]]] = {}
        # The newest frame of each sticky ephemeral kind per sender, for late joiners.
        self._sticky: dict[tuple[str, str], bytes] = {}
        self._windows: dict[tuple[str, str], _Window] = {}
        self._waiting_acks: dict[int, list[tuple[Connection, int]]] = {}
        self._ring: deque[tuple[int, bytes]] = deque(maxlen=config.ring_ops)
        self._pending: list[_Pending] = []
        self._wake = asyncio.Event()
        self._commit_waiters: list[tuple[int, asyncio.Future]] = []
        self._last_ts = 0.0
        self._committed_ts = 0.0
        self._closing = False
        self.failed: BaseException | None = None
        self.outage: BaseException | None = None  # the store is unreachable (edits paused)
        self._committer: asyncio.Task | None = None
        self._snapshot_task: asyncio.Task | None = None
        self._snapshot_cache: tuple[int, bytes] | None = None
        self._last_snapshot_seq = 0
        self._last_snapshot_time = 0.0
        self._ops_sequenced = 0
        self._ops_rejected = 0
        self._commits = 0
        self._largest_batch = 0
        self._peak_pending = 0
        self._snapshots_written = 0

    # -- loading ----------------------------------------------------------------------------------
    @classmethod
    async def open(
        cls,
        session: str,
        store: OpLog,
        clock: Clock,
        resource: Resources,
        config: RoomConfig | None = None,
    ) -> Room:
        """Load a session from the store and become its writer. Raises SessionNotFound."""
        room = cls(session, store, clock, resource, config or RoomConfig())
        await room._load()
        return room

    async def _load(self) -> None:
        self.epoch = await self.store.acquire(self.session)
        await self._load_state()
        self._start_sequencing()

    async def _load_state(self) -> None:
        """The committed scene from the latest snapshot and the log after it."""
        scene = EMPTY_SCENE
        seq = 0
        snap = await self.store.latest_snapshot(self.session)
        if snap is not None:
            blob = msgpack.unpackb(snap.data, raw=False, strict_map_key=False)
            if blob.get("v") != SNAPSHOT_VERSION:
                raise StoreError(f"snapshot version {blob.get('v')!r} is not supported")
            scene = scene_from_wire(blob["scene"])
            seq = snap.seq
            self._last_ts = float(blob["ts"])
            for by, client, last, accepted in blob["clients"]:
                window = _Window(last, last, {int(c): int(s) for c, s in accepted})
                self._windows[(by, client)] = window
        self.scene = self.committed_scene = scene
        self.head = self.committed = seq
        self._last_snapshot_seq = snap.seq if snap is not None else 0
        self._last_snapshot_time = self.clock.now()
        while True:
            records = await self.store.read(self.session, self.committed, 5000)
            if not records:
                break
            self.scene = self.committed_scene = self._apply_logged(records)
            self.head = self.committed
        self._committed_ts = self._last_ts

    def _apply_logged(self, records: list[LogRecord]) -> Scene:
        """Apply committed records read from the log to the committed scene (exactly-once
        windows and resume ring follow); returns the new committed scene."""
        scene = self.committed_scene
        for record in records:
            op = msgpack.unpackb(record.data, raw=False)
            try:
                scene = apply(scene, op)
            except OpRejected as exc:
                raise StoreError(
                    f"session {self.session!r}: logged op {record.seq} does not apply: {exc}"
                ) from exc
            self._last_ts = max(self._last_ts, record.ts)
            self._note_accepted(op, record.seq, committed=True)
            self._ring.append((record.seq, record.data))
            self.committed = record.seq
        return scene

    def _start_sequencing(self) -> None:
        """Become the session's sequencer: start the committer. Nobody is connected to a
        freshly opened room: anyone the log says is online left when the previous server
        stopped."""
        self._committer = asyncio.create_task(self._commit_loop(), name=f"commit:{self.session}")
        for pid, person in sorted(self.scene.participants.items()):
            if person.online and not self._presence.get(pid):
                self.submit_system({"type": "participant.leave", "participant": pid})

    def _note_accepted(self, op: dict, seq: int, *, committed: bool) -> None:
        client, cseq = op.get("client"), op.get("cseq")
        if client is None or cseq is None:
            return
        window = self._windows.setdefault((op["by"], client), _Window())
        window.accept(cseq, seq)
        if committed:
            window.committed_last = max(window.committed_last, cseq)

    # -- sequencing -------------------------------------------------------------------------------
    def _stamp(self, op: dict, by: str, client: str | None, cseq: int | None) -> dict:
        ts = max(self.clock.now(), self._last_ts)
        record = dict(op)
        stamp = OP_TYPES[op["type"]].stamp
        if stamp is not None:
            stamp(record, StampContext(ts, self.config.play_lead, self._resource))
        record["seq"] = self.head + 1
        record["ts"] = ts
        record["by"] = by
        record["client"] = client
        record["cseq"] = cseq
        return record

    def sequence(
        self,
        bare: object,
        by: str,
        client: str | None = None,
        cseq: int | None = None,
        ack: tuple[Connection, int] | None = None,
        *,
        system: bool = False,
    ) -> int:
        """Validate, authorize, stamp and apply one op from ``by``; returns its seq.

        The op becomes durable (and is published) with the next commit; ``ack`` is the
        connection and cseq to acknowledge then. ``system`` marks the server's own ops (by
        SERVER_AUTHOR), which are not authorised. Raises OpRejected (nothing changed). Callers
        that are not connections (benchmarks, replay) use :meth:`wait_committed`.
        """
        if self._closing or self.failed is not None:
            raise OpRejected("unavailable", "the session is shutting down; resend after reconnect")
        if self.outage is not None and not system:
            raise OpRejected(
                "unavailable", "the session's store is unreachable; edits wait until it is back"
            )
        op = ops_mod.validate(bare, stamped=False)
        if not system:
            authorize(self.scene, by, op)
        record = self._stamp(op, by, client, cseq)
        scene = apply_validated(self.scene, record)
        data = encode_record(record)
        seq = record["seq"]
        self.scene = scene
        self.head = seq
        self._last_ts = record["ts"]
        self._ops_sequenced += 1
        self._note_accepted(record, seq, committed=False)
        key = None if client is None or cseq is None else (by, client, cseq)
        target = record["participant"] if OP_TYPES[op["type"]].evicts else None
        self._pending.append(
            _Pending(LogRecord(seq, record["ts"], data), scene, op["type"], key, ack, target)
        )
        self._peak_pending = max(self._peak_pending, len(self._pending))
        self._wake.set()
        return seq

    def submit_system(self, bare: dict) -> int:
        """Sequence an op authored by the server itself (joins, leaves, demo setup)."""
        return self.sequence(bare, SERVER_AUTHOR, system=True)

    def offer(
        self,
        participant: str,
        client: str,
        cseq: int,
        bare: object,
        ack: tuple[Connection, int] | None = None,
    ) -> tuple[int, bool]:
        """Sequence a client's op exactly once; returns (seq, duplicate).

        A (participant, client, cseq) seen before returns its original seq with duplicate=True
        and changes nothing; a cseq more than DEDUP_WINDOW behind the client's newest raises
        OpRejected("stale"). A rejected op is not remembered, so a resend is evaluated again
        (it was never applied). Other rejections as :meth:`sequence`.
        """
        window = self._windows.get((participant, client))
        if window is not None:
            seq = window.accepted.get(cseq)
            if seq is not None:
                return seq, True
            if cseq <= window.last - DEDUP_WINDOW:
                raise OpRejected(
                    "stale",
                    f"cseq={cseq} is more than {DEDUP_WINDOW} behind this client's newest op "
                    f"{window.last}; its outcome is no longer known",
                )
        return self.sequence(bare, participant, client, cseq, ack), False

    def submit(self, conn: Connection, cseq: object, bare: object) -> None:
        """Handle one client ``op`` frame: sequence it, or answer a duplicate or a rejection."""
        pid, client = conn.participant, conn.client_id
        assert pid is not None and client is not None
        if self._closing or self.failed is not None:
            return  # unanswered on purpose: the client resends it to the next server
        try:
            cseq = ops_mod.read_int(cseq, "cseq", 1)
        except OpRejected as exc:
            conn.ops_rejected += 1
            conn.send_control(error_frame(exc.code, exc.message, frame="op"))
            return
        try:
            seq, duplicate = self.offer(pid, client, cseq, bare, (conn, cseq))
        except OpRejected as exc:
            self._ops_rejected += 1
            conn.ops_rejected += 1
            conn.send_control(error_frame(exc.code, exc.message, cseq=cseq))
            return
        if duplicate:
            self._ack_duplicate(conn, cseq, seq)
        else:
            conn.ops_accepted += 1

    def _ack_duplicate(self, conn: Connection, cseq: int, seq: int) -> None:
        if seq <= self.committed:
            conn.send_control(encode_frame({"t": "ack", "cseq": cseq, "seq": seq, "dup": True}))
            conn.acks_sent += 1
        else:
            self._waiting_acks.setdefault(seq, []).append((conn, cseq))

    # -- committing -------------------------------------------------------------------------------
    async def _commit_loop(self) -> None:
        while True:
            if not self._pending:
                if self._closing:
                    return
                self._wake.clear()
                await self._wake.wait()
                continue
            batch, self._pending = self._pending, []
            try:
                await self._append_durably(batch)
            except StoreError as exc:
                self._fail(exc)
                return
            self._publish(batch)
            self._maybe_snapshot()

    async def _append_durably(self, batch: list[_Pending]) -> None:
        """Append a batch, waiting out an unreachable store: the room then refuses new ops
        (``unavailable``) and keeps serving what it has, and retries with backoff. An append
        whose answer was lost may have landed: the store's head tells."""
        records = [p.record for p in batch]
        delay = 0.1
        uncertain = False
        while True:
            try:
                await self.store.append(self.session, self.epoch, records)
                break
            except StoreUnavailable as exc:
                if self.outage is None:
                    log.warning(
                        "session %s: store unreachable, edits paused: %s", self.session, exc
                    )
                self.outage = exc
                uncertain = True
                await asyncio.sleep(delay)
                delay = min(5.0, delay * 2)
            except OrderError:
                info = None if not uncertain else await self.store.get_session(self.session)
                if info is None or info.head < records[-1].seq:
                    raise
                break  # the append that seemed lost had landed
        if self.outage is not None:
            log.warning("session %s: store reachable again", self.session)
            self.outage = None

    def _publish(self, batch: list[_Pending]) -> None:
        self.committed = batch[-1].record.seq
        self.committed_scene = batch[-1].scene
        self._committed_ts = batch[-1].record.ts
        self._commits += 1
        self._largest_batch = max(self._largest_batch, len(batch))
        for p in batch:
            self._ring.append((p.record.seq, p.record.data))
            if p.key is not None:
                window = self._windows.get(p.key[:2])
                if window is not None:
                    window.committed_last = max(window.committed_last, p.key[2])
        frames = _ops_frames(p.record.data for p in batch)
        for conn in list(self.connections):
            for frame in frames:
                conn.send_ops(frame)
        for p in batch:
            seq = p.record.seq
            if p.ack is not None:
                conn, cseq = p.ack
                conn.send_control(encode_frame({"t": "ack", "cseq": cseq, "seq": seq}))
                conn.acks_sent += 1
            for conn, cseq in self._waiting_acks.pop(seq, ()):
                conn.send_control(encode_frame({"t": "ack", "cseq": cseq, "seq": seq, "dup": True}))
                conn.acks_sent += 1
            if p.target is not None:
                for conn in list(self.connections):
                    if conn.participant == p.target:
                        conn.send_control(
                            error_frame("kicked", "a host removed you from this session")
                        )
                        conn.close_soon(CLOSE_FORBIDDEN, "kicked")
        self._snapshot_cache = None
        self._notify_committed()
        self._published(batch)

    def _published(self, batch: list[_Pending]) -> None:
        """After a batch went out (a hook for session.cluster, which tells other processes)."""

    def _notify_committed(self) -> None:
        if not self._commit_waiters:
            return
        waiting, self._commit_waiters = self._commit_waiters, []
        for seq, future in waiting:
            if future.done():
                continue
            if self.failed is not None:
                future.set_exception(RoomClosed(str(self.failed)))
            elif seq <= self.committed:
                future.set_result(None)
            else:
                self._commit_waiters.append((seq, future))

    async def wait_committed(self, seq: int) -> None:
        """Wait until ``seq`` is durable (benchmarks, demo setup); RoomClosed if the room fails."""
        if self.failed is not None:
            raise RoomClosed(str(self.failed))
        if seq <= self.committed:
            return
        future = asyncio.get_running_loop().create_future()
        self._commit_waiters.append((seq, future))
        await future

    def _maybe_snapshot(self) -> None:
        if self._snapshot_task is not None and not self._snapshot_task.done():
            return
        due = self.committed - self._last_snapshot_seq >= self.config.snapshot_every_ops or (
            self.committed > self._last_snapshot_seq
            and self.clock.now() - self._last_snapshot_time >= self.config.snapshot_every_s
        )
        if due:
            self._snapshot_task = asyncio.get_running_loop().create_task(self._write_snapshot())

    def _snapshot_blob(self) -> tuple[int, bytes]:
        seq = self.committed
        clients = [
            [by, client, w.committed_last, [[c, s] for c, s in w.accepted.items() if s <= seq]]
            for (by, client), w in sorted(self._windows.items())
            if w.committed_last > 0
        ]
        blob = {
            "v": SNAPSHOT_VERSION,
            "scene": scene_to_wire(self.committed_scene),
            "clients": clients,
            "ts": self._committed_ts,
        }
        return seq, msgpack.packb(blob, use_bin_type=True)

    async def _write_snapshot(self) -> None:
        seq, data = self._snapshot_blob()
        try:
            await self.store.put_snapshot(self.session, self.epoch, seq, data)
        except StoreUnavailable:
            return  # the next one will be due at once: nothing is lost but trimming
        except StoreError as exc:
            self._fail(exc)
            return
        self._last_snapshot_seq = seq
        self._last_snapshot_time = self.clock.now()
        self._snapshots_written += 1

    def _fail(self, exc: BaseException) -> None:
        log.error("session %s: store failed, closing the room: %s", self.session, exc)
        self.failed = exc
        self._closing = True
        for conn in list(self.connections):
            conn.send_control(error_frame("unavailable", "the session's store failed; reconnect"))
            conn.close_soon(CLOSE_GOING_AWAY, "store failure")
        self._notify_committed()

    # -- connections ------------------------------------------------------------------------------
    def snapshot_frame(self) -> bytes:
        """The snapshot frame of the committed scene (cached per committed seq)."""
        cached = self._snapshot_cache
        if cached is None or cached[0] != self.committed:
            data = snapshot_frame(self.epoch, self.committed, encode_scene(self.committed_scene))
            cached = self._snapshot_cache = (self.committed, data)
        return cached[1]

    def effective_role(self, participant: str, token_role: str) -> str | None:
        """The role a joining participant gets: the scene's if known (None if kicked)."""
        if participant in self.scene.participants:
            return role_of(self.scene, participant)
        return token_role

    async def admit(
        self, conn: Connection, name: str, token_role: str, resume: tuple[int, int] | None
    ) -> None:
        """:meth:`attach`, as the WebSocket endpoint calls it (a room that sequences in another
        process waits for that process here)."""
        self.attach(conn, name, token_role, resume)

    def attach(
        self, conn: Connection, name: str, token_role: str, resume: tuple[int, int] | None
    ) -> None:
        """Register a connection that passed hello; queue welcome and snapshot or tail.

        Raises OpRejected("forbidden") if the participant was kicked, or RoomClosed.
        """
        if self._closing or self.failed is not None:
            raise RoomClosed("the session is shutting down")
        pid = conn.participant
        assert pid is not None
        role = self.arrive(pid, name, token_role, (LOCAL, _key_of(conn)))
        self.welcome(conn, role, resume)

    def arrive(self, pid: str, name: str, token_role: str, where: tuple[str, str]) -> str:
        """Count a connection of ``pid`` at ``where`` (node, connection key); the participant
        joins (a server op) when it is their first. Returns their role; OpRejected if kicked."""
        role = self.effective_role(pid, token_role)
        if role is None:
            raise OpRejected("forbidden", f"participant {pid!r} was kicked from this session")
        present = self._presence.setdefault(pid, set())
        person = self.scene.participants.get(pid)
        if not present or person is None or not person.online:
            self.submit_system(
                {"type": "participant.join", "participant": pid, "name": name, "role": role}
            )
        present.add(where)
        return role

    def depart(self, pid: str, where: tuple[str, str]) -> None:
        """Forget a connection of ``pid``; the participant leaves when it was their last."""
        present = self._presence.get(pid)
        if present is None:
            return
        present.discard(where)
        if present:
            return
        del self._presence[pid]
        for key in [key for key in self._sticky if key[0] == pid]:
            del self._sticky[key]
        person = self.scene.participants.get(pid)
        if person is not None and person.online and not self._closing and self.failed is None:
            self.submit_system({"type": "participant.leave", "participant": pid})

    def welcome(self, conn: Connection, role: str, resume: tuple[int, int] | None) -> None:
        """Queue the welcome and the snapshot or the resumed tail; register the connection."""
        pid = conn.participant
        assert pid is not None
        ring_first = self._ring[0][0] if self._ring else self.committed + 1
        tail_ok = (
            resume is not None
            and resume[0] == self.epoch
            and ring_first - 1 <= resume[1] <= self.committed
        )
        conn.send_control(
            encode_frame(
                {
                    "t": "welcome",
                    "v": PROTOCOL_VERSION,
                    "session": self.session,
                    "participant": pid,
                    "role": role,
                    "epoch": self.epoch,
                    "head": self.head,  # includes this participant's join
                    "server_time": self.clock.now(),
                    "mode": "resume" if tail_ok else "snapshot",
                    "limits": conn.limits.to_wire(),
                    "permissions": permissions(),
                    "fatal_close_codes": list(FATAL_CLOSE_CODES),
                }
            )
        )
        conn.snapshot = self.snapshot_frame
        conn.role = lambda: role_of(self.scene, pid)
        if tail_ok:
            assert resume is not None
            start = resume[1] - ring_first + 1
            for frame in _ops_frames(d for _, d in itertools.islice(self._ring, start, None)):
                conn.send_ops(frame)
        else:
            conn.send_snapshot(resync=False)
        self.connections.add(conn)

    def detach(self, conn: Connection) -> None:
        """Unregister a connection; the participant leaves when their last connection goes."""
        if conn not in self.connections:
            return
        self.connections.discard(conn)
        assert conn.participant is not None
        self.depart(conn.participant, (LOCAL, _key_of(conn)))

    def send_presence(self, conn: Connection) -> None:
        """Queue for a joining connection the newest sticky ephemeral frame (camera,
        follow, following) of every other participant online, so that it shows the presenter's
        view at once instead of at the presenter's next move."""
        for (sender, kind), data in self._sticky.items():
            if sender != conn.participant:
                conn.send_ephemeral((sender, kind, None), data)

    def ephemeral(self, conn: Connection, frame: dict) -> None:
        """Validate, stamp and fan out one ephemeral frame to every other connection."""
        pid = conn.participant
        assert pid is not None
        payload = ops_mod.validate_ephemeral(frame)
        role = role_of(self.scene, pid)
        kind = EPHEMERAL_KINDS[payload["kind"]]
        if role is None or role not in kind.roles:
            raise OpRejected("forbidden", f"role {role} may not send ephemeral {kind.name}")
        if kind.check is not None:
            kind.check(self.scene, payload)
        out = {"t": "eph", "by": pid, "ts": self.clock.now(), **payload}
        if "ct" in frame:
            out["ct"] = ops_mod.read_float(frame["ct"], "ct")
        data = encode_frame(out)
        key = (pid, kind.name, None if kind.key is None else payload[kind.key])
        self.fan_out_ephemeral(key, data, conn)

    def fan_out_ephemeral(self, key: tuple, data: bytes, sender: Connection | None) -> None:
        """Queue an ephemeral frame on every connection but its sender's."""
        if EPHEMERAL_KINDS[key[1]].sticky:
            self._sticky[(key[0], key[1])] = data
        for other in self.connections:
            if other is not sender:
                other.send_ephemeral(key, data)

    # -- shutdown ---------------------------------------------------------------------------------
    async def close(self) -> None:
        """Commit what is queued, write a final snapshot, close connections (GOING_AWAY)."""
        self._closing = True
        self._wake.set()
        if self._committer is not None:
            with contextlib.suppress(asyncio.CancelledError):
                await self._committer
        if self._snapshot_task is not None:
            with contextlib.suppress(asyncio.CancelledError):
                await self._snapshot_task
        if self.failed is None and self.committed > self._last_snapshot_seq:
            await self._write_snapshot()
        for conn in list(self.connections):
            conn.close_soon(CLOSE_GOING_AWAY, "server shutting down")
        self._notify_committed()

    def statistics(self) -> RoomStatistics:
        return RoomStatistics(
            session=self.session,
            epoch=self.epoch,
            head=self.head,
            committed=self.committed,
            connections=len(self.connections),
            online=len(self._presence),
            ops_sequenced=self._ops_sequenced,
            ops_rejected=self._ops_rejected,
            commits=self._commits,
            largest_batch=self._largest_batch,
            pending=len(self._pending),
            peak_pending=self._peak_pending,
            ring=len(self._ring),
            snapshots_written=self._snapshots_written,
            last_snapshot_seq=self._last_snapshot_seq,
        )


#: The node of this process's own connections in presence keys (a cluster names its nodes).
LOCAL = "local"


def _key_of(conn: Connection) -> str:
    return format(id(conn), "x")


def _ops_frames(records) -> list[bytes]:
    """``ops`` frames of about OPS_FRAME_BYTES each, in order, from encoded records."""
    frames: list[bytes] = []
    chunk: list[bytes] = []
    size = 0
    for data in records:
        chunk.append(data)
        size += len(data)
        if size >= OPS_FRAME_BYTES:
            frames.append(ops_frame(chunk))
            chunk, size = [], 0
    if chunk:
        frames.append(ops_frame(chunk))
    return frames
