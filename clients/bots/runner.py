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

This module only sequences the steps; each lives in its own module: :mod:`~clients.bots.config`
(the run's arguments), :mod:`~clients.bots.tokens` (sessions and tokens),
:mod:`~clients.bots.provision` (models and scenes), :mod:`~clients.bots.part` (one process's
bots, convergence), :mod:`~clients.bots.workers` (bot processes), :mod:`~clients.bots.watch`
(what the parent watches) and :mod:`~clients.bots.report`.
"""

from __future__ import annotations

import asyncio
import contextlib
import os
import secrets
from collections.abc import Callable
from dataclasses import dataclass

import aiohttp

from clients.bots.bot import server_stats
from clients.bots.config import RunConfig, RunError
from clients.bots.metrics import CLOCK, CpuSampler, Recorder
from clients.bots.part import LocalBarrier, Part, quiet_gc, raise_fd_limit
from clients.bots.provision import provision, split_clients
from clients.bots.report import build_report
from clients.bots.tokens import HttpMinter, minter_for, session_names
from clients.bots.watch import PROGRESS_EVERY, Watch, local_pid, monitor
from clients.bots.workers import run_workers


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
    server_pid = local_pid(config.url, before) or config.server_pid
    sizes = split_clients(config.clients, config.sessions)
    sessions = [(k, names[k], sizes[k]) for k in range(config.sessions)]
    watch = Watch(CpuSampler([server_pid]) if server_pid else None, CpuSampler([os.getpid()]))

    def load_started() -> float:
        return watch.mark("start")

    monitoring = asyncio.create_task(monitor(watch, progress, started))
    try:
        with quiet_gc():
            if config.procs == 1:
                results, after = await _run_local(config, sessions, watch, admin, load_started)
            else:
                results, after = await run_workers(config, sessions, watch, admin, load_started)
    finally:
        monitoring.cancel()
        with contextlib.suppress(asyncio.CancelledError):
            await monitoring
    watch.bots.sample()
    if watch.server is not None:
        watch.server.sample()
    metrics = Recorder()
    for r in results:
        metrics.merge(Recorder.from_dict(r["metrics"]))
    report = build_report(config, metrics, results, after, watch, server_pid, CLOCK.now() - started)
    return RunOutcome(report, metrics)


async def _run_local(config, sessions, watch: Watch, admin, load_started):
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
