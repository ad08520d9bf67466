"""One client connection: its state machine, its bounded send queue and its writer.

Outbound frames are of three classes:
- ``ops`` frames (the durable stream): dropped, never reordered, when the queue would exceed
  ``Limits.send_queue_bytes``; the connection is then *moved to resync*: the writer sends a fresh
  snapshot of the committed scene when it gets to it, and the stream continues after it. A slow
  client therefore costs bounded memory and never delays the room.
- control frames (acks, errors, pongs, welcome): always kept, in order, after the snapshot of a
  resync (an ack only ever refers to an op that snapshot contains). A client that lets control
  frames pile up past the same byte bound is closed.
- ephemeral frames: coalesced per key (sender, kind, node): a newer frame replaces a queued older
  one (and moves to the back), and past ``Limits.eph_queue`` the oldest is dropped.

A frame for a connection whose queue is empty, whose writer is idle and whose socket has taken
everything written so far is written to the socket at once, as a WebSocket frame built once per
fan-out (:func:`ws_frame`), without a round trip through the writer task: that hop was most of
what one more receiver cost a drag frame. Anything else waits in the queue as described above,
so a slow client still costs the queue bound plus its socket's send buffer, no more.
"""

from __future__ import annotations

import asyncio
import contextlib
import socket
import struct
from collections import OrderedDict, deque
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

from aiohttp import web

from session.clock import Clock, MonotonicClock
from session.protocol import CLOSE_GOING_AWAY, CLOSE_NORMAL, CLOSE_POLICY, ConnState, Limits

try:  # the kernel's send-queue fill level (statistics only); not on Windows
    import fcntl
    import termios
except ImportError:  # pragma: no cover
    fcntl = termios = None  # type: ignore[assignment]

_OPS, _CTL, _EPH, _SNAP = 0, 1, 2, 3


@dataclass(frozen=True, slots=True)
class ConnectionStatistics:
    """A snapshot of one connection's counters (bots and load reports read these)."""

    state: str
    session: str | None
    participant: str | None
    role: str | None
    queued_frames: int
    queued_bytes: int
    peak_queued_bytes: int
    frames_in: int
    frames_out: int
    bytes_out: int
    ops_accepted: int
    ops_rejected: int
    acks_sent: int
    resyncs: int
    eph_dropped: int
    rate_limited: int
    transport_buffered_bytes: int | None  # written, still in the process (asyncio's buffer)
    socket_unsent_bytes: int | None  # in the kernel's send queue, not yet acknowledged
    socket_send_buffer: int | None  # SO_SNDBUF as the kernel reports it (Linux: twice the set)


_PACK_SHORT = struct.Struct("!BB").pack
_PACK_MEDIUM = struct.Struct("!BBH").pack
_PACK_LONG = struct.Struct("!BBQ").pack
_last_frame: tuple[bytes, bytes] = (b"", b"")


def _header_len(n: int) -> int:
    return 2 if n < 126 else 4 if n < 65536 else 10


def ws_frame(data: bytes) -> bytes:
    """``data`` as one unmasked, uncompressed binary WebSocket frame (RFC 6455 section 5.2),
    the form a server sends. A fan-out passes the same ``data`` to every receiver: the frame of
    the last ``data`` is kept, so it is built once."""
    global _last_frame
    if _last_frame[0] is data:
        return _last_frame[1]
    n = len(data)
    if n < 126:
        header = _PACK_SHORT(0x82, n)
    elif n < 65536:
        header = _PACK_MEDIUM(0x82, 126, n)
    else:
        header = _PACK_LONG(0x82, 127, n)
    frame = header + data
    _last_frame = (data, frame)
    return frame


class _Entry:
    __slots__ = ("data", "key", "kind")

    def __init__(self, kind: int, data: bytes, key: Any = None) -> None:
        self.kind = kind
        self.data: bytes | None = data
        self.key = key


