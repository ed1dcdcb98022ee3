"""IMU samples -> attitude: calibration maths and fusion (x-io Fusion, through `imufusion`).

Pure: nothing here reads a clock or touches a bus. The sample period comes from the times of
the samples; files are read and written only by `load_calibration` / `save_calibration`.

Frames: *board* is the IMU's own accelerometer/gyroscope axes (for an MPU9250, the axes printed
on the chip; the driver turns the AK8963 magnetometer's axes into them). `board_to_body` turns
board axes into body FRD; the attitude out is body FRD -> NED, as everywhere else.

Pipeline, per sample: calibration (`ImuCalibration.apply`, board axes) -> mounting rotation
(body FRD) -> `imufusion.Ahrs` in its NED convention -> magnetic declination -> `AhrsOutput`
(an `AttitudeSample`, body rates, and Fusion's flags as `AhrsHealth`).

Calibration maths:

- gyroscope bias: the mean rate while the IMU is at rest (`estimate_gyro_bias`);
- accelerometer offsets and scales from six static positions, each axis once up and once down
  (`fit_accelerometer_six_position`);
- magnetometer hard and soft iron from readings while the IMU is turned through all
  orientations: an ellipsoid fit (`fit_magnetometer_ellipsoid`).

Exceptions::

    AhrsError (ValueError)
     ├─ CalibrationError        the data cannot give a calibration (moved, a position
     │                          missing, too little rotation for the ellipsoid, ...)
     ├─ CalibrationFileError    a calibration file is missing, unreadable or malformed
     │                          (names the file and the key)
     ├─ BadSampleError          a sample's time or reading is not finite
     └─ SampleOrderError        a sample is not newer than the previous one
"""

from __future__ import annotations

import json
import math
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import imufusion
import numpy as np
import numpy.typing as npt
from scipy.spatial.transform import Rotation

from companion.files import write_text_atomically
from companion.messages import AttitudeSample

FloatArray = npt.NDArray[np.float64]

#: Standard gravity, m/s^2; the accelerometer scale is fitted against it.
STANDARD_GRAVITY_M_S2 = 9.80665

CALIBRATION_FORMAT = "companion-imu-calibration"
CALIBRATION_VERSION = 1


class AhrsError(ValueError):
    """Base of this module's errors."""


class CalibrationError(AhrsError):
    """The data cannot give a calibration; the message says why and what to do."""


class CalibrationFileError(AhrsError):
    """A calibration file is missing, unreadable or malformed."""

    def __init__(self, path: Path | str, key: str, reason: str) -> None:
        self.path = Path(path)
        self.key = key
        self.reason = reason
        where = f"{path}: {key}" if key else str(path)
        super().__init__(f"{where}: {reason}")


class BadSampleError(AhrsError):
    """A sample holds a value that is not finite: it is refused, the filter left as it was
    (fused, one NaN made every later attitude NaN)."""


class SampleOrderError(AhrsError):
    """A sample's time is not after the previous sample's."""

    def __init__(self, t_s: float, previous_t_s: float) -> None:
        self.t_s = t_s
        self.previous_t_s = previous_t_s
        super().__init__(
            f"sample at t={t_s:.6f} s is not after the previous ({previous_t_s:.6f} s)"
        )


def _check_finite(sample: ImuSample) -> None:
    readings = [sample.gyro_board_rad_s, sample.accel_board_m_s2]
    if sample.mag_board_ut is not None:
        readings.append(sample.mag_board_ut)
    if not math.isfinite(sample.t_s) or not all(np.all(np.isfinite(r)) for r in readings):
        raise BadSampleError(f"sample at t={sample.t_s} s holds a value that is not finite")


def _vec3(value: npt.ArrayLike, name: str) -> FloatArray:
    arr = np.asarray(value, dtype=np.float64)
    if arr.shape != (3,) or not np.all(np.isfinite(arr)):
        raise ValueError(f"{name} must be 3 finite numbers, got {value!r}")
    return arr


