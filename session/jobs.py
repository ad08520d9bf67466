"""Long server-side work (dense-mesh conversion, volume reconstruction) as bounded jobs.

Each job runs a function in a child process of its own (``spawn``): its memory is capped with
``RLIMIT_AS`` and given back to the system when it ends, a crash in native code takes down the
child and not the server, and the event loop never waits for it. The child reports
``(stage, fraction)`` progress and then its result (bytes) or an error message over a pipe.

A :class:`JobRunner` admits at most ``max_running`` jobs at once, ``max_per_session`` of them
for one session (:class:`Busy` otherwise, which the HTTP API answers with 429), and keeps a
finished job's state for ``keep_finished`` seconds (at most ``max_kept`` of them), so that the
table of jobs stays bounded however long the server runs.
"""

from __future__ import annotations

import asyncio
import contextlib
import importlib
import logging
import multiprocessing
import resource
import secrets
import time
import traceback
from collections.abc import Awaitable, Callable
from dataclasses import dataclass
from typing import Any

from session.clock import Clock

log = logging.getLogger("lattice.session")

_PROGRESS_EVERY = 0.1  # seconds between two progress messages of a child


class Busy(Exception):
    """Too many jobs are running (in total or for the session); try again later."""


@dataclass
class Job:
    """The state of one job, as ``GET /api/jobs/{id}`` shows it."""

    id: str
    session: str
    kind: str
    state: str = "queued"  # queued, running, done, failed
    stage: str = "queued"
    progress: float = 0.0  # within the stage
    result: dict | None = None
    error: str | None = None
    finished: float | None = None
    result_key: str = "model"  # the key of the result in to_json ("model", "volume")

    def to_json(self) -> dict:
        out: dict[str, Any] = {
            "job": self.id,
            "kind": self.kind,
            "state": self.state,
            "stage": self.stage,
            "progress": round(self.progress, 4),
        }
        if self.result is not None:
            out[self.result_key] = self.result
        if self.error is not None:
            out["error"] = self.error
        return out


@dataclass(frozen=True, slots=True)
class JobStatistics:
    running: int
    kept: int
    started: int
    failed: int
    refused_busy: int


def limit_memory(memory_limit: int | None) -> None:
    """Cap this process's address space (a worker's first act); None leaves it as it is."""
    if memory_limit is not None:
        resource.setrlimit(resource.RLIMIT_AS, (memory_limit, memory_limit))


def _child_main(target: str, args: tuple, conn: Any, memory_limit: int | None) -> None:
    """Entry point of a job's process: run ``module:function(*args, progress=...)``."""
    limit_memory(memory_limit)
    last = 0.0

    def progress(stage: str, fraction: float) -> None:
        nonlocal last
        now = time.monotonic()
        if now - last >= _PROGRESS_EVERY or fraction >= 1.0:
            last = now
            conn.send(("progress", str(stage), float(fraction)))

    try:
        module, _, name = target.partition(":")
        function = getattr(importlib.import_module(module), name)
        result = function(*args, progress=progress)
        conn.send(("done", result))
    except MemoryError:
        limit = "its memory limit" if memory_limit is None else f"{memory_limit >> 20} MB"
        conn.send(("error", f"the job needs more memory than {limit}"))
    except ValueError as exc:  # bad input (ModelError, LatticeMeshError, ...): says what is wrong
        conn.send(("error", str(exc) or type(exc).__name__))
    except Exception as exc:  # a bug: the user gets its name, the log its traceback
        traceback.print_exc()
        conn.send(("error", f"internal error: {exc!r}"))
    finally:
        conn.close()


