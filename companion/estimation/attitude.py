"""Timestamped attitude and position samples, looked up at a frame's capture time.

`AttitudeBuffer` keeps the newest `capacity` samples (bounded memory) and answers "what was
the attitude at time t" by spherical interpolation between the two samples around t. It
never extrapolates and never answers "the latest": a time outside the buffer, or inside a gap
longer than `max_gap_s`, is an error that says which. `PositionBuffer` does the same for the
vehicle's EKF position (LOCAL_POSITION_NED), interpolating linearly. Both share
`TimedBuffer`, which holds samples in time order and finds the two around a time. A sample
that is not finite (or, for attitude, whose quaternion is not unit to within 1 %) is refused
with a `ValueError` when pushed.

Exceptions::

    SampleUnavailable (LookupError)
     ├─ AttitudeUnavailable
     │   ├─ AttitudeOutOfRange     t is before the first or after the last sample
     │   └─ AttitudeGap            the samples around t are more than max_gap_s apart
     └─ PositionUnavailable
         ├─ PositionOutOfRange
         └─ PositionGap
    OutOfOrderSample (ValueError)   a pushed sample is older than the newest one
"""

from __future__ import annotations

import bisect
from collections import deque
from collections.abc import Callable
from typing import Generic, Protocol, TypeVar

import numpy as np
import numpy.typing as npt
from scipy.spatial.transform import Rotation

from companion.messages import AttitudeSample, PositionSample

FloatArray = npt.NDArray[np.float64]

# How far from 1 an attitude quaternion's norm may be. Float32 MAVLink quaternions are unit
# to about 1e-7 (the recorded PX4 SITL run: 1.5e-7 at most); a norm off by more than this is
# not rounding.
_MAX_QUATERNION_NORM_ERROR = 1e-2


def _range_reason(t_s: float, first_s: float | None, last_s: float | None) -> str:
    if np.isnan(t_s):
        return "the time is NaN"
    if first_s is None or last_s is None:
        return "the buffer is empty"
    if t_s < first_s:
        return f"{first_s - t_s:.6f} s before the oldest sample"
    return f"{t_s - last_s:.6f} s after the newest sample"


class SampleUnavailable(LookupError):
    """No sample can be given for the asked time."""


class AttitudeUnavailable(SampleUnavailable):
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
        super().__init__(t_s, _range_reason(t_s, first_s, last_s))


class AttitudeGap(AttitudeUnavailable):
    """The samples around the asked time are too far apart to interpolate."""

    def __init__(self, t_s: float, gap_s: float, max_gap_s: float) -> None:
        self.gap_s = gap_s
        self.max_gap_s = max_gap_s
        super().__init__(t_s, f"samples around it are {gap_s:.6f} s apart (max {max_gap_s} s)")


class PositionUnavailable(SampleUnavailable):
    """No position can be given for the asked time."""

    def __init__(self, t_s: float, reason: str) -> None:
        self.t_s = t_s
        self.reason = reason
        super().__init__(f"no position at t={t_s:.6f} s: {reason}")


class PositionOutOfRange(PositionUnavailable):
    """The asked time lies outside the buffered samples (or the buffer is empty)."""

    def __init__(self, t_s: float, first_s: float | None, last_s: float | None) -> None:
        self.first_s = first_s
        self.last_s = last_s
        super().__init__(t_s, _range_reason(t_s, first_s, last_s))


class PositionGap(PositionUnavailable):
    """The samples around the asked time are too far apart to interpolate."""

    def __init__(self, t_s: float, gap_s: float, max_gap_s: float) -> None:
        self.gap_s = gap_s
        self.max_gap_s = max_gap_s
        super().__init__(t_s, f"samples around it are {gap_s:.6f} s apart (max {max_gap_s} s)")


class OutOfOrderSample(ValueError):
    """A sample older than the newest one in the buffer was pushed."""


class _Timed(Protocol):
    @property
    def t_s(self) -> float: ...


S = TypeVar("S", bound=_Timed)
V = TypeVar("V")


