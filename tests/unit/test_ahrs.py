"""estimation.ahrs: calibration maths, calibration files, and the fusion (x-io Fusion)."""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from companion.estimation import ahrs
from companion.estimation.ahrs import (
    AttitudeFilter,
    CalibrationError,
    CalibrationFileError,
    FusionSettings,
    ImuCalibration,
    ImuSample,
    SampleOrderError,
)
from companion.estimation.frames import euler_zyx

G = ahrs.STANDARD_GRAVITY_M_S2
FIELD_NED_UT = np.array([40.0, 0.0, 30.0])


def _static_sample(
    t_s: float, body_to_ned: Rotation, gyro_body_rad_s: np.ndarray | None = None
) -> ImuSample:
    """A perfect sample with board = body axes."""
    return ImuSample(
        t_s=t_s,
        gyro_board_rad_s=np.zeros(3) if gyro_body_rad_s is None else gyro_body_rad_s,
        accel_board_m_s2=body_to_ned.inv().apply([0.0, 0.0, -G]),
        mag_board_ut=body_to_ned.inv().apply(FIELD_NED_UT),
    )


def _angles_deg(rotation: Rotation) -> np.ndarray:
    yaw, pitch, roll = euler_zyx(rotation)
    return np.degrees([roll, pitch, yaw])


# --- calibration maths -------------------------------------------------------------------


def test_gyro_bias_is_the_mean_at_rest() -> None:
    rng = np.random.default_rng(1)
    bias = np.radians([0.8, -1.3, 0.5])
    gyro = bias + rng.normal(0.0, math.radians(0.05), (500, 3))
    assert np.allclose(ahrs.estimate_gyro_bias(gyro), bias, atol=math.radians(0.01))


def test_gyro_bias_refuses_a_moving_imu() -> None:
    t = np.linspace(0, 2, 200)
    gyro = np.column_stack([np.sin(3 * t), np.zeros_like(t), np.zeros_like(t)])
    with pytest.raises(CalibrationError, match="moved"):
        ahrs.estimate_gyro_bias(gyro)


def _six_means(offset: np.ndarray, scale: np.ndarray) -> list[np.ndarray]:
    means = []
    for axis in range(3):
        for sign in (1.0, -1.0):
            up = np.zeros(3)
            up[axis] = sign * G
            means.append(up * scale + offset)
    return means


def test_six_positions_recover_offsets_and_scales() -> None:
    offset = np.array([0.25, -0.18, 0.35])
    scale = np.array([1.02, 0.985, 1.01])
    means = _six_means(offset, scale)
    rng = np.random.default_rng(2)
    order = rng.permutation(6)
    got_offset, got_scale = ahrs.fit_accelerometer_six_position([means[i] for i in order])
    assert np.allclose(got_offset, offset, atol=1e-9)
    assert np.allclose(got_scale, scale, atol=1e-9)


def test_six_positions_name_the_missing_face() -> None:
    means = _six_means(np.zeros(3), np.ones(3))
    means[5] = means[4]  # +z twice, -z never
    with pytest.raises(CalibrationError, match=r"\+z up"):
        ahrs.fit_accelerometer_six_position(means)
    means = _six_means(np.zeros(3), np.ones(3))[:5]
    with pytest.raises(CalibrationError, match="at least 6"):
        ahrs.fit_accelerometer_six_position(means)


def test_six_positions_refuse_a_tilted_face() -> None:
    means = _six_means(np.zeros(3), np.ones(3))
    means[0] = Rotation.from_euler("y", 40, degrees=True).apply(means[0])
    with pytest.raises(CalibrationError, match="axis-aligned"):
        ahrs.fit_accelerometer_six_position(means)


def _sphere_directions(n: int, seed: int = 3) -> np.ndarray:
    v = np.random.default_rng(seed).normal(size=(n, 3))
    return v / np.linalg.norm(v, axis=1, keepdims=True)