@dataclass(frozen=True, slots=True, eq=False)
class ImuSample:
    """One IMU reading in board axes, in SI units, stamped on the companion clock.

    `accel_board_m_s2` is the specific force (what an accelerometer measures: about 9.81 m/s^2
    *up* at rest). `mag_board_ut` is None when this sample carries no new magnetometer reading
    (the magnetometer is slower than the IMU, or its reading overflowed). `saturated` is set
    when any accelerometer or gyroscope axis was at the end of its range.
    """

    t_s: float
    gyro_board_rad_s: FloatArray
    accel_board_m_s2: FloatArray
    mag_board_ut: FloatArray | None = None
    temperature_c: float = math.nan
    saturated: bool = False


@dataclass(frozen=True, slots=True, eq=False)
class ImuCalibration:
    """Sensor corrections in board axes.

    calibrated gyro  = raw - gyro_bias_board_rad_s
    calibrated accel = (raw - accel_offset_board_m_s2) / accel_scale_board
    calibrated mag   = mag_soft_iron_board @ (raw - mag_hard_iron_board_ut)
    """

    gyro_bias_board_rad_s: FloatArray = field(default_factory=lambda: np.zeros(3))
    accel_offset_board_m_s2: FloatArray = field(default_factory=lambda: np.zeros(3))
    accel_scale_board: FloatArray = field(default_factory=lambda: np.ones(3))
    mag_hard_iron_board_ut: FloatArray = field(default_factory=lambda: np.zeros(3))
    mag_soft_iron_board: FloatArray = field(default_factory=lambda: np.eye(3))

    def __post_init__(self) -> None:
        for name in (
            "gyro_bias_board_rad_s",
            "accel_offset_board_m_s2",
            "accel_scale_board",
            "mag_hard_iron_board_ut",
        ):
            object.__setattr__(self, name, _vec3(getattr(self, name), name))
        soft = np.asarray(self.mag_soft_iron_board, dtype=np.float64)
        if soft.shape != (3, 3) or not np.all(np.isfinite(soft)):
            raise ValueError("mag_soft_iron_board must be a finite 3x3 matrix")
        if abs(float(np.linalg.det(soft))) < 1e-12:
            raise ValueError("mag_soft_iron_board is singular")
        object.__setattr__(self, "mag_soft_iron_board", soft)
        if np.any(self.accel_scale_board <= 0):
            raise ValueError("accel_scale_board must be positive")

    def apply(self, sample: ImuSample) -> ImuSample:
        """The sample with these corrections applied (still in board axes)."""
        mag = None
        if sample.mag_board_ut is not None:
            mag = self.mag_soft_iron_board @ (sample.mag_board_ut - self.mag_hard_iron_board_ut)
        return ImuSample(
            t_s=sample.t_s,
            gyro_board_rad_s=sample.gyro_board_rad_s - self.gyro_bias_board_rad_s,
            accel_board_m_s2=(sample.accel_board_m_s2 - self.accel_offset_board_m_s2)
            / self.accel_scale_board,
            mag_board_ut=mag,
            temperature_c=sample.temperature_c,
            saturated=sample.saturated,
        )

    def to_json_dict(self) -> dict[str, Any]:
        """Plain JSON-ready data (what `save_calibration` writes)."""
        return {
            "format": CALIBRATION_FORMAT,
            "version": CALIBRATION_VERSION,
            "gyro_bias_board_rad_s": self.gyro_bias_board_rad_s.tolist(),
            "accel_offset_board_m_s2": self.accel_offset_board_m_s2.tolist(),
            "accel_scale_board": self.accel_scale_board.tolist(),
            "mag_hard_iron_board_ut": self.mag_hard_iron_board_ut.tolist(),
            "mag_soft_iron_board": self.mag_soft_iron_board.tolist(),
        }


