"""Measurements of a bot run: one host-wide monotonic clock, HDR-style histograms, CPU samplers.

Every time stamp of a run (a bot's send, another bot's receive, a join, a resume) comes from
:data:`CLOCK`, which reads ``CLOCK_MONOTONIC``: one clock for every process of the host, so a
latency measured from a ``ct`` stamp sent by one bot process and received by another is exact up
to the clock's resolution (bots and server must share the host).

:class:`Histogram` buckets values log-linearly as HdrHistogram does: exact below 256 us, then
128 sub-buckets per power of two, so every reported value is within 0.8 % of the true one, the
memory is a few KB whatever the count, and histograms from several bots or processes merge by
adding counts.
"""

from __future__ import annotations

import math
import os
import time
from collections import Counter
from collections.abc import Iterable
from dataclasses import dataclass
from pathlib import Path

import numpy as np

SUB_BITS = 7
_HALF = 1 << SUB_BITS  # sub-buckets per power of two above the exact range
_EXACT = 2 * _HALF  # values below this many microseconds are counted exactly
_MAX_US = 1 << 40  # ~12.7 days; larger values are clamped (and flagged by ``clamped``)
PERCENTILES = (("p50", 50.0), ("p90", 90.0), ("p99", 99.0), ("p999", 99.9))


class HostMonotonic:
    """``time.monotonic()``: CLOCK_MONOTONIC, shared by every process on the host.

    Satisfies :class:`session.clock.Clock`, so it is what bots give their SessionClient.
    """

    def now(self) -> float:
        return time.monotonic()


CLOCK = HostMonotonic()

#: Client statistics that each bot process sums over its bots, and the report over processes.
CLIENT_TOTALS = (
    "gaps",
    "frames_in",
    "bytes_in",
    "eph_received",
    "ops_applied",
    "snapshots",
    "reconnects",
)


def bucket_index(us: int) -> int:
    """The bucket of a value in whole microseconds (0 <= us < 2**40)."""
    if us < _EXACT:
        return us
    shift = us.bit_length() - SUB_BITS - 1
    return (shift + 1) * _HALF + (us >> shift) - _HALF


def bucket_bounds(index: int) -> tuple[int, int]:
    """The smallest and largest microsecond value counted in bucket ``index``."""
    if index < _EXACT:
        return index, index
    shift = index // _HALF - 1
    mantissa = index - shift * _HALF
    return mantissa << shift, ((mantissa + 1) << shift) - 1


N_BUCKETS = bucket_index(_MAX_US - 1) + 1


class Histogram:
    """Latency histogram in microseconds with HDR-style log-linear buckets; mergeable.

    ``record(seconds)`` is O(1) and allocation free. Percentiles report the upper end of the
    bucket that holds the requested rank (as HdrHistogram's ``valueAtPercentile``), capped by the
    exact maximum, in milliseconds.
    """

    __slots__ = ("clamped", "count", "counts", "max_us", "min_us", "sum_us")

    def __init__(self) -> None:
        # A list, not an array: bots record one value per received frame, and a list item
        # update costs a fraction of a numpy scalar one. The readers convert it once.
        self.counts: list[int] = [0] * N_BUCKETS
        self.count = 0
        self.sum_us = 0
        self.min_us: int | None = None
        self.max_us = 0
        self.clamped = 0

    def record(self, seconds: float) -> None:
        """Count one value in seconds; negatives count as 0 (below the clock's resolution)."""
        us = int(seconds * 1e6 + 0.5) if seconds > 0 else 0
        if us < _EXACT:
            index = us
        else:
            if us >= _MAX_US:
                us = _MAX_US - 1
                self.clamped += 1
            shift = us.bit_length() - SUB_BITS - 1  # bucket_index, inlined (hot path)
            index = (shift + 1) * _HALF + (us >> shift) - _HALF
        self.counts[index] += 1
        self.count += 1
        self.sum_us += us
        if us > self.max_us:
            self.max_us = us
        if self.min_us is None or us < self.min_us:
            self.min_us = us

    def merge(self, other: Histogram) -> Histogram:
        """Add another histogram's counts to this one; returns self."""
        self.counts = (np.asarray(self.counts) + np.asarray(other.counts)).tolist()
        self.count += other.count
        self.sum_us += other.sum_us
        self.max_us = max(self.max_us, other.max_us)
        if other.min_us is not None:
            self.min_us = other.min_us if self.min_us is None else min(self.min_us, other.min_us)
        self.clamped += other.clamped
        return self

    def percentile(self, q: float) -> float | None:
        """The value in ms at or below which ``q`` percent of the values fall; None if empty."""
        if not 0.0 <= q <= 100.0:
            raise ValueError(f"q={q} is outside [0, 100]")
        if self.count == 0:
            return None
        rank = max(1, math.ceil(q / 100.0 * self.count))
        index = int(np.searchsorted(np.cumsum(np.asarray(self.counts)), rank))
        return min(bucket_bounds(index)[1], self.max_us) / 1e3

    def summary(self) -> dict:
        """``{count, p50, p90, p99, p999, max, min, mean}`` in ms (values None when empty)."""
        out: dict = {"count": self.count}
        if self.count:
            cumulative = np.cumsum(np.asarray(self.counts))
            for name, q in PERCENTILES:
                rank = max(1, math.ceil(q / 100.0 * self.count))
                index = int(np.searchsorted(cumulative, rank))
                out[name] = round(min(bucket_bounds(index)[1], self.max_us) / 1e3, 3)
        else:
            out.update(dict.fromkeys(name for name, _ in PERCENTILES))
        out["max"] = round(self.max_us / 1e3, 3) if self.count else None
        out["min"] = round(self.min_us / 1e3, 3) if self.min_us is not None else None
        out["mean"] = round(self.sum_us / self.count / 1e3, 3) if self.count else None
        return out

    def buckets(self) -> tuple[np.ndarray, np.ndarray]:
        """(lower bound in ms, count) of every non-empty bucket, for plotting."""
        counts = np.asarray(self.counts, dtype=np.int64)
        nonzero = np.flatnonzero(counts)
        lows = np.array([bucket_bounds(int(i))[0] for i in nonzero], dtype=np.float64) / 1e3
        return lows, counts[nonzero]

    def to_dict(self) -> dict:
        """A JSON/pickle-friendly form; :meth:`from_dict` restores it exactly."""
        return {
            "buckets": [[i, c] for i, c in enumerate(self.counts) if c],
            "count": self.count,
            "sum_us": self.sum_us,
            "min_us": self.min_us,
            "max_us": self.max_us,
            "clamped": self.clamped,
        }

    @classmethod
    def from_dict(cls, data: dict) -> Histogram:
        hist = cls()
        for index, count in data["buckets"]:
            if not 0 <= index < N_BUCKETS or count < 0:
                raise ValueError(f"bucket [{index}, {count}] is outside the histogram")
            hist.counts[index] = int(count)
        hist.count = int(data["count"])
        hist.sum_us = int(data["sum_us"])
        hist.min_us = data["min_us"]
        hist.max_us = int(data["max_us"])
        hist.clamped = int(data["clamped"])
        if sum(hist.counts) != hist.count:
            raise ValueError(f"count={hist.count} does not match the bucket total")
        return hist


