"""Run a scenario: provision sessions and tokens, run the bots, check convergence, report.

A run has four steps:
1. provision: create the sessions, upload the demo model and build each session's scene (one
   node per dragging bot, the jaw track), with tokens minted from the server's data dir or
   through the HTTP API with an admin or host token;
2. load: the scenario joins its bots in every session, all sessions start their load phase
   together, and it runs for ``duration`` seconds;
3. settle: behaviours stop, every ack is awaited, every bot's scene hash is compared with the
   server's at the same seq, and the server's statistics are read (its pid, to read its CPU from
   ``/proc``, and the send-queue peaks of each connection);
4. close, and the report: one dict (see :func:`build_report`), the ``--json`` output.

Bots run in one asyncio process, or in ``procs`` processes with the sessions split between them
(each process measures its own bots; histograms merge). All share :data:`metrics.CLOCK`.
"""

from __future__ import annotations

import asyncio
import base64
import contextlib
import gc
import json
import multiprocessing
import os
import resource
import secrets
import threading
from collections.abc import Callable
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any
from urllib.parse import urlsplit

import aiohttp

from clients.bots.bot import Barrier, Bot, Options, SessionRun, server_stats
from clients.bots.isolated import CALL_TIMEOUT, IsolatedBot
from clients.bots.metrics import CLIENT_TOTALS, CLOCK, CpuSampler, Histogram, Recorder
from clients.bots.report import build_report
from clients.bots.scenarios import SCENARIOS, setup_ops
from clients.client import ClientRejected, SessionClient

TARGETS = ("server", "relay")
PROGRESS_EVERY = 0.5  # seconds between progress reports
SETUP_CONCURRENCY = 10  # sessions set up at once before the run
LAG_EVERY = 0.05  # seconds between event-loop lag probes
GC_PAUSE_KEPT = 0.002  # collector pauses at least this long (s) go into the bots' timeline


class RunError(Exception):
    """The run could not be set up (bad arguments, unreachable server, refused token)."""


@dataclass(frozen=True)
class RunConfig:
    """One bot run.

    url: server base URL (``http://127.0.0.1:8765``).
    scenario: a name in :data:`SCENARIOS`.
    clients: bots in total, spread over ``sessions`` sessions (the first get one more when
        ``clients`` is not a multiple).
    duration: seconds of the load phase (joining comes before it).
    data_dir: the server's data dir, to mint tokens and create sessions locally; or
    token: an admin token (any number of sessions) or a session's host token (that session).
    target: ``server``, or ``relay`` for bench/relay.py (no scene: no setup, no statistics and
        no convergence check).
    procs: bot processes (sessions are split between them).
    server_pid: a local server process to read CPU from when the server has no stats endpoint
        (the relay); a real server tells its pid through GET /api/stats.
    """

    url: str
    scenario: str
    clients: int
    duration: float
    sessions: int = 1
    data_dir: Path | None = None
    token: str | None = None
    target: str = "server"
    options: Options = field(default_factory=Options)
    seed: int = 0
    procs: int = 1
    server_pid: int | None = None

    def __post_init__(self) -> None:
        if self.scenario not in SCENARIOS:
            raise RunError(f"scenario={self.scenario!r} is not one of {', '.join(SCENARIOS)}")
        if self.clients < 1:
            raise RunError(f"clients={self.clients} must be >= 1")
        if not 1 <= self.sessions <= self.clients:
            raise RunError(f"sessions={self.sessions} must be in 1..clients={self.clients}")
        if self.duration <= 0:
            raise RunError(f"duration={self.duration} must be positive")
        if self.target not in TARGETS:
            raise RunError(f"target={self.target!r} is not one of {', '.join(TARGETS)}")
        if (self.data_dir is None) == (self.token is None):
            raise RunError("pass exactly one of data_dir (mint tokens locally) or token")
        if not 1 <= self.procs <= self.sessions:
            raise RunError(f"procs={self.procs} must be in 1..sessions={self.sessions}")
        parts = urlsplit(self.url)
        if parts.scheme not in ("http", "https") or parts.hostname is None:
            raise RunError(f"url={self.url!r} is not an http(s) URL with a host")


