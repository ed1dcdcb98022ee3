"""Every setting of the service, as pydantic models, loaded from TOML.

`load_config(path, overrides)` reads one TOML file (or none: the defaults below, which
`config/default.toml` documents key by key), applies `--set dotted.key=value` overrides, and
validates. Unknown keys and bad values raise `ConfigError`, which names the file (or `--set`),
the dotted key and the reason. Relative paths in a file are taken relative to that file.

Units and frames are in the names: `_m` metres, `_deg` degrees, `_s` seconds, `_hz` hertz,
`_px` pixels, `_dps` degrees per second, `_g` standard gravities; the camera's `fx`, `fy`,
`cx`, `cy`, `width` and `height` are pixels.
"""

from __future__ import annotations

import copy
import re
import tomllib
from collections.abc import Iterable, Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Literal, get_args, get_origin

from pydantic import (
    BaseModel,
    ConfigDict,
    Field,
    ModelWrapValidatorHandler,
    ValidationError,
    ValidationInfo,
    field_validator,
    model_validator,
)
from pydantic_core import PydanticCustomError

from companion.estimation.frames import CameraMounting
from companion.link.endpoint import EndpointError, mavsdk_problem, parse_endpoint
from companion.vision.camera import (
    PAPER_CAMERA,
    CalibrationError,
    CameraModel,
    five_distortion_coefficients,
    load_calibration,
)

Vector3 = tuple[float, float, float]


@dataclass(frozen=True, slots=True)
class ConfigProblem:
    """One bad setting: where it came from, its dotted key, and why it is wrong."""

    source: str
    key: str
    reason: str

    def __str__(self) -> str:
        where = f"{self.source}: {self.key}" if self.key else self.source
        return f"{where}: {self.reason}"


class ConfigError(ValueError):
    """The configuration could not be loaded; `problems` lists every bad setting."""

    def __init__(self, problems: Sequence[ConfigProblem]) -> None:
        self.problems = tuple(problems)
        super().__init__("\n".join(str(p) for p in self.problems))


def _numeric(annotation: Any) -> bool:
    """Whether a setting of this type is a number or numbers (`float | None`, `Literal[0, 1]`,
    `tuple[float, float, float]`); `bool` is not one."""
    if annotation in (int, float):
        return True
    args = get_args(annotation)
    if get_origin(annotation) is Literal:
        return bool(args) and all(type(a) is int for a in args)
    return any(_numeric(a) for a in args)


def _takes_path(annotation: Any) -> bool:
    return annotation is Path or Path in get_args(annotation)


class _Section(BaseModel):
    # NaN and infinity are never a setting: they would pass every range check (NaN compares
    # false) and come out as fixes of NaN metres
    model_config = ConfigDict(extra="forbid", frozen=True, allow_inf_nan=False)

    @field_validator("*", mode="before")
    @classmethod
    def _no_stand_ins(cls, value: Any, info: ValidationInfo) -> Any:
        # pydantic's lax mode reads true as 1 (a 1 m pad, a 1 px wide image), "1" as 1 and
        # "" as the path "." (a folder, found wrong only when the file is opened): none is a
        # setting
        assert info.field_name is not None
        annotation = cls.model_fields[info.field_name].annotation
        if _numeric(annotation) and (
            isinstance(value, bool)
            or (isinstance(value, list | tuple) and any(isinstance(v, bool) for v in value))
        ):
            raise PydanticCustomError(
                "bool_is_no_number", "Input should be a number, not true/false"
            )
        if _numeric(annotation) and (
            isinstance(value, str)
            or (isinstance(value, list | tuple) and any(isinstance(v, str) for v in value))
        ):
            # and a quoted "1" read as 1: a number typed as text is a slip somewhere
            raise PydanticCustomError("text_is_no_number", "Input should be a number, not text")
        if annotation is bool and not isinstance(value, bool):
            # lax mode reads 1, "yes" and "on" as true
            raise PydanticCustomError("not_a_bool", "Input should be true or false")
        if _takes_path(annotation) and value == "":
            raise PydanticCustomError("empty_path", "Input should be a file path, not empty")
        return value


def _resolve_path(value: Path | None, info: ValidationInfo) -> Path | None:
    if value is None:
        return None
    base = (info.context or {}).get("base_dir")
    path = Path(value).expanduser()
    if not path.is_absolute() and base is not None:
        path = Path(base) / path
    return path