_CALIBRATION_KEYS = {
    "gyro_bias_board_rad_s": (3,),
    "accel_offset_board_m_s2": (3,),
    "accel_scale_board": (3,),
    "mag_hard_iron_board_ut": (3,),
    "mag_soft_iron_board": (3, 3),
}


def _holds_no_number(value: Any) -> bool:
    # JSON true/false, and text: numpy reads both as numbers (true as 1, "1" as 1.0)
    if isinstance(value, list):
        return any(_holds_no_number(v) for v in value)
    return isinstance(value, bool | str)


#: the largest value on an axis of each calibration vector that an MPU9250 + AK8963 can have (its
#: datasheet's spreads, with a wide margin: ±5 deg/s gyroscope bias, ±80 mg accelerometer
#: offset, ±3 % scale, hard iron of a board's magnets), so that a file of another sensor or in
#: other units is refused (a gyroscope bias of 1e300 rad/s ended in a traceback)
_CALIBRATION_LIMITS = {
    "gyro_bias_board_rad_s": (math.radians(30.0), "rad/s"),
    "accel_offset_board_m_s2": (0.5 * STANDARD_GRAVITY_M_S2, "m/s^2"),
    "mag_hard_iron_board_ut": (1000.0, "uT"),
}
#: the accelerometer's scale factors, each within these
_ACCEL_SCALE_RANGE = (0.5, 2.0)


def calibration_from_json_dict(data: Any, source: Path | str = "(data)") -> ImuCalibration:
    """An `ImuCalibration` from `to_json_dict` data; raises `CalibrationFileError`."""
    if not isinstance(data, dict):
        raise CalibrationFileError(source, "", "must be a JSON object")
    if data.get("format") != CALIBRATION_FORMAT:
        raise CalibrationFileError(source, "format", f"expected {CALIBRATION_FORMAT!r}")
    if type(data.get("version")) is not int or data.get("version") != CALIBRATION_VERSION:
        raise CalibrationFileError(
            source, "version", f"unsupported version {data.get('version')!r}"
        )
    unknown = sorted(set(data) - set(_CALIBRATION_KEYS) - {"format", "version"})
    if unknown:
        raise CalibrationFileError(source, unknown[0], "unknown key")
    values: dict[str, FloatArray] = {}
    for key, shape in _CALIBRATION_KEYS.items():
        if key not in data:
            raise CalibrationFileError(source, key, "missing")
        try:
            # JSON true/false would pass as 1 and 0 (a gyro bias of 1 rad/s)
            if _holds_no_number(data[key]):
                raise TypeError("true/false or text")
            arr = np.asarray(data[key], dtype=np.float64)
        except (TypeError, ValueError):
            raise CalibrationFileError(source, key, "must be numbers") from None
        if arr.shape != shape or not np.all(np.isfinite(arr)):
            raise CalibrationFileError(source, key, f"must be finite numbers of shape {shape}")
        if key in _CALIBRATION_LIMITS:
            limit, unit = _CALIBRATION_LIMITS[key]
            worst = float(np.max(np.abs(arr)))
            if worst > limit:
                raise CalibrationFileError(
                    source,
                    key,
                    f"{worst:.4g} {unit} is no MPU9250's (at most {limit:.3g} on an axis): a "
                    "file of another sensor, or in other units?",
                )
        if key == "accel_scale_board":
            lo, hi = _ACCEL_SCALE_RANGE
            if not np.all((arr >= lo) & (arr <= hi)):
                raise CalibrationFileError(source, key, f"each scale must be in [{lo}, {hi}]")
        values[key] = arr
    try:
        return ImuCalibration(**values)
    except ValueError as exc:
        raise CalibrationFileError(source, "", str(exc)) from exc