# Hard iron weaker than the field, about as strong (the origin near the ellipsoid), stronger.
@pytest.mark.parametrize(
    "hard_true", [(18.0, -25.0, 9.0), (30.0, -35.0, 13.0), (90.0, -120.0, 40.0)]
)
def test_ellipsoid_fit_undoes_hard_and_soft_iron(hard_true: tuple[float, float, float]) -> None:
    field_ut = 50.0
    soft_true = np.array([[1.08, 0.04, -0.02], [0.04, 0.94, 0.03], [-0.02, 0.03, 1.02]])
    true_fields = field_ut * _sphere_directions(600)
    rng = np.random.default_rng(4)
    raw = true_fields @ soft_true.T + hard_true + rng.normal(0, 0.2, (600, 3))
    hard, soft = ahrs.fit_magnetometer_ellipsoid(raw)
    assert np.allclose(hard, hard_true, atol=0.1)
    corrected = (raw - hard) @ soft.T
    strength = np.linalg.norm(corrected, axis=1)
    assert strength.std() < 0.3
    # The correction is the inverse of the distortion up to a scale (soft iron symmetric).
    product = soft @ soft_true
    assert np.allclose(product / product[0, 0], np.eye(3), atol=0.01)


def test_ellipsoid_fit_refuses_turning_about_one_axis() -> None:
    angle = np.linspace(0, 2 * np.pi, 300)
    raw = np.column_stack([40 * np.cos(angle), 40 * np.sin(angle), np.full_like(angle, 30.0)])
    raw += np.random.default_rng(5).normal(0, 0.3, raw.shape)
    with pytest.raises(CalibrationError, match=r"every axis|all orientations"):
        ahrs.fit_magnetometer_ellipsoid(raw)


# --- calibration files -------------------------------------------------------------------


def _calibration() -> ImuCalibration:
    return ImuCalibration(
        gyro_bias_board_rad_s=np.array([0.01, -0.02, 0.005]),
        accel_offset_board_m_s2=np.array([0.25, -0.18, 0.35]),
        accel_scale_board=np.array([1.02, 0.985, 1.01]),
        mag_hard_iron_board_ut=np.array([18.0, -25.0, 9.0]),
        mag_soft_iron_board=np.array([[1.1, 0.02, 0.0], [0.02, 0.9, 0.0], [0.0, 0.0, 1.0]]),
    )


def test_calibration_file_round_trip(tmp_path: Path) -> None:
    cal = _calibration()
    path = tmp_path / "imu.json"
    ahrs.save_calibration(cal, path)
    back = ahrs.load_calibration(path)
    for name in ImuCalibration.__slots__:
        assert np.array_equal(getattr(back, name), getattr(cal, name)), name
    assert json.loads(path.read_text())["format"] == ahrs.CALIBRATION_FORMAT


@pytest.mark.parametrize(
    ("mutate", "key"),
    [
        (lambda d: d.pop("accel_scale_board"), "accel_scale_board"),
        (lambda d: d.update(mag_soft_iron_board=[1, 2, 3]), "mag_soft_iron_board"),
        (lambda d: d.update(gyro_bias_board_rad_s=["a", 0, 0]), "gyro_bias_board_rad_s"),
        # JSON true was read as 1 rad/s
        (lambda d: d.update(gyro_bias_board_rad_s=[True, 0, 0]), "gyro_bias_board_rad_s"),
        (lambda d: d.update(version=99), "version"),
        (lambda d: d.update(colour="red"), "colour"),
        # numpy read numbers written as text, and true as version 1
        (lambda d: d.update(accel_scale_board=["1", "1", "1"]), "accel_scale_board"),
        (lambda d: d.update(version=True), "version"),
        # a file of another sensor or units: 1e300 rad/s ended in a traceback at the first
        # sample, 100 rad/s and a scale of 1e-12 in a nonsense attitude
        (lambda d: d.update(gyro_bias_board_rad_s=[1e300, 0, 0]), "gyro_bias_board_rad_s"),
        (lambda d: d.update(gyro_bias_board_rad_s=[100.0, 0, 0]), "gyro_bias_board_rad_s"),
        (lambda d: d.update(accel_scale_board=[1e-12, 1, 1]), "accel_scale_board"),
        (lambda d: d.update(accel_offset_board_m_s2=[0, 0, 9.81]), "accel_offset_board_m_s2"),
        (lambda d: d.update(mag_hard_iron_board_ut=[5000.0, 0, 0]), "mag_hard_iron_board_ut"),
    ],
)
def test_bad_calibration_file_names_file_and_key(tmp_path: Path, mutate: object, key: str) -> None:
    data = _calibration().to_json_dict()
    mutate(data)  # type: ignore[operator]
    path = tmp_path / "bad.json"
    path.write_text(json.dumps(data))
    with pytest.raises(CalibrationFileError) as info:
        ahrs.load_calibration(path)
    assert info.value.key == key
    assert str(path) in str(info.value)