class MountingConfig(_Section):
    """How the camera sits on the vehicle.

    The reference orientation is the common one: camera looking straight down, top of the
    image toward the nose (so image right is the vehicle's right). `roll_deg`, `pitch_deg` and
    `yaw_deg` turn the camera away from it, as intrinsic Z-Y-X (yaw, then pitch, then roll)
    Euler angles about the body FRD axes. Positive `pitch_deg` tilts the view toward the nose;
    positive `yaw_deg` turns the top of the image toward the right.
    """

    roll_deg: float = Field(0.0, ge=-180, le=180)
    pitch_deg: float = Field(0.0, ge=-90, le=90)
    yaw_deg: float = Field(0.0, ge=-180, le=180)
    offset_m: Vector3 = (0.0, 0.0, 0.0)
    """Camera optical centre in body FRD axes, from the vehicle's reference point, metres."""

    def camera_mounting(self) -> CameraMounting:
        """The `CameraMounting` these settings describe."""
        return CameraMounting.from_euler_deg(
            self.roll_deg, self.pitch_deg, self.yaw_deg, self.offset_m
        )


class CameraConfig(_Section):
    """The downward camera: intrinsics, distortion and mounting.

    The defaults are a Raspberry Pi Camera V2 at 640x480 as calibrated on the paper's rig.
    When `calibration_file` is set (OpenCV YAML as written by `cv2.FileStorage`, a ROS
    camera_info YAML file, or a folder
    holding `cam_mat.npy` and `dist.npy`), its values replace fx, fy, cx, cy and dist, and
    its image size replaces width and height where the file has one (a YAML file; a folder
    keeps the width and height set here, which must be the size it was made at: a principal
    point outside the middle half of that image is refused), in the validated settings
    themselves.
    """

    width: int = Field(PAPER_CAMERA.width, gt=0)
    height: int = Field(PAPER_CAMERA.height, gt=0)
    fx: float = Field(PAPER_CAMERA.fx, gt=0)
    fy: float = Field(PAPER_CAMERA.fy, gt=0)
    cx: float = PAPER_CAMERA.cx
    cy: float = PAPER_CAMERA.cy
    dist: tuple[float, float, float, float, float] = PAPER_CAMERA.dist
    """Distortion (k1, k2, p1, p2, k3), OpenCV's order; 4 (k3 = 0), or OpenCV's 8, 12 or 14
    with the terms past k3 zero, are taken as a calibration file's are."""
    calibration_file: Path | None = None
    mounting: MountingConfig = MountingConfig()

    @model_validator(mode="wrap")
    @classmethod
    def _take_calibration(
        cls, data: Any, handler: ModelWrapValidatorHandler[CameraConfig]
    ) -> CameraConfig:
        # The file's intrinsics and image size become these settings, so that the effective
        # configuration (`companion config check`) is the camera that runs. Validated first
        # as given, so that a bad file or size is reported against its own key.
        config = handler(data)
        if config.calibration_file is None or not isinstance(data, Mapping):
            return config
        try:
            camera = load_calibration(
                config.calibration_file, width=config.width, height=config.height
            )
        except CalibrationError as exc:
            raise ValueError(f"calibration_file: {exc}") from exc
        return handler(
            {
                **data,
                "calibration_file": config.calibration_file,
                "width": camera.width,
                "height": camera.height,
                "fx": camera.fx,
                "fy": camera.fy,
                "cx": camera.cx,
                "cy": camera.cy,
                "dist": camera.dist,
            }
        )

    @field_validator("dist", mode="before")
    @classmethod
    def _five_coefficients(cls, value: Any) -> Any:
        # (k1, k2, p1, p2) alone, common, was "camera.dist.4: Field required"
        numbers = isinstance(value, list | tuple) and all(
            isinstance(v, int | float) and not isinstance(v, bool) for v in value
        )
        if not numbers:
            return value  # pydantic says what is wrong with it
        try:
            return five_distortion_coefficients(value)
        except CalibrationError as exc:
            raise ValueError(str(exc)) from None

    @field_validator("calibration_file")
    @classmethod
    def _load(cls, value: Path | None, info: ValidationInfo) -> Path | None:
        # Resolved and read now (width and height, declared before, are in info.data), so
        # that a bad file is reported against camera.calibration_file.
        path = _resolve_path(value, info)
        if path is not None:
            size = (
                info.data.get("width", PAPER_CAMERA.width),
                info.data.get("height", PAPER_CAMERA.height),
            )
            try:
                load_calibration(path, width=size[0], height=size[1])
            except CalibrationError as exc:
                raise ValueError(str(exc)) from exc
        return path

    @model_validator(mode="after")
    def _no_fold(self) -> CameraConfig:
        # A principal point outside the image is no camera's (cx = 10000 was taken, and
        # localize failed later as "the pad would be 207 m away").
        # The image spans -0.5 to width - 0.5 (the centre of the top-left pixel is 0, 0).
        for name, centre, size in (("cx", self.cx, self.width), ("cy", self.cy, self.height)):
            if not -0.5 <= centre <= size - 0.5:
                raise ValueError(
                    f"{name}: the principal point ({self.cx:g}, {self.cy:g}) lies outside the "
                    f"{self.width}x{self.height} image (x from -0.5 to {self.width - 0.5:g}, y "
                    f"from -0.5 to {self.height - 0.5:g})"
                )
        model = self.camera_model()
        focal = model.field_of_view_problem()
        if focal is not None:
            raise ValueError(f"{focal[0]}: {focal[1]}")
        # A calibration that folds back inside the image gives wrong rays near its corners
        # (a file's is refused as it is read; these are the settings as given).
        try:
            model.check_no_fold()
        except CalibrationError as exc:
            raise ValueError(f"dist: {exc}") from None
        return self

    def camera_model(self) -> CameraModel:
        """The `CameraModel` these settings describe (with `calibration_file` set, its values,
        which validation put in these settings)."""
        return CameraModel(
            fx=self.fx,
            fy=self.fy,
            cx=self.cx,
            cy=self.cy,
            width=self.width,
            height=self.height,
            dist=self.dist,
        )


