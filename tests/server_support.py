"""Helpers of the server tests: servers in this process or in a child, raw sockets, tokens,
and a healthy client that measures its ack latency while an attack goes on."""

from __future__ import annotations

import asyncio
import contextlib
import os
import resource
import statistics
import sys
import time
from pathlib import Path

import aiohttp
import pytest
import pytest_asyncio

from clients.client import SessionClient
from session.protocol import decode_server_frame, encode_frame
from session.server import ServerConfig, start_server


async def serve(tmp_path: Path, **config):
    running = await start_server(ServerConfig(tmp_path / "data", **config))
    await running.server.create_session("s1")
    return running


def mint(running, role: str, session: str = "s1", **kw) -> str:
    return running.server.signer.mint(session, role, **kw)


async def upload(running, data: bytes, session: str | None = None) -> str:
    entry = await asyncio.to_thread(running.server.models.put_lat, data, session)
    return entry.sha256


class Raw:
    """A bare WebSocket speaking msgpack frames, for frames no well-behaved client sends."""

    def __init__(self, ws: aiohttp.ClientWebSocketResponse) -> None:
        self.ws = ws
        self.close_code: int | None = None

    @classmethod
    async def open(
        cls, http: aiohttp.ClientSession, running, token=None, client="c-raw", hello=True
    ) -> Raw:
        raw = cls(await http.ws_connect(running.ws_url, max_msg_size=0))
        if hello:
            await raw.send({"t": "hello", "v": 1, "token": token, "client": client})
            assert (await raw.recv_type("welcome"))["t"] == "welcome"
        return raw

    async def send(self, frame) -> None:
        await self.ws.send_bytes(frame if isinstance(frame, bytes) else encode_frame(frame))

    async def recv(self, timeout: float = 5.0) -> dict | None:
        msg = await asyncio.wait_for(self.ws.receive(), timeout)
        if msg.type == aiohttp.WSMsgType.CLOSE:
            self.close_code = msg.data  # the code in the close frame itself
        if msg.type != aiohttp.WSMsgType.BINARY:
            return None
        return decode_server_frame(msg.data)

    async def recv_type(self, kind: str, timeout: float = 5.0) -> dict:
        deadline = time.monotonic() + timeout
        while True:
            frame = await self.recv(max(0.01, deadline - time.monotonic()))
            if frame is None:
                raise AssertionError(f"closed ({self.ws.close_code}) while waiting for {kind}")
            if frame["t"] == kind:
                return frame

    async def closed(self, timeout: float = 5.0) -> tuple[int | None, list[dict]]:
        """Read until the server closes; returns the close code and the frames before it."""
        frames = []
        while True:
            frame = await self.recv(timeout)
            if frame is None:
                return self.close_code or self.ws.close_code, frames
            frames.append(frame)


class AckProbe:
    """A well-behaved presenter that posts a chat message every ``interval`` seconds and keeps
    the time from send to ack of each (the latency a participant feels during an attack)."""

    def __init__(self, url: str, token: str, interval: float = 0.05) -> None:
        self.client = SessionClient(url, token)
        self.interval = interval
        self.latencies: list[float] = []
        self._task: asyncio.Task | None = None

    async def __aenter__(self) -> AckProbe:
        await self.client.connect()
        self._task = asyncio.create_task(self._run())
        return self

    async def _run(self) -> None:
        i = 0
        while True:
            started = time.perf_counter()
            await self.client.submit({"type": "chat.post", "text": f"probe {i}"})
            self.latencies.append(time.perf_counter() - started)
            i += 1
            await asyncio.sleep(self.interval)

    async def warm(self, samples: int = 5, timeout: float = 20.0) -> float:
        """Wait for ``samples`` acks; returns their median (the latency before an attack)."""
        deadline = time.monotonic() + timeout
        while len(self.latencies) < samples:
            if time.monotonic() > deadline:
                raise AssertionError(f"only {len(self.latencies)} acks in {timeout} s")
            await asyncio.sleep(0.02)
        return self.median()

    def reset(self) -> None:
        self.latencies.clear()

    def median(self) -> float:
        return statistics.median(self.latencies)

    def worst(self) -> float:
        return max(self.latencies)

    async def __aexit__(self, *exc: object) -> None:
        assert self._task is not None
        self._task.cancel()
        with contextlib.suppress(asyncio.CancelledError):
            await self._task
        await self.client.close()


async def spawn_server(
    data: Path,
    *args: str,
    nofile: int | None = None,
) -> tuple[asyncio.subprocess.Process, str]:
    """``lattice serve`` in a process of its own on an ephemeral port (rate limit off, extra
    ``args`` appended, file descriptors limited to ``nofile``); returns it and its URL."""

    def limit_files() -> None:
        if nofile is not None:
            resource.setrlimit(resource.RLIMIT_NOFILE, (nofile, nofile))

    proc = await asyncio.create_subprocess_exec(
        sys.executable,
        "-m",
        "session",
        "serve",
        "--port",
        "0",
        "--data",
        str(data),
        "--rate-limit",
        "100000",
        *args,
        stdout=asyncio.subprocess.PIPE,
        stderr=asyncio.subprocess.PIPE,
        env={**os.environ, "PYTHONUNBUFFERED": "1"},
        preexec_fn=limit_files,
    )
    line = (await asyncio.wait_for(proc.stdout.readline(), 30)).decode()
    assert "listening on" in line, line + (await proc.stderr.read()).decode()
    return proc, line.split("listening on ")[1].split()[0]


# -- fixtures the server tests share (a module imports the ones it uses by name) -------------
@pytest.fixture(scope="module")
def demo_lat() -> bytes:
    """The generated demo jaw as .lat bytes."""
    from lattice_core.codec import encode
    from lattice_core.demo import demo_model

    return encode(demo_model())


@pytest_asyncio.fixture
async def running(tmp_path):
    """A server on a free loopback port with a fresh data dir (:func:`serve`)."""
    server = await serve(tmp_path)
    yield server
    await server.stop()


@pytest_asyncio.fixture
async def http():
    async with aiohttp.ClientSession() as session:
        yield session
