"""SessionClient: an asyncio client of the session server with a local mirror of the scene.

This module is the connection: hello, resume, reconnects, heartbeat, sending ops and waiting for
their acks. The mirror (:mod:`clients.mirror`) is built with the same :func:`session.scene.apply`
as the server, from the snapshot and the ordered op stream, so ``client.scene_hash()`` equals
the server's at the same seq; models and tessellations are cached by :mod:`clients.models`. The
client is not optimistic: its own ops show up in the mirror when the server streams them back,
which happens before their ack (``await client.submit(op)`` returns with the op applied).

Reconnects are automatic, with full-jitter exponential backoff (``uniform(0, min(cap, base *
2**attempt))``); the client resumes from (epoch, last seq) and resends every unacked op with
its original client seq, which the server applies exactly once.

Frames are handled in the socket's data callback, not by a task woken per frame
(:class:`~clients.direct_frames.DirectFrames`), and the liveness check costs nothing per
frame: after ``heartbeat`` s (default :data:`HEARTBEAT`) without a frame the client pings the
server, and it reconnects when nothing arrives within half that again. Unacked ops wait in
:mod:`clients.outbox`.

What the server tells a client about itself comes with ``welcome``: its limits, the close codes
after which a client must not reconnect (:attr:`SessionClient.fatal_close_codes`; before the
first welcome, :data:`FATAL_BEFORE_WELCOME`) and the permission table
(:attr:`SessionClient.permissions`).

``SessionClient(feed=...)`` is the same mirror without a transport: a :class:`~clients.mirror.Feed`
(a replay player, through :func:`replay.mirror.client_for`) sends its ops as ``op`` events and its
jumps as ``snapshot`` events, models come from the feed, and :meth:`SessionClient.server_now` is
the feed's time, so code written for a live session (the viewer, bots that only watch) runs
unchanged on a recording. It cannot send ops.
"""

from __future__ import annotations

import asyncio
import contextlib
import logging
import random
import secrets
from collections.abc import Callable, Coroutine, Sequence
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any
from urllib.parse import parse_qs, urlsplit, urlunsplit

import aiohttp

from clients.direct_frames import DirectFrames
from clients.mirror import Feed, SceneMirror
from clients.models import ModelCache
from clients.outbox import MAX_IN_FLIGHT, Outbox, WouldBlock
from session.clock import Clock, MonotonicClock
from session.ops import OpRejected, validate
from session.protocol import (
    CLOSE_GOING_AWAY,
    FATAL_CLOSE_CODES,
    PROTOCOL_VERSION,
    FrameError,
    decode_server_frame,
    encode_frame,
)
from session.scene import Scene, scene_from_wire, scene_hash

if TYPE_CHECKING:
    from clients.shared_scenes import SharedScenes
    from lattice_core.mesh import LatticeMesh
    from lattice_core.surface import TriangleMesh

__all__ = [
    "ClientRejected",
    "ClientStatistics",
    "SessionClient",
    "WouldBlock",
    "parse_link",
]

log = logging.getLogger("lattice.client")

