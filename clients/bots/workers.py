"""Bot worker processes: a run with ``procs`` > 1 splits its sessions between processes, each
running a :class:`~clients.bots.part.Part`, driven by the parent over two one-way pipes."""

from __future__ import annotations

import asyncio
import multiprocessing
import os
import threading

from clients.bots.bot import server_stats
from clients.bots.config import RunConfig, RunError
from clients.bots.metrics import CpuSampler
from clients.bots.part import Part, quiet_gc, raise_fd_limit, settle_gc
from clients.bots.watch import PROGRESS_EVERY, Watch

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


async def run_workers(config, sessions, watch: Watch, admin, load_started):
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
    watch.bots = CpuSampler([os.getpid(), *(p.pid for p, _, _ in workers if p.pid is not None)])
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
    joined: set[int] = set()
    settled: set[int] = set()
    results: dict[int, dict] = {}
    after: dict | None = None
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