class ArucoConfig(_Section):
    """An ArUco tag printed beside the pad (the paper's reference estimator)."""

    dictionary: str = "DICT_6X6_250"
    """One of OpenCV's predefined dictionaries (`cv2.aruco.DICT_*`)."""
    side_m: float = Field(0.18, gt=0)
    pad_offset_in_tag_m: Vector3 = (0.245, 0.0, 0.0)
    """The pad centre in the tag's own axes (x right, y up on the printed tag), metres."""

    @field_validator("dictionary")
    @classmethod
    def _known_dictionary(cls, value: str) -> str:
        import cv2

        known = sorted({n for n in dir(cv2.aruco) if n.startswith("DICT_")})
        if value not in known:
            raise ValueError(
                f"{value!r} is not one of OpenCV's ArUco dictionaries ({', '.join(known)})"
            )
        return value


class PadConfig(_Section):
    """The landing pad. Measure yours: the metric scale of every fix comes from this size."""

    diameter_m: float = Field(1.0, gt=0, le=50)
    """Outer diameter of the pad's outline, metres: a round pad's across, an octagon's corner
    to corner (its circumscribed circle's)."""
    shape: Literal["auto", "circle", "octagon"] = "auto"
    """The pad's outline: "circle" (a ring, a sheet with a circle), "octagon" (the paper's
    pad; `diameter_m` is then its circumscribed circle's, corner to corner), or "auto" (an
    octagon recognised by its outline, which misses small or blurred ones). Read by outline
    refinement (`companion.vision.refine.pad_shape_options`)."""
    aruco: ArucoConfig | None = None


class DetectorConfig(_Section):
    """The helipad detector (ONNX, onnxruntime); see `companion.vision.detector`."""

    model_path: Path | None = None
    """ONNX model; its model card is the file beside it with the suffix `.json`. Unset means
    the model shipped in the package."""
    score_threshold: float | None = Field(None, gt=0, lt=1)
    """Minimum score of a detection; unset means the model card's `operating_threshold` (with
    `refine_boxes` off and a verifying refiner, its `box_refiner.operating_threshold_unrefined`,
    the threshold for the network's own scores)."""
    nms_iou: float | None = Field(None, gt=0, lt=1)
    """Non-maximum suppression: a box overlapping a better one by more than this IoU is
    dropped; unset means the model card's `nms_iou`."""
    max_detections: int = Field(10, ge=1, le=1000)
    """At most this many detections per frame, best first."""
    threads: int = Field(1, ge=1, le=64)
    """onnxruntime intra-op threads (the graph runs sequentially, one inter-op thread)."""
    resize: Literal["area", "area_fast", "linear"] | None = None
    """Letterbox resize (`companion.vision.detector.letterbox`): `area_fast` (cv2.INTER_AREA
    by the largest whole factor, then cv2.INTER_LINEAR), `area` (cv2.INTER_AREA throughout,
    as training resizes: several times slower when the scale is not a whole fraction) or
    `linear` (cv2.INTER_LINEAR); unset means the model card's `input.resize`, the resize
    its thresholds were chosen at (`linear` for cards without it)."""
    refine_boxes: bool = True
    """Tighten each detection's box with the box refiner its model card names
    (`companion.vision.box_refiner`; the shipped model has one), and score it with the
    refiner's verifier where it has one; false: the network's boxes and scores."""
    search: bool = True
    """Run the model card's search pass where it names one (and `refine_boxes` verifies): on
    a frame where the first pass finds no pad, the network again at a larger input, for
    small pads, at several times the cost; false: the first pass only, whatever the frame."""

    _resolve = field_validator("model_path")(_resolve_path)


