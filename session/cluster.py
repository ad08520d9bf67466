"""Several server processes on one Redis: one owner per session, the others follow it.

Every process that has clients of a session holds a :class:`ClusterRoom` for it. The one that
holds the session's lease (session.store_redis) is its **owner**: it sequences, applies and
appends every op exactly as a single server's Room does, and the Lua append refuses it as soon
as another process has taken the lease with a newer epoch. Every other process is a
**follower**: it mirrors the session from its stream (a blocking XREAD of the appended records)
and fans the records out to its own clients, so a client sees no difference.

What a follower's clients send goes to the owner through the session's inbox stream
(``P:{S}:inbox``): ops (with participant, client id and cseq, so the owner's exactly-once windows
apply), and arrivals and departures (presence is counted per process and connection, so a
participant connected to two processes stays online while either holds them). A forwarded op is
acked by the follower when its record appears in the stream; what has no record (a rejection, a
duplicate, an arrival of someone already online) comes back on the session's outcome stream
(``P:{S}:out``), addressed to the process that asked. Ephemeral frames cross processes on a
pub/sub channel per session: losing one is harmless.

Failover: a follower checks the lease every ``lease_ms / 4``; when it has lapsed (the owner died
or is paused), the follower takes it with the next epoch, catches up with the stream, and
becomes the owner. It resends the ops it had forwarded and not seen acked (the exactly-once
windows, kept in snapshots and rebuilt from the log, make that safe), every other follower
resends its arrivals to the new owner, and every client gets a snapshot with the new epoch.
Participants the log shows online whom no process re-announces within two lease periods leave.
A process that finds it lost its lease (a renewal or an append refused) closes the room; its
clients reconnect and resend, with nothing acked lost.
"""

from __future__ import annotations

import asyncio
import contextlib
import logging
from collections.abc import Mapping
from typing import Any

import msgpack

from session import ops as ops_mod
from session.clock import Clock
from session.connection import Connection
from session.ops import OpRejected
from session.protocol import CLOSE_FORBIDDEN, CLOSE_GOING_AWAY, encode_frame, error_frame
from session.room import (
    LOCAL,
    Resources,
    Room,
    RoomClosed,
    RoomConfig,
    _key_of,
    _ops_frames,
    _Pending,
)
from session.store import FencedError, StoreError, StoreUnavailable
from session.store_redis import LeaseHeld, RedisOpLog, record_of_entry

log = logging.getLogger("lattice.session")

ARRIVAL_TIMEOUT = 10.0  # seconds a follower waits for the owner to count a new connection
NODE_TTL_MS = 3000  # a process's liveness key; renewed three times as often