# -- tokens and sessions ------------------------------------------------------------------------


class DataDirMinter:
    """Mints tokens with the secret in the server's data dir, as ``lattice token`` does.

    ``create``: make the dir and its secret if missing (a relay checks no signature); a
    server's dir must already hold ``secret.key``, or every token would be refused as forged.
    """

    def __init__(self, data_dir: Path, *, create: bool = False) -> None:
        from session.auth import SECRET_FILE, signer_for

        if not create and not (Path(data_dir) / SECRET_FILE).is_file():
            raise RunError(
                f"{data_dir} has no {SECRET_FILE}: pass the server's --data dir (or --token)"
            )
        self.data_dir = Path(data_dir)
        try:
            self.signer = signer_for(self.data_dir)
        except (PermissionError, ValueError) as exc:
            raise RunError(str(exc)) from exc

    async def create_session(self, session: str) -> None:
        from session.cli import ensure_session

        await ensure_session(self.data_dir, session)

    async def token(self, session: str, role: str, participant: str, name: str) -> str:
        return self.signer.mint(session, role, participant=participant, name=name)

    def admin_token(self) -> str:
        from session.auth import ADMIN_SESSION

        return self.signer.mint(ADMIN_SESSION, "host", name="bots-admin", ttl=3600.0)


class HttpMinter:
    """Creates sessions and mints tokens through the HTTP API with an admin or host token."""

    def __init__(self, url: str, token: str) -> None:
        self.url = url.rstrip("/")
        self.bearer = token
        claims = _unverified_claims(token)
        self.session = claims.get("s")
        self.is_admin = self.session == "*"
        if not self.is_admin and claims.get("r") != "host":
            raise RunError(
                f"--token is a {claims.get('r')!r} token; bots need an admin token or a host "
                "token of the session to mint one token per bot"
            )
        self._http: aiohttp.ClientSession | None = None

    async def _post(self, path: str, body: dict) -> tuple[int, dict]:
        if self._http is None:
            self._http = aiohttp.ClientSession()
        headers = {"Authorization": f"Bearer {self.bearer}"}
        async with self._http.post(self.url + path, json=body, headers=headers) as resp:
            return resp.status, await resp.json()

    async def create_session(self, session: str) -> None:
        if not self.is_admin:
            if session != self.session:
                raise RunError(f"a host token of {self.session!r} cannot create {session!r}")
            return
        status, body = await self._post("/api/sessions", {"session": session})
        if status not in (201, 409):
            raise RunError(f"creating session {session!r}: {status} {body}")

    async def token(self, session: str, role: str, participant: str, name: str) -> str:
        status, body = await self._post(
            f"/api/sessions/{session}/tokens",
            {"role": role, "name": name, "participant": participant},
        )
        if status != 201:
            raise RunError(f"minting a {role} token for {session!r}: {status} {body}")
        return body["token"]

    def admin_token(self) -> str | None:
        return self.bearer if self.is_admin else None

    async def close(self) -> None:
        if self._http is not None:
            await self._http.close()


def _unverified_claims(token: str) -> dict:
    body = token.partition(".")[0]
    try:
        return json.loads(base64.urlsafe_b64decode(body + "=" * (-len(body) % 4)))
    except ValueError as exc:
        raise RunError(f"--token is not a lattice token: {exc}") from None


def minter_for(config: RunConfig) -> DataDirMinter | HttpMinter:
    if config.data_dir is not None:
        return DataDirMinter(config.data_dir, create=config.target == "relay")
    assert config.token is not None
    return HttpMinter(config.url, config.token)


def session_names(config: RunConfig, run_id: str, minter: Any) -> list[str]:
    if isinstance(minter, HttpMinter) and not minter.is_admin:
        if config.sessions != 1:
            raise RunError("a host token names one session: use --sessions 1 or an admin token")
        return [minter.session]
    return [f"bots-{config.scenario}-{run_id}-{k}" for k in range(config.sessions)]


