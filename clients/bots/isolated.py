"""A bot in a process of its own, at idle CPU priority: the slow reader.

Every bot of a process shares one event loop, so whatever one bot's client does delays every
other bot's receive time stamps there. For the slow reader that is an artefact, not server
behaviour: when its link recovers its client decodes and applies up to the server's queue
bound of backlog (1 MB of lattice edits: tens of ms of CPU at once), and its resync snapshot
is decoded whenever it has trickled through, in the loop that stamps the others' fan-out.
:class:`IsolatedBot` runs one :class:`~clients.client.SessionClient` (and, with ``throttled``,
the :class:`~clients.bots.throttle.ThrottledProxy` it connects through) in a child process:

- scheduled ``SCHED_IDLE`` on Linux (else at nice 19): on the shared bot core it runs only when
  the bot process has nothing to do, so its CPU never delays the others' measurements (the run
  reports the CPU it used and how long it waited for the core);
- it measures what a :class:`~clients.bots.bot.Bot` measures, on the same host-wide
  :data:`~clients.bots.metrics.CLOCK`: ephemeral fan-out (under the bot's ``fanout`` name), and
  the arrival time of every op, which the parent turns into op fan-out with the send times it
  holds; it counts duplicates, gaps and unexpected errors the same way.

The parent drives the child by calls over a pipe (``await bot.call(name, *args)``, answered
out of order by request id, so a cancelled call never confuses the next one): ``join``,
``rate`` (the link's B/s, None for unlimited), ``point`` / ``stop`` (its pointer behaviour),
``link`` (the proxy's byte counters), ``reach`` (wait for a seq, return seq and scene hash) and
``finish`` (close; returns the measurements, see :meth:`IsolatedBot.finish`).
"""

from __future__ import annotations

import asyncio
import contextlib
import itertools
import math
import multiprocessing
import os
import random
import threading
from dataclasses import asdict, dataclass
from typing import Any

from clients.bots.metrics import CLOCK, OpDeliveries, Recorder
from clients.bots.throttle import ThrottledProxy
from clients.client import ClientRejected, SessionClient

CALL_TIMEOUT = 30.0  # seconds a call may take beyond the time it asks for itself


@dataclass(frozen=True)
class IsolatedSpec:
    """What the child needs to connect: the server, its token and identity.

    url: the server's base URL; token: the bot's join token; client_id: its client id;
    seed: seeds its client's and behaviours' randomness; fanout: the metric name of its
    ephemeral fan-out samples; throttled: connect through a ThrottledProxy (unlimited until
    ``rate`` is called).
    """

    url: str
    token: str
    client_id: str
    seed: float
    fanout: str = "slow_fanout"
    throttled: bool = True