def save_calibration(calibration: ImuCalibration, path: Path | str) -> None:
    """Writes the calibration as JSON (see `ImuCalibration.to_json_dict`), whole or not at
    all: a write that fails leaves the file there before as it was."""
    text = json.dumps(calibration.to_json_dict(), indent=2) + "\n"
    try:
        write_text_atomically(path, text)
    except OSError as exc:
        raise CalibrationFileError(path, "", f"cannot write: {exc}") from exc


def load_calibration(path: Path | str) -> ImuCalibration:
    """Reads a calibration file written by `save_calibration`; raises `CalibrationFileError`."""
    try:
        text = Path(path).read_text(encoding="utf-8")
    except FileNotFoundError:
        raise CalibrationFileError(path, "", "no such file") from None
    except OSError as exc:
        raise CalibrationFileError(path, "", f"cannot read: {exc}") from exc
    except UnicodeDecodeError as exc:
        raise CalibrationFileError(path, "", f"not UTF-8 text: {exc}") from exc
    try:
        data = json.loads(text)
    except json.JSONDecodeError as exc:
        raise CalibrationFileError(path, "", f"not JSON: {exc.msg}") from exc
    except (ValueError, RecursionError) as exc:  # a 5000-digit number, 200000 nested lists
        raise CalibrationFileError(path, "", f"not a calibration file: {exc}") from None
    return calibration_from_json_dict(data, path)


def _samples_array(values: npt.ArrayLike, name: str, minimum: int) -> FloatArray:
    arr = np.asarray(values, dtype=np.float64)
    if arr.ndim != 2 or arr.shape[1] != 3:
        raise CalibrationError(f"{name}: expected an (N, 3) array, got shape {arr.shape}")
    if len(arr) < minimum:
        raise CalibrationError(f"{name}: {len(arr)} samples, need at least {minimum}")
    if not np.all(np.isfinite(arr)):
        raise CalibrationError(f"{name}: samples are not finite")
    return arr


def estimate_gyro_bias(
    gyro_board_rad_s: npt.ArrayLike, max_std_rad_s: float = math.radians(1.0)
) -> FloatArray:
    """The gyroscope bias: the mean rate of samples taken at rest, rad/s.

    Raises `CalibrationError` if the rates spread by more than `max_std_rad_s` on any axis
    (the IMU moved).
    """
    gyro = _samples_array(gyro_board_rad_s, "gyroscope", 10)
    std = gyro.std(axis=0)
    if np.any(std > max_std_rad_s):
        raise CalibrationError(
            f"the IMU moved while the gyroscope bias was measured (rate spread "
            f"{np.degrees(std.max()):.2f} deg/s > {math.degrees(max_std_rad_s):.2f}); keep it still"
        )
    return np.asarray(gyro.mean(axis=0), dtype=np.float64)


AXIS_NAMES = ("+x", "-x", "+y", "-y", "+z", "-z")


def position_name(accel_board_m_s2: npt.ArrayLike) -> str:
    """Which board axis points up in a static accelerometer mean ("+x", "-z", ...)."""
    a = np.asarray(accel_board_m_s2, dtype=np.float64)
    axis = int(np.argmax(np.abs(a)))
    return ("+" if a[axis] > 0 else "-") + "xyz"[axis]


