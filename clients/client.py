"""SessionClient: an asyncio client of the session server with a local mirror of the scene.

The mirror is built with the same :func:`session.scene.apply` as the server, from the snapshot
and the ordered op stream, so ``client.scene_hash()`` equals the server's at the same seq. The
client is not optimistic: its own ops show up in the mirror when the server streams them back,
which happens before their ack (``await client.submit(op)`` returns with the op applied).

Reconnects are automatic, with full-jitter exponential backoff (``uniform(0, min(cap, base *
2**attempt))``); the client resumes from (epoch, last seq) and resends every unacked op with
its original client seq, which the server applies exactly once.

Frames are handled in the socket's data callback, not by a task woken per frame
(:class:`_DirectFrames`), and the liveness check costs nothing per frame: after
:data:`HEARTBEAT` s without a frame the client pings the server, and it reconnects when nothing
arrives within half that again.

Models are fetched once per sha256 over HTTP and tessellated locally at the client's level of
detail ``n`` (``lattice_core.round_mesh(mesh).tessellate(n)``), cached per (model, n) and per
node for lattice edits; changing ``n`` re-tessellates without downloading anything.

``SessionClient.from_player(player)`` is the same mirror without a transport: a
:class:`replay.player.Player` feeds it (its ops as ``op`` events, its jumps as ``snapshot``
events), models come from the recording, and :meth:`SessionClient.server_now` is the recorded
session's time at the player's position, so code written for a live session (the viewer, bots
that only watch) runs unchanged on a recording. It cannot send ops.
"""

from __future__ import annotations

import asyncio
import contextlib
import logging
import random
import secrets
from collections.abc import Callable, Coroutine
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any
from urllib.parse import parse_qs, urlsplit, urlunsplit

import aiohttp
import numpy as np

from session.clock import Clock, MonotonicClock
from session.ops import OpRejected, validate
from session.protocol import (
    CLOSE_FORBIDDEN,
    CLOSE_GOING_AWAY,
    CLOSE_NO_SESSION,
    CLOSE_PROTOCOL,
    CLOSE_UNAUTHORIZED,
    PROTOCOL_VERSION,
    FrameError,
    decode_server_frame,
    encode_frame,
)
from session.scene import EMPTY_SCENE, Node, Scene, apply, scene_from_wire, scene_hash

if TYPE_CHECKING:
    from clients.shared_scenes import SharedScenes
    from replay.player import Player

log = logging.getLogger("lattice.client")

MAX_IN_FLIGHT = 512  # unacked ops; below the server's dedup window of 1024
# Seconds without a frame from the server before the client pings it (see _check_alive).
HEARTBEAT = 20.0
FATAL_CLOSE_CODES = frozenset(
    {CLOSE_UNAUTHORIZED, CLOSE_PROTOCOL, CLOSE_FORBIDDEN, CLOSE_NO_SESSION}
)
EVENTS = ("op", "snapshot", "ephemeral", "error", "state")
_END = (
    aiohttp.WSMsgType.CLOSE,
    aiohttp.WSMsgType.CLOSING,
    aiohttp.WSMsgType.CLOSED,
    aiohttp.WSMsgType.ERROR,
)


class ClientRejected(Exception):
    """The server refused the connection for good (bad token, kicked, no such session)."""

    def __init__(self, code: str, message: str, close_code: int | None = None) -> None:
        super().__init__(f"{code}: {message}")
        self.code = code
        self.message = message
        self.close_code = close_code


class WouldBlock(Exception):
    """A ``_nowait`` call could not complete without waiting."""


@dataclass(frozen=True, slots=True)
class ClientStatistics:
    connected: bool
    session: str | None
    participant: str | None
    role: str | None
    epoch: int
    seq: int
    ops_applied: int
    snapshots: int
    pending: int
    acked: int
    rejected: int
    reconnects: int
    resumes: int
    gaps: int
    divergences: int
    frames_in: int
    bytes_in: int
    eph_received: int
    models_downloaded: int
    tessellations: int
    clock_offset: float
    best_rtt: float | None
    direct_delivery: bool  # frames are handled in the socket's data callback (_DirectFrames)


def parse_link(link: str) -> tuple[str, str | None]:
    """Split a join link ``http://HOST:PORT/join#token=T`` into (base http URL, token or None).

    Also accepts ``ws://HOST:PORT/ws``, a bare ``http://HOST:PORT`` and ``?token=T``.
    """
    parts = urlsplit(link)
    scheme = {"ws": "http", "wss": "https"}.get(parts.scheme, parts.scheme)
    if scheme not in ("http", "https") or not parts.netloc:
        raise ValueError(f"link={link!r} is not an http(s) or ws(s) URL")
    token = None
    for query in (parts.fragment, parts.query):
        values = parse_qs(query).get("token")
        if values:
            token = values[0]
            break
    return urlunsplit((scheme, parts.netloc, "", "", "")), token