class Connection:
    """Send side and counters of one WebSocket client; the server's handler drives the reader.

    Args:
        ws: the prepared aiohttp WebSocketResponse.
        limits: queue bounds.
        transport: the connection's transport (``request.transport``), to write frames straight
            to the socket when nothing is waiting (see the module docstring); None: every frame
            goes through the writer task.
        clock: server time, for the pacing of resyncs the client asks for.

    The room sets ``snapshot`` (returns the snapshot frame of its committed scene, used on
    resync) and ``role`` (the participant's current role) when the client joins.
    """

    def __init__(
        self,
        ws: web.WebSocketResponse,
        limits: Limits,
        *,
        transport: asyncio.WriteTransport | None = None,
        clock: Clock | None = None,
    ) -> None:
        self.ws = ws
        self.limits = limits
        self._transport = transport
        self._clock = clock or MonotonicClock()
        self.last_heard = self._clock.now()  # server time of the last message from the client
        self.expires: float | None = None  # the token's expiry, once the client joined
        self._last_asked_snapshot = -float("inf")
        self._resync_timer: asyncio.TimerHandle | None = None
        self._sending = False  # the writer task holds a frame it has not finished writing
        self.state = ConnState.AWAITING_HELLO
        self.session: str | None = None
        self.participant: str | None = None
        self.client_id: str | None = None
        self.token_role: str | None = None
        self.snapshot: Callable[[], bytes] | None = None
        self._queue: deque[_Entry] = deque()
        self._eph: OrderedDict[Any, _Entry] = OrderedDict()
        self._queued_bytes = 0
        self._peak_bytes = 0
        self._resync = False
        self._wake = asyncio.Event()
        self._closed = False
        self.close_code: int | None = None
        self.close_reason = ""
        self.frames_in = 0
        self.frames_out = 0
        self.bytes_out = 0
        self._written = 0  # bytes handed to the transport, WebSocket headers included
        self.ops_accepted = 0
        self.ops_rejected = 0
        self.acks_sent = 0
        self.resyncs = 0
        self.eph_dropped = 0
        self.rate_limited = 0
        self.role: Callable[[], str | None] = lambda: self.token_role

    # -- enqueue (sync, called from the room) ---------------------------------------------------
    def send_ops(self, data: bytes) -> None:
        """Queue a durable ``ops`` frame, or move the connection to resync if it would overflow."""
        if self._closed or self.state is not ConnState.LIVE or self._resync:
            return
        if self._queued_bytes + len(data) > self.limits.send_queue_bytes:
            self._start_resync()
            return
        if not self._write_now(data):
            self._push(_Entry(_OPS, data))

    def send_control(self, data: bytes) -> None:
        """Queue an ack, error, pong or welcome; never dropped (overflow closes the connection)."""
        if self._closed:
            return
        if self._queued_bytes + len(data) > 2 * self.limits.send_queue_bytes:
            self.close_soon(CLOSE_POLICY, "client does not read its acks and errors")
            return
        if data and self.state is not ConnState.CLOSING and not self._write_now(data):
            self._push(_Entry(_CTL, data))

    def send_ephemeral(self, key: Any, data: bytes) -> None:
        """Queue an ephemeral frame, replacing a queued one with the same key."""
        if self._closed or self.state is not ConnState.LIVE or self._write_now(data):
            return
        old = self._eph.pop(key, None)
        if old is not None:
            self._drop(old)
        entry = _Entry(_EPH, data, key)
        self._eph[key] = entry
        self._push(entry)
        while len(self._eph) > self.limits.eph_queue:
            _, oldest = self._eph.popitem(last=False)
            self._drop(oldest)
            self.eph_dropped += 1

    def send_snapshot(self, *, resync: bool = True) -> None:
        """Queue a snapshot of the committed scene, built when the writer gets to it; ops
        frames queued until then are dropped (the snapshot contains them). ``resync=False`` for
        the first snapshot after welcome (not counted in ``resyncs``)."""
        if not self._closed and self.state is ConnState.LIVE:
            self._start_resync(count=resync)

    def request_resync(self) -> None:
        """A ``resync`` from the client: a snapshot now, or, if the last one it asked for is
        younger than ``limits.resync_interval``, one when that interval has passed; requests in
        between are coalesced into that one."""
        if self._closed or self._resync_timer is not None:
            return
        wait = self._last_asked_snapshot + self.limits.resync_interval - self._clock.now()
        if wait <= 0:
            self._asked_snapshot()
        else:
            loop = asyncio.get_running_loop()
            self._resync_timer = loop.call_later(wait, self._asked_snapshot)

    def _asked_snapshot(self) -> None:
        self._resync_timer = None
        self._last_asked_snapshot = self._clock.now()
        self.send_snapshot()

    def delivered(self) -> int:
        """Bytes the client has taken: written, less what is still in asyncio's buffer and the
        kernel's send queue. It grows while a client reads, however slowly, and stops when it
        is gone (the server's heartbeat tells the two apart with it)."""
        stats = self._socket_statistics()
        return (
            self._written
            - (stats["transport_buffered_bytes"] or 0)
            - (stats["socket_unsent_bytes"] or 0)
        )

    def write_ping(self) -> None:
        """Write a WebSocket ping straight to the socket, behind whatever is queued there."""
        transport = self._transport
        if transport is not None and not transport.is_closing() and not self._closed:
            transport.write(b"\x89\x00")
            self._written += 2

    def _write_now(self, data: bytes) -> bool:
        """Write ``data`` to the socket at once if nothing can be ahead of it: an empty queue,
        no frame in the writer's hands, and a transport that has passed every byte written so
        far to the kernel. False (nothing written) otherwise: the caller queues it."""
        transport = self._transport
        if (
            transport is None
            or self._queue
            or self._sending
            or self._closed
            or self.ws.closed
            or transport.is_closing()
            or transport.get_write_buffer_size()
        ):
            return False
        frame = ws_frame(data)
        transport.write(frame)
        self._written += len(frame)
        self.frames_out += 1
        self.bytes_out += len(data)
        return True

    def _push(self, entry: _Entry) -> None:
        self._queue.append(entry)
        assert entry.data is not None
        self._queued_bytes += len(entry.data)
        self._peak_bytes = max(self._peak_bytes, self._queued_bytes)
        self._wake.set()

    def _drop(self, entry: _Entry) -> None:
        if entry.data is not None:
            self._queued_bytes -= len(entry.data)
            entry.data = None

    def _start_resync(self, *, count: bool = True) -> None:
        # The snapshot takes the place of the first queued ops frame, so every ack queued after
        # it still follows the state it acknowledges; later ops frames and stale ephemeral frames
        # are dropped, and ops frames are not queued until the writer has taken the snapshot.
        if self._resync:
            return
        marker = _Entry(_SNAP, b"")
        placed = False
        for i, entry in enumerate(self._queue):
            if entry.kind == _OPS and entry.data is not None and not placed:
                self._drop(entry)
                self._queue[i] = marker
                placed = True
            elif entry.kind in (_OPS, _EPH):
                self._drop(entry)
        if not placed:
            self._queue.append(marker)
        self._eph.clear()
        self._resync = True
        self.resyncs += int(count)
        self._wake.set()

    def close_soon(self, code: int, reason: str) -> None:
        """Stop queueing; the writer flushes control frames already queued, then closes."""
        if self._closed:
            return
        if self._resync_timer is not None:
            self._resync_timer.cancel()
            self._resync_timer = None
        self._closed = True
        self.state = ConnState.CLOSING
        self.close_code = code
        self.close_reason = reason
        self._wake.set()

    def abort(self, reason: str) -> None:
        """Close at once, without a close frame (a peer that reads nothing would not get it)."""
        self.close_soon(CLOSE_GOING_AWAY, reason)
        if self._transport is not None:
            self._transport.abort()

    # -- writer (one task per connection) -------------------------------------------------------
    def _next_frame(self) -> bytes | None:
        while self._queue:
            entry = self._queue.popleft()
            if entry.kind == _SNAP:
                self._resync = False
                if self._closed or self.snapshot is None:
                    continue
                return self.snapshot()
            data = entry.data
            if data is None:
                continue
            if entry.kind == _EPH:
                self._eph.pop(entry.key, None)
            self._queued_bytes -= len(data)
            if self._closed and entry.kind != _CTL:
                continue
            return data
        return None

    async def run_writer(self) -> None:
        """Send queued frames until closed; then close the socket with the recorded code."""
        try:
            while True:
                data = self._next_frame()
                if data is None:
                    if self._closed:
                        break
                    self._wake.clear()
                    await self._wake.wait()
                    continue
                self._sending = True
                self._written += _header_len(len(data)) + len(data)
                try:
                    await self.ws.send_bytes(data)
                finally:
                    self._sending = False
                self.frames_out += 1
                self.bytes_out += len(data)
        except (ConnectionResetError, RuntimeError):
            self._closed = True  # peer gone or socket closing: nothing more can be delivered
        finally:
            self._queue.clear()
            self._eph.clear()
            self._queued_bytes = 0
        if not self.ws.closed:
            with contextlib.suppress(ConnectionResetError, RuntimeError):
                await self.ws.close(
                    code=self.close_code or CLOSE_NORMAL, message=self.close_reason.encode()[:120]
                )

    def statistics(self) -> ConnectionStatistics:
        alive = sum(1 for e in self._queue if e.data is not None)
        return ConnectionStatistics(
            state=self.state.value,
            session=self.session,
            participant=self.participant,
            role=self.role(),
            queued_frames=alive,
            queued_bytes=self._queued_bytes,
            peak_queued_bytes=self._peak_bytes,
            frames_in=self.frames_in,
            frames_out=self.frames_out,
            bytes_out=self.bytes_out,
            ops_accepted=self.ops_accepted,
            ops_rejected=self.ops_rejected,
            acks_sent=self.acks_sent,
            resyncs=self.resyncs,
            eph_dropped=self.eph_dropped,
            rate_limited=self.rate_limited,
            **self._socket_statistics(),
        )

    def _socket_statistics(self) -> dict[str, int | None]:
        """Where the bytes written but not yet delivered are: asyncio's buffer, the kernel's
        send queue (Linux SIOCOUTQ), and that queue's limit (None when unknown)."""
        out: dict[str, int | None] = dict.fromkeys(
            ("transport_buffered_bytes", "socket_unsent_bytes", "socket_send_buffer")
        )
        transport = self._transport
        if transport is None or transport.is_closing():
            return out
        out["transport_buffered_bytes"] = transport.get_write_buffer_size()
        sock = transport.get_extra_info("socket")
        if sock is None:
            return out
        with contextlib.suppress(OSError):
            out["socket_send_buffer"] = sock.getsockopt(socket.SOL_SOCKET, socket.SO_SNDBUF)
        if fcntl is None:
            return out
        with contextlib.suppress(OSError, AttributeError, ValueError):
            unsent = fcntl.ioctl(sock.fileno(), termios.TIOCOUTQ, b"\0\0\0\0")
            out["socket_unsent_bytes"] = struct.unpack("i", unsent)[0]
        return out
