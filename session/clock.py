"""Injectable clocks. Server, client and bots read time only through one of these.

Server time is seconds on a wall-clock scale (close to Unix time, so token expiry and recordings
make sense across restarts) but advanced by the monotonic clock, so it never jumps backwards
within a process. Tests use :class:`ManualClock` and advance it instead of sleeping.
"""

from __future__ import annotations

import time
from typing import Protocol


class Clock(Protocol):
    def now(self) -> float:
        """Current time in seconds; never decreases."""
        ...


class MonotonicClock:
    """Wall time at construction plus monotonic time elapsed since."""

    def __init__(self) -> None:
        self._wall0 = time.time()
        self._mono0 = time.monotonic()

    def now(self) -> float:
        return self._wall0 + (time.monotonic() - self._mono0)


class ManualClock:
    """A clock that moves only when told to."""

    def __init__(self, start: float = 1_000_000.0) -> None:
        self._now = float(start)

    def now(self) -> float:
        return self._now

    def advance(self, seconds: float) -> None:
        if seconds < 0:
            raise ValueError(f"seconds={seconds} would move the clock backwards")
        self._now += seconds

    def set(self, value: float) -> None:
        if value < self._now:
            raise ValueError(f"value={value} is before now={self._now}")
        self._now = float(value)