class SessionClient:
    """Connect to one session and mirror its scene.

    Args:
        url: server base URL (``http://127.0.0.1:8765``), ws URL, or a join link (its token is
            used when ``token`` is None). None only with ``player``.
        token: join token, or a callable returning a fresh one for each (re)connect.
        player: mirror this replay player instead of a server (see :meth:`from_player`).
        client_id: exactly-once identity of this client's op stream (random by default).
        clock: time source for backoff and clock sync (injectable for tests).
        n: tessellation level of detail.
        reconnect: reconnect automatically after a dropped connection.
        backoff_base, backoff_cap: seconds; full-jitter exponential backoff.
        rng: random source of the backoff jitter (seed it for reproducible tests).
        shared: scenes shared with the other mirrors of this session in this process (bots):
            each op is then applied once for all of them (see :mod:`clients.shared_scenes`).
    """

    def __init__(
        self,
        url: str | None = None,
        token: str | Callable[[], str] | None = None,
        *,
        player: Player | None = None,
        client_id: str | None = None,
        clock: Clock | None = None,
        n: int = 8,
        reconnect: bool = True,
        backoff_base: float = 0.25,
        backoff_cap: float = 10.0,
        rng: random.Random | None = None,
        shared: SharedScenes | None = None,
    ) -> None:
        self._player = player
        self._shared = shared
        self._attached = False
        if player is not None:
            if url is not None or token is not None:
                raise ValueError("give a url (and token) or a player, not both")
            self.base_url = self.ws_url = ""
            self._token: str | Callable[[], str] = ""
        else:
            if url is None:
                raise ValueError("url is required (or player=)")
            base, link_token = parse_link(url)
            token = token if token is not None else link_token
            if token is None:
                raise ValueError("no token: pass token= or a join link with #token=")
            self.base_url = base
            self.ws_url = base.replace("http", "ws", 1) + "/ws"
            self._token = token
        self.client_id = client_id or "c-" + secrets.token_hex(8)
        self.clock = clock or MonotonicClock()
        self.n = n
        self.reconnect = reconnect
        self.backoff_base = backoff_base
        self.backoff_cap = backoff_cap
        self.rng = rng or random.Random()
        self.scene: Scene = EMPTY_SCENE
        self.seq = 0
        self.epoch: int | None = None
        self.session: str | None = None
        self.participant: str | None = None
        self.role: str | None = None
        self.error: ClientRejected | None = None
        self.presence: dict[tuple[str, str, str | None], dict] = {}
        self._ws: aiohttp.ClientWebSocketResponse | None = None
        self._http: aiohttp.ClientSession | None = None
        self._task: asyncio.Task | None = None
        self._closing = False
        self._next_cseq = 1
        self._pending: dict[int, tuple[dict, asyncio.Future]] = {}
        self._outcomes: dict[int, int | OpRejected | None] = {}  # newest outcomes by cseq
        self._head_target = 0
        self._awaiting_snapshot = False
        self._synced = asyncio.Event()
        self._changed = asyncio.Event()
        self._listeners: dict[str, list[Callable[..., Any]]] = {e: [] for e in EVENTS}
        self._last_error: tuple[str, str] | None = None
        self._welcomed = False
        self._heartbeat: asyncio.TimerHandle | None = None
        self._background: set[asyncio.Task] = set()
        self._direct: _DirectFrames | None = None
        self._ping_id = 0
        self._pings: dict[int, asyncio.Future] = {}
        self.clock_offset = 0.0
        self.best_rtt: float | None = None
        self._models: dict[str, Any] = {}
        self._model_locks: dict[str, asyncio.Lock] = {}
        self._base_tess: dict[tuple[str, int], Any] = {}
        self._node_tess: dict[str, tuple] = {}
        self._stats = dict.fromkeys(
            (
                "ops_applied",
                "snapshots",
                "acked",
                "rejected",
                "reconnects",
                "resumes",
                "gaps",
                "divergences",
                "frames_in",
                "bytes_in",
                "eph_received",
                "models_downloaded",
                "tessellations",
            ),
            0,
        )

    @classmethod
    def from_player(cls, player: Player, *, n: int = 8) -> SessionClient:
        """A client without a server whose mirror follows ``player`` (a
        :class:`replay.player.Player`): :meth:`connect` attaches it, and from then on every op
        the player applies arrives as an ``op`` event and every jump (seek, step back) as a
        ``snapshot`` event. Models come from the recording; :meth:`server_now` is the recorded
        time at the player's position; :meth:`send` raises OpRejected("forbidden")."""
        return cls(player=player, n=n, reconnect=False)

    @property
    def player(self) -> Player | None:
        """The replay player this client mirrors (None for a live session)."""
        return self._player

    # -- events -----------------------------------------------------------------------------------
    def on(self, event: str, callback: Callable[..., Any]) -> None:
        """Register a callback (sync, called on the event loop):

        ``op(record, scene)``, ``snapshot(scene)``, ``ephemeral(frame)``, ``error(code, message,
        frame)``, ``state(connected: bool)``.
        """
        if event not in self._listeners:
            raise ValueError(f"event={event!r} is not one of {', '.join(EVENTS)}")
        self._listeners[event].append(callback)

    def off(self, event: str, callback: Callable[..., Any]) -> None:
        """Remove a callback registered with :meth:`on` (no error if it is not registered)."""
        with contextlib.suppress(KeyError, ValueError):
            self._listeners[event].remove(callback)

    def _emit(self, event: str, *args: Any) -> None:
        for callback in self._listeners[event]:
            try:
                callback(*args)
            except Exception:  # a faulty callback must not break the mirror
                log.exception("%s callback failed", event)

    # -- lifecycle --------------------------------------------------------------------------------
    async def connect(self, *, timeout: float = 10.0) -> None:
        """Connect, join and wait until the mirror has caught up with the server.

        Raises ClientRejected if the server refuses the token or the session, TimeoutError if
        not synced within ``timeout`` seconds (the client keeps trying in the background).
        """
        if self._player is not None:
            self._attach_player()
            return
        if self._task is None:
            self._http = aiohttp.ClientSession()
            self._task = asyncio.create_task(self._run(), name=f"client:{self.client_id}")
        await self.wait_synced(timeout=timeout)

    async def close(self) -> None:
        """Say bye and stop; unacked ops fail with OpRejected("closed")."""
        self._closing = True
        if self._player is not None:
            self._detach_player()
        ws = self._ws
        if ws is not None and not ws.closed:
            with contextlib.suppress(ConnectionError, RuntimeError, aiohttp.ClientError):
                await ws.send_bytes(encode_frame({"t": "bye"}))
                await ws.close()
        if self._task is not None:
            self._task.cancel()
            with contextlib.suppress(asyncio.CancelledError):
                await self._task
        if self._http is not None:
            await self._http.close()
        self._fail_pending(OpRejected("closed", "the client was closed before the ack"))

    async def drop_connection(self) -> None:
        """Cut the socket without a bye (as a network failure would); the client resumes."""
        ws = self._ws
        if ws is not None:
            await ws.close(code=4999, message=b"dropped by client")

    @property
    def connected(self) -> bool:
        if self._player is not None:
            return self._attached
        return self._ws is not None and not self._ws.closed

    def _attach_player(self) -> None:
        player = self._player
        assert player is not None
        if self._attached:
            return
        self.session = player.recording.header.session
        self.role = "viewer"
        self.epoch = 0
        self._attached = True
        player.on("op", self._took_op)
        player.on("seek", self._player_jumped)
        self._replace_mirror(player.scene, player.seq)
        self._emit("state", True)

    def _detach_player(self) -> None:
        player = self._player
        if player is None or not self._attached:
            return
        player.off("op", self._took_op)
        player.off("seek", self._player_jumped)
        self._attached = False
        self._synced.clear()
        self._emit("state", False)

    def _player_jumped(self, scene: Scene, seq: int) -> None:
        self._replace_mirror(scene, seq)

    def _fail_pending(self, exc: Exception) -> None:
        for _, future in self._pending.values():
            if not future.done():
                _fail(future, exc)
        self._pending.clear()

    def _current_token(self) -> str:
        return self._token() if callable(self._token) else self._token

    async def _run(self) -> None:
        attempt = 0
        while not self._closing:
            try:
                welcomed = await self._session_once()
            except (aiohttp.ClientError, ConnectionError, OSError, TimeoutError) as exc:
                log.debug("connection failed: %s", exc)
                welcomed = False
            if self.error is not None:
                self._fail_pending(OpRejected(self.error.code, self.error.message))
                self._synced.set()  # wake waiters so they see the error
                return
            if self._closing:
                return
            if not self.reconnect:
                self._fail_pending(OpRejected("disconnected", "the connection was lost"))
                return
            attempt = 0 if welcomed else attempt + 1
            delay = self.rng.uniform(0.0, min(self.backoff_cap, self.backoff_base * 2**attempt))
            self._stats["reconnects"] += 1
            await asyncio.sleep(delay)

    async def _session_once(self) -> bool:
        """One connection's life; returns whether it got as far as welcome."""
        assert self._http is not None
        welcomed = False
        loop = asyncio.get_running_loop()
        async with self._http.ws_connect(self.ws_url, max_msg_size=0) as ws:
            self._ws = ws
            self._synced.clear()
            self._welcomed = False
            # Before hello, while nothing can be queued; it delivers once the loop below starts.
            direct = self._direct = _DirectFrames.install(ws, self._took_frame)
            resume = None if self.epoch is None else [self.epoch, self.seq]
            hello = {
                "t": "hello",
                "v": PROTOCOL_VERSION,
                "token": self._current_token(),
                "client": self.client_id,
                "resume": resume,
            }
            await ws.send_bytes(encode_frame(hello))
            for cseq in sorted(self._pending):
                op, _ = self._pending[cseq]
                await ws.send_bytes(encode_frame({"t": "op", "cseq": cseq, "op": op}))
            self._emit("state", True)
            frames = self._stats["frames_in"]
            self._heartbeat = loop.call_later(HEARTBEAT, self._check_alive, ws, frames, False)
            code = None
            try:
                # Once direct delivery has started, binary frames never reach this loop: it only
                # sees the close (aiohttp answers pings itself). It starts when the frames that
                # arrived before the loop (during the resends) have been read here, in order.
                while True:
                    if direct is not None and not direct.started:
                        direct.start()
                    msg = await ws.receive()
                    if msg.type == aiohttp.WSMsgType.CLOSE:
                        code = msg.data  # the frame's code; ws.close_code can say 1006 in a race
                    if msg.type in _END:
                        break
                    if msg.type == aiohttp.WSMsgType.BINARY:
                        self._took_frame(msg.data)
            finally:
                if direct is not None:
                    direct.stop()
                    self._direct = None
                if self._heartbeat is not None:
                    self._heartbeat.cancel()
                self._ws = None
                self._synced.clear()
                self._emit("state", False)
            welcomed = self._welcomed
            code = code or ws.close_code
        if code in FATAL_CLOSE_CODES and not self._closing:
            err_code, message = self._last_error or ("closed", f"closed with code {code}")
            self.error = ClientRejected(err_code, message, code)
        return welcomed

    def _check_alive(self, ws: aiohttp.ClientWebSocketResponse, seen: int, pinged: bool) -> None:
        """The heartbeat, at no cost per frame: a connection that read no frame for HEARTBEAT s
        is pinged (the server answers with a pong frame); one that then reads nothing for
        HEARTBEAT / 2 more is closed, and the client reconnects."""
        if ws is not self._ws or ws.closed:
            return
        loop = asyncio.get_running_loop()
        frames = self._stats["frames_in"]
        if frames != seen:
            handle = loop.call_later(HEARTBEAT, self._check_alive, ws, frames, False)
        elif not pinged:
            ping = encode_frame({"t": "ping", "ct": self.clock.now()})
            self._spawn(_send_quietly(ws, ping))
            handle = loop.call_later(HEARTBEAT / 2, self._check_alive, ws, frames, True)
        else:
            log.warning("no frame from the server %g s after a ping; reconnecting", HEARTBEAT / 2)
            self._spawn(ws.close(code=CLOSE_GOING_AWAY, message=b"no answer to a ping"))
            return
        self._heartbeat = handle

    def _spawn(self, coro: Coroutine[Any, Any, Any]) -> None:
        task = asyncio.get_running_loop().create_task(coro)
        self._background.add(task)  # the loop keeps only a weak reference
        task.add_done_callback(self._background.discard)

    # -- incoming frames --------------------------------------------------------------------------
    def _took_frame(self, data: bytes) -> None:
        """One binary message from the server (called from the protocol's data callback when
        the frames are delivered directly, else from the receive loop)."""
        stats = self._stats
        stats["frames_in"] += 1
        stats["bytes_in"] += len(data)
        try:
            frame = decode_server_frame(data)
        except FrameError as exc:
            log.warning("bad frame from server: %s", exc)
            return
        self._handle(frame)

    def _handle(self, frame: dict) -> None:
        kind = frame["t"]
        if kind == "eph":  # the bulk of the traffic: first
            self._stats["eph_received"] += 1
            self.presence[(frame["by"], frame["kind"], frame.get("node"))] = frame
            self._emit("ephemeral", frame)
        elif kind == "ops":
            self._apply_ops(frame["ops"])
        elif kind == "welcome":
            self._welcomed = True
            epoch = frame["epoch"]
            self.session = frame["session"]
            self.participant = frame["participant"]
            self.role = frame["role"]
            if frame["mode"] == "resume":
                self._stats["resumes"] += 1
            self._awaiting_snapshot = frame["mode"] == "snapshot"
            if not self._awaiting_snapshot:
                # A snapshot sets the epoch itself: until it arrives the mirror still belongs to
                # the old one, and a resume must say so.
                self.epoch = epoch
            self._head_target = frame["head"]
            self.clock_offset = frame["server_time"] - self.clock.now()
            self._check_synced()
        elif kind == "snapshot":
            self.epoch = frame["epoch"]
            self._awaiting_snapshot = False
            scene = scene_from_wire(frame["scene"])
            if self._shared is not None:
                scene = self._shared.intern(scene, frame["seq"])
            self._replace_mirror(scene, frame["seq"])
        elif kind == "ack":
            cseq = frame["cseq"]
            entry = self._pending.pop(cseq, None)
            seq = frame.get("seq")
            self._remember(cseq, seq)
            if entry is not None and not entry[1].done():
                entry[1].set_result(seq)
            self._stats["acked"] += 1
            self._changed.set()
        elif kind == "error":
            code, message = frame.get("code", "error"), frame.get("message", "")
            self._last_error = (code, message)
            cseq = frame.get("cseq")
            entry = self._pending.pop(cseq, None) if isinstance(cseq, int) else None
            if entry is not None:
                self._stats["rejected"] += 1
                error = OpRejected(code, message)
                self._remember(cseq, error)
                if not entry[1].done():
                    _fail(entry[1], error)
            self._emit("error", code, message, frame)
            self._changed.set()
        elif kind == "pong":
            future = self._pings.pop(frame.get("id"), None)
            if future is not None and not future.done():
                future.set_result((frame.get("ct"), frame["st"], self.clock.now()))

    def _remember(self, cseq: int, outcome: int | OpRejected | None) -> None:
        self._outcomes[cseq] = outcome
        if len(self._outcomes) > 4 * MAX_IN_FLIGHT:  # keep the newest outcomes only
            for old in list(self._outcomes)[: 2 * MAX_IN_FLIGHT]:
                del self._outcomes[old]

    def _apply_ops(self, records: list[dict]) -> None:
        for record in records:
            seq = record["seq"]
            if seq <= self.seq:
                continue  # already in the mirror (e.g. overlap after a resync)
            if seq != self.seq + 1:
                # A gap means a lost frame: never guess, ask for a fresh snapshot.
                self._stats["gaps"] += 1
                self._request_resync()
                return
            try:
                shared = self._shared
                scene = (apply if shared is None else shared.apply)(self.scene, record)
            except OpRejected as exc:
                # The server applied this record, so the mirror has diverged from it: never
                # keep a diverged mirror (nor die), count it and take a fresh snapshot.
                log.warning("record %d does not apply to the mirror (%s); resyncing", seq, exc)
                self._stats["divergences"] += 1
                self._request_resync()
                return
            self._took_op(record, scene)
        self._check_synced()

    def _took_op(self, record: dict, scene: Scene) -> None:
        """The mirror moved to ``scene``, the scene after ``record``."""
        self.scene = scene
        self.seq = record["seq"]
        self._stats["ops_applied"] += 1
        if record["type"].startswith("lattice.") or record["type"] == "node.remove":
            self._node_tess.pop(record["node"], None)
        self._emit("op", record, scene)
        self._changed.set()

    def _replace_mirror(self, scene: Scene, seq: int) -> None:
        """The mirror is replaced by ``scene`` at ``seq`` (a snapshot, or a replay's jump)."""
        self.scene = scene
        self.seq = seq
        self._stats["snapshots"] += 1
        self._node_tess.clear()
        self._emit("snapshot", scene)
        self._check_synced()

    def _request_resync(self) -> None:
        ws = self._ws
        if ws is not None and not ws.closed:
            self._awaiting_snapshot = True
            asyncio.get_running_loop().create_task(ws.send_bytes(encode_frame({"t": "resync"})))

    def _check_synced(self) -> None:
        if self.connected and not self._awaiting_snapshot and self.seq >= self._head_target:
            self._synced.set()
        self._changed.set()

    # -- sending ----------------------------------------------------------------------------------
    def send(self, op: dict) -> int:
        """Queue one durable op and return its client seq (no waiting, no I/O here).

        The op is validated locally first (OpRejected, nothing queued). Raises WouldBlock when
        MAX_IN_FLIGHT ops are unacked.
        """
        op = _plain(validate(op, stamped=False))
        if self._player is not None:
            raise OpRejected("forbidden", "this client replays a recording; it cannot send ops")
        if len(self._pending) >= MAX_IN_FLIGHT:
            raise WouldBlock(f"{MAX_IN_FLIGHT} ops are waiting for their ack")
        if self.error is not None:
            raise self.error
        cseq = self._next_cseq
        self._next_cseq += 1
        future = asyncio.get_running_loop().create_future()
        self._pending[cseq] = (op, future)
        ws = self._ws
        if ws is not None and not ws.closed:
            asyncio.get_running_loop().create_task(
                _send_quietly(ws, encode_frame({"t": "op", "cseq": cseq, "op": op}))
            )
        return cseq

    async def submit(self, op: dict) -> int:
        """Send an op and wait for its ack; returns its seq (None for an acked duplicate whose
        seq the server no longer knows). The mirror already contains the op when this returns.

        Raises OpRejected with the server's code and message.
        """
        while len(self._pending) >= MAX_IN_FLIGHT:
            self._changed.clear()
            await self._changed.wait()
        return await self.wait_acked(self.send(op))

    async def wait_acked(self, cseq: int) -> int:
        """Wait for the ack of ``cseq``; returns its seq or raises OpRejected."""
        if cseq in self._outcomes:
            return self.acked_nowait(cseq)
        entry = self._pending.get(cseq)
        if entry is None:
            raise KeyError(f"cseq={cseq} was never sent or its outcome was already consumed")
        return await asyncio.shield(entry[1])

    def acked_nowait(self, cseq: int) -> int:
        """The seq of an acked op (OpRejected if it was rejected); WouldBlock while pending."""
        if cseq not in self._outcomes:
            raise WouldBlock(f"cseq={cseq} is not acked yet")
        outcome = self._outcomes[cseq]
        if isinstance(outcome, OpRejected):
            raise outcome
        return outcome

    def send_ephemeral(self, kind: str, **fields: Any) -> bool:
        """Send a presence/drag frame if connected; returns False when it was not sent."""
        ws = self._ws
        if ws is None or ws.closed:
            return False
        asyncio.get_running_loop().create_task(
            _send_quietly(ws, encode_frame({"t": "eph", "kind": kind, **fields}))
        )
        return True

    def request_snapshot(self) -> None:
        """Ask the server for a fresh snapshot (e.g. after comparing hashes)."""
        self._request_resync()

    # -- waiting ----------------------------------------------------------------------------------
    async def wait_synced(self, *, timeout: float | None = None) -> None:
        """Wait until connected, caught up with the server's head at join, and (re)sent ops
        are acked. Raises ClientRejected if the server refused the client."""
        async with asyncio.timeout(timeout):
            while True:
                if self.error is not None:
                    raise self.error
                if self._synced.is_set() and self.connected:
                    if not self._pending:
                        return
                    self._changed.clear()
                    await self._changed.wait()
                    continue
                if self._task is not None and self._task.done():
                    raise ClientRejected("disconnected", "the connection was lost", None)
                if self._synced.is_set():
                    # The socket closed but the reader has not noticed yet: let it run, so that
                    # it clears the flag, instead of spinning on an event that is still set.
                    await asyncio.sleep(0)
                    continue
                await self._synced.wait()
                if self.error is not None:
                    raise self.error

    async def wait_seq(self, seq: int, *, timeout: float | None = None) -> None:
        """Wait until the mirror has applied ``seq``."""
        async with asyncio.timeout(timeout):
            while self.seq < seq:
                if self.error is not None:
                    raise self.error
                self._changed.clear()
                await self._changed.wait()

    # -- clock ------------------------------------------------------------------------------------
    async def sync_clock(self, samples: int = 8, *, timeout: float = 2.0) -> float:
        """Estimate server time - local time from ``samples`` pings, keeping the lowest round
        trip (its error is at most half that round trip). Returns and stores the offset.
        A replay client has no server clock to sync: it returns 0."""
        if self._player is not None:
            return 0.0
        best: tuple[float, float] | None = None
        for _ in range(samples):
            ws = self._ws
            if ws is None or ws.closed:
                raise ConnectionError("not connected")
            self._ping_id += 1
            future = asyncio.get_running_loop().create_future()
            self._pings[self._ping_id] = future
            sent = self.clock.now()
            await ws.send_bytes(encode_frame({"t": "ping", "id": self._ping_id, "ct": sent}))
            _, server_time, received = await asyncio.wait_for(future, timeout)
            rtt = received - sent
            if best is None or rtt < best[0]:
                best = (rtt, server_time - (sent + rtt / 2.0))
        assert best is not None
        self.best_rtt, self.clock_offset = best
        return self.clock_offset

    def server_now(self) -> float:
        """Estimated current server time (a replay client: the recorded session's time at the
        player's position)."""
        if self._player is not None:
            return self._player.recorded_time()
        return self.clock.now() + self.clock_offset

    # -- state ------------------------------------------------------------------------------------
    def scene_hash(self) -> str:
        return scene_hash(self.scene)

    async def server_state(self) -> dict:
        """GET /api/sessions/{session}: the server's committed seq and scene hash (a replay
        client: the player's seq and scene hash)."""
        if self._player is not None:
            return {"session": self.session, "seq": self.seq, "hash": self.scene_hash()}
        return await self._get_json(f"/api/sessions/{self.session}")

    async def _get_json(self, path: str) -> dict:
        assert self._http is not None
        headers = {"Authorization": f"Bearer {self._current_token()}"}
        async with self._http.get(self.base_url + path, headers=headers) as resp:
            resp.raise_for_status()
            return await resp.json()

    async def download(self, path: str) -> bytes:
        """GET ``path`` (e.g. ``/api/replays/{sha256}``) from the server with this client's
        token; raises aiohttp.ClientResponseError for an error status."""
        if self._http is None:
            raise ConnectionError("this client has no server connection")
        headers = {"Authorization": f"Bearer {self._current_token()}"}
        async with self._http.get(self.base_url + path, headers=headers) as resp:
            resp.raise_for_status()
            return await resp.read()

    def statistics(self) -> ClientStatistics:
        s = self._stats
        return ClientStatistics(
            connected=self.connected,
            session=self.session,
            participant=self.participant,
            role=self.role,
            epoch=self.epoch or 0,
            seq=self.seq,
            ops_applied=s["ops_applied"],
            snapshots=s["snapshots"],
            pending=len(self._pending),
            acked=s["acked"],
            rejected=s["rejected"],
            reconnects=s["reconnects"],
            resumes=s["resumes"],
            gaps=s["gaps"],
            divergences=s["divergences"],
            frames_in=s["frames_in"],
            bytes_in=s["bytes_in"],
            eph_received=s["eph_received"],
            models_downloaded=s["models_downloaded"],
            tessellations=s["tessellations"],
            clock_offset=self.clock_offset,
            best_rtt=self.best_rtt,
            direct_delivery=self._direct is not None and self._direct.started,
        )

    # -- models and tessellation ------------------------------------------------------------------
    async def model(self, sha256: str):
        """The LatticeMesh of a model, downloaded once per sha256 (HTTP, token-authenticated;
        a replay client takes it from the recording)."""
        mesh = self._models.get(sha256)
        if mesh is not None:
            return mesh
        lock = self._model_locks.setdefault(sha256, asyncio.Lock())
        async with lock:
            mesh = self._models.get(sha256)
            if mesh is None:
                from lattice_core.codec import decode

                if self._player is not None:
                    data = self._player.recording.models.get(sha256)
                    if data is None:
                        raise KeyError(f"model {sha256} is not embedded in the recording")
                else:
                    data = await self.download(f"/api/models/{sha256}")
                self._stats["models_downloaded"] += 1
                mesh = self._models[sha256] = await asyncio.to_thread(decode, data)
        return mesh

    def set_lod(self, n: int) -> None:
        """Change the level of detail; the next :meth:`tessellation` calls re-tessellate."""
        if n < 1:
            raise ValueError(f"n={n} must be >= 1")
        self.n = n

    async def tessellation(self, node_id: str, n: int | None = None):
        """The TriangleMesh of a node's model with its lattice edits, at level ``n`` (default the
        client's). Computed in a worker thread; cached per (model, n) and per edited node."""
        n = self.n if n is None else n
        node = self.scene.nodes.get(node_id)
        if node is None:
            raise KeyError(f"node {node_id!r} is not in the scene")
        base = await self.model(node.model)
        edited = bool(node.vertices or node.vertex_weights or node.edge_weights)
        if not edited:
            key = (node.model, n)
            tri = self._base_tess.get(key)
            if tri is None:
                tri = self._base_tess[key] = await asyncio.to_thread(_tessellate, base, n)
                self._stats["tessellations"] += 1
            return tri
        cached = self._node_tess.get(node_id)
        if cached is not None:
            model, cn, verts, vw, ew, tri = cached
            if (model, cn) == (node.model, n) and (verts, vw, ew) == (
                id(node.vertices),
                id(node.vertex_weights),
                id(node.edge_weights),
            ):
                return tri
        mesh = edited_mesh(base, node)
        tri = await asyncio.to_thread(_tessellate, mesh, n)
        self._stats["tessellations"] += 1
        self._node_tess[node_id] = (
            node.model,
            n,
            id(node.vertices),
            id(node.vertex_weights),
            id(node.edge_weights),
            tri,
        )
        return tri