# Seconds without a frame from the server before the client pings it (see _check_alive).
HEARTBEAT = 20.0
#: Close codes after which the client does not reconnect, until a welcome tells it the
#: server's own list (``fatal_close_codes``): a connection refused at hello has no welcome.
FATAL_BEFORE_WELCOME = frozenset(FATAL_CLOSE_CODES)
#: The code this client closes with to simulate a network failure (:meth:`drop_connection`).
CLOSE_DROPPED = 4999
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
    direct_delivery: bool  # frames are handled in the socket's data callback (DirectFrames)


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
            used when ``token`` is None). None only with ``feed``.
        token: join token, or a callable returning a fresh one for each (re)connect.
        feed: mirror this local feed instead of a server (a replay player: see
            :func:`replay.mirror.client_for`); the client then cannot send ops.
        client_id: exactly-once identity of this client's op stream (random by default).
        clock: time source for backoff and clock sync (injectable for tests).
        n: tessellation level of detail.
        reconnect: reconnect automatically after a dropped connection.
        backoff_base, backoff_cap: seconds; full-jitter exponential backoff.
        heartbeat: seconds without a frame before the client pings the server (it reconnects
            when nothing arrives within half that again).
        rng: random source of the backoff jitter (seed it for reproducible tests).
        shared: scenes shared with the other mirrors of this session in this process (bots):
            each op is then applied once for all of them (see :mod:`clients.shared_scenes`).
        fallback_urls: other server processes of the same session (docs/deploy.md): after a
            lost connection the client reconnects to the next URL in turn, keeping its client
            id, its unacked ops and its resume point.
    """

    def __init__(
        self,
        url: str | None = None,
        token: str | Callable[[], str] | None = None,
        *,
        feed: Feed | None = None,
        client_id: str | None = None,
        clock: Clock | None = None,
        n: int = 8,
        reconnect: bool = True,
        backoff_base: float = 0.25,
        backoff_cap: float = 10.0,
        heartbeat: float = HEARTBEAT,
        rng: random.Random | None = None,
        shared: SharedScenes | None = None,
        fallback_urls: Sequence[str] = (),
    ) -> None:
        self.feed = feed
        self._attached = False
        if feed is not None:
            if url is not None or token is not None:
                raise ValueError("give a url (and token) or a feed, not both")
            self.base_url = self.ws_url = ""
            self._urls = [""]
            self._token: str | Callable[[], str] = ""
        else:
            if url is None:
                raise ValueError("url is required (or feed=)")
            base, link_token = parse_link(url)
            token = token if token is not None else link_token
            if token is None:
                raise ValueError("no token: pass token= or a join link with #token=")
            self._urls = [base, *(parse_link(u)[0] for u in fallback_urls)]
            self._use_url(0)
            self._token = token
        self.client_id = client_id or "c-" + secrets.token_hex(8)
        self.clock = clock or MonotonicClock()
        self.n = n
        self.reconnect = reconnect
        self.backoff_base = backoff_base
        self.backoff_cap = backoff_cap
        self.heartbeat = heartbeat
        self.rng = rng or random.Random()
        self.mirror = SceneMirror(self._took_op, self._replaced, shared)
        self.epoch: int | None = None
        self.session: str | None = None
        self.participant: str | None = None
        self.role: str | None = None
        self.error: ClientRejected | None = None
        self.presence: dict[tuple[str, str, str | None], dict] = {}
        self.fatal_close_codes = FATAL_BEFORE_WELCOME
        #: The server's permission table from the last welcome (see docs/protocol.md), or None.
        self.permissions: dict | None = None
        self._ws: aiohttp.ClientWebSocketResponse | None = None
        self._http: aiohttp.ClientSession | None = None
        self._task: asyncio.Task | None = None
        self._closing = False
        self.outbox = Outbox()
        self._head_target = 0
        self._awaiting_snapshot = False
        self._synced = asyncio.Event()
        self._changed = asyncio.Event()
        self._listeners: dict[str, list[Callable[..., Any]]] = {e: [] for e in EVENTS}
        self._last_error: tuple[str, str] | None = None
        self._welcomed = False
        self._heartbeat: asyncio.TimerHandle | None = None
        self._background: set[asyncio.Task] = set()
        self._direct: DirectFrames | None = None
        self._ping_id = 0
        self._pings: dict[int, asyncio.Future] = {}
        self.clock_offset = 0.0
        self.best_rtt: float | None = None
        self.models = ModelCache(self._fetch_model)
        self._stats = dict.fromkeys(
            (
                "acked",
                "rejected",
                "reconnects",
                "resumes",
                "frames_in",
                "bytes_in",
                "eph_received",
            ),
            0,
        )

    @property
    def scene(self) -> Scene:
        """The mirrored scene (immutable; replaced as ops arrive)."""
        return self.mirror.scene

    @scene.setter
    def scene(self, scene: Scene) -> None:
        self.mirror.scene = scene

    @property
    def seq(self) -> int:
        """The seq of the last op in the mirror."""
        return self.mirror.seq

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
        if self.feed is not None:
            self._attach_feed()
            return
        if self._task is None:
            self._http = aiohttp.ClientSession()
            self._task = asyncio.create_task(self._run(), name=f"client:{self.client_id}")
        await self.wait_synced(timeout=timeout)

    async def close(self) -> None:
        """Say bye and stop; unacked ops fail with OpRejected("closed")."""
        self._closing = True
        if self.feed is not None:
            self._detach_feed()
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
        self.outbox.fail_all(OpRejected("closed", "the client was closed before the ack"))

    async def drop_connection(self) -> None:
        """Cut the socket without a bye (as a network failure would); the client resumes."""
        ws = self._ws
        if ws is not None:
            await ws.close(code=CLOSE_DROPPED, message=b"dropped by client")

    @property
    def connected(self) -> bool:
        if self.feed is not None:
            return self._attached
        return self._ws is not None and not self._ws.closed

    def _attach_feed(self) -> None:
        feed = self.feed
        assert feed is not None
        if self._attached:
            return
        self.session = feed.session
        self.role = "viewer"
        self.epoch = 0
        self._attached = True
        scene, seq = feed.attach(self.mirror.took, self.mirror.replace)
        self.mirror.replace(scene, seq)
        self._emit("state", True)

    def _detach_feed(self) -> None:
        feed = self.feed
        if feed is None or not self._attached:
            return
        feed.detach()
        self._attached = False
        self._synced.clear()
        self._emit("state", False)

    def _use_url(self, index: int) -> None:
        self._url_index = index % len(self._urls)
        self.base_url = self._urls[self._url_index]
        self.ws_url = self.base_url.replace("http", "ws", 1) + "/ws"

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
                self.outbox.fail_all(OpRejected(self.error.code, self.error.message))
                self._synced.set()  # wake waiters so they see the error
                return
            if self._closing:
                return
            if not self.reconnect:
                self.outbox.fail_all(OpRejected("disconnected", "the connection was lost"))
                return
            attempt = 0 if welcomed else attempt + 1
            if len(self._urls) > 1:
                self._use_url(self._url_index + 1)  # the next process (its URL's may be gone)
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
            direct = self._direct = DirectFrames.install(ws, self._took_frame)
            resume = None if self.epoch is None else [self.epoch, self.seq]
            hello = {
                "t": "hello",
                "v": PROTOCOL_VERSION,
                "token": self._current_token(),
                "client": self.client_id,
                "resume": resume,
            }
            await ws.send_bytes(encode_frame(hello))
            for cseq, op in self.outbox.unacked():
                await ws.send_bytes(encode_frame({"t": "op", "cseq": cseq, "op": op}))
            self._emit("state", True)
            frames = self._stats["frames_in"]
            self._heartbeat = loop.call_later(self.heartbeat, self._check_alive, ws, frames, False)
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
        if code in self.fatal_close_codes and not self._closing:
            err_code, message = self._last_error or ("closed", f"closed with code {code}")
            self.error = ClientRejected(err_code, message, code)
        return welcomed

    def _check_alive(self, ws: aiohttp.ClientWebSocketResponse, seen: int, pinged: bool) -> None:
        """The heartbeat, at no cost per frame: a connection that read no frame for
        :attr:`heartbeat` s is pinged (the server answers with a pong frame); one that then reads
        nothing for half that more is closed, and the client reconnects."""
        if ws is not self._ws or ws.closed:
            return
        loop = asyncio.get_running_loop()
        frames = self._stats["frames_in"]
        if frames != seen:
            handle = loop.call_later(self.heartbeat, self._check_alive, ws, frames, False)
        elif not pinged:
            ping = encode_frame({"t": "ping", "ct": self.clock.now()})
            self._spawn(_send_quietly(ws, ping))
            handle = loop.call_later(self.heartbeat / 2, self._check_alive, ws, frames, True)
        else:
            log.warning(
                "no frame from the server %g s after a ping; reconnecting", self.heartbeat / 2
            )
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
            self._take_server_tables(frame)
            self._check_synced()
        elif kind == "snapshot":
            self.epoch = frame["epoch"]
            self._awaiting_snapshot = False
            self.mirror.replace(scene_from_wire(frame["scene"]), frame["seq"], from_wire=True)
        elif kind == "ack":
            self.outbox.acked(frame["cseq"], frame.get("seq"))
            self._stats["acked"] += 1
            self._changed.set()
        elif kind == "error":
            code, message = frame.get("code", "error"), frame.get("message", "")
            self._last_error = (code, message)
            cseq = frame.get("cseq")
            if isinstance(cseq, int) and self.outbox.rejected(cseq, OpRejected(code, message)):
                self._stats["rejected"] += 1
            self._emit("error", code, message, frame)
            self._changed.set()
        elif kind == "pong":
            future = self._pings.pop(frame.get("id", -1), None)
            if future is not None and not future.done():
                future.set_result((frame.get("ct"), frame["st"], self.clock.now()))

    def _take_server_tables(self, welcome: dict) -> None:
        """What the welcome says about the server: the close codes that end reconnecting and
        the permission table. A malformed value is ignored (logged): the previous one stays."""
        codes = welcome.get("fatal_close_codes")
        if codes is not None:
            if isinstance(codes, list) and all(type(c) is int for c in codes):
                self.fatal_close_codes = frozenset(codes)
            else:
                log.warning("welcome: fatal_close_codes=%r is not a list of ints", codes)
        permissions = welcome.get("permissions")
        if permissions is not None:
            if isinstance(permissions, dict):
                self.permissions = permissions
            else:
                log.warning("welcome: permissions=%r is not a map", permissions)

    def _apply_ops(self, records: list[dict]) -> None:
        if not self.mirror.apply_records(records):
            # A gap means a lost frame, a record that does not apply a diverged mirror: never
            # guess (nor die), ask for a fresh snapshot.
            self._request_resync()
            return
        self._check_synced()

    def _took_op(self, record: dict, scene: Scene) -> None:
        """The mirror moved to ``scene``, the scene after ``record``."""
        if record["type"].startswith("lattice.") or record["type"] == "node.remove":
            self.models.forget(record["node"])
        self._emit("op", record, scene)
        self._changed.set()

    def _replaced(self, scene: Scene, seq: int) -> None:
        """The mirror was replaced by ``scene`` at ``seq`` (a snapshot, or a feed's jump)."""
        self.models.forget_nodes()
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
        if self.feed is not None:
            raise OpRejected("forbidden", "this client mirrors a feed; it cannot send ops")
        if self.outbox.full:
            raise WouldBlock(f"{MAX_IN_FLIGHT} ops are waiting for their ack")
        if self.error is not None:
            raise self.error
        cseq = self.outbox.add(op)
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
        while self.outbox.full:
            self._changed.clear()
            await self._changed.wait()
        return await self.wait_acked(self.send(op))

    async def wait_acked(self, cseq: int) -> int:
        """Wait for the ack of ``cseq``; returns its seq or raises OpRejected."""
        return await self.outbox.wait(cseq)

    def acked_nowait(self, cseq: int) -> int:
        """The seq of an acked op (OpRejected if it was rejected); WouldBlock while pending."""
        return self.outbox.outcome_nowait(cseq)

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
                    if not self.outbox:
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
        A client on a feed has no server clock to sync: it returns 0."""
        if self.feed is not None:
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
        """Estimated current server time (a client on a feed: the feed's time, e.g. the recorded
        session's time at a replay player's position)."""
        if self.feed is not None:
            return self.feed.now()
        return self.clock.now() + self.clock_offset

    # -- state ------------------------------------------------------------------------------------
    def scene_hash(self) -> str:
        return scene_hash(self.scene)

    async def server_state(self) -> dict:
        """GET /api/sessions/{session}: the server's committed seq and scene hash (a client on a
        feed: its mirror's seq and scene hash)."""
        if self.feed is not None:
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
            ops_applied=self.mirror.ops_applied,
            snapshots=self.mirror.snapshots,
            pending=len(self.outbox),
            acked=s["acked"],
            rejected=s["rejected"],
            reconnects=s["reconnects"],
            resumes=s["resumes"],
            gaps=self.mirror.gaps,
            divergences=self.mirror.divergences,
            frames_in=s["frames_in"],
            bytes_in=s["bytes_in"],
            eph_received=s["eph_received"],
            models_downloaded=self.models.downloaded,
            tessellations=self.models.tessellations,
            clock_offset=self.clock_offset,
            best_rtt=self.best_rtt,
            direct_delivery=self._direct is not None and self._direct.started,
        )

    # -- models and tessellation ------------------------------------------------------------------
    async def model(self, sha256: str) -> LatticeMesh:
        """The LatticeMesh of a model, downloaded once per sha256 (HTTP, token-authenticated;
        a client on a feed takes it from the feed)."""
        return await self.models.model(sha256)

    async def _fetch_model(self, sha256: str) -> bytes:
        if self.feed is not None:
            return await self.feed.model(sha256)
        return await self.download(f"/api/models/{sha256}")

    def set_lod(self, n: int) -> None:
        """Change the level of detail; the next :meth:`tessellation` calls re-tessellate."""
        if n < 1:
            raise ValueError(f"n={n} must be >= 1")
        self.n = n

    async def tessellation(self, node_id: str, n: int | None = None) -> TriangleMesh:
        """The TriangleMesh of a node's model with its lattice edits, at level ``n`` (default the
        client's). Computed in a worker thread; cached per (model, n) and per edited node."""
        node = self.scene.nodes.get(node_id)
        if node is None:
            raise KeyError(f"node {node_id!r} is not in the scene")
        return await self.models.tessellation(node, node_id, self.n if n is None else n)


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
