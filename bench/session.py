"""Session server benchmark: sequencing throughput and ack latency.

    .venv/bin/python bench/session.py [--ops 50000] [--quick]

1. Pipeline throughput, one session, in process, pinned to one core: every op goes through
   ``Room.offer`` (exactly-once check, validation, role check, stamping, ``apply``, encoding once)
   and the group committer (SQLite WAL, synchronous=FULL: each commit is fsynced). Ops arrive in
   bursts of 100 per event-loop turn, as from many sockets. Throughput counts until the last op
   is durable. The same run on the in-memory log shows the cost of durability.
2. Ack latency in process at fixed offered rates: time from ``offer`` to durable (what an ack
   waits for), p50/p90/p99/max.
3. Ack latency end to end: the server in a subprocess pinned to core 0, SessionClients in this
   process pinned to core 1, each op awaited from send to ack over a WebSocket on 127.0.0.1.

Target (issue 5): 20,000 ops/s sequence + validate + apply + log on one core with group commit.
"""

from __future__ import annotations

import argparse
import asyncio
import os
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from clients.client import SessionClient  # noqa: E402
from lattice_testkit.load import make_ops, open_room, throughput  # noqa: E402
from session.auth import signer_for  # noqa: E402
from session.cli import ensure_session  # noqa: E402
from session.models import ModelStore  # noqa: E402
from session.store import MemoryOpLog, OpLog, SqliteOpLog  # noqa: E402


def pin(cpu: int) -> None:
    if hasattr(os, "sched_setaffinity") and cpu < os.cpu_count():
        os.sched_setaffinity(0, {cpu})


async def latency_at_rate(store: OpLog, ops: list[dict], rate: float) -> np.ndarray:
    room = await open_room(store)
    loop = asyncio.get_running_loop()
    latencies: list[float] = []
    start = loop.time()
    waits = []
    for i, op in enumerate(ops):
        due = start + i / rate
        delay = due - loop.time()
        if delay > 0:
            await asyncio.sleep(delay)
        t0 = time.perf_counter()
        seq, _ = room.offer("p1", "c1", i + 1, op)

        async def wait(seq: int = seq, t0: float = t0) -> None:
            await room.wait_committed(seq)
            latencies.append(time.perf_counter() - t0)

        waits.append(asyncio.create_task(wait()))
    await asyncio.gather(*waits)
    await room.close()
    await store.close()
    return np.array(latencies) * 1e3


async def end_to_end(ops: list[dict], clients: int, rate: float) -> np.ndarray:
    data = Path(tempfile.mkdtemp(prefix="bench-session-"))
    await ensure_session(data, "s1")
    signer = signer_for(data)
    from lattice_core.demo import demo_model

    sha = ModelStore(data / "models").put_mesh(demo_model()).sha256

    def pin_server() -> None:
        pin(0)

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
        stdout=asyncio.subprocess.PIPE,
        preexec_fn=pin_server,
        cwd=str(ROOT),
    )
    try:
        line = (await proc.stdout.readline()).decode()
        url = line.split("listening on ")[1].split()[0]
        pin(1)
        sessions = [SessionClient(url, signer.mint("s1", "host")) for _ in range(clients)]
        for c in sessions:
            await c.connect()
        await sessions[0].submit({"type": "node.add", "node": "n0", "model": sha})
        per_client = len(ops) // clients
        latencies: list[float] = []

        async def drive(c: SessionClient, mine: list[dict]) -> None:
            loop = asyncio.get_running_loop()
            start = loop.time()
            waits = []
            for i, op in enumerate(mine):
                delay = start + i * clients / rate - loop.time()
                if delay > 0:
                    await asyncio.sleep(delay)
                t0 = time.perf_counter()
                cseq = c.send(op)

                async def wait(cseq: int = cseq, t0: float = t0) -> None:
                    await c.wait_acked(cseq)
                    latencies.append(time.perf_counter() - t0)

                waits.append(asyncio.create_task(wait()))
            await asyncio.gather(*waits)

        only_node0 = [
            dict(op, node="n0") if "node" in op else op
            for op in ops
            if op["type"] in ("node.transform", "chat.post")
        ]
        await asyncio.gather(
            *(
                drive(c, only_node0[k * per_client : (k + 1) * per_client])
                for k, c in enumerate(sessions)
            )
        )
        for c in sessions:
            await c.close()
        return np.array(latencies) * 1e3
    finally:
        proc.terminate()
        await proc.wait()


def row(name: str, values: np.ndarray) -> str:
    p50, p90, p99 = np.percentile(values, [50, 90, 99])
    return f"| {name} | {len(values)} | {p50:.2f} | {p90:.2f} | {p99:.2f} | {values.max():.2f} |"


async def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--ops", type=int, default=50_000, help="ops for the throughput runs")
    parser.add_argument("--quick", action="store_true", help="smaller runs (a smoke test)")
    args = parser.parse_args()
    n = 5_000 if args.quick else args.ops
    pin(0)
    ops = make_ops(max(n, 20_000))
    tmp = Path(tempfile.mkdtemp(prefix="bench-session-"))
    print(f"python {sys.version.split()[0]}, {os.cpu_count()} cores; pinned to core 0\n")
    print("## Pipeline throughput (one session, one core)\n")
    print("| log backend | ops | seconds | ops/s | commits | largest batch |")
    print("|---|---:|---:|---:|---:|---:|")
    for name, store in (
        ("SQLite WAL, synchronous=FULL", SqliteOpLog(tmp / "t.db")),
        ("in memory (no durability)", MemoryOpLog()),
    ):
        r = await throughput(store, ops[:n])
        print(
            f"| {name} | {r['ops']} | {r['seconds']:.2f} | {r['rate']:,.0f} | {r['commits']} "
            f"| {r['largest']} |"
        )
    print("\n## Ack latency (ms): offer -> durable, in process, SQLite\n")
    print("| offered load | ops | p50 | p90 | p99 | max |")
    print("|---|---:|---:|---:|---:|---:|")
    count = 2_000 if args.quick else 10_000
    for k, rate in enumerate((1_000.0, 2_000.0, 5_000.0)):
        lat = await latency_at_rate(SqliteOpLog(tmp / f"l{k}.db"), ops[:count], rate)
        print(row(f"{rate:,.0f} ops/s", lat))
    print("\n## Ack latency (ms): client send -> ack over WebSocket, server on core 0\n")
    print("| clients, offered load | ops | p50 | p90 | p99 | max |")
    print("|---|---:|---:|---:|---:|---:|")
    for clients, rate in ((1, 500.0), (4, 2_000.0)):
        lat = await end_to_end(ops[: (1_000 if args.quick else 6_000)], clients, rate)
        print(row(f"{clients} x {rate / clients:,.0f} ops/s", lat))


if __name__ == "__main__":
    asyncio.run(main())
