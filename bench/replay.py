"""Replay benchmark: a synthetic 2-hour, 200,000-op recording; file size, load and seek times.

The session is generated through the real server code (lattice_testkit/synthetic.py: a Room
with its validation, stamping and apply, on an in-memory log and a manual clock), exported with the
Recorder (keyframes every 1,000 ops or 60 s), written to a temporary file and read back.
Seeks go to random positions (seeded) in the order drawn, as a user scrubbing would, each
through the nearest keyframe; the worst case (the op just before a keyframe) is timed too.
Target: every seek under 300 ms.

    .venv/bin/python bench/replay.py [--ops 200000] [--hours 2] [--seeks 20] [--seed 7] [--verify]
"""

from __future__ import annotations

import argparse
import asyncio
import os
import random
import statistics
import sys
import tempfile
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from lattice_testkit.synthetic import SESSION, synthetic_log
from replay.format import Recording
from replay.player import Player, verify
from replay.recorder import export_store

TARGET_MS = 300.0


def _row(cells: list, widths: list[int]) -> str:
    return "  ".join(str(c).rjust(w) for c, w in zip(cells, widths, strict=True))


async def _build(path: Path, n_ops: int, duration: float, seed: int) -> tuple[float, float]:
    started = time.perf_counter()
    store, models = await synthetic_log(n_ops, duration, seed=seed)
    generated = time.perf_counter() - started
    started = time.perf_counter()
    with path.open("wb") as fh:
        await export_store(store, SESSION, fh, models.get)
    return generated, time.perf_counter() - started


def _timed_seek(player: Player, position: float) -> tuple[float, int]:
    before = player.statistics().ops_applied
    started = time.perf_counter()
    player.seek(position)
    return (time.perf_counter() - started) * 1e3, player.statistics().ops_applied - before


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--ops", type=int, default=200_000)
    parser.add_argument("--hours", type=float, default=2.0)
    parser.add_argument("--seeks", type=int, default=20)
    parser.add_argument("--seed", type=int, default=7)
    parser.add_argument("--verify", action="store_true", help="also replay every op once")
    args = parser.parse_args()

    with tempfile.TemporaryDirectory() as tmp:
        path = Path(tmp) / "bench.lrec"
        generated, exported = asyncio.run(_build(path, args.ops, args.hours * 3600.0, args.seed))
        size = os.path.getsize(path)

        loads = []
        for _ in range(3):
            started = time.perf_counter()
            player = Player(Recording.read(path))
            loads.append(time.perf_counter() - started)
        recording = player.recording

        rng = random.Random(args.seed)
        seeks = []
        for _ in range(args.seeks):
            position = rng.uniform(0.0, player.duration)
            ms, applied = _timed_seek(player, position)
            seeks.append((position, player.seq, applied, ms))

        # Worst case: the op just before a keyframe, from a far-away position (cold cache).
        gaps = [
            (b.seq - a.seq, b.seq)
            for a, b in zip(recording.keyframes[:-1], recording.keyframes[1:], strict=True)
        ]
        _, worst_seq = max(gaps)
        player.seek(0.0)
        index = worst_seq - recording.start_seq - 2
        ms_worst, applied_worst = _timed_seek(player, player.op_position(index))

        verified = None
        if args.verify:
            started = time.perf_counter()
            verified = (verify(recording), time.perf_counter() - started)

    print(
        f"replay benchmark: {recording.n_ops} ops over {recording.duration / 3600:.2f} h, "
        f"seed {args.seed}"
    )
    print()
    widths = [34, 14]
    print(_row(["", "value"], widths))
    rows = [
        ("generate session (Room, apply)", f"{generated:.1f} s"),
        ("export (Recorder)", f"{exported:.1f} s"),
        ("file size", f"{size / 1e6:.1f} MB"),
        ("bytes per op (all frames)", f"{size / recording.n_ops:.0f}"),
        ("keyframes", f"{len(recording.keyframes)}"),
        (
            "keyframe bytes (compressed)",
            f"{sum(len(k.compressed) for k in recording.keyframes) / 1e6:.1f} MB",
        ),
        ("models embedded", f"{len(recording.models)}"),
        ("load (read, check, index), best", f"{min(loads) * 1e3:.0f} ms"),
        ("load, median of 3", f"{statistics.median(loads) * 1e3:.0f} ms"),
    ]
    if verified is not None:
        rows.append(("verify (replay all ops)", f"{verified[1]:.1f} s"))
    for label, value in rows:
        print(_row([label, value], widths))
    print()
    widths = [5, 12, 8, 9, 9]
    print(_row(["#", "position s", "seq", "applied", "ms"], widths))
    for i, (position, seq, applied, ms) in enumerate(seeks, 1):
        print(_row([i, f"{position:.1f}", seq, applied, f"{ms:.1f}"], widths))
    print(
        _row(
            ["worst", f"{player.position():.1f}", player.seq, applied_worst, f"{ms_worst:.1f}"],
            widths,
        )
    )
    times = [s[3] for s in seeks] + [ms_worst]
    print()
    print(
        f"seek ms: min {min(times):.1f}, median {statistics.median(times):.1f}, "
        f"max {max(times):.1f} (target < {TARGET_MS:.0f}: "
        f"{'met' if max(times) < TARGET_MS else 'MISSED'})"
    )
    return 0 if max(times) < TARGET_MS else 1


if __name__ == "__main__":
    sys.exit(main())