def fit_accelerometer_six_position(
    means_board_m_s2: Sequence[npt.ArrayLike],
    gravity_m_s2: float = STANDARD_GRAVITY_M_S2,
    tolerance: float = 0.25,
) -> tuple[FloatArray, FloatArray]:
    """Accelerometer offsets (m/s^2) and scales (dimensionless) from six static positions.

    `means_board_m_s2` holds the mean reading of each position, in any order; between them
    each board axis must have pointed up once and down once (within about 25 degrees).
    Returns `(offset, scale)` such that `(raw - offset) / scale` reads `gravity_m_s2` up.
    """
    means = _samples_array(np.asarray(list(means_board_m_s2), dtype=np.float64), "positions", 6)
    found: dict[str, FloatArray] = {}
    for mean in means:
        norm = float(np.linalg.norm(mean))
        if abs(norm - gravity_m_s2) > tolerance * gravity_m_s2:
            raise CalibrationError(
                f"a position reads {norm:.2f} m/s^2, not about {gravity_m_s2:.2f}: "
                "hold the IMU still in each position"
            )
        name = position_name(mean)
        axis = "xyz".index(name[1])
        if abs(mean[axis]) < math.cos(math.radians(25.0)) * norm:
            raise CalibrationError(
                f"a position is not axis-aligned ({name} is only "
                f"{math.degrees(math.acos(min(1.0, abs(mean[axis]) / norm))):.0f} deg from "
                "vertical): lay the IMU flat on each face"
            )
        if name in found:
            raise CalibrationError(f"two positions had {name} up; each of {AXIS_NAMES} once")
        found[name] = mean
    missing = [n for n in AXIS_NAMES if n not in found]
    if missing:
        raise CalibrationError(f"positions missing: {', '.join(missing)} up")
    offset = np.zeros(3)
    scale = np.ones(3)
    for axis, letter in enumerate("xyz"):
        up = found["+" + letter][axis]
        down = found["-" + letter][axis]
        offset[axis] = (up + down) / 2.0
        scale[axis] = (up - down) / (2.0 * gravity_m_s2)
    return offset, scale


def fit_magnetometer_ellipsoid(
    mag_board_ut: npt.ArrayLike, min_coverage: float = 0.05
) -> tuple[FloatArray, FloatArray]:
    """Hard iron (uT) and soft iron (3x3) from magnetometer readings over many orientations.

    Fits the quadric x'Ax + 2b'x + d = 0 (the smallest right singular vector of the scaled
    design matrix); the centre is the hard iron, and the soft-iron matrix maps the ellipsoid
    onto a sphere whose radius is the geometric mean of its semi-axes (so the corrected field
    keeps about its strength in uT). Raises `CalibrationError` when the fit is not an
    ellipsoid or the readings do not cover enough directions (`min_coverage`: the smallest
    eigenvalue of the mean outer product of the corrected directions; 1/3 for a full sphere,
    0 for turning about one axis only).
    """
    m = _samples_array(mag_board_ut, "magnetometer", 50)
    x, y, z = m[:, 0], m[:, 1], m[:, 2]
    design = np.column_stack(
        [x * x, y * y, z * z, 2 * y * z, 2 * x * z, 2 * x * y, 2 * x, 2 * y, 2 * z, np.ones(len(m))]
    )
    # The constant term is a free unknown, not fixed at -1: x'Ax + 2b'x = 1 cannot hold an
    # ellipsoid that passes near the origin, i.e. a hard iron about as strong as the field
    # (common on a drone: battery, motors, power leads), and flips A's sign past it.
    col = np.abs(design).max(axis=0)
    col[col == 0] = 1.0
    v = np.linalg.svd(design / col, full_matrices=False)[2][-1] / col
    a_mat = np.array([[v[0], v[5], v[4]], [v[5], v[1], v[3]], [v[4], v[3], v[2]]])
    b_vec, d = v[6:9], float(v[9])
    not_ellipsoid = CalibrationError(
        "magnetometer readings do not fit an ellipsoid: turn the IMU through all orientations"
    )
    try:
        centre = -np.linalg.solve(a_mat, b_vec)
    except np.linalg.LinAlgError:
        raise not_ellipsoid from None
    k = float(centre @ a_mat @ centre) - d  # (x - c)'A(x - c) = k; v's sign cancels in A / k
    if k == 0 or not np.isfinite(k):
        raise not_ellipsoid
    shape = a_mat / k
    eigval, eigvec = np.linalg.eigh(shape)
    if np.any(eigval <= 0):
        raise not_ellipsoid
    radius = float(np.prod(eigval) ** (-1.0 / 6.0))
    soft = radius * (eigvec @ np.diag(np.sqrt(eigval)) @ eigvec.T)
    corrected = (m - centre) @ soft.T
    directions = corrected / np.linalg.norm(corrected, axis=1, keepdims=True)
    coverage = float(np.linalg.eigvalsh(directions.T @ directions / len(m)).min())
    if coverage < min_coverage:
        raise CalibrationError(
            f"magnetometer readings cover too few directions (coverage {coverage:.3f} < "
            f"{min_coverage}): turn the IMU about every axis, not only one"
        )
    return np.asarray(centre, dtype=np.float64), np.asarray(soft, dtype=np.float64)