def split_clients(clients: int, sessions: int) -> list[int]:
    base, extra = divmod(clients, sessions)
    return [base + (1 if k < extra else 0) for k in range(sessions)]


async def _upload_model(url: str, token: str) -> str:
    from lattice_core.codec import encode
    from lattice_core.demo import demo_model

    data = await asyncio.to_thread(lambda: encode(demo_model()))
    headers = {"Authorization": f"Bearer {token}"}
    async with (
        aiohttp.ClientSession() as http,
        http.post(url.rstrip("/") + "/api/models", data=data, headers=headers) as resp,
    ):
        body = await resp.json()
        if resp.status not in (200, 201):
            raise RunError(f"uploading the demo model: {resp.status} {body}")
        return body["sha256"]


async def _set_up_scene(url: str, token: str, ops: list[dict]) -> None:
    """Apply the setup ops a session does not have yet (by node and track id), as its host."""
    client = SessionClient(url, token, client_id=f"setup.{secrets.token_hex(4)}", clock=CLOCK)
    try:
        await client.connect(timeout=30.0)
        for op in ops:
            scene = client.scene
            if op.get("node") in scene.nodes and op["type"] == "node.add":
                continue
            if op.get("track") in scene.tracks and op["type"] == "track.add":
                continue
            await client.submit(op)
    finally:
        await client.close()


async def provision(config: RunConfig, minter: Any, sessions: list[str]) -> None:
    """Create the sessions and, on a real server, their scenes."""
    for session in sessions:
        await minter.create_session(session)
    if config.target != "server":
        return
    upload_token = minter.admin_token() or await minter.token(sessions[0], "host", "setup", "setup")
    sha = await _upload_model(config.url, upload_token)
    ops = setup_ops(sha, config.options.draggers)
    gate = asyncio.Semaphore(SETUP_CONCURRENCY)

    async def set_up(session: str) -> None:
        async with gate:
            token = await minter.token(session, "host", "setup", "setup")
            try:
                await _set_up_scene(config.url, token, ops)
            except ClientRejected as exc:
                raise RunError(f"setting up session {session!r}: {exc}") from exc

    await asyncio.gather(*(set_up(s) for s in sessions))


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
        if any(run.deadline is None for run in self.runs):
            return "join"
        return "load" if CLOCK.now() < max(run.deadline for run in self.runs) else "settle"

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
        slow = any(b.fanout == "slow_fanout" for b in [*run.bots, *run.isolated])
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


# -- orchestration ------------------------------------------------------------------------------


@dataclass
class _Watch:
    """What the parent process watches while the bots run."""

    server: CpuSampler | None
    bots: CpuSampler
    load_start: float | None = None
    load_end: float | None = None
    progress: dict[int, dict] = field(default_factory=dict)
    server_pct: float | None = None
    bots_pct: float | None = None

    def mark(self, which: str) -> float:
        """Record the start or end of the load phase, with a CPU sample exactly there."""
        now = CLOCK.now()
        setattr(self, f"load_{which}", now)
        for sampler in (self.server, self.bots):
            if sampler is not None:
                sampler.sample()
        return now


def _local_pid(url: str, stats: dict | None) -> int | None:
    """The server's pid if it runs on this host (loopback URL and a matching /proc entry)."""
    if stats is None or "pid" not in stats:
        return None
    host = urlsplit(url).hostname
    if host not in ("127.0.0.1", "localhost", "::1"):
        return None
    pid = int(stats["pid"])
    return pid if Path(f"/proc/{pid}/stat").exists() else None


async def _monitor(watch: _Watch, emit: Callable[[dict], None] | None, started: float) -> None:
    while True:
        pct = watch.bots.sample()
        if pct is not None:
            watch.bots_pct = pct
        if watch.server is not None:
            pct = watch.server.sample()
            if pct is not None:
                watch.server_pct = pct
        if emit is not None and watch.progress:
            emit(_status(watch, started))
        await asyncio.sleep(PROGRESS_EVERY)


