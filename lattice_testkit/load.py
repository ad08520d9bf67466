"""A load of ops for benchmarks: a seeded mix of what a conference sends, and the throughput of
one session's room over any op log (bench/session.py, bench/scale.py)."""

from __future__ import annotations

import asyncio
import random
import time
from collections import deque

from session.clock import MonotonicClock
from session.ops import IDENTITY
from session.room import Room
from session.store import OpLog

SHA = "ab" * 32
INFO = {"n_vertices": 184, "n_edges": 363, "n_patches": 782}


def make_ops(n: int, seed: int = 1) -> list[dict]:
    """70 % transforms, 10 % chat, 10 % annotations added and removed (at most 1,000 alive, as
    the scene caps them), 10 % small lattice edits."""
    rng = random.Random(seed)
    ops: list[dict] = []
    alive: deque[str] = deque()
    for i in range(n):
        r = rng.random()
        if r < 0.7:
            t = list(IDENTITY)
            t[3], t[7], t[11] = rng.uniform(-50, 50), rng.uniform(-50, 50), rng.uniform(-50, 50)
            ops.append({"type": "node.transform", "node": f"n{i % 8}", "transform": t})
        elif r < 0.8:
            ops.append({"type": "chat.post", "text": f"message {i} " + "x" * rng.randrange(80)})
        elif r < 0.9:
            if len(alive) >= 1000 or (alive and rng.random() < 0.4):
                ops.append({"type": "annotation.remove", "annotation": alive.popleft()})
            else:
                alive.append(f"a{i}")
                ops.append(
                    {
                        "type": "annotation.add",
                        "annotation": f"a{i}",
                        "anchor": [f"n{i % 8}", rng.randrange(782), rng.random(), rng.random()],
                        "text": "note",
                    }
                )
        else:
            k = rng.randrange(1, 5)
            idx = rng.sample(range(184), k)
            ops.append(
                {
                    "type": "lattice.move",
                    "node": f"n{i % 8}",
                    "indices": idx,
                    "positions": [[rng.random() * 10 for _ in range(3)] for _ in idx],
                }
            )
    return ops


async def open_room(store: OpLog) -> Room:
    await store.create_session("bench", created=0.0)
    room = await Room.open("bench", store, MonotonicClock(), lambda kind, sha: INFO)
    room.submit_system(
        {"type": "participant.join", "participant": "p1", "name": "bench", "role": "host"}
    )
    for k in range(8):
        room.submit_system({"type": "node.add", "node": f"n{k}", "model": SHA})
    await room.wait_committed(room.head)
    return room


async def throughput(store: OpLog, ops: list[dict]) -> dict:
    room = await open_room(store)
    started = time.perf_counter()
    for i, op in enumerate(ops):
        room.offer("p1", "c1", i + 1, op)
        if i % 100 == 99:
            await asyncio.sleep(0)
    await room.wait_committed(room.head)
    elapsed = time.perf_counter() - started
    stats = room.statistics()
    await room.close()
    await store.close()
    return {
        "ops": len(ops),
        "seconds": elapsed,
        "rate": len(ops) / elapsed,
        "commits": stats.commits,
        "largest": stats.largest_batch,
    }
