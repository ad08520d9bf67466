"""Scale-out benchmark: several server processes on one Redis (session/cluster.py).

    .venv/bin/python bench/scale.py [--quick] [--out DIR]

A redis-server (appendonly, appendfsync always) runs in a temporary folder on a free port.

1. Fan-out across processes: process A (the session's owner) pinned to core 0, process B (a
   follower) to core 1. One presenter on A sends a durable op every 33 ms; half the receivers are
   on A, half on B. Latency is the presenter's send to each receiver's mirror having the op
   (one monotonic clock: same host, loopback). Target: B's p99 at most 5 ms above A's.
2. Ops per second of one session's room (bench/session.py's mix, pipelined, in process) with
   the Redis store against the embedded SQLite store (both fsync every commit).
3. Clients held by 2 processes against 1: the same load (one presenter at 30 ops/s, N receivers)
   on one process pinned to core 0, then split over A and B pinned to cores 0 and 1. On a
   machine of two cores the load generator shares them, so what is compared is each server
   process's CPU per second of load (read from /proc), and the clients a configuration holds is
   N divided by the busiest process's share of a core: capacity(2) / capacity(1) =
   cpu(1) / max(cpu(A), cpu(B)). Target: at least 1.7.

Prints the tables; writes fanout.png (latency histograms of row 1) to --out.
"""

from __future__ import annotations

import argparse
import asyncio
import os
import signal
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from clients.client import SessionClient  # noqa: E402
from clients.shared_scenes import SharedScenes  # noqa: E402
from lattice_testkit.load import make_ops, throughput  # noqa: E402
from lattice_testkit.redis import RedisServer  # noqa: E402
from session.auth import TokenSigner  # noqa: E402
from session.cli import ensure_session  # noqa: E402
from session.store import SqliteOpLog  # noqa: E402
from session.store_redis import RedisOpLog, connect, secret_from_redis, sync_client  # noqa: E402

TICKS = os.sysconf("SC_CLK_TCK")


def cpu_seconds(pid: int) -> float:
    fields = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
    return (int(fields[11]) + int(fields[12])) / TICKS


def spawn(data: Path, redis_url: str, core: int) -> tuple[subprocess.Popen, str]:
    argv = ["taskset", "-c", str(core), sys.executable, "-m", "session", "serve", "--port", "0"]
    argv += ["--data", str(data), "--store", redis_url, "--rate-limit", "100000"]
    proc = subprocess.Popen(
        argv,
        stdout=subprocess.PIPE,
        stderr=subprocess.DEVNULL,
        text=True,
        env={**os.environ, "PYTHONUNBUFFERED": "1"},
    )
    assert proc.stdout is not None
    line = proc.stdout.readline()
    if "listening on" not in line:
        raise RuntimeError(f"server did not start: {line!r}")
    return proc, line.split("listening on ")[1].split()[0]


def stop(procs) -> None:
    for proc, _ in procs:
        proc.send_signal(signal.SIGTERM)
    for proc, _ in procs:
        try:
            proc.wait(20)
        except subprocess.TimeoutExpired:
            proc.kill()


class Receiver:
    """A mirror that notes when each chat op (by its text, a send index) reaches it."""

    def __init__(self, url: str, token: str, shared: SharedScenes) -> None:
        self.client = SessionClient(url, token, shared=shared)
        self.arrived: dict[int, float] = {}
        self.client.on("op", self._op)

    def _op(self, record: dict, _scene: object) -> None:
        if record.get("type") == "chat.post" and record["text"].startswith("t "):
            self.arrived.setdefault(int(record["text"][2:]), time.perf_counter())