def test_missing_and_non_json_calibration_files(tmp_path: Path) -> None:
    with pytest.raises(CalibrationFileError, match="no such file"):
        ahrs.load_calibration(tmp_path / "absent.json")
    (tmp_path / "x.json").write_text("{not json")
    with pytest.raises(CalibrationFileError, match="not JSON"):
        ahrs.load_calibration(tmp_path / "x.json")
    (tmp_path / "x.json").write_bytes(b"\xff\xfe")
    with pytest.raises(CalibrationFileError, match="not UTF-8"):
        ahrs.load_calibration(tmp_path / "x.json")
    # what json itself refuses other than by JSONDecodeError: tracebacks before
    for text in ("[" * 200_000, '{"version": ' + "9" * 5000 + "}"):
        (tmp_path / "x.json").write_text(text)
        with pytest.raises(CalibrationFileError, match="not a calibration file"):
            ahrs.load_calibration(tmp_path / "x.json")


def test_calibration_apply() -> None:
    cal = _calibration()
    raw = ImuSample(
        t_s=1.0,
        gyro_board_rad_s=np.array([0.11, -0.02, 0.005]),
        accel_board_m_s2=np.array([0.25 + 1.02 * 2.0, -0.18, 0.35]),
        mag_board_ut=np.array([18.0 + 1.0, -25.0, 9.0]),
    )
    out = cal.apply(raw)
    assert np.allclose(out.gyro_board_rad_s, [0.1, 0.0, 0.0])
    assert np.allclose(out.accel_board_m_s2, [2.0, 0.0, 0.0])
    assert out.mag_board_ut is not None
    assert np.allclose(out.mag_board_ut, [1.1, 0.02, 0.0])


# --- fusion ------------------------------------------------------------------------------


@pytest.mark.parametrize("rpy_deg", [(0, 0, 0), (-20, 10, 60), (30, -25, -150), (5, 40, 100)])
def test_static_attitude_is_recovered(rpy_deg: tuple[float, float, float]) -> None:
    """Also pins imufusion's NED accelerometer sign: a wrong sign would give roll off by 180."""
    roll, pitch, yaw = rpy_deg
    truth = Rotation.from_euler("ZYX", [yaw, pitch, roll], degrees=True)
    filt = AttitudeFilter(FusionSettings())
    for i in range(500):
        out = filt.update(_static_sample(i * 0.01, truth))
    assert not out.health.initialising and out.health.valid
    err = (out.attitude.rotation * truth.inv()).magnitude()
    assert math.degrees(err) < 0.05


def test_mounting_rotation_turns_board_into_body() -> None:
    board_to_body = Rotation.from_euler("ZYX", [90, 0, 180], degrees=True)
    truth = Rotation.from_euler("ZYX", [30, 5, -10], degrees=True)
    filt = AttitudeFilter(FusionSettings(), board_to_body=board_to_body)
    body = _static_sample(0.0, truth)
    to_board = board_to_body.inv()
    for i in range(500):
        out = filt.update(
            ImuSample(
                t_s=i * 0.01,
                gyro_board_rad_s=np.zeros(3),
                accel_board_m_s2=to_board.apply(body.accel_board_m_s2),
                mag_board_ut=to_board.apply(body.mag_board_ut),
            )
        )
    assert math.degrees((out.attitude.rotation * truth.inv()).magnitude()) < 0.05


