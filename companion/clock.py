"""Clocks. Services read time through a `Clock`; algorithms take times from their samples.

Every time in the service is seconds on one monotonic clock (`Clock.now_s`), so that frame
capture times, attitude samples and autopilot times mapped through TIMESYNC can be compared.
"""

from __future__ import annotations

import time
from typing import Protocol


class Clock(Protocol):
    """A monotonic clock, in seconds."""

    def now_s(self) -> float:
        """The current time in seconds; never goes backwards."""
        ...


class MonotonicClock:
    """The process's monotonic clock (`time.monotonic`)."""

    def now_s(self) -> float:
        return time.monotonic()


class ManualClock:
    """A clock that moves only when told to; for tests and as-fast-as-possible replay."""

    def __init__(self, start_s: float = 0.0) -> None:
        self._now_s = float(start_s)

    def now_s(self) -> float:
        return self._now_s

    def advance(self, dt_s: float) -> None:
        """Moves the clock forward by `dt_s` seconds (>= 0)."""
        if dt_s < 0:
            raise ValueError(f"a monotonic clock cannot go back (dt_s={dt_s})")
        self._now_s += dt_s

    def set(self, t_s: float) -> None:
        """Moves the clock to `t_s`, which must not be earlier than now."""
        if t_s < self._now_s:
            raise ValueError(f"a monotonic clock cannot go back ({t_s} < {self._now_s})")
        self._now_s = float(t_s)
