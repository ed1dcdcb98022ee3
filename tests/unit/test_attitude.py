"""AttitudeBuffer: slerp at capture time, typed errors, bounded memory."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given
from hypothesis import strategies as st
from scipy.spatial.transform import Rotation, Slerp

from companion.estimation.attitude import (
    AttitudeBuffer,
    AttitudeGap,
    AttitudeOutOfRange,
    AttitudeUnavailable,
    OutOfOrderSample,
    PositionBuffer,
)
from companion.estimation.frames import quaternion_wxyz
from companion.messages import AttitudeSample, PositionSample


def _filled(times: np.ndarray, rotations: Rotation, **kwargs: float) -> AttitudeBuffer:
    buf = AttitudeBuffer(capacity=len(times) + 1, **kwargs)
    for t, r in zip(times, rotations, strict=True):
        buf.push(AttitudeSample(float(t), quaternion_wxyz(r)))
    return buf


@given(seed=st.integers(0, 2**31), fraction=st.floats(0.0, 1.0))
def test_interpolation_matches_scipy_slerp(seed: int, fraction: float) -> None:
    rng = np.random.default_rng(seed)
    times = np.cumsum(rng.uniform(0.001, 0.02, 50))
    # A smooth motion, as between two IMU samples (< 180 degrees apart).
    rotvecs = np.cumsum(rng.normal(0.0, 0.05, (50, 3)), axis=0)
    rotations = Rotation.from_rotvec(rotvecs)
    buf = _filled(times, rotations, max_gap_s=1.0)
    t = times[0] + fraction * (times[-1] - times[0])
    expected = Slerp(times, rotations)([t])[0]
    assert buf.at(t).approx_equal(expected, atol=1e-9)


def test_exact_sample_times_return_the_sample() -> None:
    rotations = Rotation.random(3, rng=0)
    buf = _filled(np.array([1.0, 2.0, 3.0]), rotations, max_gap_s=5.0)
    for t, r in zip((1.0, 2.0, 3.0), rotations, strict=True):
        assert buf.at(t).approx_equal(r, atol=1e-12)


def test_outside_the_buffer_is_an_error_that_says_which_side() -> None:
    buf = AttitudeBuffer()
    with pytest.raises(AttitudeOutOfRange, match="empty"):
        buf.at(0.0)
    buf = _filled(np.array([1.0, 1.01]), Rotation.random(2, rng=1))
    with pytest.raises(AttitudeOutOfRange, match="before the oldest"):
        buf.at(0.5)
    with pytest.raises(AttitudeOutOfRange, match="after the newest") as info:
        buf.at(1.5)
    assert isinstance(info.value, AttitudeUnavailable)
    assert info.value.last_s == 1.01


def test_a_gap_is_not_interpolated_across() -> None:
    buf = _filled(np.array([0.0, 0.01, 0.5, 0.51]), Rotation.random(4, rng=2), max_gap_s=0.1)
    buf.at(0.005)
    with pytest.raises(AttitudeGap) as info:
        buf.at(0.2)
    assert info.value.gap_s == pytest.approx(0.49)


def test_samples_exactly_the_largest_gap_apart_are_interpolated() -> None:
    # 0.4 - 0.3 is 0.10000000000000003: samples 0.1 s apart were refused at max_gap_s 0.1
    times = np.array([0.0, 0.1, 0.2, 0.3, 0.4])
    buf = _filled(times, Rotation.random(5, rng=3), max_gap_s=0.1)
    for t in (0.05, 0.15, 0.25, 0.35):
        buf.at(t)
    with pytest.raises(AttitudeGap):
        _filled(np.array([0.0, 0.1001]), Rotation.random(2, rng=4), max_gap_s=0.1).at(0.05)


@pytest.mark.parametrize(
    ("p", "v"),
    [
        ((1.0, 2.0, float("nan")), (0.0, 0.0, 0.0)),
        ((1.0, 2.0), (0.0, 0.0, 0.0)),  # a position of two axes was taken, at() of shape (2,)
        ((1.0, 2.0, -3.0), (0.0, 0.0)),
    ],
)
def test_a_position_sample_not_finite_or_not_three_axes_is_refused(
    p: tuple[float, ...], v: tuple[float, ...]
) -> None:
    buf = PositionBuffer(capacity=4)
    with pytest.raises(ValueError, match=r"finite|north, east, down"):
        buf.push(PositionSample(1.0, p, v))  # type: ignore[arg-type]
    assert len(buf) == 0
    # a velocity the EKF does not give (NaN) does not cost the position: it is not used
    buf.push(PositionSample(1.0, (1.0, 2.0, -3.0), (float("nan"), 0.0, 0.0)))
    assert buf.at(1.0).shape == (3,)


def test_memory_is_bounded_and_oldest_samples_go() -> None:
    buf = AttitudeBuffer(capacity=10)
    for k in range(100):
        buf.push(AttitudeSample(k * 0.01, (1.0, 0.0, 0.0, 0.0)))
    assert len(buf) == 10
    assert buf.first_s == pytest.approx(0.9)
    with pytest.raises(AttitudeOutOfRange):
        buf.at(0.5)
    assert buf.age_s(1.0) == pytest.approx(0.01)
    assert buf.times_s() == pytest.approx([k * 0.01 for k in range(90, 100)])


def test_out_of_order_and_repeated_samples() -> None:
    buf = AttitudeBuffer()
    buf.push(AttitudeSample(1.0, (1.0, 0.0, 0.0, 0.0)))
    with pytest.raises(OutOfOrderSample):
        buf.push(AttitudeSample(0.5, (1.0, 0.0, 0.0, 0.0)))
    turned = quaternion_wxyz(Rotation.from_euler("z", 0.3))
    buf.push(AttitudeSample(1.0, turned))  # same stamp: replaces
    assert len(buf) == 1 and buf.times_s() == (1.0,)
    assert buf.at(1.0).approx_equal(Rotation.from_euler("z", 0.3))
    with pytest.raises(ValueError):
        buf.push(AttitudeSample(float("nan"), (1.0, 0.0, 0.0, 0.0)))


def test_bad_settings() -> None:
    with pytest.raises(ValueError):
        AttitudeBuffer(capacity=1)
    with pytest.raises(ValueError):
        AttitudeBuffer(max_gap_s=0.0)


@pytest.mark.parametrize(
    "q",
    [
        (0.0, 0.0, 0.0, 0.0),  # was buffered; every lookup beside it then raised scipy's error
        (1e-6, 1e-6, 0.0, 0.0),  # was buffered as a 90 degree roll
        (0.5, 0.0, 0.0, 0.0),
        (1.0, 0.0, 0.0),
    ],
)
def test_a_quaternion_that_is_not_unit_is_refused_when_pushed(q: tuple[float, ...]) -> None:
    buf = _filled(np.array([0.0, 0.02]), Rotation.from_euler("z", [[0.0], [0.2]]))
    with pytest.raises(ValueError):
        buf.push(AttitudeSample(0.04, q))  # type: ignore[arg-type]
    assert len(buf) == 2
    assert buf.at(0.01).approx_equal(Rotation.from_euler("z", 0.1), atol=1e-12)
    # float32 rounding, as MAVLink carries quaternions, is not refused
    q32 = np.float32(quaternion_wxyz(Rotation.from_euler("ZYX", [2.0, 0.1, -0.2])))
    buf.push(AttitudeSample(0.04, tuple(float(v) for v in q32)))  # type: ignore[arg-type]
    assert len(buf) == 3


@pytest.mark.parametrize("flip", [False, True])
def test_interpolation_takes_the_short_way_across_a_sign_flip_and_yaw_wrap(flip: bool) -> None:
    # 179 -> -179 degrees of yaw: 2 degrees apart through +-180, whichever sign each
    # quaternion comes with.
    r0 = Rotation.from_euler("ZYX", [179.0, 2.0, 1.0], degrees=True)
    r1 = Rotation.from_euler("ZYX", [-179.0, 2.0, 1.0], degrees=True)
    q0 = np.array(quaternion_wxyz(r0))
    q1 = np.array(quaternion_wxyz(r1)) * (-1.0 if flip else 1.0)
    buf = AttitudeBuffer()
    buf.push(AttitudeSample(0.0, tuple(q0)))  # type: ignore[arg-type]
    buf.push(AttitudeSample(0.01, tuple(q1)))  # type: ignore[arg-type]
    expected = Slerp([0.0, 0.01], Rotation.concatenate([r0, r1]))
    for t in np.linspace(0.0, 0.01, 21):
        got = buf.at(float(t))
        assert got.approx_equal(expected([t])[0], atol=1e-12)
        assert np.degrees((r0.inv() * got).magnitude()) <= 2.0 + 1e-9
    yaw = np.degrees(buf.at(0.005).as_euler("ZYX")[0])
    assert abs(abs(yaw) - 180.0) < 1e-9


def test_a_nan_time_is_out_of_range_and_says_so() -> None:
    # It said "nan s after the newest sample".
    buf = _filled(np.array([1.0, 1.01]), Rotation.random(2, rng=3))
    with pytest.raises(AttitudeOutOfRange, match="the time is NaN"):
        buf.at(float("nan"))
