"""Clocks. Services read time through a `Clock`; algorithms take times from their samples.

Every time in the service is seconds on one monotonic clock (`Clock.now_s`), so that frame
capture times, attitude samples and autopilot times mapped through TIMESYNC can be compared.
`TimeSync` does that mapping (offset and drift, fitted to TIMESYNC round trips);
`BootTime` unwraps the autopilot's 32-bit millisecond boot time first.

Exceptions::

    TimeSyncUnavailable (LookupError)   no remote time can be mapped yet
"""

from __future__ import annotations

import asyncio
import contextlib
import heapq
import itertools
import threading
import time
from collections import deque
from typing import Protocol

import numpy as np


class Clock(Protocol):
    """A monotonic clock, in seconds."""

    def now_s(self) -> float:
        """The current time in seconds; never goes backwards."""
        ...

    async def sleep(self, dt_s: float) -> None:
        """Returns once `dt_s` seconds have passed on this clock."""
        ...


class MonotonicClock:
    """The process's monotonic clock (`time.monotonic`)."""

    def now_s(self) -> float:
        return time.monotonic()

    async def sleep(self, dt_s: float) -> None:
        await asyncio.sleep(max(0.0, dt_s))


class ManualClock:
    """A clock that moves only when told to; for tests and as-fast-as-possible replay.

    Thread-safe: a test may move it from another thread (an emulated sensor's), and a
    sleeper is woken through its own event loop."""

    def __init__(self, start_s: float = 0.0) -> None:
        self._now_s = float(start_s)
        self._lock = threading.Lock()
        # (due time, order, future) of each `sleep` under way, the soonest first
        self._sleepers: list[tuple[float, int, asyncio.Future[None]]] = []
        self._order = itertools.count()

    def now_s(self) -> float:
        return self._now_s

    async def sleep(self, dt_s: float) -> None:
        """Returns once the clock has been moved `dt_s` on (a fast replay's heartbeats go
        out each second of the log's time, not of the machine's)."""
        if dt_s <= 0:
            await asyncio.sleep(0)
            return
        done: asyncio.Future[None] = asyncio.get_running_loop().create_future()
        with self._lock:
            heapq.heappush(self._sleepers, (self._now_s + dt_s, next(self._order), done))
        try:
            await done
        finally:
            done.cancel()  # cancelled meanwhile: left in the heap, passed over when due

    def advance(self, dt_s: float) -> None:
        """Moves the clock forward by `dt_s` seconds (>= 0)."""
        if dt_s < 0:
            raise ValueError(f"a monotonic clock cannot go back (dt_s={dt_s})")
        with self._lock:
            self._now_s += dt_s
            due = self._due()
        _wake(due)

    def set(self, t_s: float) -> None:
        """Moves the clock to `t_s`, which must not be earlier than now."""
        with self._lock:
            if t_s < self._now_s:
                raise ValueError(f"a monotonic clock cannot go back ({t_s} < {self._now_s})")
            self._now_s = float(t_s)
            due = self._due()
        _wake(due)

    def _due(self) -> list[asyncio.Future[None]]:
        due = []
        while self._sleepers and self._sleepers[0][0] <= self._now_s:
            due.append(heapq.heappop(self._sleepers)[2])
        return due


def _wake(due: list[asyncio.Future[None]]) -> None:
    for done in due:
        if done.done():  # cancelled: its sleeper is gone
            continue
        # through the future's loop: the clock may be moved from another thread
        with contextlib.suppress(RuntimeError):  # its loop closed meanwhile
            done.get_loop().call_soon_threadsafe(_resolve, done)


def _resolve(done: asyncio.Future[None]) -> None:
    if not done.done():  # a sleeper cancelled meanwhile
        done.set_result(None)


BOOT_MS_WRAP_S = 2**32 * 1e-3
"""A uint32 `time_boot_ms` wraps after 2**32 ms: 49.7 days of uptime."""