def edited_mesh(base, node: Node):
    """The node's model with its lattice edits applied (vertex moves, weight overrides)."""
    mesh = base
    if node.vertices:
        vertices = np.array(base.vertices)
        idx = np.fromiter(node.vertices.keys(), dtype=np.int64, count=len(node.vertices))
        vertices[idx] = np.array(list(node.vertices.values()), dtype=np.float64)
        mesh = mesh.with_vertices(vertices)
    if node.vertex_weights or node.edge_weights:
        vw = np.array(mesh.vertex_weights)
        ew = np.array(mesh.edge_weights)
        if node.vertex_weights:
            vw[list(node.vertex_weights)] = list(node.vertex_weights.values())
        if node.edge_weights:
            ew[list(node.edge_weights)] = list(node.edge_weights.values())
        mesh = mesh.with_weights(vw, ew)
    return mesh


def _tessellate(mesh, n: int):
    from lattice_core import round_mesh

    return round_mesh(mesh).tessellate(n)


def _fail(future: asyncio.Future, error: Exception) -> None:
    future.set_exception(error)
    future.exception()  # nobody may await it (send without wait_acked): do not log it


def _plain(value: Any) -> Any:
    """Tuples to lists, for msgpack and readable resends."""
    if isinstance(value, tuple | list):
        return [_plain(v) for v in value]
    if isinstance(value, dict):
        return {k: _plain(v) for k, v in value.items()}
    return value