class IsolatedBot:
    """A bot running in a child process (see the module docstring).

    Args:
        index: bot number within the session; role: the role its token names.
        spec: how it connects.

    ``await start()`` launches the process and joins (returns False, the error counted by the
    caller, if it could not); ``await call(name, *args)``; ``await finish()`` once, at the end.
    """

    def __init__(self, index: int, role: str, spec: IsolatedSpec) -> None:
        self.index = index
        self.role = role
        self.spec = spec
        self.fanout = spec.fanout
        self.join_error: str | None = None
        self.join_seconds: float | None = None
        self.policy: str | None = None  # the child's CPU scheduling ("SCHED_IDLE", "nice 19")
        self.final: dict | None = None  # finish()'s result
        self._process: multiprocessing.process.BaseProcess | None = None
        self._conn: Any = None
        self._ids = itertools.count()
        self._waiting: dict[int, asyncio.Future] = {}
        self._send_lock = threading.Lock()

    @property
    def pid(self) -> int | None:
        return None if self._process is None else self._process.pid

    @property
    def client_id(self) -> str:
        return self.spec.client_id

    async def start(self, timeout: float = 30.0) -> bool:
        """Start the child and join; True once its client is synced."""
        ctx = multiprocessing.get_context("spawn")
        parent_end, child_end = ctx.Pipe(duplex=True)
        self._process = ctx.Process(target=_child_main, args=(child_end, self.spec), daemon=True)
        self._process.start()
        child_end.close()
        self._conn = parent_end
        loop = asyncio.get_running_loop()
        threading.Thread(target=self._pump, args=(loop,), daemon=True).start()
        try:
            answer = await self.call("join", timeout, timeout=timeout + CALL_TIMEOUT)
        except (ConnectionError, RuntimeError, TimeoutError) as exc:
            self.join_error = f"join_{type(exc).__name__}"
            return False
        self.join_error = answer.get("error")
        self.join_seconds = answer.get("seconds")
        self.policy = answer.get("policy")
        return self.join_error is None

    def _pump(self, loop: asyncio.AbstractEventLoop) -> None:
        # The child's answers, handed to the waiting calls on the loop's thread.
        while True:
            try:
                ident, ok, value = self._conn.recv()
            except (EOFError, OSError):
                loop.call_soon_threadsafe(self._fail_all)
                return
            loop.call_soon_threadsafe(self._resolve, ident, ok, value)

    def _resolve(self, ident: int, ok: bool, value: Any) -> None:
        future = self._waiting.pop(ident, None)
        if future is None or future.done():
            return  # the caller gave up (cancelled or timed out)
        if ok:
            future.set_result(value)
        else:
            future.set_exception(RuntimeError(f"isolated bot {self.client_id}: {value}"))

    def _fail_all(self) -> None:
        for future in self._waiting.values():
            if not future.done():
                future.set_exception(
                    ConnectionError(f"isolated bot {self.client_id}: its process is gone")
                )
        self._waiting.clear()

    async def call(self, name: str, *args: Any, timeout: float = CALL_TIMEOUT) -> Any:
        """Run ``name(*args)`` in the child and return its answer.

        Raises ConnectionError if the child is gone, RuntimeError if the call failed there,
        TimeoutError after ``timeout`` seconds."""
        if self._conn is None:
            raise ConnectionError(f"isolated bot {self.client_id} is not started")
        ident = next(self._ids)
        future = asyncio.get_running_loop().create_future()
        self._waiting[ident] = future
        try:
            with self._send_lock:
                self._conn.send((ident, name, args))
        except (BrokenPipeError, OSError) as exc:
            self._waiting.pop(ident, None)
            raise ConnectionError(f"isolated bot {self.client_id}: {exc}") from exc
        try:
            async with asyncio.timeout(timeout):
                return await future
        finally:
            self._waiting.pop(ident, None)

    async def finish(self) -> dict:
        """Close the bot and end its process; returns (and keeps in :attr:`final`) ``{metrics:
        Recorder.to_dict(), statistics: ClientStatistics as a dict, connected: at the end,
        duplicates, arrivals: [[client, cseq, t], ...] of every op it applied}``. A child that
        died yields an empty result with ``lost`` set."""
        if self.final is not None:
            return self.final
        try:
            self.final = await self.call("finish")
        except (ConnectionError, RuntimeError, TimeoutError) as exc:
            self.final = {"lost": repr(exc), "connected": False}
        if self._process is not None:
            await asyncio.to_thread(self._process.join, 10.0)
            if self._process.is_alive():
                self._process.kill()
                await asyncio.to_thread(self._process.join, 5.0)
        if self._conn is not None:
            self._conn.close()
        return self.final


# -- the child ----------------------------------------------------------------------------------


def _lower_priority() -> str:
    """Run only when nothing else on the core wants it; returns the policy in effect."""
    if hasattr(os, "sched_setscheduler") and hasattr(os, "SCHED_IDLE"):
        try:
            os.sched_setscheduler(0, os.SCHED_IDLE, os.sched_param(0))
            return "SCHED_IDLE"
        except OSError:
            pass
    with contextlib.suppress(OSError):
        os.nice(19)
    return "nice 19"


def _child_main(conn: Any, spec: IsolatedSpec) -> None:
    policy = _lower_priority()
    asyncio.run(_Agent(conn, spec, policy).serve())