class LocalizationConfig(_Section):
    """Turning a box (or the pad's outline) and the attitude into metres."""

    method: Literal["paper", "corners", "tangent", "outline"] = "tangent"
    pixel_sigma_px: float = Field(1.0, gt=0, le=50)
    """Pixel noise on box edges and outline points; drives the fix's covariance."""
    paper_corner_distance_m: float | None = Field(None, gt=0)
    """Distance the `paper`/`corners` methods assume between the box's two corners on the
    ground; unset means the paper's literal choice, the pad diameter."""
    border_margin_px: float = Field(1.0, ge=0, le=100)
    """A box edge this close to the image border is taken as cut off and not used."""
    max_range_m: float = Field(100.0, gt=0)
    """A fix farther than this is rejected as implausible."""


#: the shortest `attitude.mpu9250.data_timeout_s`, in sample periods
MIN_DATA_TIMEOUT_SAMPLES = 2

#: the shortest `attitude.max_gap_s`, in periods of the attitude source: one sample lost
MIN_GAP_SAMPLES = 2


class Mpu9250Config(_Section):
    """A local MPU9250 (or MPU9255) IMU on I2C, with its AK8963 magnetometer.

    Read by `companion.link.mpu9250` (driver) and fused by `companion.estimation.ahrs`
    (x-io Fusion). The board's axes are the ones printed on the chip; `board_to_body_*_deg`
    turn them into body FRD as intrinsic Z-Y-X (yaw, then pitch, then roll) Euler angles of
    the board -> body rotation. The default, roll 180 degrees, is the board flat with its
    components up and its x arrow toward the nose (chip z up is body z down).
    """

    bus: int = Field(1, ge=0)
    """I2C bus number: /dev/i2c-N."""
    address: int = Field(0x68, ge=0x03, le=0x77)
    """0x68 with AD0 low, 0x69 with AD0 high."""
    gyro_range_dps: Literal[250, 500, 1000, 2000] = 500
    """Gyroscope full scale, degrees per second (also arms Fusion's overrange recovery)."""
    accel_range_g: Literal[2, 4, 8, 16] = 4
    """Accelerometer full scale, g."""
    dlpf_bandwidth_hz: Literal[5, 10, 20, 41, 92, 184] = 41
    """Digital low-pass filter of the gyroscope and accelerometer; below half the rate."""
    sample_rate_hz: int = Field(100, ge=100, le=1000)
    """1 kHz / n: 100, 111, 125, 142, 166, 200, 250, 333, 500 or 1000."""
    use_magnetometer: bool = True
    """Read the AK8963 and fuse it for heading; without it yaw drifts."""
    calibration_file: Path | None = None
    """JSON written by `companion imu calibrate`; unset means no corrections."""
    board_to_body_roll_deg: float = Field(180.0, ge=-180, le=180)
    """Board -> body FRD rotation, roll (intrinsic Z-Y-X: yaw, then pitch, then roll)."""
    board_to_body_pitch_deg: float = Field(0.0, ge=-90, le=90)
    """Board -> body FRD rotation, pitch."""
    board_to_body_yaw_deg: float = Field(0.0, ge=-180, le=180)
    """Board -> body FRD rotation, yaw."""
    fusion_gain: float = Field(0.5, ge=0, le=10)
    """Fusion's gain: weight of accelerometer and magnetometer against the gyroscope."""
    acceleration_rejection_deg: float = Field(10.0, ge=0, le=90)
    """Ignore the accelerometer when it disagrees by more than this; 0 disables."""
    magnetic_rejection_deg: float = Field(10.0, ge=0, le=90)
    """Ignore the magnetometer when it disagrees by more than this; 0 disables."""
    recovery_trigger_period_s: float = Field(5.0, ge=0, le=600)
    """Fusion's rejection timeout: after about this long rejecting, trust the sensor again."""
    magnetic_declination_deg: float = Field(0.0, ge=-180, le=180)
    """East of true north positive; turns magnetic heading into true heading."""
    data_timeout_s: float = Field(0.1, gt=0, le=10)
    """No new sample for this long is a read failure."""
    stuck_samples: int = Field(50, ge=2, le=100_000)
    """This many identical raw samples in a row means the data registers are stuck."""
    max_consecutive_errors: int = Field(5, ge=1, le=1000)
    """Failed reads in a row before the chip is reset and configured again."""
    max_reinits: int = Field(3, ge=0, le=1000)
    """Re-initialisations in a row (none followed by a second of good reads) before the source
    stops."""

    _resolve = field_validator("calibration_file")(_resolve_path)

    @field_validator("sample_rate_hz")
    @classmethod
    def _rate_divides_1khz(cls, value: int) -> int:
        if int(1000 / round(1000 / value)) != value:
            raise ValueError("must be 1000 / n Hz (the chip divides its 1 kHz rate)")
        return value

    @model_validator(mode="after")
    def _dlpf_below_nyquist(self) -> Mpu9250Config:
        if self.dlpf_bandwidth_hz >= self.sample_rate_hz / 2:
            raise ValueError(
                f"dlpf_bandwidth_hz: {self.dlpf_bandwidth_hz} must be below half of "
                f"sample_rate_hz {self.sample_rate_hz} (aliasing)"
            )
        return self

    @model_validator(mode="after")
    def _timeout_spans_samples(self) -> Mpu9250Config:
        # the wait for a new sample starts before the reader sleeps most of a period, so a
        # timeout under a period or two fails nearly every read (0.001 s: 358 of 359)
        shortest = MIN_DATA_TIMEOUT_SAMPLES / self.sample_rate_hz
        if self.data_timeout_s < shortest:
            raise ValueError(
                f"data_timeout_s: {self.data_timeout_s:g} s is under "
                f"{MIN_DATA_TIMEOUT_SAMPLES} sample periods at sample_rate_hz "
                f"{self.sample_rate_hz} ({shortest:g} s): nearly every read would time out"
            )
        return self