class ClusterNode:
    """One process's part in the cluster: its name, its liveness key, the pub/sub connection
    that carries ephemeral frames between processes, and its rooms."""

    def __init__(self, store: RedisOpLog, clock: Clock) -> None:
        self.store = store
        self.client = store.client
        self.name = store.node
        self.clock = clock
        self.rooms: dict[str, ClusterRoom] = {}
        self._pubsub = self.client.pubsub(ignore_subscribe_messages=True)
        self._tasks: list[asyncio.Task] = []
        self._closed = False

    def node_key(self, node: str) -> str:
        return f"{self.store.prefix}:node:{node}"

    def channel(self, session: str) -> str:
        return f"{self.store.prefix}:{{{session}}}:eph"

    async def start(self) -> None:
        await self._beat()
        self._tasks = [
            asyncio.create_task(self._heartbeat(), name="cluster-heartbeat"),
            asyncio.create_task(self._listen(), name="cluster-eph"),
        ]

    async def _beat(self) -> None:
        await self.client.set(self.node_key(self.name), b"1", px=NODE_TTL_MS)

    async def _heartbeat(self) -> None:
        while not self._closed:
            await asyncio.sleep(NODE_TTL_MS / 3000)
            with contextlib.suppress(Exception):  # Redis away: the key lapses, as it should
                await self._beat()

    async def alive(self, nodes: set[str]) -> set[str]:
        """Which of ``nodes`` still renew their liveness key."""
        if not nodes:
            return set()
        names = sorted(nodes)
        found = await self.client.exists(*[self.node_key(n) for n in names])
        if found == len(names):
            return set(names)
        pipe = self.client.pipeline(transaction=False)
        for name in names:
            pipe.exists(self.node_key(name))
        return {n for n, ok in zip(names, await pipe.execute(), strict=True) if ok}

    async def subscribe(self, room: ClusterRoom) -> None:
        self.rooms[room.session] = room
        await self._pubsub.subscribe(self.channel(room.session))

    async def unsubscribe(self, room: ClusterRoom) -> None:
        if self.rooms.get(room.session) is room:
            del self.rooms[room.session]
        with contextlib.suppress(Exception):
            await self._pubsub.unsubscribe(self.channel(room.session))

    async def publish(self, session: str, key: tuple, data: bytes) -> None:
        payload = msgpack.packb([self.name, list(key), data], use_bin_type=True)
        with contextlib.suppress(Exception):  # ephemeral: a lost frame is harmless
            await self.client.publish(self.channel(session), payload)

    async def _listen(self) -> None:
        while not self._closed:
            if not self._pubsub.subscribed:
                await asyncio.sleep(0.05)
                continue
            try:
                message = await self._pubsub.get_message(timeout=1.0)
            except Exception:  # reconnecting: the rooms resubscribe when Redis is back
                await asyncio.sleep(0.5)
                continue
            if message is None or message.get("type") != "message":
                continue
            session = message["channel"].decode().split("{", 1)[1].rsplit("}", 1)[0]
            room = self.rooms.get(session)
            node, key, data = msgpack.unpackb(message["data"], raw=False)
            if room is not None and node != self.name:
                room.fan_out_ephemeral(tuple(key), data, None)

    async def close(self) -> None:
        self._closed = True
        await _finish(self._tasks, timeout=1.5)
        with contextlib.suppress(Exception):
            await self._pubsub.aclose()
        with contextlib.suppress(Exception):
            await self.client.delete(self.node_key(self.name))