@dataclass(frozen=True, slots=True)
class FusionSettings:
    """Settings of the fusion (Fusion's `FusionAhrsSettings`, plus ours).

    `gain` weighs the accelerometer and magnetometer against the gyroscope (0.5 suits most
    uses). A reading further than `acceleration_rejection_deg` / `magnetic_rejection_deg` from
    the current estimate is ignored, until `recovery_trigger_period_s` of mostly-rejected
    readings forces recovery (Fusion's rejection timeout); 0 disables rejection.
    `gyro_range_dps` arms Fusion's overrange recovery (0 disables it). `sample_rate_hz` is the
    nominal rate (Fusion's startup ramp and rejection timers count samples at it); the period
    actually used is the time between samples. A gap longer than `max_sample_gap_s` restarts
    the fusion. A magnetometer reading older than `max_mag_age_s` is not used.
    `magnetic_declination_deg` (east positive) turns magnetic heading into true heading.
    """

    sample_rate_hz: float = 100.0
    gain: float = 0.5
    gyro_range_dps: float = 500.0
    acceleration_rejection_deg: float = 10.0
    magnetic_rejection_deg: float = 10.0
    recovery_trigger_period_s: float = 5.0
    use_magnetometer: bool = True
    magnetic_declination_deg: float = 0.0
    max_sample_gap_s: float = 0.1
    max_mag_age_s: float = 0.1

    def __post_init__(self) -> None:
        if not self.sample_rate_hz > 0:
            raise ValueError(f"sample_rate_hz must be positive, got {self.sample_rate_hz}")
        if not self.gain >= 0:
            raise ValueError(f"gain must not be negative, got {self.gain}")
        if not self.max_sample_gap_s > 0:
            raise ValueError(f"max_sample_gap_s must be positive, got {self.max_sample_gap_s}")
        # what the configuration checks, checked for a caller who builds these directly (a
        # NaN or a negative angle went into Fusion as it was)
        for name in ("gyro_range_dps", "recovery_trigger_period_s", "max_mag_age_s"):
            value = getattr(self, name)
            if not (math.isfinite(value) and value >= 0):
                raise ValueError(f"{name} must be a number >= 0, got {value}")
        for name in ("acceleration_rejection_deg", "magnetic_rejection_deg"):
            value = getattr(self, name)
            if not 0 <= value <= 90:  # (Fusion takes the sine of it: past 90 it falls again)
                raise ValueError(f"{name} must be within 0..90 degrees, got {value}")
        if not -180 <= self.magnetic_declination_deg <= 180:
            raise ValueError(
                f"magnetic_declination_deg must be within -180..180, got "
                f"{self.magnetic_declination_deg}"
            )