async def fanout_load(
    urls: list[str],
    signer: TokenSigner,
    session: str,
    receivers: int,
    seconds: float,
    pids: list[int] = (),  # type: ignore[assignment]
) -> tuple[list[np.ndarray], list[float]]:
    """One presenter on urls[0] posting every 33 ms; ``receivers`` mirrors spread over the
    URLs in turn. Returns per-URL latencies (s) and, for each of ``pids``, its CPU share of
    a core during the load (joins left out)."""
    shared = SharedScenes()
    presenter = SessionClient(urls[0], signer.mint(session, "presenter"))
    mirrors = [
        (i % len(urls), Receiver(urls[i % len(urls)], signer.mint(session, "viewer"), shared))
        for i in range(receivers)
    ]
    await presenter.connect()
    for _, mirror in mirrors:
        await mirror.client.connect()
    sent: dict[int, float] = {}
    await asyncio.sleep(0.5)  # the joins' snapshots are out
    cpu_before = [cpu_seconds(pid) for pid in pids]
    started = time.perf_counter()
    i = 0
    while time.perf_counter() - started < seconds:
        sent[i] = time.perf_counter()
        presenter.send({"type": "chat.post", "text": f"t {i}"})
        i += 1
        await asyncio.sleep(0.033)
    load = time.perf_counter() - started
    shares = [(cpu_seconds(pid) - b) / load for pid, b in zip(pids, cpu_before, strict=True)]
    await asyncio.sleep(1.0)  # the last ones arrive
    per_url: list[list[float]] = [[] for _ in urls]
    for where, mirror in mirrors:
        for k, at in mirror.arrived.items():
            if k in sent and k > 5:  # the first ones wait for joins to settle
                per_url[where].append(at - sent[k])
    for _, mirror in mirrors:
        await mirror.client.close()
    await presenter.close()
    return [np.asarray(v) for v in per_url], shares


def pct(values: np.ndarray, q: float) -> float:
    return float(np.percentile(values, q) * 1000) if len(values) else float("nan")


async def row_fanout(redis: RedisServer, tmp: Path, receivers: int, seconds: float, out: Path):
    await ensure_session(None, "fan", store_url=redis.url)
    signer = TokenSigner(_secret(redis.url))
    a = spawn(tmp / "a", redis.url, 0)
    b = spawn(tmp / "b", redis.url, 1)
    try:
        first = SessionClient(a[1], signer.mint("fan", "host"))  # A owns: it came first
        await first.connect()
        (on_a, on_b), _ = await fanout_load([a[1], b[1]], signer, "fan", receivers, seconds)
        await first.close()
    finally:
        stop([a, b])
    _plot(out / "fanout.png", on_a, on_b)
    return on_a, on_b


async def row_throughput(redis: RedisServer, tmp: Path, n: int) -> dict[str, dict]:
    ops = make_ops(n)
    sqlite = await throughput(SqliteOpLog(tmp / "tp.db"), ops)
    store = RedisOpLog(connect(redis.url), node="bench", prefix="tp")
    via_redis = await throughput(store, ops)
    return {"SQLite (WAL, synchronous=FULL)": sqlite, "Redis (AOF, fsync always)": via_redis}


async def row_capacity(redis: RedisServer, tmp: Path, loads: tuple[int, int], seconds: float):
    """CPU share of each server process at two receiver counts, per configuration; a line
    through the two gives each process's fixed and per-receiver cost, and so the receivers it
    holds before its core is full."""
    signer = TokenSigner(_secret(redis.url))
    results: dict[str, dict] = {}
    for label, cores in (("1 process", [0]), ("2 processes", [0, 1])):
        runs = []
        for receivers in loads:
            session = f"cap{len(cores)}-{receivers}"
            await ensure_session(None, session, store_url=redis.url)
            procs = [spawn(tmp / f"{session}-{c}", redis.url, c) for c in cores]
            try:
                owner = SessionClient(procs[0][1], signer.mint(session, "host"))
                await owner.connect()
                lat, shares = await fanout_load(
                    [u for _, u in procs], signer, session, receivers, seconds,
                    [p.pid for p, _ in procs],
                )  # fmt: skip
                await owner.close()
            finally:
                stop(procs)
            runs.append((receivers, shares, [pct(v, 99) for v in lat]))
        (r1, c1, _), (r2, c2, _) = runs
        # each process holds receivers / len(cores); cpu = fixed + per_receiver * its share
        held = []
        for k in range(len(cores)):
            per = (c2[k] - c1[k]) / ((r2 - r1) / len(cores))
            fixed = c1[k] - per * r1 / len(cores)
            held.append(len(cores) * (1.0 - fixed) / per if per > 0 else float("inf"))
        results[label] = {"runs": runs, "held": min(held)}
    results["ratio"] = results["2 processes"]["held"] / results["1 process"]["held"]
    return results