def _status(watch: _Watch, started: float) -> dict:
    parts = list(watch.progress.values())
    fanout, ack = Histogram(), Histogram()
    for p in parts:
        fanout.merge(Histogram.from_dict(p["fanout"]))
        ack.merge(Histogram.from_dict(p["ack"]))
    now = CLOCK.now()
    phases = {p["phase"] for p in parts}
    return {
        "phase": "join" if "join" in phases else ("load" if "load" in phases else "settle"),
        "elapsed": now - started,
        "load_elapsed": None if watch.load_start is None else now - watch.load_start,
        "joined": sum(p["joined"] for p in parts),
        "online": sum(p["online"] for p in parts),
        "errors": sum(p["errors"] for p in parts),
        "fanout_p99": fanout.percentile(99.0),
        "fanout_count": fanout.count,
        "ack_p99": ack.percentile(99.0),
        "server_cpu": watch.server_pct,
        "bots_cpu": watch.bots_pct,
    }


@dataclass(frozen=True)
class RunOutcome:
    """The report (JSON-ready, see :func:`build_report`) and the merged measurements."""

    report: dict
    metrics: Recorder

    @property
    def passed(self) -> bool:
        return bool(self.report["passed"])


async def run(config: RunConfig, *, progress: Callable[[dict], None] | None = None) -> RunOutcome:
    """Run ``config``; returns its report and histograms.

    ``progress`` is called about twice a second with a status dict (phase, elapsed,
    load_elapsed, joined, online, errors, fanout_p99, fanout_count, ack_p99 in ms, server_cpu
    and bots_cpu in percent of one core). Raises RunError when the run cannot be set up.
    """
    raise_fd_limit(3 * config.clients + 256)
    started = CLOCK.now()
    minter = minter_for(config)
    try:
        names = session_names(config, secrets.token_hex(3), minter)
        try:
            await provision(config, minter, names)
        except (aiohttp.ClientError, OSError) as exc:
            raise RunError(f"cannot reach {config.url}: {exc}") from exc
        admin = minter.admin_token() if config.target == "server" else None
    finally:
        if isinstance(minter, HttpMinter):
            await minter.close()
    before = await server_stats(config.url, admin)
    server_pid = _local_pid(config.url, before) or config.server_pid
    sizes = split_clients(config.clients, config.sessions)
    sessions = [(k, names[k], sizes[k]) for k in range(config.sessions)]
    watch = _Watch(CpuSampler([server_pid]) if server_pid else None, CpuSampler([os.getpid()]))

    def load_started() -> float:
        return watch.mark("start")

    monitor = asyncio.create_task(_monitor(watch, progress, started))
    try:
        with quiet_gc():
            if config.procs == 1:
                results, after = await _run_local(config, sessions, watch, admin, load_started)
            else:
                results, after = await _run_workers(config, sessions, watch, admin, load_started)
    finally:
        monitor.cancel()
        with contextlib.suppress(asyncio.CancelledError):
            await monitor
    watch.bots.sample()
    if watch.server is not None:
        watch.server.sample()
    metrics = Recorder()
    for r in results:
        metrics.merge(Recorder.from_dict(r["metrics"]))
    report = build_report(config, metrics, results, after, watch, server_pid, CLOCK.now() - started)
    return RunOutcome(report, metrics)


async def _run_local(config, sessions, watch: _Watch, admin, load_started):
    async def on_ready() -> float:
        return load_started()

    part = Part(config, sessions, LocalBarrier(len(sessions), on_ready))

    async def report_progress() -> None:
        while True:
            watch.progress[0] = part.progress()
            await asyncio.sleep(PROGRESS_EVERY)

    reporter = asyncio.create_task(report_progress())
    try:
        await part.load()
        watch.mark("end")
        await part.settle()
        after = await server_stats(config.url, admin)
    finally:
        reporter.cancel()
        await part.close()
    return [part.result()], after


# Messages between the parent and a bot worker process (two one-way pipes):
#   worker -> parent: ("progress", dict), ("joined", None), ("settled", None), ("result", dict),
#                     ("failed", str)
#   parent -> worker: ("start", t), ("close", None)