class AttitudeConfig(_Section):
    """Where the vehicle attitude comes from, and how it is buffered."""

    source: Literal["autopilot", "mpu9250"] = "autopilot"
    buffer_capacity: int = Field(2048, ge=2, le=1_000_000)
    """Samples kept for interpolation at frame capture times."""
    max_gap_s: float = Field(0.1, gt=0)
    """Two samples farther apart than this are not interpolated across."""
    mpu9250: Mpu9250Config = Mpu9250Config()


def unreadable_file(path: Path | None, what: str) -> str | None:
    """Why the file a setting names cannot be read (missing, not a file, unreadable, empty),
    or None: for `config check`, where a file read only when it is used (the signing key,
    read when the link opens) is found before the flight. Not a validation rule: a command
    that never reads it (replay, demo) runs without it."""
    if path is None:
        return None
    if not path.exists():
        return f"{path}: no such file"
    if not path.is_file():
        return f"{path}: not a file"
    try:
        with path.open("rb") as fh:
            empty = not fh.read(1)
    except OSError as exc:
        return f"{path}: cannot read: {exc.strerror or exc}"
    return f"{path}: an empty file, not {what}" if empty else None


#: the shortest `autopilot.heartbeat_timeout_s`: one and a half heartbeat periods of 1 s
MIN_HEARTBEAT_TIMEOUT_S = 1.5