class _Agent:
    """The child's side: one client, its proxy, its measurements, and the calls it answers."""

    def __init__(self, conn: Any, spec: IsolatedSpec, policy: str) -> None:
        self.conn = conn
        self.spec = spec
        self.policy = policy
        self.metrics = Recorder()
        self.rng = random.Random(spec.seed)
        self.proxy: ThrottledProxy | None = None
        self.client: SessionClient | None = None
        self.arrivals: list[list] = []
        self._deliveries = OpDeliveries()
        self._behaviours: set[asyncio.Task] = set()
        self._done = asyncio.Event()

    async def serve(self) -> None:
        loop = asyncio.get_running_loop()
        lock = threading.Lock()

        def answer(ident: int, task: asyncio.Future) -> None:
            if task.cancelled():
                reply = (ident, False, "cancelled")
            elif task.exception() is not None:
                reply = (ident, False, repr(task.exception()))
            else:
                reply = (ident, True, task.result())
            with lock, contextlib.suppress(BrokenPipeError, OSError):
                self.conn.send(reply)

        def dispatch(ident: int, name: str, args: tuple) -> None:
            method = getattr(self, f"do_{name}", None)
            if method is None:
                answer(ident, _failed(loop, ValueError(f"no call named {name!r}")))
                return
            task = loop.create_task(method(*args))
            task.add_done_callback(lambda t: answer(ident, t))

        def read() -> None:
            while True:
                try:
                    ident, name, args = self.conn.recv()
                except (EOFError, OSError):  # the parent is gone: so are we
                    loop.call_soon_threadsafe(self._done.set)
                    return
                loop.call_soon_threadsafe(dispatch, ident, name, args)

        threading.Thread(target=read, daemon=True).start()
        await self._done.wait()
        await self._close()

    # -- measurements (the same as Bot's) ---------------------------------------------------
    def _on_ephemeral(self, frame: dict) -> None:
        ct = frame.get("ct")
        if isinstance(ct, float):
            self.metrics.record(self.spec.fanout, CLOCK.now() - ct)

    def _on_op(self, record: dict, scene: Any) -> None:
        key = self._deliveries.first(record)
        if key is not None and key[0] != self.spec.client_id:
            self.arrivals.append([*key, CLOCK.now()])

    def _on_error(self, code: str, message: str, frame: dict) -> None:
        if "cseq" not in frame:
            self.metrics.error(code)

    # -- calls -------------------------------------------------------------------------------------
    async def do_join(self, timeout: float) -> dict:
        url = self.spec.url
        if self.spec.throttled:
            from urllib.parse import urlsplit

            parts = urlsplit(url)
            if parts.hostname is None or parts.port is None:
                raise ValueError(f"url={url!r} needs an explicit host and port")
            self.proxy = ThrottledProxy(parts.hostname, parts.port)
            await self.proxy.start()
            url = self.proxy.url
        client = self.client = SessionClient(
            url,
            self.spec.token,
            client_id=self.spec.client_id,
            clock=CLOCK,
            rng=random.Random(self.rng.random()),
        )
        client.on("ephemeral", self._on_ephemeral)
        client.on("op", self._on_op)
        client.on("error", self._on_error)
        started = CLOCK.now()
        try:
            await client.connect(timeout=timeout)
        except ClientRejected as exc:
            return {"error": f"join_{exc.code}"}
        except TimeoutError:
            return {"error": "join_timeout"}
        return {"error": None, "seconds": CLOCK.now() - started, "policy": self.policy}

    async def do_rate(self, rate: float | None) -> None:
        if self.proxy is None:
            raise ValueError("this bot has no throttled link")
        if rate is not None and not (math.isfinite(rate) and rate > 0):
            raise ValueError(f"rate={rate} must be positive or None")
        self.proxy.rate = rate

    async def do_point(self, node: str, period: float) -> None:
        """A pointer on ``node`` every ``period`` s, as the in-process scenarios' ``point``."""

        async def point() -> None:
            client = self.client
            assert client is not None
            while True:
                await asyncio.sleep(period)
                scene = client.scene
                patches = scene.models[scene.nodes[node].model].n_patches
                anchor = [node, self.rng.randrange(patches), self.rng.random(), self.rng.random()]
                client.send_ephemeral("pointer", ct=CLOCK.now(), anchor=anchor)

        task = asyncio.get_running_loop().create_task(point())
        self._behaviours.add(task)

    async def do_stop(self) -> None:
        for task in list(self._behaviours):
            task.cancel()
        for task in list(self._behaviours):
            with contextlib.suppress(asyncio.CancelledError):
                await task
            if not task.cancelled() and task.exception() is not None:
                self.metrics.error(f"behaviour_{type(task.exception()).__name__}")
        self._behaviours.clear()

    async def do_link(self) -> dict:
        p = self.proxy
        if p is None:
            return {"bytes_down": None, "largest_down": None, "bytes_up": None}
        return {"bytes_down": p.bytes_down, "largest_down": p.largest_down, "bytes_up": p.bytes_up}

    async def do_reach(self, seq: int, timeout: float) -> dict:
        """Wait (at most ``timeout`` s) until the mirror is at ``seq``; its seq and hash then."""
        client = self.client
        assert client is not None
        with contextlib.suppress(TimeoutError, ClientRejected):
            await client.wait_seq(seq, timeout=max(0.0, timeout))
        return {"seq": client.seq, "hash": client.scene_hash(), "participant": client.participant}

    async def do_finish(self) -> dict:
        await self.do_stop()
        client = self.client
        out = {
            "metrics": self.metrics.to_dict(),
            "statistics": None if client is None else asdict(client.statistics()),
            "connected": client is not None and client.connected,
            "participant": None if client is None else client.participant,
            "duplicates": self._deliveries.duplicates,
            "arrivals": self.arrivals,
            "policy": self.policy,
        }
        await self._close()
        # Answer first (the done callback runs after this returns), then stop the loop.
        asyncio.get_running_loop().call_later(0.2, self._done.set)
        return out

    async def _close(self) -> None:
        if self.client is not None:
            await self.client.close()
            self.client = None
        if self.proxy is not None:
            await self.proxy.close()
            self.proxy = None


def _failed(loop: asyncio.AbstractEventLoop, exc: Exception) -> asyncio.Future:
    future = loop.create_future()
    future.set_exception(exc)
    return future
