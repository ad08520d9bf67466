"""One process's share of a bot run: :class:`Part` runs its sessions' scenarios, measures
them and checks convergence (:func:`converge`); the collector and descriptor settings a
bot process needs (:func:`quiet_gc`, :func:`raise_fd_limit`)."""

from __future__ import annotations

import asyncio
import contextlib
import gc
import resource
from collections.abc import Callable
from dataclasses import asdict
from typing import Any

import aiohttp

from clients.bots.bot import Barrier, Bot, SessionRun
from clients.bots.config import RunConfig
from clients.bots.isolated import CALL_TIMEOUT, IsolatedBot
from clients.bots.metrics import CLIENT_TOTALS, CLOCK, Recorder
from clients.bots.scenarios import SCENARIOS
from clients.bots.tokens import HttpMinter, minter_for
from clients.client import ClientRejected

LAG_EVERY = 0.05  # seconds between event-loop lag probes
GC_PAUSE_KEPT = 0.002  # collector pauses at least this long (s) go into the bots' timeline


@contextlib.contextmanager
def quiet_gc():
    """Keep the cyclic garbage collector from pausing the bots mid-measurement.

    Objects alive at the start are frozen (never scanned again), and so are those the joins
    built, when the load phase starts (:func:`settle_gc`); young collections run 500 times less
    often; scene values and frames are freed by reference counting anyway.
    """
    threshold = gc.get_threshold()
    gc.freeze()
    gc.set_threshold(350_000, threshold[1], threshold[2])
    try:
        yield
    finally:
        gc.set_threshold(*threshold)
        gc.unfreeze()


def settle_gc() -> None:
    """Freeze what the joins built (clients, mirrors, sockets), at the start of the load phase:
    it lives until the end of the run, and a full collection that scans it stalls every bot
    for tens of milliseconds with 1,000 clients. Undone by :func:`quiet_gc` at the end."""
    gc.freeze()


def raise_fd_limit(needed: int) -> tuple[int, int]:
    """Raise this process's soft descriptor limit toward ``needed`` (at most the hard limit);
    returns (soft, hard) after."""
    soft, hard = resource.getrlimit(resource.RLIMIT_NOFILE)
    want = needed if hard == resource.RLIM_INFINITY else min(needed, hard)
    if soft != resource.RLIM_INFINITY and soft < want:
        resource.setrlimit(resource.RLIMIT_NOFILE, (want, hard))
        soft = want
    return soft, hard


# -- one process's share of the run ------------------------------------------------------------


class LocalBarrier:
    """Every session in this process starts its load when the last one has joined."""

    def __init__(self, parties: int, on_ready: Callable[[], Any] | None = None) -> None:
        self.parties = parties
        self._arrived = 0
        self._start: asyncio.Future | None = None
        self._on_ready = on_ready

    async def wait(self) -> float:
        if self._start is None:
            self._start = asyncio.get_running_loop().create_future()
        self._arrived += 1
        if self._arrived == self.parties:
            settle_gc()
            start = await self._on_ready() if self._on_ready is not None else CLOCK.now()
            self._start.set_result(start)
        return await asyncio.shield(self._start)