class AutopilotConfig(_Section):
    """The MAVLink link to the autopilot (see README, "Autopilot link")."""

    url: str = "udpin:127.0.0.1:14550"
    """pymavlink-style connection string: udpin:HOST:PORT (listen), udpout:HOST:PORT (send
    to), tcp:HOST:PORT, or a serial device such as /dev/ttyAMA0 (with `baud`)."""
    baud: int = Field(921600, gt=0)
    flavour: Literal["auto", "ardupilot", "px4"] = "auto"
    """auto: from the autopilot field of its HEARTBEAT."""
    backend: Literal["pymavlink", "mavsdk"] = "pymavlink"
    system_id: int = Field(1, ge=1, le=255)
    """Our MAVLink system id: an onboard computer shares its vehicle's (usually 1)."""
    component_id: int = Field(191, ge=1, le=255)
    """Our MAVLink component id; 191 is MAV_COMP_ID_ONBOARD_COMPUTER."""
    target_system: int | None = Field(None, ge=1, le=255)
    """Only accept the autopilot with this system id; unset: the first one heard."""
    heartbeat_timeout_s: float = Field(3.0, ge=MIN_HEARTBEAT_TIMEOUT_S)
    """No HEARTBEAT for this long: the link is lost and targets stop until it returns. At
    least `MIN_HEARTBEAT_TIMEOUT_S`: autopilots send one a second, so that a shorter timeout
    loses the link between two of them (at 0.1 s, nine tenths of the time)."""
    attitude_rate_hz: float = Field(50.0, gt=0, le=1000)
    """ATTITUDE_QUATERNION (or ATTITUDE) rate asked with SET_MESSAGE_INTERVAL."""
    position_rate_hz: float = Field(30.0, gt=0, le=1000)
    """LOCAL_POSITION_NED rate asked with SET_MESSAGE_INTERVAL (PX4 targets need it)."""
    signing_key_file: Path | None = None
    """MAVLink 2 signing key (32 raw bytes, 64 hex digits, or a passphrase whose SHA-256 is
    the key); set: outgoing frames are signed, unsigned or badly signed input is dropped."""
    landing_target_frame: Literal["body_frd", "local_frd"] = "body_frd"
    """ArduPilot only: the frame LANDING_TARGET is sent in. PX4 always gets local NED.
    `local_frd` needs ArduPilot 4.7 or later with the fix of its issue #31651 (older firmware
    drops it; 4.7 builds before that fix turn it by the yaw the wrong way)."""
    target_num: int = Field(0, ge=0, le=255)

    _resolve = field_validator("signing_key_file")(_resolve_path)

    @model_validator(mode="after")
    def _url_names_an_endpoint(self) -> AutopilotConfig:
        # checked here, where `config check` sees it (it was only when the link opened)
        try:
            end = parse_endpoint(self.url, baud=self.baud)
        except EndpointError as exc:
            raise ValueError(f"url: {exc}") from None
        if end.kind == "serial" and "baud" in self.model_fields_set and end.baud != self.baud:
            # a device's ",57600" and baud = 115200: one of the two would be silently dropped
            raise ValueError(
                f"baud: {self.baud} but url {self.url!r} gives {end.baud}: give the rate once"
            )
        problem = mavsdk_problem(end) if self.backend == "mavsdk" else None
        if problem is not None:  # as mavsdk_backend.mavsdk_url refuses it
            raise ValueError(f"url: {self.url!r}: {problem}")
        return self

    @model_validator(mode="after")
    def _backend_keeps_every_setting(self) -> AutopilotConfig:
        # MAVSDK takes the first autopilot it hears and does not sign: a setting it cannot
        # keep is refused here, where `config check` sees it, not only when the link opens
        if self.backend == "mavsdk" and (problem := mavsdk_cannot_keep(self)) is not None:
            raise ValueError(problem)
        return self


def mavsdk_cannot_keep(config: AutopilotConfig) -> str | None:
    """What of `config` the MAVSDK backend cannot keep, said as an error (the setting's name
    first), whatever its `backend`; None where it keeps every setting. MAVSDK takes the
    first autopilot it hears, does not sign, and notices link loss by its own timeout."""
    for name in ("signing_key_file", "target_system"):
        if getattr(config, name) is not None:
            return f"{name}: supported by the pymavlink backend only (backend = mavsdk)"
    default = type(config).model_fields["heartbeat_timeout_s"].default
    if config.heartbeat_timeout_s != default:
        return (
            f"heartbeat_timeout_s: the MAVSDK backend keeps MAVSDK's own link timeout "
            f"(about {default:g} s); {config.heartbeat_timeout_s:g} is supported by the "
            "pymavlink backend only"
        )
    return None


class TelemetryConfig(_Section):
    """MQTT telemetry for ground stations."""

    enabled: bool = True
    host: str = Field("127.0.0.1", min_length=1)
    port: int = Field(1883, ge=1, le=65535)
    topic_prefix: str = Field("companion", min_length=1)
    client_id: str = "companion"
    qos: Literal[0, 1, 2] = 0


class LoggingConfig(_Section):
    """Log output."""

    level: Literal["DEBUG", "INFO", "WARNING", "ERROR"] = "INFO"
    format: Literal["text", "json"] = "text"


