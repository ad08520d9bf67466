"""What the parent process of a bot run watches while the bots run: CPU of the server and of
the bot processes, the load phase's start and end, and each process's progress."""

from __future__ import annotations

import asyncio
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from urllib.parse import urlsplit

from clients.bots.metrics import CLOCK, CpuSampler, Histogram

PROGRESS_EVERY = 0.5  # seconds between progress reports


@dataclass
class Watch:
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


def local_pid(url: str, stats: dict | None) -> int | None:
    """The server's pid if it runs on this host (loopback URL and a matching /proc entry)."""
    if stats is None or "pid" not in stats:
        return None
    host = urlsplit(url).hostname
    if host not in ("127.0.0.1", "localhost", "::1"):
        return None
    pid = int(stats["pid"])
    return pid if Path(f"/proc/{pid}/stat").exists() else None


async def monitor(watch: Watch, emit: Callable[[dict], None] | None, started: float) -> None:
    while True:
        pct = watch.bots.sample()
        if pct is not None:
            watch.bots_pct = pct
        if watch.server is not None:
            pct = watch.server.sample()
            if pct is not None:
                watch.server_pct = pct
        if emit is not None and watch.progress:
            emit(status(watch, started))
        await asyncio.sleep(PROGRESS_EVERY)


def status(watch: Watch, started: float) -> dict:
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