class Part:
    """The sessions one process runs, their bots and the process's recorder."""

    def __init__(
        self, config: RunConfig, sessions: list[tuple[int, str, int]], barrier: Barrier
    ) -> None:
        self.config = config
        self.metrics = Recorder()
        self.minter = minter_for(config)
        self.runs = [
            SessionRun(
                url=config.url,
                session=name,
                index=index,
                size=size,
                duration=config.duration,
                options=config.options,
                metrics=self.metrics,
                minter=self.minter,
                barrier=barrier,
                seed=config.seed,
                check=config.target == "server",
            )
            for index, name, size in sessions
        ]
        self.phase = "join"
        self.converged: dict[str, dict] = {}
        self.offline: list[str | None] = []
        self._lag_task: asyncio.Task | None = None
        # lag_max_ms: the worst loop lag of each second of the load phase; gc_pauses: [s into
        # the load phase, generation, ms] of each collection of GC_PAUSE_KEPT or more.
        self.timeline: dict[str, list] = {"lag_max_ms": [], "gc_pauses": []}
        self._gc_started = 0.0

    async def load(self) -> None:
        """Run the scenario in every session until the end of the load phase."""
        self._lag_task = asyncio.create_task(self._probe_lag())
        scenario = SCENARIOS[self.config.scenario]

        async def one(run: SessionRun) -> None:
            try:
                await scenario(run)
            finally:
                await run.stop_behaviours()

        await asyncio.gather(*(one(run) for run in self.runs))
        self.phase = "settle"

    async def _probe_lag(self) -> None:
        # How late the event loop wakes a sleeper: above a few ms, the bots themselves add
        # latency to every measurement (a saturated bot process). The worst lag of every second
        # and the collector's pauses are kept as a timeline, to tell when an outlier happened.
        gc.callbacks.append(self._gc_pause)
        try:
            while True:
                due = CLOCK.now() + LAG_EVERY
                await asyncio.sleep(LAG_EVERY)
                if self._phase() == "load":
                    lag = CLOCK.now() - due
                    self.metrics.record("loop_lag", lag)
                    start = min(run.start for run in self.runs if run.start is not None)
                    second = int(CLOCK.now() - start)
                    worst = self.timeline["lag_max_ms"]
                    worst.extend([0.0] * (second + 1 - len(worst)))
                    worst[second] = max(worst[second], round(lag * 1e3, 1))
        finally:
            gc.callbacks.remove(self._gc_pause)

    def _gc_pause(self, phase: str, info: dict) -> None:
        if phase == "start":
            self._gc_started = CLOCK.now()
            return
        pause = CLOCK.now() - self._gc_started
        starts = [run.start for run in self.runs if run.start is not None]
        if pause >= GC_PAUSE_KEPT and starts and self._phase() == "load":
            at = self._gc_started - min(starts)
            self.timeline["gc_pauses"].append(
                [round(at, 3), info["generation"], round(pause * 1e3, 1)]
            )

    def _phase(self) -> str:
        if self.phase == "settle":
            return "settle"
        deadlines = [run.deadline for run in self.runs]
        if None in deadlines:
            return "join"
        return "load" if CLOCK.now() < max(d for d in deadlines if d is not None) else "settle"

    async def settle(self) -> None:
        """Await acks, then compare every bot's scene hash with the server's."""
        timeout = self.config.options.settle_timeout
        for run in self.runs:
            for finisher in run.finishers:
                await finisher()
        await asyncio.gather(*(run.drain_background(timeout) for run in self.runs))
        if self._lag_task is not None:
            self._lag_task.cancel()
        if self.config.target == "server":
            results = await asyncio.gather(
                *(converge(run, self._timeout_for(run)) for run in self.runs)
            )
            self.converged = {run.session: r for run, r in zip(self.runs, results, strict=True)}

    def _timeout_for(self, run: SessionRun) -> float:
        slow = any(b.fanout == "slow_fanout" for b in run.bots) or any(
            b.fanout == "slow_fanout" for b in run.isolated
        )
        o = self.config.options
        return o.settle_timeout + (o.catchup_timeout if slow else 0.0)

    async def close(self) -> None:
        # A bot whose connection is gone at the end (and that is not coming back) is a failure
        # the relay's runs, which have no convergence check, would otherwise not show.
        self.offline = [
            b.client.participant for run in self.runs for b in run.bots if not b.client.connected
        ]
        for run in self.runs:
            finals = await asyncio.gather(*(b.finish() for b in run.isolated))
            for bot, final in zip(run.isolated, finals, strict=True):
                self._take_isolated(run, bot, final)
            await asyncio.gather(*(b.client.close() for b in run.bots), return_exceptions=True)
            for closer in run.closers:
                await closer()
        if isinstance(self.minter, HttpMinter):
            await self.minter.close()

    def _take_isolated(self, run: SessionRun, bot: IsolatedBot, final: dict) -> None:
        """Merge what an isolated bot measured: its histograms and errors, and the op fan-out
        of the ops it applied (their send times are in ``run.sent``, in this process)."""
        if not final.get("connected"):
            self.offline.append(final.get("participant") or bot.client_id)
        if "lost" in final:
            self.metrics.error("isolated_bot_lost")
            return
        self.metrics.merge(Recorder.from_dict(final["metrics"]))
        name = "op_" + bot.fanout
        for client, cseq, arrived in final["arrivals"]:
            sent = run.sent.get((client, cseq))
            if sent is not None:
                self.metrics.histogram(name).record(arrived - sent)

    def progress(self) -> dict:
        online = sum(b.client.connected for run in self.runs for b in run.bots)
        return {
            "phase": self._phase(),
            "joined": sum(run.joined for run in self.runs),
            "online": online,
            "errors": sum(self.metrics.errors.values()),
            "fanout": self.metrics.histogram("fanout").to_dict(),
            "ack": self.metrics.histogram("ack").to_dict(),
        }

    def result(self) -> dict:
        """This process's measurements, in a picklable form."""
        bots = [b for run in self.runs for b in run.bots]
        stats = [asdict(b.client.statistics()) for b in bots]
        finals = [b.final or {} for run in self.runs for b in run.isolated]
        stats += [f["statistics"] for f in finals if f.get("statistics")]
        duplicates = sum(b.duplicates for b in bots) + sum(f.get("duplicates", 0) for f in finals)
        total = {key: sum(s[key] for s in stats) for key in CLIENT_TOTALS}
        # The in-process mirrors of a session compute each op once between them (SharedScenes);
        # an isolated bot computes every op it applies.
        total["ops_computed"] = sum(run.scenes.misses for run in self.runs) + sum(
            f["statistics"]["ops_applied"] for f in finals if f.get("statistics")
        )
        return {
            "metrics": self.metrics.to_dict(),
            "sessions": {run.session: run.report for run in self.runs},
            "converged": self.converged,
            "bots": len(bots) + len(finals),
            "duplicates": duplicates,
            **total,
            "offline": self.offline,
            "timeline": self.timeline,
        }