class Recorder:
    """The histograms, counters and error codes of one bot process; mergeable.

    ``record(name, seconds)`` also records into ``name@phase`` while :attr:`phase` is set, so a
    scenario can compare a metric before and during a disturbance in the same run.
    """

    def __init__(self) -> None:
        self.histograms: dict[str, Histogram] = {}
        self.counters: Counter[str] = Counter()
        self.errors: Counter[str] = Counter()
        self.phase: str | None = None

    def histogram(self, name: str) -> Histogram:
        hist = self.histograms.get(name)
        if hist is None:
            hist = self.histograms[name] = Histogram()
        return hist

    def record(self, name: str, seconds: float) -> None:
        self.histogram(name).record(seconds)
        if self.phase is not None:
            self.histogram(f"{name}@{self.phase}").record(seconds)

    def count(self, name: str, n: int = 1) -> None:
        self.counters[name] += n

    def error(self, code: str) -> None:
        """Count an unexpected error (a refusal a well-behaved bot should never get)."""
        self.errors[code] += 1

    def merge(self, other: Recorder) -> Recorder:
        for name, hist in other.histograms.items():
            self.histogram(name).merge(hist)
        self.counters.update(other.counters)
        self.errors.update(other.errors)
        return self

    def to_dict(self) -> dict:
        return {
            "histograms": {k: h.to_dict() for k, h in self.histograms.items()},
            "counters": dict(self.counters),
            "errors": dict(self.errors),
        }

    @classmethod
    def from_dict(cls, data: dict) -> Recorder:
        rec = cls()
        rec.histograms = {k: Histogram.from_dict(v) for k, v in data["histograms"].items()}
        rec.counters.update(data["counters"])
        rec.errors.update(data["errors"])
        return rec


# -- CPU --------------------------------------------------------------------------------------

_TICKS = os.sysconf("SC_CLK_TCK") if hasattr(os, "sysconf") else 100


def process_cpu_seconds(pid: int) -> float | None:
    """User + system CPU seconds of a local process from ``/proc/<pid>/stat`` (None if gone)."""
    try:
        text = Path(f"/proc/{pid}/stat").read_text()
    except OSError:
        return None
    # The command name (field 2) may contain spaces; fields after its closing ")" are fixed.
    fields = text[text.rindex(")") + 2 :].split()
    return (int(fields[11]) + int(fields[12])) / _TICKS


