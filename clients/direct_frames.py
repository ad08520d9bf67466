"""Frames handed to the client in the socket's data callback: a shortcut through aiohttp's
internals. bench/client_frames.py measures what it buys (CPU per frame read, against aiohttp's
public ``ws.receive()``: 8.5 against 10.6 us here, 40 readers of 2,000 frames each), and
tests/test_bots.py fails when an aiohttp upgrade changes what it relies on."""

from __future__ import annotations

import asyncio
import logging
from collections.abc import Callable
from typing import Any

import aiohttp

log = logging.getLogger("lattice.client")


class DirectFrames:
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
    ) -> DirectFrames | None:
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

            class Sink(WebSocketDataQueue):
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