class Config(_Section):
    """The whole configuration."""

    camera: CameraConfig = CameraConfig()
    pad: PadConfig = PadConfig()
    detector: DetectorConfig = DetectorConfig()
    localization: LocalizationConfig = LocalizationConfig()
    attitude: AttitudeConfig = AttitudeConfig()
    autopilot: AutopilotConfig = AutopilotConfig()
    telemetry: TelemetryConfig = TelemetryConfig()
    logging: LoggingConfig = LoggingConfig()

    @model_validator(mode="after")
    def _attitude_comes_within_its_gap(self) -> Config:
        # across sections: the gap allowed is the attitude's, the rate the source's
        if self.attitude.source == "autopilot":
            rate_key, rate_hz = "autopilot.attitude_rate_hz", self.autopilot.attitude_rate_hz
        else:
            rate_key = "attitude.mpu9250.sample_rate_hz"
            rate_hz = float(self.attitude.mpu9250.sample_rate_hz)
        shortest_s = MIN_GAP_SAMPLES / rate_hz
        if self.attitude.max_gap_s < shortest_s * (1 - 1e-9):
            raise ValueError(
                f"attitude.max_gap_s: {self.attitude.max_gap_s:g} s is under "
                f"{MIN_GAP_SAMPLES} sample periods at {rate_key} {rate_hz:g} "
                f"({shortest_s:g} s): a frame beside one lost sample would get no attitude"
                + (" (nor would any frame)" if self.attitude.max_gap_s < 1 / rate_hz else "")
            )
        # positions (PX4's targets are placed with them) are interpolated across twice it
        position_hz = self.autopilot.position_rate_hz
        if self.autopilot.flavour != "ardupilot" and 2 * self.attitude.max_gap_s < (
            MIN_GAP_SAMPLES / position_hz * (1 - 1e-9)
        ):
            raise ValueError(
                f"attitude.max_gap_s: twice its {self.attitude.max_gap_s:g} s, the gap allowed "
                f"between positions, is under {MIN_GAP_SAMPLES} periods at "
                f"autopilot.position_rate_hz {position_hz:g} ({MIN_GAP_SAMPLES / position_hz:g}"
                f" s): a PX4 target beside one lost position would not be sent (with ArduPilot, "
                f'which needs no position, set autopilot.flavour = "ardupilot")'
            )
        return self


def parse_override(text: str) -> tuple[str, Any]:
    """Splits `dotted.key=value`; the value is read as a TOML value, else kept as a string."""
    key, sep, raw = text.partition("=")
    key = key.strip()
    if not sep or not key or any(not part for part in key.split(".")):
        raise ConfigError(
            [ConfigProblem("--set", text, "expected dotted.key=value, e.g. pad.diameter_m=0.5")]
        )
    try:
        value = tomllib.loads(f"v = {raw.strip()}")["v"]
    except tomllib.TOMLDecodeError:
        value = raw.strip()
    return key, value


def _apply_override(data: dict[str, Any], key: str, value: Any) -> None:
    node = data
    parts = key.split(".")
    for i, part in enumerate(parts[:-1]):
        child = node.setdefault(part, {})
        if not isinstance(child, dict):
            where = ".".join(parts[: i + 1])
            raise ConfigError([ConfigProblem("--set", key, f"{where} is a value, not a table")])
        node = child
    node[parts[-1]] = value


def _dotted(loc: Iterable[int | str]) -> str:
    return ".".join(str(part) for part in loc)


def _is_setting(dotted: str) -> bool:
    """Whether `dotted` names a setting (a field of `Config` or of a section in it)."""
    model: Any = Config
    for part in dotted.split("."):
        fields = getattr(model, "model_fields", None)
        if not isinstance(fields, dict) or part not in fields:
            return False
        kinds = get_args(fields[part].annotation) or (fields[part].annotation,)
        model = next((k for k in kinds if isinstance(k, type) and issubclass(k, BaseModel)), None)
    return True