def process_page_faults(pid: int) -> tuple[int, int] | None:
    """(minor, major) page faults of a local process so far (``/proc/<pid>/stat``; None if
    gone): a burst of them while the load is unchanged means the kernel took the process's
    pages away (reclaim), which slows it however idle its core is."""
    try:
        text = Path(f"/proc/{pid}/stat").read_text()
    except OSError:
        return None
    fields = text[text.rindex(")") + 2 :].split()
    return int(fields[7]), int(fields[9])


def process_run_delay_seconds(pid: int) -> float | None:
    """Seconds the main thread of a local process has spent runnable but waiting for a CPU
    (``/proc/<pid>/schedstat``; None if gone or not Linux): time other processes on its core
    took, which every latency measured in that process includes."""
    try:
        return int(Path(f"/proc/{pid}/schedstat").read_text().split()[1]) / 1e9
    except (OSError, IndexError, ValueError):
        return None


@dataclass(frozen=True, slots=True)
class CpuSummary:
    """CPU use of one or more processes over a run, in percent of one core."""

    seconds: float  # CPU seconds used
    wall: float  # wall seconds observed
    mean: float  # 100 * seconds / wall
    peak: float  # the busiest sampling interval
    over_90_s: float  # wall seconds spent in intervals above 90 %
    waited: float | None = None  # seconds runnable but waiting for a CPU (other processes)

    def to_dict(self) -> dict:
        return {
            "cpu_s": round(self.seconds, 3),
            "wall_s": round(self.wall, 3),
            "mean_pct": round(self.mean, 1),
            "peak_pct": round(self.peak, 1),
            "over_90_s": round(self.over_90_s, 1),
            "waited_s": None if self.waited is None else round(self.waited, 3),
            "waited_pct": (
                None
                if self.waited is None or self.wall <= 0
                else round(100 * self.waited / self.wall, 1)
            ),
        }


class CpuSampler:
    """Samples the summed CPU time of some local processes; call :meth:`sample` periodically.

    Args:
        pids: processes to watch (e.g. the server, or this bot process and its workers).
    """

    def __init__(self, pids: Iterable[int]) -> None:
        self.pids = tuple(pids)
        self.samples: list[tuple[float, float]] = []
        self.waits: list[float | None] = []  # run-queue wait of the pids, with each sample
        self.faults: list[tuple[int, int] | None] = []  # (minor, major) page faults, likewise

    def _total(self) -> float | None:
        total = 0.0
        for pid in self.pids:
            value = process_cpu_seconds(pid)
            if value is None:
                return None
            total += value
        return total

    def sample(self) -> float | None:
        """Take a sample; returns the CPU percentage since the previous one (None at first)."""
        cpu = self._total()
        if cpu is None:
            return None
        now = CLOCK.now()
        self.samples.append((now, cpu))
        waits = [process_run_delay_seconds(pid) for pid in self.pids]
        self.waits.append(None if None in waits else sum(w for w in waits if w is not None))
        faults = [process_page_faults(pid) for pid in self.pids]
        known = [f for f in faults if f is not None]
        self.faults.append(
            None
            if len(known) < len(faults)
            else (sum(f[0] for f in known), sum(f[1] for f in known))
        )
        if len(self.samples) < 2:
            return None
        (t0, c0), (t1, c1) = self.samples[-2], self.samples[-1]
        return 100.0 * (c1 - c0) / (t1 - t0) if t1 > t0 else None

    def summary(self, since: float | None = None, until: float | None = None) -> CpuSummary | None:
        """Totals over the samples taken in [since, until] on CLOCK (None with fewer than two)."""
        lo = -math.inf if since is None else since
        hi = math.inf if until is None else until
        picked = [i for i, s in enumerate(self.samples) if lo <= s[0] <= hi]
        window = [self.samples[i] for i in picked]
        if len(window) < 2:
            return None
        first, last = self.waits[picked[0]], self.waits[picked[-1]]
        times = np.array([s[0] for s in window])
        cpu = np.array([s[1] for s in window])
        dt = np.diff(times)
        pct = 100.0 * np.diff(cpu) / np.where(dt > 0, dt, np.inf)
        wall = float(times[-1] - times[0])
        seconds = float(cpu[-1] - cpu[0])
        return CpuSummary(
            seconds=seconds,
            wall=wall,
            mean=100.0 * seconds / wall if wall > 0 else 0.0,
            peak=float(pct.max()),
            over_90_s=float(dt[pct > 90.0].sum()),
            waited=None if first is None or last is None else last - first,
        )


class OpDeliveries:
    """The op records one bot applied, by (client, cseq): the first delivery of each client op,
    and how many arrived again (a duplicate is a protocol failure)."""

    def __init__(self) -> None:
        self.duplicates = 0
        self._seen: set[tuple[str, int]] = set()

    def first(self, record: dict) -> tuple[str, int] | None:
        """The record's (client, cseq) the first time it arrives; None for ops the server made
        itself and for repeats (which are counted)."""
        client = record.get("client")
        if client is None:
            return None
        key = (client, record["cseq"])
        if key in self._seen:
            self.duplicates += 1
            return None
        self._seen.add(key)
        return key