class BootTime:
    """The autopilot's time since boot, in seconds, from its uint32 `time_boot_ms`, unwrapped.

    The field wraps after 49.7 days of uptime (a vehicle left powered in a dock), where
    TIMESYNC's 64-bit `tc1` does not: read raw, every stamp after the wrap is 49.7 days early.
    A step back from the last `wrap_window_s` before the wrap to its first `wrap_window_s` is
    a wrap, and so is one whose wrapped reading is the time the clock sync expects (a link
    down across the wrap); any other step back of more than `reboot_step_s` is a reboot
    (`observe` says so). A full time since boot (`observe_since_boot`, from `tc1`) sets the
    wrap count outright: a companion started after the wrap has seen none happen.
    """

    def __init__(self, wrap_window_s: float = 60.0, reboot_step_s: float = 1.0) -> None:
        self.wrap_window_s = wrap_window_s
        self.reboot_step_s = reboot_step_s
        self.wraps = 0
        """How many times the field has wrapped since the last reboot."""
        self.last_s: float | None = None
        """The newest time observed, unwrapped."""

    def seconds(self, time_boot_ms: int) -> float:
        """`time_boot_ms` unwrapped against the times observed so far (not one of them)."""
        t = time_boot_ms * 1e-3 + self.wraps * BOOT_MS_WRAP_S
        if self.wraps and self.last_s is not None and t > self.last_s + BOOT_MS_WRAP_S / 2:
            t -= BOOT_MS_WRAP_S  # stamped just before the wrap, read after it
        return t

    def observe(
        self,
        time_boot_ms: int,
        *,
        expected_s: float | None = None,
        tolerance_s: float = 0.0,
    ) -> tuple[float, bool]:
        """(`time_boot_ms` unwrapped, whether the autopilot rebooted before it).

        `expected_s`: the autopilot time the clock sync predicts for it, good to
        `tolerance_s`, where there is one: a step back whose wrapped reading is within
        that of it is a wrap, however long the link was down."""
        t = self.seconds(time_boot_ms)
        last = self.last_s
        rebooted = False
        if last is not None and t < last - self.reboot_step_s:
            since_wrap_s = last - self.wraps * BOOT_MS_WRAP_S
            wrapped_s = t + BOOT_MS_WRAP_S
            if (
                since_wrap_s > BOOT_MS_WRAP_S - self.wrap_window_s
                and time_boot_ms * 1e-3 < self.wrap_window_s
            ) or (expected_s is not None and abs(wrapped_s - expected_s) <= tolerance_s):
                self.wraps += 1
                t = wrapped_s
            else:
                rebooted = True
                self.wraps = 0
                t = time_boot_ms * 1e-3
        self.last_s = t
        return t, rebooted

    def observe_since_boot(self, t_s: float) -> bool:
        """A full time since boot that does not wrap (TIMESYNC's 64-bit `tc1`, seconds):
        the wrap count is taken from it. Whether the autopilot rebooted before it (it is
        more than `reboot_step_s` before the newest time observed)."""
        rebooted = self.last_s is not None and t_s < self.last_s - self.reboot_step_s
        if rebooted or self.last_s is None or t_s > self.last_s:
            self.last_s = t_s
        # (from the newest time: a stamp just past the wrap may have come before this)
        self.wraps = int(self.last_s // BOOT_MS_WRAP_S)
        return rebooted

    def restart(self, t_s: float) -> None:
        """Starts again from a full time since boot (the autopilot restarted, as its clock
        sync found without a step back: a reboot during a link outage longer than the
        uptime before it)."""
        self.wraps = int(t_s // BOOT_MS_WRAP_S)
        self.last_s = t_s


class TimeSyncUnavailable(LookupError):
    """No remote time can be mapped yet: no TIMESYNC round trip and no stamped message."""


class TimeSync:
    """Maps a remote clock (an autopilot's time since boot) onto the companion clock.

    The model is `t_remote = t_local + offset_s + drift * (t_local - t_ref_s)`: an offset and
    a linear drift, fitted to TIMESYNC round trips. Each round trip gives the remote time at
    (about) the midpoint of the local send and receive times; its error is half the
    asymmetry of the two legs, at most half the round-trip time. So the fit uses the
    round trips with the shortest round-trip times in its window (`best_fraction` of them),
    rejects outliers by their residual (median absolute deviation), and fits the drift once
    the window spans `min_drift_span_s`.

    The defaults follow a simulator's clock as well as an autopilot's crystal: SITL's time
    runs at the simulation's pace, not the wall's (the recorded PX4 SITL run, 6.7 % slow,
    varying by 2 % over seconds; ArduPilot's 0.15 %), so the drift may reach
    `max_drift_ppm` = 10 % and the window is short enough (10 s) for a line to follow a
    rate that wanders. Fed that run's 802 exchanges, the mapping is 22 ms off (median),
    where a 1000 ppm bound and a 30 s window left it 258 ms off, with 5 false restarts; on
    a crystal's clock the two settings map alike.

    Until a round trip arrives, `add_one_way` observations (a remote stamp and the local
    arrival time of the message that carried it) bound the offset from one side: the
    least-delayed message gives the tightest bound, which is used as the estimate.

    A pure algorithm: it never reads a clock; every time comes from the caller, in seconds.
    """

    def __init__(
        self,
        *,
        window_s: float = 10.0,
        max_samples: int = 300,
        best_fraction: float = 0.5,
        min_drift_span_s: float = 2.0,
        max_drift_ppm: float = 100_000.0,
        jump_s: float = 0.5,
    ) -> None:
        if not 0 < best_fraction <= 1:
            raise ValueError(f"best_fraction must be in (0, 1], got {best_fraction}")
        self.window_s = window_s
        self.max_samples = max_samples
        self.best_fraction = best_fraction
        self.min_drift_span_s = min_drift_span_s
        self.max_drift = max_drift_ppm * 1e-6
        self.jump_s = jump_s
        self.rejected = 0
        self.resets = 0
        self.reset()
        self.resets = 0

    def reset(self) -> None:
        """Forgets everything (the remote rebooted, or the link changed)."""
        self._rt: list[tuple[float, float, float]] = []  # (t_mid_local, offset, rtt)
        self._ow: deque[tuple[float, float]] = deque()  # (t_arrival, remote - arrival)
        self._fit: tuple[float, float, float] | None = None  # (t_ref, offset, drift)
        self._residual_s = float("nan")
        self._jumps = 0
        self.resets += 1

    @property
    def synced(self) -> bool:
        """True once the mapping comes from TIMESYNC round trips (not one-way bounds)."""
        return self._fit is not None

    @property
    def round_trips(self) -> int:
        """Round trips in the current window."""
        return len(self._rt)

    @property
    def offset_s(self) -> float | None:
        """remote - local at the newest round trip (or the one-way estimate), or None."""
        if self._fit is not None:
            t_ref, offset, drift = self._fit
            t_last = self._rt[-1][0]
            return offset + drift * (t_last - t_ref)
        if self._ow:
            return self._ow[0][1]
        return None

    @property
    def last_round_trip_s(self) -> float | None:
        """The local midpoint of the newest round trip in the fit, or None."""
        return self._rt[-1][0] if self._fit is not None else None

    @property
    def drift_ppm(self) -> float:
        """The fitted drift of the remote clock against ours, parts per million."""
        return 0.0 if self._fit is None else self._fit[2] * 1e6

    @property
    def residual_s(self) -> float:
        """Robust spread (MAD-based sigma) of the used round trips about the fit, seconds."""
        return self._residual_s

    def add_round_trip(
        self, t_send_local_s: float, t_remote_s: float, t_recv_local_s: float
    ) -> bool:
        """One TIMESYNC exchange: sent at `t_send_local_s`, the remote stamped it
        `t_remote_s`, the answer came back at `t_recv_local_s`. Returns False if rejected."""
        rtt = t_recv_local_s - t_send_local_s
        if not (rtt >= 0 and np.isfinite(t_remote_s)):
            self.rejected += 1
            return False
        t_mid = 0.5 * (t_send_local_s + t_recv_local_s)
        offset = t_remote_s - t_mid
        # Far off the fit: an outlier, or the remote clock restarted. Three in a row (with
        # nothing good between) means it restarted. A reply fixes the offset only to half
        # its round trip: replies held up by a radio's buffer (1.2 s) are no restart.
        if (
            self._fit is not None
            and abs(offset - self._predict_offset(t_mid)) > self.jump_s + rtt / 2
        ):
            self._jumps += 1
            self.rejected += 1
            if self._jumps < 3:
                return False
            self.reset()
        self._jumps = 0
        self._rt.append((t_mid, offset, rtt))
        newest = self._rt[-1][0]
        while self._rt and (newest - self._rt[0][0] > self.window_s):
            self._rt.pop(0)
        del self._rt[: max(0, len(self._rt) - self.max_samples)]
        self._refit()
        return True

    def add_one_way(self, t_remote_s: float, t_arrival_local_s: float) -> None:
        """A remote stamp and the local arrival time of the message carrying it."""
        offset = t_remote_s - t_arrival_local_s
        ow = self._ow
        if ow and offset < ow[0][1] - 10 * self.jump_s:
            ow.clear()  # the remote clock restarted
        while ow and t_arrival_local_s - ow[0][0] > min(self.window_s, 10.0):
            ow.popleft()
        # A monotone queue: offsets decrease from the front, so the front is the maximum.
        while ow and ow[-1][1] <= offset:
            ow.pop()
        ow.append((t_arrival_local_s, offset))

    def _predict_offset(self, t_local_s: float) -> float:
        assert self._fit is not None
        t_ref, offset, drift = self._fit
        return offset + drift * (t_local_s - t_ref)

    def _refit(self) -> None:
        data = np.asarray(self._rt, dtype=np.float64)
        t, off, rtt = data[:, 0], data[:, 1], data[:, 2]
        keep = max(3, int(np.ceil(self.best_fraction * len(rtt))))
        idx = np.argsort(rtt, kind="stable")[:keep]
        t, off = t[idx], off[idx]
        t_ref = float(t.max())
        fit = self._line(t, off, t_ref)
        for _ in range(2):
            resid = off - (fit[0] + fit[1] * (t - t_ref))
            mad = float(np.median(np.abs(resid - np.median(resid))))
            sigma = max(1.4826 * mad, 1e-5)
            good = np.abs(resid) <= 3.0 * sigma
            if good.sum() < 2 or good.all():
                break
            t, off = t[good], off[good]
            fit = self._line(t, off, t_ref)
        resid = off - (fit[0] + fit[1] * (t - t_ref))
        self._residual_s = float(1.4826 * np.median(np.abs(resid - np.median(resid))))
        self._fit = (t_ref, fit[0], fit[1])

    def _line(self, t: np.ndarray, off: np.ndarray, t_ref: float) -> tuple[float, float]:
        if len(t) < 3 or float(t.max() - t.min()) < self.min_drift_span_s:
            return float(np.median(off)), 0.0
        x = t - t_ref
        slope, intercept = np.polyfit(x, off, 1)
        slope = float(np.clip(slope, -self.max_drift, self.max_drift))
        intercept = float(np.mean(off - slope * x))
        return intercept, slope

    def to_local(self, t_remote_s: float) -> float:
        """The companion-clock time of remote time `t_remote_s`."""
        if self._fit is not None:
            t_ref, offset, drift = self._fit
            return (t_remote_s - offset + drift * t_ref) / (1.0 + drift)
        if self._ow:
            return t_remote_s - self._ow[0][1]
        raise TimeSyncUnavailable("no TIMESYNC round trip and no stamped message yet")

    def to_remote(self, t_local_s: float) -> float:
        """The remote time at companion-clock time `t_local_s`."""
        if self._fit is not None:
            return t_local_s + self._predict_offset(t_local_s)
        if self._ow:
            return t_local_s + self._ow[0][1]
        raise TimeSyncUnavailable("no TIMESYNC round trip and no stamped message yet")
