"""What the client's frame shortcut buys: CPU per frame read, direct delivery vs receive().

    .venv/bin/python bench/client_frames.py [--viewers 40] [--frames 2000] [--repeat 3]

The server runs in a subprocess (its CPU is not counted). In this process a presenter sends
``--frames`` pointer frames and ``--viewers`` SessionClients of the same session read them. The
figure is this process's CPU time (user + system, from the first frame sent until every viewer
has every frame) per frame delivered, once with :class:`clients.direct_frames.DirectFrames`
(frames handled in the socket's data callback) and once without it: aiohttp's public
``ws.receive()``, the named peer. Best of ``--repeat`` runs each, alternating.
"""

from __future__ import annotations

import argparse
import asyncio
import os
import resource
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from clients.client import SessionClient  # noqa: E402
from clients.direct_frames import DirectFrames  # noqa: E402
from session.auth import signer_for  # noqa: E402
from session.cli import ensure_session  # noqa: E402


def cpu_seconds() -> float:
    usage = resource.getrusage(resource.RUSAGE_SELF)
    return usage.ru_utime + usage.ru_stime


async def one_run(url: str, signer, viewers: int, frames: int, direct: bool) -> dict:
    DirectFrames._unavailable = not direct
    DirectFrames._queue_class = None
    presenter = SessionClient(url, signer.mint("s1", "presenter"))
    readers = [SessionClient(url, signer.mint("s1", "viewer")) for _ in range(viewers)]
    counts = [0] * viewers
    for k, reader in enumerate(readers):

        def count(frame: dict, k: int = k) -> None:
            counts[k] += 1

        reader.on("ephemeral", count)
    await presenter.connect()
    await asyncio.gather(*(r.connect() for r in readers))
    assert all(r.statistics().direct_delivery is direct for r in readers)
    cpu0, t0 = cpu_seconds(), time.perf_counter()
    for i in range(frames):
        presenter.send_ephemeral("pointer", anchor=None, ct=float(i))
        if i % 20 == 19:
            await asyncio.sleep(0.002)  # 10,000 frames/s offered
    async with asyncio.timeout(120):
        while min(counts) < frames:
            await asyncio.sleep(0.005)
    cpu, wall = cpu_seconds() - cpu0, time.perf_counter() - t0
    await asyncio.gather(presenter.close(), *(r.close() for r in readers))
    delivered = viewers * frames
    return {"cpu_s": cpu, "wall_s": wall, "delivered": delivered, "us": cpu / delivered * 1e6}


async def main_async(args: argparse.Namespace) -> None:
    data = Path(tempfile.mkdtemp(prefix="bench-frames-"))
    await ensure_session(data, "s1")
    signer = signer_for(data)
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
        "1000000",
        stdout=asyncio.subprocess.PIPE,
        cwd=str(ROOT),
    )
    try:
        assert proc.stdout is not None
        line = (await proc.stdout.readline()).decode()
        url = line.split("listening on ")[1].split()[0]
        best: dict[bool, dict] = {}
        for k in range(args.repeat):
            for direct in (True, False):
                got = await one_run(url, signer, args.viewers, args.frames, direct)
                print(f"run {k + 1}/{args.repeat} direct={direct}: {got['us']:.1f} us/frame")
                if direct not in best or got["us"] < best[direct]["us"]:
                    best[direct] = got
    finally:
        proc.terminate()
        await proc.wait()
    print()
    print("| delivery | frames delivered | client CPU (s) | wall (s) | CPU per frame (us) |")
    print("|---|---|---|---|---|")
    for direct, name in ((True, "DirectFrames (socket callback)"), (False, "ws.receive() (peer)")):
        r = best[direct]
        print(
            f"| {name} | {r['delivered']} | {r['cpu_s']:.2f} | {r['wall_s']:.2f} | {r['us']:.1f} |"
        )
    print(f"\nreceive() costs {best[False]['us'] / best[True]['us']:.2f}x the CPU per frame")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--viewers", type=int, default=40)
    parser.add_argument("--frames", type=int, default=2000)
    parser.add_argument("--repeat", type=int, default=3)
    args = parser.parse_args()
    if hasattr(os, "sched_setaffinity") and (os.cpu_count() or 1) > 1:
        os.sched_setaffinity(0, {1})  # the server is free to use the other core
    asyncio.run(main_async(args))


if __name__ == "__main__":
    main()
