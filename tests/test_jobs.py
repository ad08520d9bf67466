"""session.jobs: jobs in child processes, bounded in number, memory and time kept."""

from __future__ import annotations

import asyncio
import os

import pytest

from session.clock import ManualClock
from session.jobs import Busy, JobRunner


def grow(megabytes: int, *, progress) -> bytes:
    """A job target: reports progress, then holds ``megabytes`` (a conversion of a huge mesh)."""
    progress("allocating", 0.5)
    block = bytearray(megabytes << 20)
    return bytes(len(block).to_bytes(8, "little")) + str(os.getpid()).encode()


def fail(message: str, *, progress) -> bytes:
    raise ValueError(message)


def crash(*, progress) -> bytes:
    os._exit(3)


async def _finish(result: bytes) -> dict:
    return {"bytes": int.from_bytes(result[:8], "little"), "pid": int(result[8:])}


@pytest.mark.asyncio
async def test_a_job_runs_in_its_own_process_and_reports_its_result():
    runner = JobRunner(ManualClock(), memory_limit=1 << 30)
    job = runner.submit("s1", "test", "tests.test_jobs:grow", (8,), _finish)
    await runner.wait(job)
    assert job.state == "done" and job.result["bytes"] == 8 << 20
    assert job.result["pid"] != os.getpid()
    assert job.to_json()["progress"] == 1.0


@pytest.mark.asyncio
async def test_a_job_over_its_memory_limit_fails_with_a_message_not_the_server():
    runner = JobRunner(ManualClock(), memory_limit=512 << 20)
    job = runner.submit("s1", "test", "tests.test_jobs:grow", (2048,), _finish)
    await runner.wait(job)
    assert job.state == "failed"
    assert job.error == "the job needs more memory than 512 MB"


@pytest.mark.asyncio
async def test_bad_input_and_crashes_end_the_job_visibly():
    runner = JobRunner(ManualClock(), max_running=2, max_per_session=2)
    bad = runner.submit("s1", "test", "tests.test_jobs:fail", ("vertex 3 is nan",), _finish)
    dead = runner.submit("s1", "test", "tests.test_jobs:crash", (), _finish)
    await asyncio.gather(runner.wait(bad), runner.wait(dead))
    assert (bad.state, bad.error) == ("failed", "vertex 3 is nan")
    assert dead.state == "failed" and "exit code 3" in dead.error


@pytest.mark.asyncio
async def test_jobs_are_limited_per_session_and_in_total_and_pruned():
    clock = ManualClock()
    cleaned = []
    runner = JobRunner(clock, max_running=2, max_per_session=1, keep_finished=60.0, max_kept=2)
    first = runner.submit("s1", "test", "tests.test_jobs:grow", (1,), _finish)
    with pytest.raises(Busy, match="1 per session"):
        runner.submit(
            "s1", "test", "tests.test_jobs:grow", (1,), _finish, cleanup=lambda: cleaned.append(1)
        )
    assert cleaned == [1]  # a refused job's upload is removed at once
    second = runner.submit("s2", "test", "tests.test_jobs:grow", (1,), _finish)
    with pytest.raises(Busy, match="at most 2"):
        runner.submit("s3", "test", "tests.test_jobs:grow", (1,), _finish)
    await asyncio.gather(runner.wait(first), runner.wait(second))
    more = [runner.submit(f"s{i}", "test", "tests.test_jobs:grow", (1,), _finish) for i in (4, 5)]
    await asyncio.gather(*(runner.wait(j) for j in more))
    assert runner.get(first.id) is None  # only the newest max_kept finished jobs are kept
    assert runner.get(more[1].id) is not None
    clock.advance(61.0)
    assert runner.get(more[1].id) is None  # and only for keep_finished seconds
    assert runner.statistics().refused_busy == 2
