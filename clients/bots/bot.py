"""What a scenario works with: :class:`Bot` (a measured SessionClient) and :class:`SessionRun`
(one session's share of a run: joining, timing, the shared record of sent ops).

Measurements, all on :data:`~clients.bots.metrics.CLOCK`:
- ``fanout``: an ephemeral frame's ``ct`` (stamped by the sender just before sending) to the
  moment another bot's client hands it to the ``ephemeral`` callback;
- ``op_fanout``: a durable op's send to its arrival, in an ``ops`` frame, at every other bot of
  the session (records carry ``client`` and ``cseq``, which key :attr:`SessionRun.sent`);
- ``ack``: send to ack at the sender; ``join``: connect to synced (snapshot applied, head
  reached); ``resume``: connection cut to synced again.

Every bot also checks the op stream it applies: the same (client, cseq) twice is a duplicate, an
exactly-once violation; the client's own gap counter says whether the server ever skipped a seq.
"""

from __future__ import annotations

import asyncio
import contextlib
import random
from collections.abc import Awaitable, Callable, Coroutine
from typing import Any, Protocol

import aiohttp

from clients.bots.isolated import IsolatedBot, IsolatedSpec
from clients.bots.metrics import CLOCK, OpDeliveries, Recorder
from clients.bots.options import Options
from clients.client import ClientRejected, SessionClient, WouldBlock
from clients.shared_scenes import SharedScenes
from session.ops import OpRejected

ROLES_THAT_DRAG = frozenset({"host", "presenter", "editor", "bot"})


class Minter(Protocol):
    """Creates sessions and join tokens (from the server's data dir, or over HTTP)."""

    async def create_session(self, session: str) -> None: ...

    async def token(self, session: str, role: str, participant: str, name: str) -> str: ...

    def admin_token(self) -> str | None:
        """A token for the admin API (server statistics), or None if there is none."""
        ...


class Barrier(Protocol):
    """All sessions of a run (in every bot process) start their load phase together."""

    async def wait(self) -> float:
        """Wait for every session; returns the common start time on :data:`CLOCK`."""
        ...


class Bot:
    """One measured SessionClient of a session.

    Args:
        run: the session's run.
        index: bot number within the session (0 is the presenter in most scenarios).
        role: the role its token names.
        client: its (not yet connected) client.
        fanout: metric name for its ephemeral fan-out samples (the slow reader uses another
            name so that its own, deliberately bad, latency does not mix with the others').
    """

    def __init__(
        self, run: SessionRun, index: int, role: str, client: SessionClient, fanout: str
    ) -> None:
        self.run = run
        self.index = index
        self.role = role
        self.client = client
        self.fanout = fanout
        self.unexpected_errors = 0
        self._deliveries = OpDeliveries()
        self._down = asyncio.Event()
        self.rng = random.Random(run.rng.random())
        client.on("ephemeral", self._on_ephemeral)
        client.on("op", self._on_op)
        client.on("error", self._on_error)
        client.on("state", self._on_state)

    @property
    def metrics(self) -> Recorder:
        return self.run.metrics

    def _on_ephemeral(self, frame: dict) -> None:
        ct = frame.get("ct")
        if isinstance(ct, float):
            apart = self.run.apart_senders
            name = apart.get(frame.get("by", ""), self.fanout) if apart else self.fanout
            self.metrics.record(name, CLOCK.now() - ct)

    @property
    def duplicates(self) -> int:
        return self._deliveries.duplicates

    def _on_op(self, record: dict, scene: Any) -> None:
        key = self._deliveries.first(record)
        if key is None:
            return
        sent = self.run.sent.get(key)
        if sent is not None and key[0] != self.client.client_id:
            self.metrics.record("op_" + self.fanout, CLOCK.now() - sent)

    def _on_error(self, code: str, message: str, frame: dict) -> None:
        # Errors naming an op are counted where the op's ack is awaited (:meth:`send_op`).
        if "cseq" not in frame:
            self.unexpected_errors += 1
            self.metrics.error(code)

    def _on_state(self, connected: bool) -> None:
        if not connected:
            self._down.set()

    # -- acting -------------------------------------------------------------------------------
    def send_op(self, op: dict) -> int | None:
        """Send a durable op without waiting; its ack latency is recorded when it comes.

        Returns the client seq, or None when the client could not take it (counted as an error).
        """
        started = CLOCK.now()
        try:
            cseq = self.client.send(op)
        except (OpRejected, WouldBlock, ClientRejected) as exc:
            self.metrics.error(getattr(exc, "code", "would_block"))
            return None
        self.run.sent[(self.client.client_id, cseq)] = started
        self.run.spawn(self._await_ack(cseq, started), background=True)
        self.metrics.count("ops_sent")
        return cseq

    async def _await_ack(self, cseq: int, started: float) -> None:
        try:
            await self.client.wait_acked(cseq)
        except OpRejected as exc:
            if exc.code != "closed":
                self.unexpected_errors += 1
                self.metrics.error(exc.code)
            return
        self.metrics.record("ack", CLOCK.now() - started)

    def send_ephemeral(self, kind: str, **fields: Any) -> bool:
        """Send an ephemeral frame stamped with ``ct`` (the fan-out measurement)."""
        sent = self.client.send_ephemeral(kind, ct=CLOCK.now(), **fields)
        self.metrics.count("eph_sent" if sent else "eph_skipped")
        return sent

    async def join(self, timeout: float = 30.0) -> bool:
        """Connect and wait until synced; records ``join``. False (and an error) on failure."""
        started = CLOCK.now()
        try:
            await self.client.connect(timeout=timeout)
        except ClientRejected as exc:
            self.metrics.error(f"join_{exc.code}")
            return False
        except TimeoutError:
            self.metrics.error("join_timeout")
            return False
        self.metrics.record("join", CLOCK.now() - started)
        return True

    async def cut(self) -> None:
        """Drop the connection as a network failure would; the client resumes by itself."""
        self._down.clear()
        await self.client.drop_connection()

    async def wait_resumed(self, since: float, timeout: float) -> bool:
        """After :meth:`cut`: wait until synced again; records ``resume`` from ``since``."""
        try:
            async with asyncio.timeout(timeout):
                # wait_synced must not run before the client has seen its socket close.
                await self._down.wait()
                await self.client.wait_synced()
        except TimeoutError:
            self.metrics.error("resume_timeout")
            return False
        except ClientRejected as exc:
            self.metrics.error(f"resume_{exc.code}")
            return False
        self.metrics.record("resume", CLOCK.now() - since)
        return True