async def _send_quietly(ws: aiohttp.ClientWebSocketResponse, data: bytes) -> None:
    # A send racing a disconnect is not an error: unacked ops are resent on reconnect.
    with contextlib.suppress(ConnectionError, RuntimeError, aiohttp.ClientError):
        await ws.send_bytes(data)


class _DirectFrames:
    """Hands the binary messages of one aiohttp client WebSocket to a callback from the
    protocol's data callback, instead of queueing each one for the reader task.

    With ``ws.receive()``, every message wakes the task that awaits it (a future, a scheduled
    step, three coroutine frames resumed), which is most of what a small frame costs a client:
    bots reading 28,500 drag frames/s in one process spent about half their time there. The
    callback runs in the same event-loop step that read the bytes, in arrival order. Everything
    else (close, ping, pong and text messages, end of stream, errors) still goes to the socket's
    own queue, so ``ws.receive()`` and ``ws.close()`` behave as before; an exception from the
    callback is put on that queue too, and the receive loop sees it as a failed connection.

    This swaps the message queue behind aiohttp's WebSocket parser, which aiohttp does not
    offer publicly; :meth:`install` checks what it relies on and returns None (the client then
    reads through ``receive()``) when this aiohttp is built differently.
    """

    _queue_class: type | None = None
    _unavailable = False

    def __init__(self, sink: Any, on_frame: Callable[[bytes], None]) -> None:
        self._sink = sink
        self._on_frame = on_frame
        self.started = False

    @classmethod
    def install(
        cls, ws: aiohttp.ClientWebSocketResponse, on_frame: Callable[[bytes], None]
    ) -> _DirectFrames | None:
        """Prepare to deliver ``ws``'s binary messages to ``on_frame(data)`` (from
        :meth:`start` until :meth:`stop`; until then they are queued as usual). None if this
        aiohttp cannot, or if messages are already queued."""
        queue_class = cls._sink_class()
        if queue_class is None:
            return None
        try:
            from aiohttp._websocket.reader import WebSocketReader

            protocol = ws._conn.protocol  # type: ignore[union-attr]
            queue = ws._reader
            if protocol is None or protocol._payload is not queue or queue._buffer:
                return None
            sink = queue_class(protocol, queue)
            parser = WebSocketReader(sink, 0, False, True)
            protocol.set_parser(parser, sink)
            ws._parser = parser  # the response owns its parser (aiohttp releases it on close)
        except (AttributeError, ImportError, TypeError) as exc:
            log.debug("direct frame delivery unavailable: %r", exc)
            return None
        return cls(sink, on_frame)

    def start(self) -> bool:
        """Deliver directly from now on, if no message waits in the queue (it would be
        overtaken): the caller reads those first and calls again."""
        if self._sink.queue._buffer:
            return False
        self._sink.on_frame = self._on_frame
        self.started = True
        return True

    def stop(self) -> None:
        """Later binary messages go to the socket's queue (nobody reads them any more)."""
        self._sink.on_frame = None
        self.started = False

    @classmethod
    def _sink_class(cls) -> type | None:
        if cls._queue_class is None and not cls._unavailable:
            try:
                from aiohttp._websocket.reader import WebSocketDataQueue
            except ImportError:
                cls._unavailable = True
                return None

            class Sink(WebSocketDataQueue):  # type: ignore[misc, valid-type]
                def __init__(self, protocol: Any, queue: Any) -> None:
                    super().__init__(protocol, 2**16, loop=asyncio.get_running_loop())
                    self.queue = queue
                    self.on_frame: Callable[[bytes], None] | None = None

                def feed_data(self, data: Any, size: int) -> None:
                    on_frame = self.on_frame
                    if on_frame is None or data[0] is not aiohttp.WSMsgType.BINARY:
                        self.queue.feed_data(data, size)
                        return
                    try:
                        on_frame(data[1])
                    except Exception as exc:  # never into aiohttp's parser: fail the connection
                        log.exception("handling a frame from the server failed")
                        self.on_frame = None
                        self.queue.set_exception(exc)

                def feed_eof(self) -> None:
                    self.queue.feed_eof()

                def is_eof(self) -> bool:
                    return self.queue.is_eof()

                def set_exception(self, exc: BaseException, *cause: BaseException) -> None:
                    self.queue.set_exception(exc, *cause)

            cls._queue_class = Sink
        return cls._queue_class
