"""Timestamped attitude samples, looked up at a frame's capture time.

`AttitudeBuffer` keeps the newest `capacity` samples (bounded memory) and answers "what was
the attitude at time t" by spherical interpolation between the two samples around t. It
never extrapolates and never answers "the latest": a time outside the buffer, or inside a gap
longer than `max_gap_s`, is an error that says which.

Exceptions::

    AttitudeUnavailable (LookupError)
     ├─ AttitudeOutOfRange     t is before the first or after the last sample
     └─ AttitudeGap            the samples around t are more than max_gap_s apart
    OutOfOrderSample (ValueError)   a pushed sample is older than the newest one
"""

from __future__ import annotations

import bisect
from collections import deque

import numpy as np
from scipy.spatial.transform import Rotation

from companion.messages import AttitudeSample


class AttitudeUnavailable(LookupError):
    """No attitude can be given for the asked time."""

    def __init__(self, t_s: float, reason: str) -> None:
        self.t_s = t_s
        self.reason = reason
        super().__init__(f"no attitude at t={t_s:.6f} s: {reason}")


class AttitudeOutOfRange(AttitudeUnavailable):
    """The asked time lies outside the buffered samples (or the buffer is empty)."""

    def __init__(self, t_s: float, first_s: float | None, last_s: float | None) -> None:
        self.first_s = first_s
        self.last_s = last_s
        if first_s is None or last_s is None:
            reason = "the buffer is empty"
        elif t_s < first_s:
            reason = f"{first_s - t_s:.6f} s before the oldest sample"
        else:
            reason = f"{t_s - last_s:.6f} s after the newest sample"
        super().__init__(t_s, reason)


class AttitudeGap(AttitudeUnavailable):
    """The samples around the asked time are too far apart to interpolate."""

    def __init__(self, t_s: float, gap_s: float, max_gap_s: float) -> None:
        self.gap_s = gap_s
        self.max_gap_s = max_gap_s
        super().__init__(t_s, f"samples around it are {gap_s:.6f} s apart (max {max_gap_s} s)")


class OutOfOrderSample(ValueError):
    """A sample older than the newest one in the buffer was pushed."""


class AttitudeBuffer:
    """The newest `capacity` attitude samples, interpolated at any time between them."""

    def __init__(self, capacity: int = 2048, max_gap_s: float = 0.1) -> None:
        if capacity < 2:
            raise ValueError(f"capacity must be at least 2, got {capacity}")
        if not max_gap_s > 0:
            raise ValueError(f"max_gap_s must be positive, got {max_gap_s}")
        self.capacity = capacity
        self.max_gap_s = max_gap_s
        self._times: deque[float] = deque(maxlen=capacity)
        self._samples: deque[AttitudeSample] = deque(maxlen=capacity)

    def __len__(self) -> int:
        return len(self._samples)

    @property
    def first_s(self) -> float | None:
        """Time of the oldest sample kept, or None when empty."""
        return self._times[0] if self._times else None

    @property
    def last_s(self) -> float | None:
        """Time of the newest sample, or None when empty."""
        return self._times[-1] if self._times else None

    def push(self, sample: AttitudeSample) -> None:
        """Adds a sample. Times must not go back; a sample at the same time replaces the
        previous one (autopilots repeat stamps when a message is resent)."""
        if not np.isfinite(sample.t_s) or not np.all(np.isfinite(sample.q_body_to_ned)):
            raise ValueError(f"sample is not finite: {sample}")
        if self._times and sample.t_s < self._times[-1]:
            raise OutOfOrderSample(
                f"sample at t={sample.t_s:.6f} s is older than the newest ({self._times[-1]:.6f} s)"
            )
        if self._times and sample.t_s == self._times[-1]:
            self._times.pop()
            self._samples.pop()
        self._times.append(sample.t_s)
        self._samples.append(sample)

    def age_s(self, now_s: float) -> float | None:
        """How old the newest sample is at `now_s`, or None when empty."""
        return None if not self._times else now_s - self._times[-1]

    def at(self, t_s: float) -> Rotation:
        """The body -> NED attitude at `t_s`, slerped between the samples around it."""
        if not self._times or not self._times[0] <= t_s <= self._times[-1]:
            raise AttitudeOutOfRange(t_s, self.first_s, self.last_s)
        i = bisect.bisect_left(self._times, t_s)
        if self._times[i] == t_s:
            return self._samples[i].rotation
        t0, t1 = self._times[i - 1], self._times[i]
        if t1 - t0 > self.max_gap_s:
            raise AttitudeGap(t_s, t1 - t0, self.max_gap_s)
        r0, r1 = self._samples[i - 1].rotation, self._samples[i].rotation
        alpha = (t_s - t0) / (t1 - t0)
        return r0 * Rotation.from_rotvec((r0.inv() * r1).as_rotvec() * alpha)