def test_sample_period_comes_from_the_sample_times() -> None:
    """Gain 0 after startup: the gyroscope alone, so uneven sample times must still integrate
    to the right angle (a fixed nominal period would not)."""
    filt = AttitudeFilter(FusionSettings(gain=0.0, sample_rate_hz=100.0, use_magnetometer=False))
    t = 0.0
    while t < 3.5:  # Fusion's 3 s startup, at rest (it holds the heading at 0 meanwhile)
        filt.update(_static_sample(t, Rotation.identity()))
        t += 0.01
    start_s = t - 0.01
    rate = np.array([0.0, 0.0, math.radians(30.0)])
    rng = np.random.default_rng(6)
    periods = []
    while t < 6.5:
        out = filt.update(_static_sample(t, Rotation.identity(), rate))
        periods.append(out.period_s)
        t += float(rng.uniform(0.004, 0.03))
    _, _, yaw = _angles_deg(out.attitude.rotation)
    # the rate rises from 0 to 30 deg/s between the last sample at rest and the first one
    # turning (0.01 s): the trapezoid rule takes half of that interval at the new rate
    assert yaw == pytest.approx(30.0 * (out.attitude.t_s - start_s - 0.005), abs=0.05)
    assert min(periods) < 0.006 and max(periods) > 0.025


def test_samples_must_move_forward() -> None:
    filt = AttitudeFilter()
    filt.update(_static_sample(1.0, Rotation.identity()))
    with pytest.raises(SampleOrderError):
        filt.update(_static_sample(1.0, Rotation.identity()))


def test_a_gap_restarts_the_fusion() -> None:
    filt = AttitudeFilter(FusionSettings(max_sample_gap_s=0.1))
    for i in range(400):
        out = filt.update(_static_sample(i * 0.01, Rotation.identity()))
    assert not out.health.initialising
    out = filt.update(_static_sample(10.0, Rotation.identity()))
    assert out.health.initialising
    assert out.health.restarts == 1
    assert out.period_s == pytest.approx(0.01)


def test_flags_initialising_then_rejecting_then_recovering() -> None:
    settings = FusionSettings(acceleration_rejection_deg=10.0, recovery_trigger_period_s=1.0)
    filt = AttitudeFilter(settings)
    flags_seen: list[tuple[str, ...]] = []
    t = 0.0
    for _ in range(400):  # 4 s at rest: startup ends after about 3 s
        out = filt.update(_static_sample(t, Rotation.identity()))
        flags_seen.append(out.health.flags())
        t += 0.01
    assert "initialising" in flags_seen[0]
    assert out.health.valid and out.health.flags() == ()
    # A sustained 5 m/s^2 forward acceleration: the accelerometer disagrees by ~27 deg.
    rejected = recovered = False
    for _ in range(400):
        s = _static_sample(t, Rotation.identity())
        accel = s.accel_board_m_s2 + np.array([5.0, 0.0, 0.0])
        out = filt.update(ImuSample(t, s.gyro_board_rad_s, accel, s.mag_board_ut))
        rejected |= out.health.accelerometer_ignored and out.health.rejecting
        recovered |= out.health.acceleration_recovery and out.health.recovering
        t += 0.01
    assert rejected and recovered


def test_overrange_recovery_flag() -> None:
    filt = AttitudeFilter(FusionSettings(gyro_range_dps=500.0))
    for i in range(400):
        out = filt.update(_static_sample(i * 0.01, Rotation.identity()))
    assert out.health.valid
    spin = np.array([math.radians(600.0), 0.0, 0.0])
    out = filt.update(_static_sample(4.0, Rotation.identity(), spin))
    assert out.health.overrange_recovery and not out.health.valid


def test_no_magnetometer_means_heading_is_not_fused() -> None:
    truth = Rotation.from_euler("ZYX", [80, 0, 0], degrees=True)
    with_mag = AttitudeFilter(FusionSettings())
    without = AttitudeFilter(FusionSettings(use_magnetometer=False))
    for i in range(500):
        a = with_mag.update(_static_sample(i * 0.01, truth))
        b = without.update(_static_sample(i * 0.01, truth))
    assert a.health.magnetometer_used and not b.health.magnetometer_used
    assert _angles_deg(a.attitude.rotation)[2] == pytest.approx(80.0, abs=0.1)
    assert _angles_deg(b.attitude.rotation)[2] == pytest.approx(0.0, abs=0.1)