def load_config(path: Path | str | None = None, overrides: Sequence[str] = ()) -> Config:
    """Loads and validates the configuration.

    `path` is a TOML file (unset: the built-in defaults); `overrides` are `dotted.key=value`
    strings applied on top. A relative file path (`PATH_KEYS`) is read against the file's
    folder where the file sets it, against the working directory where an override does.
    Raises `ConfigError` naming the file or `--set`, the key and why.
    """
    source = str(path) if path is not None else "(defaults)"
    data: dict[str, Any] = {}
    base_dir: Path | None = None
    if path is not None:
        file = Path(path)
        try:
            raw = file.read_bytes()
            # a byte-order mark (Windows Notepad writes one), which tomllib refuses as "Invalid
            # statement (at line 1, column 1)", naming nothing
            data = tomllib.loads(raw.removeprefix(b"\xef\xbb\xbf").decode("utf-8"))
        except FileNotFoundError:
            raise ConfigError([ConfigProblem(source, "", "no such file")]) from None
        except OSError as exc:
            raise ConfigError([ConfigProblem(source, "", f"cannot read: {exc}")]) from exc
        except tomllib.TOMLDecodeError as exc:
            raise ConfigError([ConfigProblem(source, "", f"not valid TOML: {exc}")]) from exc
        except UnicodeDecodeError as exc:
            raise ConfigError([ConfigProblem(source, "", f"not UTF-8 text: {exc}")]) from exc
        base_dir = file.resolve().parent
    file_data = copy.deepcopy(data)
    override_keys: set[str] = set()
    for text in overrides:
        key, value = parse_override(text)
        _apply_override(data, key, _absolute_paths(key, value))
        override_keys.add(key)
    try:
        return Config.model_validate(data, context={"base_dir": base_dir})
    except ValidationError as exc:
        # a check across keys (cx against width) fails on a key no override named: the
        # override is to blame only where the file alone passes that key
        file_keys = _failing_keys(file_data, base_dir) if override_keys else set()
        problems = []
        for err in exc.errors():
            key = _error_key(err)
            reason = err["msg"]
            if err["type"] == "extra_forbidden":
                reason = "unknown setting"
            elif err["type"] == "value_error":
                # our validators' own words, without pydantic's "Value error, " before them;
                # a section's validator that names one of its keys first ("url: ...") is
                # reported against that key (it was "autopilot: Value error, url: ...")
                reason = reason.removeprefix("Value error, ")
                if key != _dotted(err["loc"]):
                    reason = reason.split(": ", 1)[1]
            from_override = any(
                key == k or key.startswith(k + ".") or k.startswith(key + ".")
                for k in override_keys
            ) or (bool(override_keys) and key not in file_keys)
            problems.append(ConfigProblem("--set" if from_override else source, key, reason))
        raise ConfigError(problems) from None


def _error_key(err: Any) -> str:
    """The dotted key a validation error is about (a section's validator that begins its
    words with "name: " names it)."""
    key = _dotted(err["loc"])
    if err["type"] == "value_error":
        # (dotted where the check is across sections: "attitude.max_gap_s: ...")
        named = re.match(r"([a-z_][a-z0-9_.]*): ", err["msg"].removeprefix("Value error, "))
        if named and _is_setting(f"{key}.{named[1]}" if key else named[1]):
            return f"{key}.{named[1]}" if key else named[1]
    return key


def _failing_keys(data: dict[str, Any], base_dir: Path | None) -> set[str]:
    """The keys that fail validation in `data` (the file without the overrides)."""
    try:
        Config.model_validate(data, context={"base_dir": base_dir})
    except ValidationError as exc:
        return {_error_key(err) for err in exc.errors()}
    return set()


def _absolute_paths(key: str, value: Any) -> Any:
    """An override's value with every file path in it (the key's own, or those of a table
    given inline: `camera={calibration_file="cal.yaml"}`) made absolute: typed on a command
    line, a relative path is relative to where it was typed, not to the file."""
    if key in PATH_KEYS:
        return (
            str(Path(value).expanduser().absolute()) if isinstance(value, str) and value else value
        )
    if isinstance(value, dict):
        return {k: _absolute_paths(f"{key}.{k}", v) for k, v in value.items()}
    return value


def _path_keys(model: type[BaseModel], prefix: str = "") -> frozenset[str]:
    keys: set[str] = set()
    for name, field in model.model_fields.items():
        kinds = get_args(field.annotation) or (field.annotation,)
        if Path in kinds:
            keys.add(prefix + name)
        for kind in kinds:
            if isinstance(kind, type) and issubclass(kind, BaseModel):
                keys |= _path_keys(kind, f"{prefix}{name}.")
    return frozenset(keys)


#: the dotted keys of the settings that name a file: relative, they are read against the
#: configuration file's folder (in a file) or the working directory (given with `--set`)
PATH_KEYS = _path_keys(Config)


def config_as_dict(config: Config) -> Mapping[str, Any]:
    """The effective configuration as plain JSON-ready data."""
    return config.model_dump(mode="json")