@dataclass(frozen=True, slots=True)
class AhrsHealth:
    """Fusion's flags and internal states after one update, plus our counters.

    `initialising` is Fusion's startup (gain ramping down; rejection off). `accelerometer_ignored`
    and `magnetometer_ignored` mean the reading was rejected in this update;
    `acceleration_recovery` / `magnetic_recovery` that rejection timed out and the sensor is
    trusted again; `overrange_recovery` that the gyroscope went past 98 % of its range and
    the fusion restarted. `restarts` counts restarts after gaps in the samples.
    """

    initialising: bool
    overrange_recovery: bool
    acceleration_recovery: bool
    magnetic_recovery: bool
    accelerometer_ignored: bool
    magnetometer_ignored: bool
    acceleration_error_deg: float
    magnetic_error_deg: float
    magnetometer_used: bool
    saturated: bool
    restarts: int

    @property
    def rejecting(self) -> bool:
        """The accelerometer or the magnetometer was ignored in this update."""
        return self.accelerometer_ignored or self.magnetometer_ignored

    @property
    def recovering(self) -> bool:
        """Fusion is in acceleration, magnetic or overrange recovery."""
        return self.acceleration_recovery or self.magnetic_recovery or self.overrange_recovery

    @property
    def valid(self) -> bool:
        """The attitude can be used: not initialising and not restarting after overrange."""
        return not self.initialising and not self.overrange_recovery

    def flags(self) -> tuple[str, ...]:
        """The names of the flags that are set, e.g. ("initialising", "accelerometer_ignored")."""
        names = (
            "initialising",
            "overrange_recovery",
            "acceleration_recovery",
            "magnetic_recovery",
            "accelerometer_ignored",
            "magnetometer_ignored",
            "saturated",
        )
        return tuple(n for n in names if getattr(self, n))


@dataclass(frozen=True, slots=True, eq=False)
class AhrsOutput:
    """One fused sample: the attitude, the calibrated body rates, and the health."""

    attitude: AttitudeSample
    rates_body_rad_s: FloatArray
    health: AhrsHealth
    period_s: float


def _quaternion_product(a: FloatArray, b: FloatArray) -> FloatArray:
    """Hamilton product of scalar-first quaternions (the rotation a after b)."""
    aw, ax, ay, az = a
    bw, bx, by, bz = b
    return np.array(
        [
            aw * bw - ax * bx - ay * by - az * bz,
            aw * bx + ax * bw + ay * bz - az * by,
            aw * by - ax * bz + ay * bw + az * bx,
            aw * bz + ax * by - ay * bx + az * bw,
        ]
    )


