"""The listening socket's guard: connection caps and the request-head timeout.

aiohttp closes a connection that sends nothing for ``keepalive_timeout``, but one that sends
half a request head and stops is kept forever, and nothing bounds how many connections one
address (or everyone) may hold: 20,000 silent sockets fill the process's file descriptors, and
then every refused ``accept`` logs a traceback. :class:`GuardedSite` listens like aiohttp's
``TCPSite`` but wraps each connection's protocol so that

- a connection over ``max_connections`` in total, or over ``max_per_address`` from one source
  address, is closed at once (and counted; refusals are logged once per ``log_interval``, not
  once per attempt);
- a connection whose first request head is not complete within ``head_timeout`` seconds is
  closed (later requests on a keep-alive connection are bounded by aiohttp's keep-alive timeout,
  WebSockets by the server's own heartbeat).

The caps are below the file-descriptor limit by default (:func:`default_max_connections`), so
``accept`` itself never runs out.
"""

from __future__ import annotations

import asyncio
import logging
import os
import resource
import time
from collections import Counter
from dataclasses import dataclass
from typing import Any

from aiohttp import web

log = logging.getLogger("lattice.session")
_ASYNCIO_LOG = logging.getLogger("asyncio")

_HEAD_END = b"\r\n\r\n"


#: Connections the listening socket queues, and so the most that asyncio accepts in one go.
BACKLOG = 128


def default_max_connections(reserve: int = 64 + BACKLOG) -> int:
    """Connections the process can still hold: its file-descriptor limit less the descriptors
    open now (libraries, the store, the listening socket) and ``reserve`` more: files, pipes
    and job processes, and one accept burst (asyncio accepts up to the backlog at once, and a
    refused connection holds its descriptor until the loop closes it) (at most 10,000)."""
    soft, _ = resource.getrlimit(resource.RLIMIT_NOFILE)
    if soft == resource.RLIM_INFINITY:
        return 10_000
    try:
        in_use = len(os.listdir("/proc/self/fd"))
    except OSError:  # not Linux: assume a modest start-up
        in_use = 64
    return max(16, min(10_000, soft - in_use - reserve))


class _RateLimitedAcceptErrors(logging.Filter):
    """asyncio logs a traceback for every ``accept`` that fails for lack of descriptors; keep
    one such record per ``interval`` seconds, with the count of those left out."""

    def __init__(self, interval: float) -> None:
        super().__init__()
        self.interval = interval
        self._last = -float("inf")
        self._dropped = 0

    def filter(self, record: logging.LogRecord) -> bool:
        if "socket.accept() out of system resource" not in str(record.msg):
            return True
        now = time.monotonic()
        if now - self._last < self.interval:
            self._dropped += 1
            return False
        self._last = now
        record.msg = f"{record.msg} ({self._dropped} more since the last report)"
        record.exc_info = None
        self._dropped = 0
        return True


@dataclass(frozen=True)
class ConnectionLimits:
    """Caps of the listening socket; see the module docstring.

    max_connections: open connections in total (None: :func:`default_max_connections`).
    max_per_address: open connections from one source IP address.
    head_timeout: seconds a new connection may take to send its first request head.
    log_interval: seconds between two log lines about refused connections.
    """

    max_connections: int | None = None
    max_per_address: int = 1024
    head_timeout: float = 5.0
    log_interval: float = 10.0


@dataclass(frozen=True, slots=True)
class GateStatistics:
    max_connections: int
    max_per_address: int
    open: int
    peak_open: int
    addresses: int
    refused_total: int
    refused_per_address: int
    head_timeouts: int


