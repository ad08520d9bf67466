"""Peak memory of processes, for tests that prove a limit bounds memory.

- :func:`run_measured` runs a command to completion and returns its exit code, output, wall time
  and peak resident set size (the kernel's own account, from ``wait4``).
- :func:`peak_rss` and :func:`reset_peak_rss` read and restart the high-water mark of a process
  that keeps running (a server under test): reset, send the attack, read.
- :func:`python_command` is the argv that runs a module's ``main`` with this interpreter.

Why a launcher: a child that Python spawns with ``vfork`` + ``exec`` starts its rusage with the
*parent's* high-water mark (Linux records the old address space's peak at ``exec``), so a 500 MB
pytest process would make every child look 500 MB big. :func:`run_measured` therefore starts a
small launcher that forks the command and reports its ``wait4`` rusage; the command inherits the
launcher's ~10 MB at most.
"""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import time
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path

MB = 1 << 20

# Runs as ``python -S -c _LAUNCHER FD AS_LIMIT CMD...``: fork, cap the child's address space
# (AS_LIMIT bytes, 0 for none), exec CMD in it, and write "<wait status> <ru_maxrss in KiB>" to
# file descriptor FD once the child has exited.
_LAUNCHER = """
import os, resource, sys
fd, limit = int(sys.argv[1]), int(sys.argv[2])
pid = os.fork()
if pid == 0:
    os.close(fd)
    try:
        if limit:
            resource.setrlimit(resource.RLIMIT_AS, (limit, limit))
        os.execvp(sys.argv[3], sys.argv[3:])
    finally:
        os._exit(127)
_, status, usage = os.wait4(pid, 0)
os.write(fd, f"{status} {usage.ru_maxrss}".encode())
os._exit(0)
"""


@dataclass(frozen=True)
class Measured:
    """What :func:`run_measured` saw.

    returncode: the command's exit status (negative: killed by that signal).
    stdout, stderr: its output, decoded as UTF-8 (undecodable bytes replaced).
    peak_rss: its largest resident set size, in bytes.
    seconds: wall time from start to exit.
    """

    returncode: int
    stdout: str
    stderr: str
    peak_rss: int
    seconds: float

    @property
    def peak_mb(self) -> float:
        return self.peak_rss / MB


def python_command(module: str, *args: str) -> list[str]:
    """argv running ``python -m module args...`` with the interpreter running the tests."""
    return [sys.executable, "-m", module, *args]


def run_measured(
    cmd: Sequence[str],
    *,
    timeout: float = 120.0,
    cwd: str | Path | None = None,
    env: Mapping[str, str] | None = None,
    max_address_space: int | None = None,
) -> Measured:
    """Run ``cmd`` to completion and measure its peak resident set size.

    Args:
        cmd: the argv; ``cmd[0]`` is looked up on PATH.
        timeout: seconds; past it the command (its whole process group) is killed and
            ``subprocess.TimeoutExpired`` raised.
        cwd, env: as for :func:`subprocess.run` (``env`` None inherits this process's).
        max_address_space: optional RLIMIT_AS (bytes) for the command, so that a regression
            fails with MemoryError instead of taking a shared machine's memory. Python with
            numpy, scipy and VTK maps a few hundred MB of address space before doing anything.

    Returns a :class:`Measured`. The peak is the kernel's ``ru_maxrss`` of the command's own
    process (children it starts are not included).
    """
    read_end, write_end = os.pipe()
    start = time.perf_counter()
    try:
        proc = subprocess.Popen(
            [
                sys.executable,
                "-S",
                "-c",
                _LAUNCHER,
                str(write_end),
                str(max_address_space or 0),
                *cmd,
            ],
            stdout=subprocess.PIPE,
            stderr=subprocess.PIPE,
            pass_fds=(write_end,),
            cwd=cwd,
            env=None if env is None else dict(env),
            start_new_session=True,
        )
        os.close(write_end)
        write_end = -1
        try:
            out, err = proc.communicate(timeout=timeout)
        except subprocess.TimeoutExpired:
            os.killpg(proc.pid, signal.SIGKILL)
            proc.communicate()
            raise
        seconds = time.perf_counter() - start
        report = os.read(read_end, 64).decode()
    finally:
        os.close(read_end)
        if write_end >= 0:
            os.close(write_end)
    if proc.returncode != 0 or not report:
        raise RuntimeError(f"memory launcher failed ({proc.returncode}): {err.decode()[-500:]}")
    status, max_kib = (int(v) for v in report.split())
    return Measured(
        returncode=os.waitstatus_to_exitcode(status),
        stdout=out.decode("utf-8", "replace"),
        stderr=err.decode("utf-8", "replace"),
        peak_rss=max_kib * 1024,
        seconds=seconds,
    )


def _status_kib(pid: int, key: str) -> int:
    for line in Path(f"/proc/{pid}/status").read_text().splitlines():
        if line.startswith(key + ":"):
            return int(line.split()[1])
    raise RuntimeError(f"/proc/{pid}/status has no {key} line")


def peak_rss(pid: int) -> int:
    """High-water mark of resident memory (VmHWM) of running process ``pid``, in bytes."""
    return _status_kib(pid, "VmHWM") * 1024


def current_rss(pid: int) -> int:
    """Resident memory (VmRSS) of running process ``pid`` now, in bytes."""
    return _status_kib(pid, "VmRSS") * 1024


def reset_peak_rss(pid: int) -> None:
    """Restart the high-water mark of process ``pid`` at its current RSS (own processes only:
    writes "5" to /proc/PID/clear_refs)."""
    Path(f"/proc/{pid}/clear_refs").write_text("5")