class JobRunner:
    """Runs jobs in child processes within the limits described in the module docstring.

    Args:
        clock: server time (for pruning).
        max_running: jobs at once, over all sessions.
        max_per_session: jobs at once for one session.
        keep_finished: seconds a finished job stays readable.
        max_kept: finished jobs kept at most (the oldest go first).
        memory_limit: bytes of address space per child (None: unlimited).
    """

    def __init__(
        self,
        clock: Clock,
        *,
        max_running: int = 2,
        max_per_session: int = 1,
        keep_finished: float = 600.0,
        max_kept: int = 256,
        memory_limit: int | None = 4 << 30,
    ) -> None:
        self._clock = clock
        self.max_running = max_running
        self.max_per_session = max_per_session
        self.keep_finished = keep_finished
        self.max_kept = max_kept
        self.memory_limit = memory_limit
        self._jobs: dict[str, Job] = {}
        self._tasks: set[asyncio.Task] = set()
        self._processes: set[Any] = set()
        self._started = 0
        self._failed = 0
        self._busy = 0

    def get(self, job_id: str) -> Job | None:
        self._prune()
        return self._jobs.get(job_id)

    def submit(
        self,
        session: str,
        kind: str,
        target: str,
        args: tuple,
        finish: Callable[[bytes], Awaitable[dict]],
        *,
        cleanup: Callable[[], None] | None = None,
        result_key: str = "model",
    ) -> Job:
        """Start ``target`` (``"module:function"``, called as ``function(*args, progress=...)``
        in a child process, returning bytes); ``finish(result)`` then runs in this process and
        gives the job's result (e.g. the stored model's JSON, shown under ``result_key``).
        ``cleanup`` runs when the job ends either way. Raises Busy when over a limit (and runs
        ``cleanup`` then too)."""
        self._prune()
        running = [j for j in self._jobs.values() if j.state in ("queued", "running")]
        if len(running) >= self.max_running or (
            sum(1 for j in running if j.session == session) >= self.max_per_session
        ):
            self._busy += 1
            if cleanup is not None:
                cleanup()
            raise Busy(
                f"{len(running)} jobs are running (at most {self.max_running}, "
                f"{self.max_per_session} per session); try again when one has finished"
            )
        job = Job(secrets.token_hex(8), session, kind, result_key=result_key)
        self._jobs[job.id] = job
        self._started += 1
        task = asyncio.get_running_loop().create_task(
            self._run(job, target, args, finish, cleanup), name=f"job:{job.id}"
        )
        self._tasks.add(task)
        task.add_done_callback(self._tasks.discard)
        return job

    async def wait(self, job: Job) -> None:
        """Until the job has finished (tests and ``?wait=1``)."""
        while job.state in ("queued", "running"):
            await asyncio.sleep(0.05)

    async def _run(self, job: Job, target: str, args: tuple, finish, cleanup) -> None:
        context = multiprocessing.get_context("spawn")
        receiver, sender = context.Pipe(duplex=False)
        process = context.Process(
            target=_child_main,
            args=(target, args, sender, self.memory_limit),
            name=f"lattice-job-{job.id}",
            daemon=True,
        )
        try:
            job.state = job.stage = "running"
            await asyncio.to_thread(process.start)
            self._processes.add(process)
            sender.close()
            outcome = await self._follow(job, receiver)
            await asyncio.to_thread(process.join)
            if outcome is None:
                raise RuntimeError(f"the job's process ended with exit code {process.exitcode}")
            kind, value = outcome
            if kind == "error":
                job.state, job.error = "failed", value
            else:
                job.result = await finish(value)
                job.state, job.stage, job.progress = "done", "done", 1.0
        except asyncio.CancelledError:
            job.state, job.error = "failed", "the server stopped"
            raise
        except Exception as exc:  # the job must end visibly whatever went wrong
            log.exception("job %s failed", job.id)
            job.state, job.error = "failed", str(exc) or repr(exc)
        finally:
            if process.is_alive():
                process.kill()
            self._processes.discard(process)
            receiver.close()
            if job.state == "failed":
                self._failed += 1
            job.finished = self._clock.now()
            if cleanup is not None:
                cleanup()

    @staticmethod
    async def _follow(job: Job, receiver: Any) -> tuple[str, Any] | None:
        """Relay progress until the child's result or error (None if it died silently)."""
        while True:
            try:
                message = await asyncio.to_thread(receiver.recv)
            except (EOFError, OSError):
                return None
            if message[0] == "progress":
                job.stage, job.progress = message[1], min(1.0, max(0.0, message[2]))
            else:
                return message[0], message[1]

    def _prune(self) -> None:
        now = self._clock.now()
        finished = sorted(
            (j for j in self._jobs.values() if j.finished is not None), key=lambda j: j.finished
        )
        excess = len(finished) - self.max_kept
        for i, job in enumerate(finished):
            assert job.finished is not None
            if i < excess or now - job.finished > self.keep_finished:
                del self._jobs[job.id]

    async def close(self) -> None:
        """Stop every job (their processes are killed)."""
        for process in list(self._processes):
            with contextlib.suppress(Exception):
                process.kill()
        for task in list(self._tasks):
            task.cancel()
        for task in list(self._tasks):
            with contextlib.suppress(asyncio.CancelledError, Exception):
                await task

    def statistics(self) -> JobStatistics:
        return JobStatistics(
            running=sum(1 for j in self._jobs.values() if j.state in ("queued", "running")),
            kept=len(self._jobs),
            started=self._started,
            failed=self._failed,
            refused_busy=self._busy,
        )