def _secret(url: str) -> bytes:
    client = sync_client(url)
    try:
        return secret_from_redis(client, "lattice")
    finally:
        client.close()


def _plot(path: Path, on_a: np.ndarray, on_b: np.ndarray) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(7, 4))
    top = max(pct(on_a, 99.9), pct(on_b, 99.9), 1.0)
    bins = np.linspace(0, top, 60)
    ax.hist(on_a * 1000, bins=bins, alpha=0.6, label=f"on the owner (p99 {pct(on_a, 99):.1f} ms)")
    ax.hist(on_b * 1000, bins=bins, alpha=0.6, label=f"on a follower (p99 {pct(on_b, 99):.1f} ms)")
    ax.set_xlabel("fan-out latency, send to mirror (ms)")
    ax.set_ylabel("deliveries")
    ax.set_title("One session over two processes on Redis")
    ax.legend()
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)


async def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--quick", action="store_true", help="short runs (a smoke test)")
    parser.add_argument("--out", type=Path, default=Path("out/bench-scale"))
    args = parser.parse_args()
    args.out.mkdir(parents=True, exist_ok=True)
    seconds = 4.0 if args.quick else 20.0
    with tempfile.TemporaryDirectory(prefix="lattice-scale-") as folder:
        tmp = Path(folder)
        redis = RedisServer(tmp / "redis").start()
        try:
            print(f"load average {os.getloadavg()[0]:.2f} on {os.cpu_count()} cores", flush=True)
            on_a, on_b = await row_fanout(redis, tmp, 20, seconds, args.out)
            print("\n1. fan-out p99 of a durable op, receivers on the owner vs a follower")
            print("| receivers on | deliveries | p50 ms | p99 ms |")
            print("|---|---|---|---|")
            for name, v in (("owner (A)", on_a), ("follower (B)", on_b)):
                print(f"| {name} | {len(v)} | {pct(v, 50):.2f} | {pct(v, 99):.2f} |")
            added = pct(on_b, 99) - pct(on_a, 99)
            print(f"added by the follower: {added:.2f} ms p99 (target <= 5 ms: "
                  f"{'met' if added <= 5 else 'NOT met'})")  # fmt: skip
            rates = await row_throughput(redis, tmp, 5000 if args.quick else 30000)
            print("\n2. ops per second of one session (sequence, apply, durable append)")
            print("| store | ops | ops/s | commits | largest batch |")
            print("|---|---|---|---|---|")
            for name, r in rates.items():
                print(f"| {name} | {r['ops']} | {r['rate']:.0f} | {r['commits']} | "
                      f"{r['largest']} |")  # fmt: skip
            sq, rd = (r["rate"] for r in rates.values())
            print(f"Redis / SQLite: {rd / sq:.2f}")
            cap = await row_capacity(redis, tmp, (40, 160) if args.quick else (100, 300), seconds)
            print("\n3. clients held: one presenter at 30 ops/s, receivers split over processes")
            print("| configuration | receivers | CPU per process (share of a core) | p99 ms |")
            print("|---|---|---|---|")
            for name in ("1 process", "2 processes"):
                for receivers, shares, p99s in cap[name]["runs"]:
                    cpu = ", ".join(f"{c:.3f}" for c in shares)
                    p99 = ", ".join(f"{p:.1f}" for p in p99s)
                    print(f"| {name} | {receivers} | {cpu} | {p99} |")
                print(f"| {name} | held at a full core: {cap[name]['held']:.0f} | | |")
            print(f"clients held, 2 processes / 1: {cap['ratio']:.2f} "
                  f"(target >= 1.7: {'met' if cap['ratio'] >= 1.7 else 'NOT met'})")  # fmt: skip
            print(f"\nwrote {args.out / 'fanout.png'}")
        finally:
            redis.stop()


if __name__ == "__main__":
    asyncio.run(main())