class TimedBuffer(Generic[S, V]):
    """The newest `capacity` samples in time order; `at(t)` interpolates between the two
    around t with `_interpolate`, and raises the subclass's errors outside or across gaps."""

    _out_of_range: Callable[[float, float | None, float | None], SampleUnavailable]
    _gap: Callable[[float, float, float], SampleUnavailable]

    def __init__(self, capacity: int = 2048, max_gap_s: float = 0.1) -> None:
        if capacity < 2:
            raise ValueError(f"capacity must be at least 2, got {capacity}")
        if not max_gap_s > 0:
            raise ValueError(f"max_gap_s must be positive, got {max_gap_s}")
        self.capacity = capacity
        self.max_gap_s = max_gap_s
        self._times: deque[float] = deque(maxlen=capacity)
        self._samples: deque[S] = deque(maxlen=capacity)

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

    def times_s(self) -> tuple[float, ...]:
        """The kept samples' times, oldest first (a copy: for a stream's rate, say)."""
        return tuple(self._times)

    @property
    def latest(self) -> S | None:
        """The newest sample (for health output, never for geometry), or None."""
        return self._samples[-1] if self._samples else None

    def _check_finite(self, sample: S) -> None:
        if not np.isfinite(sample.t_s):
            raise ValueError(f"sample is not finite: {sample}")

    def push(self, sample: S) -> None:
        """Adds a sample. Times must not go back; a sample at the same time replaces the
        previous one (autopilots repeat stamps when a message is resent). A bad sample (see
        the module docstring) is a `ValueError` and leaves the buffer as it was."""
        self._check_finite(sample)
        if self._times and sample.t_s < self._times[-1]:
            raise OutOfOrderSample(
                f"sample at t={sample.t_s:.6f} s is older than the newest ({self._times[-1]:.6f} s)"
            )
        if self._times and sample.t_s == self._times[-1]:
            self._times.pop()
            self._samples.pop()
        self._times.append(sample.t_s)
        self._samples.append(sample)

    def clear(self) -> None:
        """Drops every sample (the source restarted)."""
        self._times.clear()
        self._samples.clear()

    def age_s(self, now_s: float) -> float | None:
        """How old the newest sample is at `now_s`, or None when empty."""
        return None if not self._times else now_s - self._times[-1]

    def _value(self, sample: S) -> V:
        raise NotImplementedError

    def _interpolate(self, s0: S, s1: S, alpha: float) -> V:
        raise NotImplementedError

    def at(self, t_s: float) -> V:
        """The value at `t_s`, interpolated between the samples around it."""
        if not self._times or not self._times[0] <= t_s <= self._times[-1]:
            raise type(self)._out_of_range(t_s, self.first_s, self.last_s)
        i = bisect.bisect_left(self._times, t_s)
        if self._times[i] == t_s:
            return self._value(self._samples[i])
        t0, t1 = self._times[i - 1], self._times[i]
        # (a hair over: samples 0.1 s apart come out 0.10000000000000003 apart in floats)
        if t1 - t0 > self.max_gap_s * (1.0 + 1e-9):
            raise type(self)._gap(t_s, t1 - t0, self.max_gap_s)
        return self._interpolate(self._samples[i - 1], self._samples[i], (t_s - t0) / (t1 - t0))


class AttitudeBuffer(TimedBuffer[AttitudeSample, Rotation]):
    """The newest `capacity` attitude samples, interpolated at any time between them."""

    _out_of_range = AttitudeOutOfRange
    _gap = AttitudeGap

    def _check_finite(self, sample: AttitudeSample) -> None:
        q = np.asarray(sample.q_body_to_ned, dtype=np.float64)
        if q.shape != (4,):
            raise ValueError(f"quaternion must be (w, x, y, z): {sample}")
        if not np.isfinite(sample.t_s) or not np.all(np.isfinite(q)):
            raise ValueError(f"sample is not finite: {sample}")
        # Refused here, not normalised: a zero quaternion would fail every lookup beside it,
        # and a tiny one (an uninitialised estimator's noise) is an arbitrary attitude.
        norm = float(np.linalg.norm(q))
        if abs(norm - 1.0) > _MAX_QUATERNION_NORM_ERROR:
            raise ValueError(f"quaternion is not unit (norm {norm:.6g}): {sample}")

    def _value(self, sample: AttitudeSample) -> Rotation:
        return sample.rotation

    def _interpolate(self, s0: AttitudeSample, s1: AttitudeSample, alpha: float) -> Rotation:
        r0, r1 = s0.rotation, s1.rotation
        return r0 * Rotation.from_rotvec((r0.inv() * r1).as_rotvec() * alpha)

    def at(self, t_s: float) -> Rotation:
        """The body -> NED attitude at `t_s`, slerped between the samples around it."""
        return super().at(t_s)


class PositionBuffer(TimedBuffer[PositionSample, FloatArray]):
    """The newest `capacity` EKF positions; `at(t)` is the local NED position (m) at t,
    linearly interpolated."""

    _out_of_range = PositionOutOfRange
    _gap = PositionGap

    def _check_finite(self, sample: PositionSample) -> None:
        p = np.asarray(sample.p_ned_m, dtype=np.float64)
        v = np.asarray(sample.v_ned_m_s, dtype=np.float64)
        if p.shape != (3,) or v.shape != (3,):
            raise ValueError(f"position and velocity must be (north, east, down): {sample}")
        # (the velocity is not used: a position whose velocity the EKF does not give, NaN,
        # is still one)
        if not np.isfinite(sample.t_s) or not np.all(np.isfinite(p)):
            raise ValueError(f"sample is not finite: {sample}")

    def _value(self, sample: PositionSample) -> FloatArray:
        return np.asarray(sample.p_ned_m, dtype=np.float64)

    def _interpolate(self, s0: PositionSample, s1: PositionSample, alpha: float) -> FloatArray:
        p0 = np.asarray(s0.p_ned_m, dtype=np.float64)
        p1 = np.asarray(s1.p_ned_m, dtype=np.float64)
        return np.asarray(p0 + (p1 - p0) * alpha, dtype=np.float64)

    def at(self, t_s: float) -> FloatArray:
        """The vehicle's local NED position (metres) at `t_s`."""
        return super().at(t_s)
