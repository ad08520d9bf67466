"""A loopback TCP proxy that reads from the server at a set byte rate: the slow reader's link.

The slow-reader bot is an ordinary SessionClient that connects through this proxy. Bytes from
the bot to the server pass at once; bytes from the server are read from the upstream socket at
``rate`` bytes per second. The upstream socket has a small receive buffer (set before connect,
which also turns off the kernel's receive-buffer autotuning), so the server's own send path
fills up as it would for a client on a slow link: that is what the server's bounded send queue
is there for.

The upstream socket also announces an Ethernet-sized MSS. Loopback's MSS is about 64 KB, and
the kernel sizes a socket's send buffer from cwnd x MSS, so on loopback the server's kernel
buffer would swallow megabytes of backlog that on a real network path it never could.
"""

from __future__ import annotations

import asyncio
import contextlib
import socket

CHUNK = 1024  # bytes per upstream read while throttled; 10 reads/s at 10 KB/s
RCVBUF = 4096  # upstream SO_RCVBUF (the kernel doubles it)
MSS = 1460  # upstream TCP_MAXSEG: an Ethernet path, not loopback's 64 KB


class ThrottledProxy:
    """Forward 127.0.0.1:<port> to ``host:port``, reading the server side at ``rate`` B/s.

    Args:
        host, port: the server.
        rate: bytes per second from the server, or None for no limit. It can be changed while
            connections are open (a scenario throttles the link half way through).

    Use ``await proxy.start()``, connect to :attr:`url`, ``await proxy.close()``.
    """

    def __init__(
        self, host: str, port: int, rate: float | None = None, *, mss: int | None = MSS
    ) -> None:
        if rate is not None and rate <= 0:
            raise ValueError(f"rate={rate} must be positive or None")
        self.host = host
        self.port = port
        self.rate = rate
        self.mss = mss
        self.bytes_down = 0  # from the server, over every connection
        self.bytes_up = 0
        self.largest_down = 0  # from the server, over the connection that got the most
        self._server: asyncio.Server | None = None
        self._tasks: set[asyncio.Task] = set()
        self._writers: set[asyncio.StreamWriter] = set()

    @property
    def url(self) -> str:
        assert self._server is not None, "start() the proxy first"
        port = self._server.sockets[0].getsockname()[1]
        return f"http://127.0.0.1:{port}"

    async def start(self) -> None:
        self._server = await asyncio.start_server(self._accept, "127.0.0.1", 0)

    async def close(self) -> None:
        """Stop accepting and close every proxied connection (both sides)."""
        if self._server is not None:
            self._server.close()
        for writer in list(self._writers):
            writer.close()
        if self._tasks:
            await asyncio.wait(list(self._tasks), timeout=5.0)
        if self._server is not None:
            await self._server.wait_closed()

    async def _accept(self, down_r: asyncio.StreamReader, down_w: asyncio.StreamWriter) -> None:
        task = asyncio.current_task()
        assert task is not None
        self._tasks.add(task)
        self._writers.add(down_w)
        up_w: asyncio.StreamWriter | None = None
        try:
            loop = asyncio.get_running_loop()
            sock = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
            sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, RCVBUF)
            if self.mss is not None:
                sock.setsockopt(socket.IPPROTO_TCP, socket.TCP_MAXSEG, self.mss)
            sock.setblocking(False)
            try:
                await loop.sock_connect(sock, (self.host, self.port))
            except OSError:
                sock.close()
                return
            # limit=CHUNK: the stream stops reading the socket past 2 * CHUNK buffered bytes.
            up_r, up_w = await asyncio.open_connection(sock=sock, limit=CHUNK)
            self._writers.add(up_w)
            counted = [0]
            pipes = [
                asyncio.create_task(self._pipe(down_r, up_w, counted, throttled=False)),
                asyncio.create_task(self._pipe(up_r, down_w, counted, throttled=True)),
            ]
            try:
                await asyncio.wait(pipes, return_when=asyncio.FIRST_COMPLETED)
            finally:
                for pipe in pipes:
                    pipe.cancel()
                await asyncio.gather(*pipes, return_exceptions=True)
        finally:
            for writer in (up_w, down_w):
                if writer is not None:
                    writer.close()
                    self._writers.discard(writer)
            self._tasks.discard(task)

    async def _pipe(
        self,
        reader: asyncio.StreamReader,
        writer: asyncio.StreamWriter,
        counted: list[int],
        *,
        throttled: bool,
    ) -> None:
        with contextlib.suppress(ConnectionError, OSError):
            while True:
                rate = self.rate if throttled else None
                data = await reader.read(CHUNK if rate is not None else 1 << 16)
                if not data:
                    return
                writer.write(data)
                await writer.drain()
                if throttled:
                    self.bytes_down += len(data)
                    counted[0] += len(data)
                    self.largest_down = max(self.largest_down, counted[0])
                    if rate is not None:
                        await asyncio.sleep(len(data) / rate)
                else:
                    self.bytes_up += len(data)