def test_declination_turns_magnetic_into_true_heading() -> None:
    truth_magnetic = Rotation.from_euler("ZYX", [20, 0, 0], degrees=True)
    filt = AttitudeFilter(FusionSettings(magnetic_declination_deg=-1.5))
    for i in range(500):
        out = filt.update(_static_sample(i * 0.01, truth_magnetic))
    assert _angles_deg(out.attitude.rotation)[2] == pytest.approx(18.5, abs=0.1)


def test_estimation_does_not_read_a_clock() -> None:
    source = Path(ahrs.__file__).read_text()
    for forbidden in ("import time", "from time", "companion.link", "companion.clock"):
        assert forbidden not in source


def test_the_attitude_is_that_of_its_stamp_while_turning() -> None:
    """A roll of 10 degrees at 2 Hz (126 deg/s peak), gyroscope alone: each attitude is the
    one at its sample's time. Turning by the newest rate alone over the period before it put
    every attitude half a period ahead (0.63 degrees at this rate, 100 Hz)."""
    filt = AttitudeFilter(FusionSettings(gain=0.0, sample_rate_hz=100.0, use_magnetometer=False))
    t = 0.0
    while t < 3.5:  # Fusion's 3 s startup, at rest
        filt.update(_static_sample(t, Rotation.identity()))
        t += 0.01
    t0 = t
    amplitude, w = math.radians(10.0), 2 * math.pi * 2.0
    errors = []
    for k in range(200):
        t = t0 + 0.01 * k
        # starts at its turning point, so the rate rises from 0 as it did at rest
        roll = amplitude * (1.0 - math.cos(w * (t - t0)))
        rate = np.array([amplitude * w * math.sin(w * (t - t0)), 0.0, 0.0])
        truth = Rotation.from_euler("x", roll)
        out = filt.update(_static_sample(t, truth, rate))
        errors.append(abs(_angles_deg(out.attitude.rotation)[0] - math.degrees(roll)))
    assert max(errors) < 0.1


def test_a_sample_that_is_not_finite_is_refused_and_leaves_the_filter_as_it_was() -> None:
    # fused, one NaN made every later attitude NaN until a gap restarted the filter; a NaN
    # first time made every later sample "not after the previous"
    import dataclasses

    filt = AttitudeFilter(FusionSettings(sample_rate_hz=100.0))
    t = 0.0
    for _ in range(400):
        out = filt.update(_static_sample(t, Rotation.identity()))
        t += 0.01
    before = out.attitude.q_body_to_ned
    good = _static_sample(t, Rotation.identity())
    for bad in (
        dataclasses.replace(good, gyro_board_rad_s=np.array([np.nan, 0.0, 0.0])),
        dataclasses.replace(good, accel_board_m_s2=np.array([0.0, np.inf, -G])),
        dataclasses.replace(good, mag_board_ut=np.array([np.nan, 0.0, 30.0])),
        dataclasses.replace(good, t_s=math.nan),
    ):
        with pytest.raises(ahrs.BadSampleError, match="not finite"):
            filt.update(bad)
    after = filt.update(good).attitude.q_body_to_ned
    assert np.all(np.isfinite(after))
    np.testing.assert_allclose(after, before, atol=1e-3)


@pytest.mark.parametrize(
    ("field", "value"),
    [
        ("sample_rate_hz", 0.0),
        ("gain", float("nan")),
        ("gyro_range_dps", -1.0),
        ("recovery_trigger_period_s", float("nan")),
        ("max_mag_age_s", -0.1),
        ("acceleration_rejection_deg", -5.0),
        ("magnetic_rejection_deg", 120.0),
        ("magnetic_declination_deg", float("nan")),
    ],
)
def test_fusion_settings_built_directly_are_checked_as_the_configuration_is(
    field: str, value: float
) -> None:
    # only the configuration checked most of these: a NaN or a negative angle given to the
    # dataclass went into Fusion as it was
    with pytest.raises(ValueError, match=field):
        FusionSettings(**{field: value})
    FusionSettings(**{field: {"magnetic_declination_deg": -90.0}.get(field, 10.0)})