async def server_stats(url: str, admin_token: str | None) -> dict | None:
    """GET /api/stats (pid, limits, rooms, connections), or None if unavailable."""
    if admin_token is None:
        return None
    headers = {"Authorization": f"Bearer {admin_token}"}
    try:
        async with (
            aiohttp.ClientSession() as http,
            http.get(url.rstrip("/") + "/api/stats", headers=headers) as resp,
        ):
            if resp.status != 200:
                return None
            return await resp.json()
    except (aiohttp.ClientError, OSError):
        return None


class SessionRun:
    """One session's part of a run, handed to the scenario function.

    Attributes:
        session: session id; index: its number in the run; size: bots to create in it.
        options: scenario knobs; metrics: the process's recorder; rng: seeded per session.
        sent: (client id, cseq) -> send time of every durable op sent in this session.
        bots: every bot joined so far in this process; isolated: those joined in a process of
        their own (:meth:`join_isolated`); apart_senders: participant -> the metric name under
        which the others record the fan-out of the ephemeral frames it sends (an isolated bot's
        frames are stamped in its idle-priority process: ``from_<its fanout>``, not ``fanout``).
        ``start`` and ``deadline`` (on CLOCK) are set by :meth:`begin`.
    """

    def __init__(
        self,
        *,
        url: str,
        session: str,
        index: int,
        size: int,
        duration: float,
        options: Options,
        metrics: Recorder,
        minter: Minter,
        barrier: Barrier,
        seed: int,
        check: bool,
    ) -> None:
        self.url = url
        self.session = session
        self.index = index
        self.size = size
        self.duration = duration
        self.options = options
        self.metrics = metrics
        self.minter = minter
        self.check = check  # a real server: setup, statistics and convergence can be checked
        self.rng = random.Random(f"{seed}:{session}")
        self._barrier = barrier
        self.sent: dict[tuple[str, int], float] = {}
        self.bots: list[Bot] = []
        self.scenes = SharedScenes()  # the in-process mirrors apply each op once between them
        self.isolated: list[IsolatedBot] = []
        self.apart_senders: dict[str, str] = {}
        self.start: float | None = None
        self.deadline: float | None = None
        self.report: dict[str, Any] = {}  # scenario-specific results, merged into the run report
        self.finishers: list[Callable[[], Awaitable[None]]] = []  # run before the final check
        self.closers: list[Callable[[], Awaitable[None]]] = []  # run after the bots closed
        self._behaviours: set[asyncio.Task] = set()
        self._background: set[asyncio.Task] = set()
        self._joined = 0

    # -- joining ------------------------------------------------------------------------------
    async def make_bot(
        self, index: int, role: str, *, url: str | None = None, fanout: str = "fanout"
    ):
        """A bot with a fresh token (not yet connected)."""
        participant = f"b{index:04d}"
        token = await self.minter.token(self.session, role, participant, f"{role} bot {index}")
        client = SessionClient(
            url or self.url,
            token,
            client_id=f"{participant}.{self.rng.getrandbits(32):08x}",
            clock=CLOCK,
            rng=random.Random(self.rng.random()),
            shared=self.scenes,
        )
        return Bot(self, index, role, client, fanout)

    async def join(
        self, index: int, role: str, *, url: str | None = None, fanout: str = "fanout"
    ) -> Bot | None:
        """Create and connect one bot; None if it could not join (the error is counted)."""
        bot = await self.make_bot(index, role, url=url, fanout=fanout)
        if not await bot.join():
            await bot.client.close()
            return None
        self.bots.append(bot)
        self._joined += 1
        return bot

    async def join_isolated(
        self, index: int, role: str, *, throttled: bool, fanout: str = "slow_fanout"
    ) -> IsolatedBot | None:
        """Create and connect one bot in a child process of its own (see
        :mod:`clients.bots.isolated`), behind a throttled link if ``throttled``; None if it
        could not join (the error is counted). The runner checks its convergence and merges its
        measurements like those of :attr:`bots`."""
        participant = f"b{index:04d}"
        token = await self.minter.token(self.session, role, participant, f"{role} bot {index}")
        spec = IsolatedSpec(
            url=self.url,
            token=token,
            client_id=f"{participant}.{self.rng.getrandbits(32):08x}",
            seed=self.rng.random(),
            fanout=fanout,
            throttled=throttled,
        )
        bot = IsolatedBot(index, role, spec)
        self.apart_senders[participant] = f"from_{fanout}"
        if not await bot.start():
            self.metrics.error(bot.join_error or "join_failed")
            await bot.finish()
            return None
        self.isolated.append(bot)
        assert bot.join_seconds is not None
        self.metrics.record("join", bot.join_seconds)
        self._joined += 1
        return bot

    async def join_all(self, roles: list[str], *, concurrency: int | None = None) -> list[Bot]:
        """Join one bot per role (bot i gets roles[i]), at most ``concurrency`` at a time
        (default ``options.join_concurrency``; 0 means all at once). Returns those that joined,
        in index order."""
        limit = self.options.join_concurrency if concurrency is None else concurrency
        gate = asyncio.Semaphore(limit if limit > 0 else len(roles) or 1)

        async def one(i: int, role: str) -> Bot | None:
            async with gate:
                return await self.join(i, role)

        bots = await asyncio.gather(*(one(i, r) for i, r in enumerate(roles)))
        return [b for b in bots if b is not None]

    @property
    def joined(self) -> int:
        return self._joined

    async def server_stats(self) -> dict | None:
        """The server's GET /api/stats, or None (no admin token, or a relay)."""
        if not self.check:
            return None
        return await server_stats(self.url, self.minter.admin_token())

    # -- timing -------------------------------------------------------------------------------
    async def begin(self) -> None:
        """Wait until every session of the run has joined; the load phase starts then."""
        self.start = await self._barrier.wait()
        self.deadline = self.start + self.duration

    async def until(self, fraction: float) -> None:
        """Sleep until ``fraction`` of the load phase has passed (after :meth:`begin`)."""
        assert self.start is not None, "call begin() first"
        delay = self.start + fraction * self.duration - CLOCK.now()
        if delay > 0:
            await asyncio.sleep(delay)

    async def end(self) -> None:
        """Sleep until the end of the load phase."""
        await self.until(1.0)

    # -- tasks --------------------------------------------------------------------------------
    def spawn(self, coro: Coroutine, *, background: bool = False) -> asyncio.Task:
        """Run a behaviour (cancelled when the load phase ends) or, with ``background``, a
        short task the run awaits at the end (an ack, a probe)."""
        task = asyncio.get_running_loop().create_task(coro)
        tasks = self._background if background else self._behaviours
        tasks.add(task)
        task.add_done_callback(self._done)
        return task

    def _done(self, task: asyncio.Task) -> None:
        self._behaviours.discard(task)
        self._background.discard(task)
        if not task.cancelled() and task.exception() is not None:
            exc = task.exception()
            self.metrics.error(f"behaviour_{type(exc).__name__}")
            self.report.setdefault("behaviour_failures", []).append(repr(exc))

    async def stop_behaviours(self) -> None:
        """Cancel every behaviour (the load phase is over)."""
        tasks = list(self._behaviours)
        for task in tasks:
            task.cancel()
        for task in tasks:
            with contextlib.suppress(asyncio.CancelledError):
                await task

    async def drain_background(self, timeout: float) -> None:
        """Wait (bounded) for acks and probes still in flight."""
        if self._background:
            await asyncio.wait(list(self._background), timeout=timeout)
        for task in list(self._background):
            task.cancel()