class ConnectionGate:
    """Counts open connections per source address and decides who may stay."""

    def __init__(self, limits: ConnectionLimits, loop: asyncio.AbstractEventLoop) -> None:
        self.limits = limits
        self.max_connections = limits.max_connections or default_max_connections()
        self.loop = loop
        self._by_address: Counter[str] = Counter()
        self._open = 0
        self._peak = 0
        self._refused_total = 0
        self._refused_address = 0
        self._head_timeouts = 0
        self._unlogged = 0
        self._last_log = -float("inf")

    def admit(self, address: str) -> bool:
        """Count a new connection from ``address``; False (and nothing counted) if over a cap."""
        if self._open >= self.max_connections:
            self._refused_total += 1
            self._note_refusal(f"{self.max_connections} connections are open")
            return False
        if self._by_address[address] >= self.limits.max_per_address:
            self._refused_address += 1
            self._note_refusal(f"{address} holds {self.limits.max_per_address} connections")
            return False
        self._by_address[address] += 1
        self._open += 1
        self._peak = max(self._peak, self._open)
        return True

    def release(self, address: str) -> None:
        self._open -= 1
        self._by_address[address] -= 1
        if self._by_address[address] <= 0:
            del self._by_address[address]

    def head_timed_out(self) -> None:
        self._head_timeouts += 1

    def _note_refusal(self, why: str) -> None:
        self._unlogged += 1
        now = self.loop.time()
        if now - self._last_log >= self.limits.log_interval:
            log.warning(
                "refused %d connection(s) in the last %.0f s; the latest because %s",
                self._unlogged,
                min(now - self._last_log, 1e9),
                why,
            )
            self._unlogged = 0
            self._last_log = now

    def statistics(self) -> GateStatistics:
        return GateStatistics(
            max_connections=self.max_connections,
            max_per_address=self.limits.max_per_address,
            open=self._open,
            peak_open=self._peak,
            addresses=len(self._by_address),
            refused_total=self._refused_total,
            refused_per_address=self._refused_address,
            head_timeouts=self._head_timeouts,
        )


class _GuardedProtocol(asyncio.Protocol):
    """Forwards everything to aiohttp's protocol for the connection, after the gate admitted
    it, and closes it if its first request head does not arrive in time."""

    def __init__(self, inner: asyncio.Protocol, gate: ConnectionGate) -> None:
        self._inner = inner
        self._gate = gate
        self._address: str | None = None
        self._timer: asyncio.TimerHandle | None = None
        self._tail = b""  # the last bytes seen before the head's end was found
        self._transport: asyncio.Transport | None = None

    def connection_made(self, transport: asyncio.BaseTransport) -> None:
        assert isinstance(transport, asyncio.Transport)
        peer = transport.get_extra_info("peername")
        address = str(peer[0]) if isinstance(peer, tuple) and peer else "?"
        if not self._gate.admit(address):
            transport.abort()
            return
        self._address = address
        self._transport = transport
        self._timer = self._gate.loop.call_later(self._gate.limits.head_timeout, self._expire)
        self._inner.connection_made(transport)

    def _expire(self) -> None:
        self._timer = None
        if self._transport is not None and not self._transport.is_closing():
            self._gate.head_timed_out()
            self._transport.abort()

    def data_received(self, data: bytes) -> None:
        if self._timer is not None:
            seen = self._tail + data
            if _HEAD_END in seen:
                self._timer.cancel()
                self._timer = None
                self._tail = b""
            else:
                self._tail = seen[-3:]
        self._inner.data_received(data)

    def eof_received(self) -> bool | None:
        return self._inner.eof_received()

    def connection_lost(self, exc: Exception | None) -> None:
        if self._address is None:
            return  # refused: aiohttp never saw it
        if self._timer is not None:
            self._timer.cancel()
            self._timer = None
        self._gate.release(self._address)
        self._address = None
        self._inner.connection_lost(exc)

    def pause_writing(self) -> None:
        self._inner.pause_writing()

    def resume_writing(self) -> None:
        self._inner.resume_writing()


class GuardedSite(web.BaseSite):
    """A TCP site like ``aiohttp.web.TCPSite`` whose connections pass a :class:`ConnectionGate`."""

    def __init__(
        self,
        runner: web.BaseRunner,
        host: str,
        port: int,
        limits: ConnectionLimits,
        *,
        shutdown_timeout: float = 60.0,
        backlog: int = BACKLOG,
    ) -> None:
        super().__init__(runner, shutdown_timeout=shutdown_timeout, backlog=backlog)
        self._host = host
        self._port = port
        self._limits = limits
        self.gate: ConnectionGate | None = None

    @property
    def name(self) -> str:
        return f"http://{self._host}:{self._port}"

    async def start(self) -> None:
        await super().start()
        loop = asyncio.get_running_loop()
        factory: Any = self._runner.server
        assert factory is not None
        gate = self.gate = ConnectionGate(self._limits, loop)
        if not any(isinstance(f, _RateLimitedAcceptErrors) for f in _ASYNCIO_LOG.filters):
            _ASYNCIO_LOG.addFilter(_RateLimitedAcceptErrors(self._limits.log_interval))
        self._server = await loop.create_server(
            lambda: _GuardedProtocol(factory(), gate),
            self._host,
            self._port,
            backlog=self._backlog,
        )
        if self._server.sockets:
            self._port = self._server.sockets[0].getsockname()[1]