class _PipeBarrier:
    def __init__(self, parties: int, events, commands) -> None:
        self.parties = parties
        self.events = events
        self.commands = commands
        self._arrived = 0
        self._start: asyncio.Future | None = None

    async def wait(self) -> float:
        if self._start is None:
            self._start = asyncio.get_running_loop().create_future()
        self._arrived += 1
        if self._arrived == self.parties:
            settle_gc()
            self.events.send(("joined", None))
            kind, value = await asyncio.to_thread(self.commands.recv)
            assert kind == "start", kind
            self._start.set_result(value)
        return await asyncio.shield(self._start)


def _worker_main(config: RunConfig, sessions: list, events, commands) -> None:
    try:
        asyncio.run(_worker(config, sessions, events, commands))
    except BaseException as exc:  # the parent must hear about any failure, not hang
        events.send(("failed", repr(exc)))
        raise


async def _worker(config: RunConfig, sessions: list, events, commands) -> None:
    raise_fd_limit(3 * sum(s[2] for s in sessions) + 256)
    part = Part(config, sessions, _PipeBarrier(len(sessions), events, commands))

    async def report_progress() -> None:
        while True:
            events.send(("progress", part.progress()))
            await asyncio.sleep(PROGRESS_EVERY)

    reporter = asyncio.create_task(report_progress())
    try:
        with quiet_gc():
            await part.load()
            await part.settle()
        reporter.cancel()
        events.send(("progress", part.progress()))
        events.send(("settled", None))
        kind, _ = await asyncio.to_thread(commands.recv)
        assert kind == "close", kind
    finally:
        reporter.cancel()
        await part.close()
    events.send(("result", part.result()))


async def _run_workers(config, sessions, watch: _Watch, admin, load_started):
    ctx = multiprocessing.get_context("spawn")
    shares = [sessions[k :: config.procs] for k in range(config.procs)]
    workers = []
    for share in shares:
        ev_recv, ev_send = ctx.Pipe(duplex=False)
        cmd_recv, cmd_send = ctx.Pipe(duplex=False)
        proc = ctx.Process(
            target=_worker_main, args=(config, share, ev_send, cmd_recv), daemon=True
        )
        proc.start()
        ev_send.close()
        cmd_recv.close()
        workers.append((proc, ev_recv, cmd_send))
    watch.bots = CpuSampler([os.getpid(), *(p.pid for p, _, _ in workers)])
    loop = asyncio.get_running_loop()
    inbox: asyncio.Queue = asyncio.Queue()

    def pump(k: int, conn) -> None:
        while True:
            try:
                message = conn.recv()
            except (EOFError, OSError):
                loop.call_soon_threadsafe(inbox.put_nowait, (k, "eof", None))
                return
            loop.call_soon_threadsafe(inbox.put_nowait, (k, *message))

    for k, (_, conn, _) in enumerate(workers):
        threading.Thread(target=pump, args=(k, conn), daemon=True).start()
    joined, settled, results, after = set(), set(), {}, None
    try:
        while len(results) < len(workers):
            k, kind, value = await inbox.get()
            if kind == "progress":
                watch.progress[k] = value
            elif kind == "joined":
                joined.add(k)
                if len(joined) == len(workers):
                    start = load_started()
                    for _, _, cmd in workers:
                        cmd.send(("start", start))
            elif kind == "settled":
                if watch.load_end is None:
                    watch.mark("end")
                settled.add(k)
                if len(settled) == len(workers):
                    after = await server_stats(config.url, admin)
                    for _, _, cmd in workers:
                        cmd.send(("close", None))
            elif kind == "result":
                results[k] = value
            elif kind in ("failed", "eof") and k not in results:
                raise RunError(f"bot process {k} failed: {value or 'exited without a result'}")
    finally:
        for proc, _, _ in workers:
            proc.join(timeout=10)
            if proc.is_alive():
                proc.kill()
    return [results[k] for k in sorted(results)], after