class AttitudeFilter:
    """Calibrated IMU samples -> body FRD to NED attitude, with x-io Fusion.

    Feed every sample, in time order, to `update`; each returns an `AhrsOutput` at the same
    time. The sample period is the time since the previous sample (the nominal period for the
    first one and after a restart), and the turn over it is the mean of the two samples'
    rates (the trapezoid rule): Fusion turns by the rate it is given times the period, and
    the newest rate alone would put each attitude half a period ahead of its stamp.
    """

    def __init__(
        self,
        settings: FusionSettings | None = None,
        calibration: ImuCalibration | None = None,
        board_to_body: Rotation | None = None,
    ) -> None:
        self.settings = settings or FusionSettings()
        self.calibration = calibration or ImuCalibration()
        self.board_to_body = board_to_body if board_to_body is not None else Rotation.identity()
        self._board_to_body_m = self.board_to_body.as_matrix()
        declination = self.settings.magnetic_declination_deg
        self._declination_wxyz: FloatArray | None = None
        if declination != 0.0:
            turn = Rotation.from_euler("z", declination, degrees=True)
            self._declination_wxyz = np.asarray(
                turn.as_quat(canonical=True, scalar_first=True), dtype=np.float64
            )
        s = self.settings
        self._ahrs = imufusion.Ahrs()
        self._ahrs.set_settings(
            imufusion.AhrsSettings(
                sample_rate=s.sample_rate_hz,
                convention=imufusion.CONVENTION_NED,
                gain=s.gain,
                gyroscope_range=s.gyro_range_dps,
                acceleration_rejection=s.acceleration_rejection_deg,
                magnetic_rejection=s.magnetic_rejection_deg,
                rejection_timeout=s.recovery_trigger_period_s,
            )
        )
        self._last_t_s: float | None = None
        self._last_mag_body: FloatArray | None = None
        self._last_mag_t_s = -math.inf
        self._last_rates_body: FloatArray | None = None
        self.restarts = 0

    def restart(self) -> None:
        """Forgets the attitude; the next sample starts Fusion's startup again."""
        self._ahrs.restart()
        self._last_t_s = None
        self._last_mag_body = None
        self._last_mag_t_s = -math.inf
        self._last_rates_body = None

    def update(self, sample: ImuSample) -> AhrsOutput:
        """Fuses one raw (uncalibrated) sample; returns the attitude at `sample.t_s`.
        `BadSampleError` (the filter unchanged) for a time or reading that is not finite."""
        _check_finite(sample)
        s = self.settings
        nominal_s = 1.0 / s.sample_rate_hz
        if self._last_t_s is not None and not sample.t_s > self._last_t_s:
            raise SampleOrderError(sample.t_s, self._last_t_s)
        if self._last_t_s is not None and sample.t_s - self._last_t_s > s.max_sample_gap_s:
            self.restart()
            self.restarts += 1
        period_s = nominal_s if self._last_t_s is None else sample.t_s - self._last_t_s
        self._last_t_s = sample.t_s

        cal = self.calibration.apply(sample)
        m = self._board_to_body_m
        rates_body = m @ cal.gyro_board_rad_s
        accel_body = m @ cal.accel_board_m_s2
        if cal.mag_board_ut is not None:
            self._last_mag_body = m @ cal.mag_board_ut
            self._last_mag_t_s = sample.t_s
        mag_body = self._last_mag_body
        use_mag = (
            s.use_magnetometer
            and mag_body is not None
            and sample.t_s - self._last_mag_t_s <= s.max_mag_age_s
        )

        previous = self._last_rates_body
        self._last_rates_body = rates_body
        gyro_dps = np.degrees(rates_body)
        # Fusion tells an over-range gyroscope from the rate it is given: a saturated sample
        # goes as it is, not halved by the mean (0.98 of the range is Fusion's own test)
        if previous is not None and np.all(np.abs(gyro_dps) < 0.98 * s.gyro_range_dps):
            gyro_dps = np.degrees(0.5 * (previous + rates_body))
        # imufusion's NED convention takes the accelerometer as the direction of gravity
        # (+1 g on z when level, checked in tests), the opposite sign of the specific force
        # an accelerometer measures.
        gravity_g = -accel_body / STANDARD_GRAVITY_M_S2
        self._ahrs.set_sample_period(period_s)
        if use_mag:
            assert mag_body is not None
            self._ahrs.update(gyro_dps, gravity_g, mag_body)
        else:
            self._ahrs.update_no_magnetometer(gyro_dps, gravity_g)

        q = np.asarray(self._ahrs.get_quaternion(), dtype=np.float64)
        if self._declination_wxyz is not None:
            q = _quaternion_product(self._declination_wxyz, q)
        q = q / np.linalg.norm(q)
        if q[0] < 0:
            q = -q
        flags = self._ahrs.get_flags()
        states = self._ahrs.get_internal_states()
        health = AhrsHealth(
            initialising=bool(flags.startup),
            overrange_recovery=bool(flags.overrange_recovery),
            acceleration_recovery=bool(flags.acceleration_recovery),
            magnetic_recovery=bool(flags.magnetic_recovery),
            accelerometer_ignored=bool(states.accelerometer_ignored),
            magnetometer_ignored=bool(states.magnetometer_ignored) and use_mag,
            acceleration_error_deg=float(states.acceleration_error),
            magnetic_error_deg=float(states.magnetic_error),
            magnetometer_used=bool(use_mag),
            saturated=sample.saturated,
            restarts=self.restarts,
        )
        return AhrsOutput(
            attitude=AttitudeSample(
                t_s=sample.t_s, q_body_to_ned=(float(q[0]), float(q[1]), float(q[2]), float(q[3]))
            ),
            rates_body_rad_s=np.asarray(rates_body, dtype=np.float64),
            health=health,
            period_s=period_s,
        )