class ClusterRoom(Room):
    """A Room that owns its session in the cluster or follows the process that does (module
    docstring). Open with :meth:`open_in`."""

    def __init__(
        self,
        session: str,
        store: RedisOpLog,
        clock: Clock,
        resource: Resources,
        config: RoomConfig,
        node: ClusterNode,
    ) -> None:
        super().__init__(session, store, clock, resource, config)
        self.redis: RedisOpLog = store
        self.node = node
        self.owner = False
        self._tasks: list[asyncio.Task] = []
        # follower: ops forwarded and not yet acked, (pid, client, cseq) -> (conn, cseq, op)
        self._forwarded: dict[tuple[str, str, int], tuple[Connection, int, Any]] = {}
        # follower: connections waiting for the owner to count them, key -> (conn, answer)
        self._arrivals: dict[str, tuple[Connection, asyncio.Future]] = {}
        # what each connection announced on arrival, key -> (pid, name, token role)
        self._announced: dict[str, tuple[str, str, str]] = {}
        self._seq_waiters: list[tuple[int, asyncio.Future]] = []
        # owner: outcomes owed to other processes once a seq commits
        self._owed: dict[int, list[dict]] = {}
        self._grace_until = 0.0
        self._out_cursor = b"$"

    @classmethod
    async def open_in(
        cls,
        session: str,
        store: RedisOpLog,
        clock: Clock,
        resource: Resources,
        config: RoomConfig,
        node: ClusterNode,
    ) -> ClusterRoom:
        room = cls(session, store, clock, resource, config, node)
        last = await store.client.xrevrange(room._key("out"), count=1)
        room._out_cursor = last[0][0] if last else b"0-0"
        try:
            room.epoch = await store.acquire(session)
            room.owner = True
        except LeaseHeld:
            info = await store.get_session(session)
            assert info is not None
            room.epoch = info.epoch
        await room._load_state()
        await node.subscribe(room)
        if room.owner:
            room._become_owner()
        else:
            room._tasks = [
                asyncio.create_task(room._follow(), name=f"follow:{session}"),
                asyncio.create_task(room._watch_lease(), name=f"lease-watch:{session}"),
            ]
        return room

    # -- both -------------------------------------------------------------------------------
    def _key(self, part: str) -> str:
        return self.redis.key(self.session, part)

    def fan_out_ephemeral(self, key: tuple, data: bytes, sender: Connection | None) -> None:
        super().fan_out_ephemeral(key, data, sender)
        if sender is not None:
            asyncio.get_running_loop().create_task(self.node.publish(self.session, key, data))

    async def admit(
        self, conn: Connection, name: str, token_role: str, resume: tuple[int, int] | None
    ) -> None:
        if self.owner:
            self.attach(conn, name, token_role, resume)
            return
        pid = conn.participant
        assert pid is not None
        if self._closing or self.failed is not None:
            raise RoomClosed("the session is shutting down")
        if self.effective_role(pid, token_role) is None:
            raise OpRejected("forbidden", f"participant {pid!r} was kicked from this session")
        key = _key_of(conn)
        answer = asyncio.get_running_loop().create_future()
        self._arrivals[key] = (conn, answer)  # announced again if the owner changes meanwhile
        self._announced[key] = (pid, name, token_role)
        try:
            await self._send_inbox(
                {"k": "arrive", "p": pid, "name": name, "role": token_role, "x": key}
            )
            outcome = await asyncio.wait_for(answer, ARRIVAL_TIMEOUT)
            if outcome["k"] == "refused":
                raise OpRejected(outcome["code"], outcome["msg"])
            await self._wait_committed_seq(int(outcome["seq"]))
        except (TimeoutError, StoreError) as exc:
            self._announced.pop(key, None)
            raise RoomClosed(f"the session's owner does not answer: {exc}") from exc
        except OpRejected:
            self._announced.pop(key, None)
            raise
        finally:
            self._arrivals.pop(key, None)
        self.welcome(conn, outcome["role"], resume)

    def detach(self, conn: Connection) -> None:
        key = _key_of(conn)
        announced = self._announced.pop(key, None)
        if self.owner:
            super().detach(conn)
            return
        self.connections.discard(conn)
        if announced is not None:
            asyncio.get_running_loop().create_task(self._depart_remote(announced[0], key))

    async def _depart_remote(self, pid: str, key: str) -> None:
        with contextlib.suppress(StoreError):  # the owner's sweep notices a dead process
            await self._send_inbox({"k": "depart", "p": pid, "x": key})

    def submit(self, conn: Connection, cseq: object, bare: object) -> None:
        if self.owner:
            super().submit(conn, cseq, bare)
            return
        pid, client = conn.participant, conn.client_id
        assert pid is not None and client is not None
        try:
            cseq = ops_mod.read_int(cseq, "cseq", 1)
            ops_mod.validate(bare, stamped=False)  # shape here; roles at the owner
        except OpRejected as exc:
            conn.ops_rejected += 1
            frame = {"cseq": cseq} if isinstance(cseq, int) else {"frame": "op"}
            conn.send_control(error_frame(exc.code, exc.message, **frame))
            return
        if self._closing or self.failed is not None:
            return  # unanswered: the client resends to the next server
        self._forwarded[(pid, client, cseq)] = (conn, cseq, bare)
        conn.ops_accepted += 1
        asyncio.get_running_loop().create_task(self._forward(pid, client, cseq, bare))

    async def _forward(self, pid: str, client: str, cseq: int, bare: Any) -> None:
        """Put a client's op in the owner's inbox, retrying while Redis is away (the op is
        not acked meanwhile; a takeover resends it anyway)."""
        op = msgpack.packb(bare, use_bin_type=True)
        delay = 0.1
        while (pid, client, cseq) in self._forwarded and not self.owner and not self._closing:
            try:
                await self._send_inbox({"k": "op", "p": pid, "c": client, "q": cseq, "o": op})
                return
            except StoreError:
                await asyncio.sleep(delay)
                delay = min(5.0, delay * 2)

    async def _send_inbox(self, entry: dict) -> None:
        fields = {k: v if isinstance(v, bytes) else str(v) for k, v in entry.items()}
        fields["n"] = self.node.name
        try:
            await self.redis.client.xadd(self._key("inbox"), fields)
        except Exception as exc:
            raise StoreUnavailable(f"Redis is unreachable: {exc}") from exc

    async def _wait_committed_seq(self, seq: int) -> None:
        if seq <= self.committed:
            return
        future = asyncio.get_running_loop().create_future()
        self._seq_waiters.append((seq, future))
        await future

    def _release_seq_waiters(self) -> None:
        waiting, self._seq_waiters = self._seq_waiters, []
        for seq, future in waiting:
            if future.done():
                continue
            if seq <= self.committed:
                future.set_result(None)
            else:
                self._seq_waiters.append((seq, future))

    # -- follower ---------------------------------------------------------------------------
    async def _follow(self) -> None:
        """Mirror the stream and read the outcomes addressed to this process."""
        client = self.redis.client
        delay = 0.1
        while not self.owner and not self._closing:
            try:
                reply = await client.xread(
                    {self._key("log"): f"{self.committed}-0", self._key("out"): self._out_cursor},
                    count=1000,
                    block=250,
                )
                delay = 0.1
            except asyncio.CancelledError:
                raise
            except Exception as exc:
                log.warning("session %s: following: %s", self.session, exc)
                await asyncio.sleep(delay)
                delay = min(5.0, delay * 2)
                continue
            for stream, entries in sorted(reply or (), key=lambda r: not r[0].endswith(b":log")):
                if stream.endswith(b":log"):
                    self._mirror([record_of_entry(e) for e in entries])
                else:
                    self._out_cursor = entries[-1][0]
                    for _, fields in entries:
                        self._outcome(fields)

    def _mirror(self, records: list) -> None:
        records = [r for r in records if r.seq > self.committed]
        if not records:
            return
        self.committed_scene = self._apply_logged(records)
        self.scene = self.committed_scene
        self.head = self.committed
        self._committed_ts = self._last_ts
        frames = _ops_frames(r.data for r in records)
        for conn in list(self.connections):
            for frame in frames:
                conn.send_ops(frame)
        for record in records:
            op = msgpack.unpackb(record.data, raw=False)
            key = (op.get("by"), op.get("client"), op.get("cseq"))
            forwarded = self._forwarded.pop(key, None)  # type: ignore[arg-type]
            if forwarded is not None:
                conn, cseq, _ = forwarded
                conn.send_control(encode_frame({"t": "ack", "cseq": cseq, "seq": record.seq}))
                conn.acks_sent += 1
            if op["type"] == "participant.kick":
                for conn in list(self.connections):
                    if conn.participant == op["participant"]:
                        conn.send_control(
                            error_frame("kicked", "a host removed you from this session")
                        )
                        conn.close_soon(CLOSE_FORBIDDEN, "kicked")
        self._snapshot_cache = None
        self._notify_committed()
        self._release_seq_waiters()

    def _outcome(self, fields: Mapping[bytes, bytes]) -> None:
        entry = {k.decode(): v.decode() for k, v in fields.items()}
        if entry.get("n") != self.node.name:
            return
        kind = entry["k"]
        if kind in ("joined", "refused"):
            waiting = self._arrivals.get(entry["x"])
            if waiting is not None and not waiting[1].done():
                waiting[1].set_result(entry)
            return
        key = (entry["p"], entry["c"], int(entry["q"]))
        forwarded = self._forwarded.pop(key, None)
        if forwarded is None:
            return
        conn, cseq, _ = forwarded
        if kind == "dup":
            seq = int(entry["seq"]) if entry.get("seq") else None
            conn.send_control(encode_frame({"t": "ack", "cseq": cseq, "seq": seq, "dup": True}))
            conn.acks_sent += 1
        else:
            conn.ops_rejected += 1
            conn.send_control(error_frame(entry["code"], entry["msg"], cseq=cseq))

    async def _watch_lease(self) -> None:
        """Take the session over when its owner's lease lapses; follow a new owner's epoch."""
        interval = self.redis.lease_ms / 4000
        while not self.owner and not self._closing:
            await asyncio.sleep(interval)
            try:
                holder = await self.redis.owner(self.session)
                if holder is None:
                    epoch = await self.redis.acquire(self.session)
                    await self._promote(epoch)
                    return
                epoch = int(holder.rsplit(":", 1)[1])
                if epoch != self.epoch:
                    await self._new_owner(epoch)
            except LeaseHeld:
                continue  # another follower was quicker
            except asyncio.CancelledError:
                raise
            except Exception as exc:
                log.warning("session %s: watching the lease: %s", self.session, exc)

    async def _new_owner(self, epoch: int) -> None:
        """Another process took over: tell it who is here, resend what it may not have, and
        give every client the new epoch."""
        self.epoch = epoch
        for key, (pid, name, role) in list(self._announced.items()):
            with contextlib.suppress(StoreError):
                await self._send_inbox(
                    {"k": "arrive", "p": pid, "name": name, "role": role, "x": key}
                )
        for conn in list(self.connections):
            conn.send_snapshot()
        for (pid, client, cseq), (_, _, bare) in list(self._forwarded.items()):
            await self._forward(pid, client, cseq, bare)

    async def _promote(self, epoch: int) -> None:
        """Become the owner: catch up with the stream, then sequence."""
        log.warning("session %s: taking over as owner at epoch %d", self.session, epoch)
        self.owner = True  # ends the follower's loops
        await _finish(self._tasks, timeout=1.0)
        self.owner = False
        self.epoch = epoch
        while True:
            records = await self.redis.read(self.session, self.committed, 5000)
            if not records:
                break
            self._mirror(records)
        self.owner = True
        for key, (pid, _, _) in self._announced.items():
            self._presence.setdefault(pid, set()).add((LOCAL, key))
        self._become_owner()
        for key, (_, answer) in list(self._arrivals.items()):
            pid, name, role = self._announced[key]
            try:
                role = self.arrive(pid, name, role, (LOCAL, key))
                outcome = {"k": "joined", "seq": self.head, "role": role}
            except OpRejected as exc:
                outcome = {"k": "refused", "code": exc.code, "msg": exc.message}
            if not answer.done():
                answer.set_result(outcome)
        forwarded, self._forwarded = self._forwarded, {}
        for (pid, client, cseq), (conn, _, bare) in forwarded.items():
            self.submit_as(conn, pid, client, cseq, bare)
        for conn in list(self.connections):
            conn.send_snapshot()

    def submit_as(self, conn: Connection, pid: str, client: str, cseq: int, bare: Any) -> None:
        """Offer an op on behalf of a local connection (a forwarded one after a takeover)."""
        try:
            seq, duplicate = self.offer(pid, client, cseq, bare, (conn, cseq))
        except OpRejected as exc:
            conn.send_control(error_frame(exc.code, exc.message, cseq=cseq))
            return
        if duplicate:
            self._ack_duplicate(conn, cseq, seq)

    # -- owner ------------------------------------------------------------------------------
    def _become_owner(self) -> None:
        self.scene = self.committed_scene
        self.head = self.committed
        self._last_ts = max(self._last_ts, self._committed_ts)
        self._grace_until = self.clock.now() + 2 * self.redis.lease_ms / 1000
        self._committer = asyncio.create_task(self._commit_loop(), name=f"commit:{self.session}")
        self._tasks = [
            asyncio.create_task(self._renew_lease(), name=f"lease:{self.session}"),
            asyncio.create_task(self._read_inbox(), name=f"inbox:{self.session}"),
            asyncio.create_task(self._sweep(), name=f"sweep:{self.session}"),
        ]

    async def _renew_lease(self) -> None:
        interval = self.redis.lease_ms / 3000
        while not self._closing:
            await asyncio.sleep(interval)
            try:
                kept = await self.redis.renew(self.session, self.epoch)
            except StoreUnavailable:
                continue  # Redis away: the append that follows will tell if the lease is lost
            if not kept:
                self._fail(FencedError(f"session {self.session!r}: the lease was taken over"))
                return

    async def _read_inbox(self) -> None:
        client = self.redis.client
        cursor = b"0-0"  # what an old owner left unread is read again: exactly-once holds
        delay = 0.1
        while not self._closing and self.failed is None:
            try:
                reply = await client.xread({self._key("inbox"): cursor}, count=500, block=250)
                delay = 0.1
            except asyncio.CancelledError:
                raise
            except Exception as exc:
                log.warning("session %s: reading the inbox: %s", self.session, exc)
                await asyncio.sleep(delay)
                delay = min(5.0, delay * 2)
                continue
            if not reply:
                continue
            entries = reply[0][1]
            cursor = entries[-1][0]
            for _, fields in entries:
                self._inbox_entry({k.decode(): v for k, v in fields.items()})
            with contextlib.suppress(Exception):
                await client.xtrim(self._key("inbox"), minid=_next_id(cursor))

    def _inbox_entry(self, entry: dict[str, bytes]) -> None:
        node = entry["n"].decode()
        kind = entry["k"].decode()
        pid = entry["p"].decode()
        if kind == "op":
            client, cseq = entry["c"].decode(), int(entry["q"])
            bare = msgpack.unpackb(entry["o"], raw=False)
            reply = {"n": node, "p": pid, "c": client, "q": cseq}
            try:
                seq, duplicate = self.offer(pid, client, cseq, bare)
            except OpRejected as exc:
                self._ops_rejected += 1
                self._tell({**reply, "k": "rej", "code": exc.code, "msg": exc.message})
                return
            if duplicate:
                self._owe(seq, {**reply, "k": "dup", "seq": seq})
        elif kind == "arrive":
            where = (node, entry["x"].decode())
            try:
                role = self.arrive(pid, entry["name"].decode(), entry["role"].decode(), where)
            except OpRejected as exc:
                self._tell({"n": node, "x": where[1], "k": "refused", "code": exc.code,
                            "msg": exc.message})  # fmt: skip
                return
            self._owe(self.head, {"n": node, "x": where[1], "k": "joined", "seq": self.head,
                                  "role": role})  # fmt: skip
        elif kind == "depart":
            self.depart(pid, (node, entry["x"].decode()))

    def _owe(self, seq: int, outcome: dict) -> None:
        if seq <= self.committed:
            self._tell(outcome)
        else:
            self._owed.setdefault(seq, []).append(outcome)

    def _tell(self, outcome: dict) -> None:
        fields = {k: str(v) for k, v in outcome.items()}
        asyncio.get_running_loop().create_task(self._xadd_out(fields))

    async def _xadd_out(self, fields: dict) -> None:
        with contextlib.suppress(Exception):  # the asker times out and asks again
            await self.redis.client.xadd(self._key("out"), fields, maxlen=10_000, approximate=True)

    def _published(self, batch: list[_Pending]) -> None:
        for seq in [s for s in self._owed if s <= self.committed]:
            for outcome in self._owed.pop(seq):
                self._tell(outcome)

    async def _sweep(self) -> None:
        """Processes that stopped renewing their liveness key have left, and so have the
        participants nobody re-announced after a takeover."""
        while not self._closing and self.failed is None:
            await asyncio.sleep(self.redis.lease_ms / 1000)
            nodes = {n for present in self._presence.values() for n, _ in present if n != LOCAL}
            try:
                alive = await self.node.alive(nodes)
            except Exception:
                continue
            for pid, present in list(self._presence.items()):
                for where in [w for w in present if w[0] != LOCAL and w[0] not in alive]:
                    self.depart(pid, where)
            if self.clock.now() >= self._grace_until:
                for pid, person in sorted(self.scene.participants.items()):
                    if person.online and not self._presence.get(pid):
                        with contextlib.suppress(OpRejected):
                            self.submit_system({"type": "participant.leave", "participant": pid})

    async def close(self) -> None:
        # The loops end by themselves once _closing is set (their Redis reads block briefly);
        # cancelling redis-py in a blocking read can leave it waiting for ever.
        self._closing = True
        await _finish(self._tasks, timeout=self.redis.lease_ms / 1000 + 1.0)
        await self.node.unsubscribe(self)
        if self.owner:
            await super().close()
            with contextlib.suppress(StoreError):
                await self.redis.release(self.session, self.epoch)
        else:
            self._closing = True
            for conn in list(self.connections):
                conn.close_soon(CLOSE_GOING_AWAY, "server shutting down")


async def _finish(tasks: list[asyncio.Task], timeout: float) -> None:
    """Wait for tasks to end, cancelling those still running after ``timeout``."""
    pending = [t for t in tasks if t is not asyncio.current_task() and not t.done()]
    if not pending:
        return
    _, late = await asyncio.wait(pending, timeout=timeout)
    for task in late:
        task.cancel()
    if late:
        await asyncio.wait(late, timeout=1.0)


def _next_id(entry_id: bytes) -> str:
    ms, _, seq = entry_id.decode().partition("-")
    return f"{ms}-{int(seq) + 1}"