async def converge(run: SessionRun, timeout: float) -> dict:
    """Wait for every bot of ``run`` to reach the server's committed seq and compare hashes.

    Returns ``{converged, seq, hash, diverged: [participant...], lagging: [...], seconds:
    {participant: s to converge}}``. The server may still sequence ops (a late leave): then
    the check is repeated at its new head.
    """
    started = CLOCK.now()
    deadline = started + timeout
    bots = run.bots
    out: dict[str, Any] = {
        "converged": False,
        "seq": None,
        "hash": None,
        "diverged": [],
        "lagging": [],
    }
    if not bots:
        out["lagging"] = ["no bot joined"]
        return out
    done_at: dict[str, float] = {}

    async def reach(bot: Bot, seq: int) -> tuple[str | None, int, str | None]:
        """(participant, seq, scene hash if at ``seq``) once the bot is at ``seq`` or late."""
        remaining = deadline - CLOCK.now()
        with contextlib.suppress(TimeoutError, ClientRejected):
            await bot.client.wait_seq(seq, timeout=max(0.0, remaining))
            done_at.setdefault(bot.client.participant or "?", CLOCK.now() - started)
        at = bot.client.seq
        return bot.client.participant, at, bot.client.scene_hash() if at == seq else None

    async def reach_isolated(bot: IsolatedBot, seq: int) -> tuple[str | None, int, str | None]:
        remaining = max(0.0, deadline - CLOCK.now())
        try:
            got = await bot.call("reach", seq, remaining, timeout=remaining + CALL_TIMEOUT)
        except (ConnectionError, RuntimeError, TimeoutError):
            return bot.client_id, -1, None
        if got["seq"] >= seq:
            done_at.setdefault(got["participant"] or "?", CLOCK.now() - started)
        return got["participant"], got["seq"], got["hash"] if got["seq"] == seq else None

    for _ in range(10):
        try:
            state = await bots[0].client.server_state()
        except (aiohttp.ClientError, OSError) as exc:
            out["lagging"] = [f"server state unavailable: {exc}"]
            return out
        seq, want = state["seq"], state["hash"]
        mirrors = await asyncio.gather(
            *(reach(b, seq) for b in bots), *(reach_isolated(b, seq) for b in run.isolated)
        )
        if any(at > seq for _, at, _ in mirrors) and CLOCK.now() < deadline:
            continue  # the server moved on while we waited: check at its new head
        out.update(seq=seq, hash=want)
        out["lagging"] = [who for who, at, _ in mirrors if at != seq]
        out["diverged"] = [who for who, at, got in mirrors if at == seq and got != want]
        out["converged"] = not out["lagging"] and not out["diverged"]
        out["seconds"] = {p: round(s, 3) for p, s in done_at.items()}
        return out
    out["lagging"] = ["the server's head kept moving"]
    return out
