"""ArduPilot and PX4 specifics: attitude and position in, LANDING_TARGET out, parameters.

`Autopilot` is the interface the service uses; `MavlinkAutopilot` implements it over
`MavlinkConnection` (`MavsdkAutopilot`, in `mavsdk_backend`, is the second implementation;
what the two share is `AutopilotBackend`). It:

- asks for the streams it needs with MAV_CMD_SET_MESSAGE_INTERVAL (ATTITUDE_QUATERNION, or
  ATTITUDE where that is refused, at `attitude_rate_hz`; LOCAL_POSITION_NED; DISTANCE_SENSOR
  where the vehicle has one), retrying and warning plainly when the autopilot refuses;
- puts each attitude and position sample into an `AttitudeBuffer` / `PositionBuffer` at the
  time the autopilot measured it, on the companion clock (its `time_boot_ms` mapped through
  TIMESYNC), never at its arrival time, and keeps the latest reading of a rangefinder that
  looks down as `range`, stamped at its `time_boot_ms` alike (ArduPilot's: when it is sent);
- encodes LANDING_TARGET the way each autopilot reads it (README, "ArduPilot" and "PX4"
  under "Autopilot link"):

  ArduPilot: `MAV_FRAME_BODY_FRD` (or `MAV_FRAME_LOCAL_FRD`), `position_valid=1`, x/y/z the
  pad in that frame at the frame's capture time, `distance` = |(x, y, z)|, and angle_x /
  angle_y in ArduPilot's own convention (it rebuilds the line of sight as
  normalise(-tan(angle_y), tan(angle_x), 1)), so angle_x = atan2(y, z) and
  angle_y = atan2(-x, z).

  PX4: `MAV_FRAME_LOCAL_NED`, `position_valid=1`, x/y/z the pad's absolute position in the
  EKF frame (the vehicle's LOCAL_POSITION_NED at capture time plus the relative vector),
  `time_usec` the capture time in microseconds on the companion clock. That is the clock
  the link answers PX4's TIMESYNC requests with, and PX4 (`Timesync::sync_stamp`) converts
  `time_usec` into its own time with the offset it measures from those answers, once
  converged (before, it stamps the arrival time). The recorded PX4 flight in
  ../shared/data/px4 did the same: its LANDING_TARGET time_usec follows the companion's
  TIMESYNC tc1, not PX4's boot time.

- reads and checks the precision-landing parameters (`check_precland_params`).

Exceptions::

    LinkError (companion.link.mavlink)
     └─ AutopilotError
         ├─ TargetNotSent      no attitude/position at the capture time, or the link is down
         └─ ParamError         a parameter could not be read or set (name, reason)
"""

from __future__ import annotations

import abc
import asyncio
import contextlib
import logging
import math
import struct
import time
from collections.abc import Awaitable, Callable, Coroutine, Iterable, Mapping, Sequence
from dataclasses import dataclass, field
from typing import Any, ClassVar, Literal, Protocol, TypeVar

import numpy as np
import numpy.typing as npt
from scipy.spatial.transform import Rotation

from companion.clock import TimeSyncUnavailable
from companion.config import AutopilotConfig
from companion.estimation.attitude import (
    AttitudeBuffer,
    OutOfOrderSample,
    PositionBuffer,
    SampleUnavailable,
)
from companion.estimation.frames import euler_zyx, ned_to_body_frd, ned_to_local_frd
from companion.link.mavlink import (
    CommandDenied,
    CommandFailed,
    Flavour,
    LinkClosed,
    LinkError,
    LinkNotReady,
    LinkState,
    MavlinkConnection,
    Message,
    RateLimitedLog,
    dialect,
    load_signing_key,
)
from companion.messages import AttitudeSample, PositionSample, RangeSample

log = logging.getLogger(__name__)

#: the `flavour` settings that name a firmware
_FORCED_FLAVOURS = {"ardupilot": Flavour.ARDUPILOT, "px4": Flavour.PX4}
_T = TypeVar("_T")

FloatArray = npt.NDArray[np.float64]


#: DISTANCE_SENSOR's rate asked for (where the vehicle has a rangefinder)
RANGE_RATE_HZ = 10.0
#: MAV_SENSOR_ROTATION_PITCH_270: the orientation of a rangefinder that looks down
RANGE_LOOKS_DOWN = int(dialect.MAV_SENSOR_ROTATION_PITCH_270)


def range_sample(t_s: float, fields: Mapping[str, Any]) -> RangeSample | None:
    """One DISTANCE_SENSOR reading (its fields by their MAVLink names: distances in cm, the
    covariance in cm^2) measured at `t_s`; None where it is no measurement: outside the
    sensor's own min..max (how rangefinders report "nothing in range"), or its
    `signal_quality` 1 (invalid). A covariance of 0 or 255 is unknown (the message's two
    conventions over the years)."""
    lo, hi = float(fields["min_distance"]) / 100.0, float(fields["max_distance"]) / 100.0
    distance = float(fields["current_distance"]) / 100.0
    if not lo <= distance <= hi or int(fields.get("signal_quality", 0)) == 1:
        return None
    cov = int(fields.get("covariance", 0))
    return RangeSample(
        t_s,
        distance,
        lo,
        hi,
        int(fields["orientation"]),
        int(fields.get("id", 0)),
        None if cov in (0, 255) else cov * 1e-4,
    )


class AutopilotError(LinkError):
    """Base of the autopilot layer's own errors."""


class TargetNotSent(AutopilotError):
    """A landing target could not be sent; `reason` says why."""

    def __init__(self, t_capture_s: float, reason: str) -> None:
        self.t_capture_s = t_capture_s
        self.reason = reason
        super().__init__(f"landing target at t={t_capture_s:.6f} s not sent: {reason}")


class ParamError(AutopilotError):
    """A parameter could not be read or set."""

    def __init__(self, name: str, reason: str) -> None:
        self.name = name
        self.reason = reason
        super().__init__(f"parameter {name}: {reason}")


# ---------------------------------------------------------------------- encoding (pure)


@dataclass(frozen=True, slots=True)
class LandingTargetFields:
    """The LANDING_TARGET fields, before framing."""

    time_usec: int
    target_num: int
    frame: int
    angle_x: float
    angle_y: float
    distance: float
    x: float
    y: float
    z: float
    position_valid: int = 1
    type: int = dialect.LANDING_TARGET_TYPE_VISION_OTHER

    def message(self) -> Message:
        return dialect.MAVLink_landing_target_message(
            self.time_usec,
            self.target_num,
            self.frame,
            self.angle_x,
            self.angle_y,
            self.distance,
            0.0,
            0.0,
            self.x,
            self.y,
            self.z,
            [1.0, 0.0, 0.0, 0.0],
            self.type,
            self.position_valid,
        )


def ardupilot_angles(p_frd_m: npt.ArrayLike) -> tuple[float, float]:
    """(angle_x, angle_y) in ArduPilot's convention for a target at `p_frd_m` (x forward,
    y right, z down): its line of sight normalise(-tan(angle_y), tan(angle_x), 1) points at
    the target. Needs z > 0 (the target below the vehicle)."""
    x, y, z = (float(v) for v in np.asarray(p_frd_m, dtype=np.float64))
    return math.atan2(y, z), math.atan2(-x, z)


def encode_ardupilot(
    p_frame_m: npt.ArrayLike,
    *,
    frame: int = dialect.MAV_FRAME_BODY_FRD,
    time_usec: int = 0,
    target_num: int = 0,
) -> LandingTargetFields:
    """LANDING_TARGET for ArduPilot: the pad at `p_frame_m` in body FRD (or local FRD)."""
    if frame not in (dialect.MAV_FRAME_BODY_FRD, dialect.MAV_FRAME_LOCAL_FRD):
        raise ValueError(f"ArduPilot accepts only BODY_FRD or LOCAL_FRD, not frame {frame}")
    p = np.asarray(p_frame_m, dtype=np.float64)
    if p.shape != (3,) or not np.all(np.isfinite(p)):
        raise ValueError(f"target must be 3 finite numbers, got {p_frame_m!r}")
    distance = float(np.linalg.norm(p))
    angle_x, angle_y = ardupilot_angles(p)
    return LandingTargetFields(
        time_usec=max(0, int(time_usec)),
        target_num=target_num,
        frame=frame,
        angle_x=angle_x,
        angle_y=angle_y,
        distance=distance,
        x=float(p[0]),
        y=float(p[1]),
        z=float(p[2]),
    )


def encode_px4(
    p_target_ned_m: npt.ArrayLike,
    p_rel_ned_m: npt.ArrayLike,
    *,
    time_usec: int,
    target_num: int = 0,
) -> LandingTargetFields:
    """LANDING_TARGET for PX4: the pad's absolute EKF-frame position `p_target_ned_m`
    (`p_rel_ned_m`, vehicle to pad, fills `distance` for logs; the angles are left 0: PX4
    reads only x, y and z)."""
    p = np.asarray(p_target_ned_m, dtype=np.float64)
    rel = np.asarray(p_rel_ned_m, dtype=np.float64)
    if p.shape != (3,) or not np.all(np.isfinite(p)) or not np.all(np.isfinite(rel)):
        raise ValueError("target must be finite 3-vectors")
    return LandingTargetFields(
        time_usec=max(0, int(time_usec)),
        target_num=target_num,
        frame=dialect.MAV_FRAME_LOCAL_NED,
        angle_x=0.0,
        angle_y=0.0,
        distance=float(np.linalg.norm(rel)),
        x=float(p[0]),
        y=float(p[1]),
        z=float(p[2]),
    )


# ---------------------------------------------------------------------- parameters (pure)

_INT_PARAM_TYPES = frozenset(
    {
        dialect.MAV_PARAM_TYPE_INT8,
        dialect.MAV_PARAM_TYPE_UINT8,
        dialect.MAV_PARAM_TYPE_INT16,
        dialect.MAV_PARAM_TYPE_UINT16,
        dialect.MAV_PARAM_TYPE_INT32,
        dialect.MAV_PARAM_TYPE_UINT32,
    }
)

STREAM_STALL_S = 1.0
"""Attitude silent this long (or five of its intervals, where longer) with the link up means
the autopilot has stopped the stream: it is asked for again, then after twice as long, up to
eight times as long, until samples come (a request lost on a lossy link, a reboot too short
to lose the link, another component turning the stream off)."""

MAX_TARGET_AGE_S = 0.5
"""The oldest fix sent, behind the newest attitude sample (ArduPilot's PLND_LAG tops at
0.25 s; its estimator drops a target after about a second)."""

REJECTED_LOG_INTERVAL_S = 5.0
"""Samples that cannot be used are logged at most this often per kind (and all counted)."""

ARDUPILOT_PRECLAND_PARAMS = (
    "PLND_ENABLED",
    "PLND_TYPE",
    "PLND_LAG",
    "PLND_EST_TYPE",
    "PLND_ORIENT",
    "PLND_YAW_ALIGN",
    "PLND_CAM_POS_X",
    "PLND_CAM_POS_Y",
    "PLND_CAM_POS_Z",
)
#: ArduPilot's PLND_ORIENT for a camera looking down (ROTATION_PITCH_270, its default).
ORIENT_DOWN = 25
PX4_PRECLAND_PARAMS = (
    "PLD_BTOUT",
    "PLD_HACC_RAD",
    "PLD_FAPPR_ALT",
    "PLD_SRCH_ALT",
    "PLD_SRCH_TOUT",
    "PLD_MAX_SRCH",
)
#: ArduPilot reads these at boot only (the backend, the lag's history buffer, the sensor's
#: orientation): changing them needs a reboot.
REBOOT_PARAMS = frozenset({"PLND_ENABLED", "PLND_TYPE", "PLND_LAG", "PLND_ORIENT"})


@dataclass(frozen=True, slots=True)
class ParamFinding:
    """One checked parameter: its value, what we want, and what is wrong (if anything)."""

    name: str
    value: float | None
    ok: bool
    message: str
    wanted: float | None = None
    needs_reboot: bool = False


def _vector_turners(params: dict[str, float | None]) -> list[ParamFinding]:
    """ArduPilot turns and shifts every target by PLND_ORIENT, PLND_YAW_ALIGN and
    PLND_CAM_POS_*, whatever the backend; ours are already the pad from the vehicle's
    reference point in body FRD, so they must be a downward camera, 0 and 0 (a value left
    from an IR-LOCK or forward-camera setup sends the vehicle away from the pad). A firmware
    without one of them does not apply it."""
    out: list[ParamFinding] = []
    for name, want, what in (
        ("PLND_ORIENT", float(ORIENT_DOWN), "the sensor looking down"),
        ("PLND_YAW_ALIGN", 0.0, "no yaw between the sensor and the body"),
        ("PLND_CAM_POS_X", 0.0, "no camera offset (the companion applies it)"),
        ("PLND_CAM_POS_Y", 0.0, "no camera offset (the companion applies it)"),
        ("PLND_CAM_POS_Z", 0.0, "no camera offset (the companion applies it)"),
    ):
        v = params.get(name)
        if v is None:
            out.append(ParamFinding(name, None, True, "absent in this firmware: not applied"))
        elif abs(v - want) > 1e-6:
            reboot = name in REBOOT_PARAMS
            out.append(
                ParamFinding(
                    name,
                    v,
                    False,
                    f"{v:g} turns or shifts every target, which is already the pad from the "
                    f"vehicle in body FRD: set {want:g} ({what})"
                    + (", then reboot" if reboot else ""),
                    want,
                    reboot,
                )
            )
        else:
            out.append(ParamFinding(name, v, True, what))
    return out


def check_precland_params(
    flavour: Flavour,
    params: dict[str, float | None],
    *,
    measured_latency_s: float | None = None,
    target_rate_hz: float = 20.0,
) -> list[ParamFinding]:
    """What is right and wrong with the precision-landing parameters, in plain words.
    `params` maps each name to its value (None: the autopilot did not answer)."""
    out: list[ParamFinding] = []

    def missing(name: str) -> ParamFinding:
        return ParamFinding(name, None, False, "not answered: this firmware may lack it")

    def boot_switch(name: str, wrong: str, right: str) -> ParamFinding:
        # A setting ArduPilot reads at boot only, which must be 1; `wrong` may name {v}.
        v = params.get(name)
        if v is None:
            return missing(name)
        if int(v) != 1:
            return ParamFinding(name, v, False, wrong.format(v=int(v)), 1.0, True)
        return ParamFinding(name, v, True, right)

    if flavour is Flavour.ARDUPILOT:
        out.append(
            boot_switch(
                "PLND_ENABLED",
                "precision landing is off: set 1, then reboot (the backend is made at boot)",
                "precision landing on",
            )
        )
        out.append(
            boot_switch(
                "PLND_TYPE",
                "type {v} does not read LANDING_TARGET from a companion: set 1 (MAVLink), "
                "then reboot",
                "MAVLink (companion) targets",
            )
        )
        v = params.get("PLND_LAG")
        if v is None:
            out.append(missing("PLND_LAG"))
        elif measured_latency_s is not None:
            want = round(min(0.25, max(0.02, measured_latency_s)), 3)
            if abs(v - want) > 0.01:
                out.append(
                    ParamFinding(
                        "PLND_LAG",
                        v,
                        False,
                        f"{v:.3f} s, but the measured capture-to-send latency is "
                        f"{measured_latency_s:.3f} s: set {want:.3f}, then reboot (ArduPilot "
                        "ignores time_usec and uses this fixed lag, sized at boot)",
                        want,
                        True,
                    )
                )
            else:
                out.append(ParamFinding("PLND_LAG", v, True, "matches the measured latency"))
        else:
            out.append(
                ParamFinding("PLND_LAG", v, True, f"{v:.3f} s (no latency measured yet to compare)")
            )
        out.extend(_vector_turners(params))
        v = params.get("PLND_EST_TYPE")
        if v is None:
            out.append(missing("PLND_EST_TYPE"))
        elif int(v) == 1:
            out.append(ParamFinding("PLND_EST_TYPE", v, True, "Kalman filter"))
        else:
            out.append(
                ParamFinding(
                    "PLND_EST_TYPE",
                    v,
                    False,
                    "raw sensor: every noisy fix moves the target; 1 (Kalman filter) is "
                    "recommended",
                    1.0,
                )
            )
        return out
    if flavour is Flavour.PX4:
        interval_s = 1.0 / target_rate_hz
        # PX4 stamps a target with its time_usec (Timesync::sync_stamp, once converged) and
        # drops it PLD_BTOUT after that stamp (precland.cpp), so a target is already the
        # pipeline's latency old when it arrives: the timeout must cover that (or, unmeasured,
        # the oldest fix sent) and then a few target intervals.
        age_s = MAX_TARGET_AGE_S if measured_latency_s is None else measured_latency_s
        need_s = age_s + 5 * interval_s
        v = params.get("PLD_BTOUT")
        if v is None:
            out.append(missing("PLD_BTOUT"))
        elif v < need_s:
            how_old = (
                f"the oldest fix the service sends ({age_s:.2f} s)"
                if measured_latency_s is None
                else f"the measured capture-to-send latency ({age_s:.3f} s)"
            )
            out.append(
                ParamFinding(
                    "PLD_BTOUT",
                    v,
                    False,
                    f"target timeout {v:.2f} s is under {how_old} plus five target "
                    f"intervals at {target_rate_hz:.0f} Hz ({need_s:.2f} s): PX4 counts it "
                    "from the capture time (time_usec), so targets would be lost on arrival "
                    "or after one dropped frame",
                    max(1.0, math.ceil(need_s * 10 - 1e-9) / 10),
                )
            )
        else:
            out.append(ParamFinding("PLD_BTOUT", v, True, f"target lost after {v:.1f} s"))
        v = params.get("PLD_HACC_RAD")
        if v is None:
            out.append(missing("PLD_HACC_RAD"))
        elif v <= 0:
            out.append(
                ParamFinding("PLD_HACC_RAD", v, False, "0: it would never start descending", 0.2)
            )
        else:
            out.append(ParamFinding("PLD_HACC_RAD", v, True, f"descends within {v:.2f} m"))
        for name, what in (
            ("PLD_FAPPR_ALT", "final approach below {v:.2f} m"),
            ("PLD_SRCH_ALT", "searches at {v:.1f} m"),
            ("PLD_SRCH_TOUT", "searches for {v:.1f} s"),
            ("PLD_MAX_SRCH", "{v:.0f} search attempts"),
        ):
            v = params.get(name)
            out.append(
                missing(name) if v is None else ParamFinding(name, v, True, what.format(v=v))
            )
        return out
    return [ParamFinding("(autopilot)", None, False, "neither ArduPilot nor PX4: nothing checked")]


def _is_signalling_nan_bits(bits: int) -> bool:
    # exponent all ones, quiet bit clear, mantissa not zero: the hardware sets the quiet bit
    # when such a float32 becomes a Python float, so these integers cannot be carried.
    return (bits & 0x7F800000) == 0x7F800000 and not bits & 0x00400000 and bool(bits & 0x3FFFFF)


def decode_param_value(flavour: Flavour, value: float, param_type: int) -> float:
    """A PARAM_VALUE's number: PX4 sends integers bytewise in the float field (its
    mavlink_parameters.cpp memcpy's an INT32's, or a bool's, bytes into it). An integer whose
    bytes are a signalling NaN reaches us already changed by pymavlink's float decoding."""
    if flavour is Flavour.PX4 and param_type in _INT_PARAM_TYPES:
        return float(struct.unpack("<i", struct.pack("<f", value))[0])
    return float(value)


def encode_param_value(flavour: Flavour, value: float, param_type: int) -> float:
    """The float to put in PARAM_SET (the inverse of `decode_param_value`). `ValueError` for
    a PX4 integer a float cannot carry: outside int32, or with a signalling NaN's bytes
    (2139095041..2143289343, -8388607..-4194305), which would arrive changed."""
    if flavour is Flavour.PX4 and param_type in _INT_PARAM_TYPES:
        n = round(value)
        if not -(2**31) <= n < 2**31:
            raise ValueError(f"{n} is not an int32")
        if _is_signalling_nan_bits(n & 0xFFFFFFFF):
            raise ValueError(f"{n}: its bytes are a signalling NaN, which a float cannot carry")
        return float(struct.unpack("<f", struct.pack("<i", n))[0])
    return float(value)


# ---------------------------------------------------------------------- interface


@dataclass(frozen=True, slots=True)
class TargetObservation:
    """Where the pad was at a frame's capture time, seen from the vehicle.

    `p_rel_ned_m`: vehicle reference point to pad centre, NED axes, metres. `p_rel_frd_m`:
    the same in body FRD axes, if the caller has it (else it is rotated here with the
    attitude at `t_capture_s`)."""

    t_capture_s: float
    p_rel_ned_m: FloatArray
    p_rel_frd_m: FloatArray | None = None


def encode_observation(
    obs: TargetObservation,
    *,
    flavour: Flavour | None,
    frame: int,
    target_num: int,
    attitude: AttitudeBuffer,
    position: PositionBuffer,
    time_usec: int,
) -> LandingTargetFields:
    """The LANDING_TARGET for `obs` in `flavour`'s convention, using the attitude (ArduPilot)
    or the EKF position (PX4) at the capture time. Raises `SampleUnavailable` when the
    buffers have nothing at that time, `ValueError` for an unknown flavour, bad numbers or a
    pad not below the vehicle."""
    rel_ned = np.asarray(obs.p_rel_ned_m, dtype=np.float64)
    t = obs.t_capture_s
    if rel_ned.shape != (3,) or not np.all(np.isfinite(rel_ned)):
        # before the buffers are read: a fix that is no number was counted as "no position"
        # where the capture time was past the newest position sample
        raise ValueError(f"target must be 3 finite numbers, got {obs.p_rel_ned_m!r}")
    if rel_ned[2] <= 0:
        # a pad level with the vehicle or above it is no landing target: ArduPilot drops
        # it without a word (AC_PrecLand takes a line of sight only with a down component)
        raise ValueError(f"the pad is not below the vehicle ({rel_ned[2]:.3g} m down)")
    if flavour is Flavour.PX4:
        return encode_px4(
            position.at(t) + rel_ned, rel_ned, time_usec=time_usec, target_num=target_num
        )
    if flavour is Flavour.ARDUPILOT:
        if frame == dialect.MAV_FRAME_BODY_FRD:
            p = (
                np.asarray(obs.p_rel_frd_m, dtype=np.float64)
                if obs.p_rel_frd_m is not None
                else ned_to_body_frd(rel_ned, attitude.at(t))
            )
        else:
            yaw, _, _ = euler_zyx(attitude.at(t))
            p = ned_to_local_frd(rel_ned, yaw)
        return encode_ardupilot(p, frame=frame, time_usec=time_usec, target_num=target_num)
    raise ValueError(f"no LANDING_TARGET convention for {flavour}")


@dataclass(slots=True)
class AutopilotHealth:
    """What the autopilot layer has done: counters and the streams it got."""

    targets_sent: int = 0
    targets_not_sent: dict[str, int] = field(default_factory=dict)
    attitude_samples: int = 0
    position_samples: int = 0
    range_samples: int = 0
    """DISTANCE_SENSOR readings of the rangefinder that looks down, kept as `range`."""
    ranges_out_of_range: int = 0
    """DISTANCE_SENSOR messages of it that held no measurement (`range_sample`)."""
    ranges_out_of_order: int = 0
    """Readings of it older than the one kept (not kept)."""
    ranges_other_sensors: int = 0
    """Readings of other rangefinders that look down (only the first sensor id heard is kept)."""
    samples_out_of_order: int = 0
    samples_rejected: dict[str, int] = field(default_factory=dict)
    """Samples that could not be used: `attitude` and `position` ones the buffers refused
    (not finite; a quaternion that is not unit, as an estimator not yet initialised sends),
    and by message type those whose fields could not be read or that came before the
    autopilot's time could be mapped to ours."""
    stream_requests: dict[str, str] = field(default_factory=dict)
    streams_asked_again: int = 0
    """Times the streams were asked for again because attitude stopped with the link up
    (`STREAM_STALL_S`); not counting the requests after a loss or a reboot seen."""
    statustexts: list[str] = field(default_factory=list)


class Autopilot(Protocol):
    """The autopilot as the service sees it (pymavlink and MAVSDK backends)."""

    attitude: AttitudeBuffer
    position: PositionBuffer
    range: RangeSample | None
    health: AutopilotHealth

    @property
    def flavour(self) -> Flavour | None: ...

    @property
    def link_state(self) -> LinkState: ...

    async def __aenter__(self) -> Autopilot: ...

    async def __aexit__(self, *exc_info: object) -> None: ...

    async def wait_ready(self, timeout_s: float | None = None) -> Flavour: ...

    def send_landing_target(self, obs: TargetObservation) -> LandingTargetFields: ...

    async def read_params(
        self, names: Sequence[str], timeout_s: float = 1.0
    ) -> dict[str, float | None]: ...

    async def set_param(self, name: str, value: float, timeout_s: float = 1.0) -> float: ...

    async def reboot(self) -> None: ...


class AutopilotBackend(abc.ABC):
    """What the pymavlink and MAVSDK backends share: the settings, the sample buffers and
    health, the task group, sample bookkeeping and LANDING_TARGET encoding and sending.

    A backend says which flavour it detected (`_detected_flavour`), its link state
    (`link_state`), the clock LANDING_TARGET's `time_usec` goes out in
    (`_target_time_usec`) and how a target goes out (`_send_target`)."""

    #: where "autopilot says" lines go (each backend logs under its own module)
    _log: ClassVar[logging.Logger] = log

    def __init__(
        self,
        *,
        flavour: Literal["auto", "ardupilot", "px4"],
        attitude_rate_hz: float,
        position_rate_hz: float,
        landing_target_frame: Literal["body_frd", "local_frd"],
        target_num: int,
        buffer_capacity: int,
        max_gap_s: float,
    ) -> None:
        self._flavour_setting = flavour
        self._contradicted: Flavour | None = None  # the announced flavour warned of
        self.attitude_rate_hz = attitude_rate_hz
        self.position_rate_hz = position_rate_hz
        self.frame = (
            dialect.MAV_FRAME_BODY_FRD
            if landing_target_frame == "body_frd"
            else dialect.MAV_FRAME_LOCAL_FRD
        )
        self.target_num = target_num
        self.attitude = AttitudeBuffer(buffer_capacity, max_gap_s)
        self.position = PositionBuffer(buffer_capacity, max_gap_s * 2)
        self.range: RangeSample | None = None
        """The latest reading of the rangefinder that looks down (DISTANCE_SENSOR, orientation
        `RANGE_LOOKS_DOWN`; the first sensor id heard), where the vehicle has one; None
        before. Stamped at its `time_boot_ms` on our clock: PX4 sets that to the measurement's
        time, ArduPilot to the time it sends the message (up to a sensor and a stream period
        later)."""
        self._range_sensor: int | None = None
        self.health = AutopilotHealth()
        self._rejected_log = RateLimitedLog(self._log, REJECTED_LOG_INTERVAL_S)
        self.max_target_age_s = MAX_TARGET_AGE_S
        """A fix captured longer than this before the newest attitude sample is not sent."""
        self._last_target_capture_s: float | None = None
        self._tasks: list[asyncio.Task[None]] = []
        self._tg: asyncio.TaskGroup | None = None

    @property
    def flavour(self) -> Flavour | None:
        """The firmware whose conventions the targets follow: the setting's where it names
        one (with a warning, once, where the autopilot announces the other), else the one
        the autopilot announced."""
        forced = _FORCED_FLAVOURS.get(self._flavour_setting)
        detected = self._detected_flavour()
        if forced is None:
            return detected
        if (
            detected is not None
            and detected in _FORCED_FLAVOURS.values()
            and detected not in (forced, self._contradicted)
        ):
            self._contradicted = detected
            log.warning(
                'autopilot.flavour is "%s" but the autopilot announces %s in its HEARTBEAT: '
                "targets go out in %s's convention, which %s does not read as meant "
                '(set autopilot.flavour = "auto")',
                forced.value,
                detected.value,
                forced.value,
                detected.value,
            )
        return forced

    @abc.abstractmethod
    def _detected_flavour(self) -> Flavour | None:
        """The flavour the autopilot announced (None before it was heard)."""

    @property
    @abc.abstractmethod
    def link_state(self) -> LinkState: ...

    # ---- streams

    @abc.abstractmethod
    async def _request_streams(self) -> None:
        """Asks the autopilot for the attitude and position streams (and records the answers
        in `health.stream_requests`)."""

    async def _watching_streams(self, wait: Callable[[], Awaitable[_T]]) -> _T:
        """`await wait()` (the link lost, a reboot seen), meanwhile asking for the streams
        again while attitude has stopped with the link up (`STREAM_STALL_S`)."""
        stall_s = max(STREAM_STALL_S, 5.0 / self.attitude_rate_hz)
        seen, misses = self.health.attitude_samples, 0
        while True:
            with contextlib.suppress(TimeoutError):
                async with asyncio.timeout(stall_s * 2 ** min(misses, 3)):
                    return await wait()
            if self.health.attitude_samples != seen or self.link_state is not LinkState.CONNECTED:
                misses = 0
            else:
                misses += 1
                self.health.streams_asked_again += 1
                (self._log.warning if misses == 1 else self._log.info)(
                    "no attitude for %.1f s with the link up: asking for the streams again",
                    stall_s * 2 ** min(misses - 1, 3),
                )
                await self._request_streams()
            seen = self.health.attitude_samples

    # ---- tasks

    async def _open_tasks(self) -> None:
        self._tg = asyncio.TaskGroup()
        await self._tg.__aenter__()

    def _start_task(self, coro: Coroutine[Any, Any, None], name: str) -> None:
        assert self._tg is not None
        self._tasks.append(self._tg.create_task(coro, name=name))

    async def _close_tasks(self) -> None:
        if self._tg is not None:
            for task in self._tasks:
                task.cancel()
            await self._tg.__aexit__(None, None, None)
            self._tg = None

    # ---- samples

    def _reject(self, kind: str, reason: object, *, expected: bool = False) -> None:
        """Counts a sample that could not be used, and says why (a warning, or where it is
        `expected` in the link's first moments a note; each kind at most every
        `REJECTED_LOG_INTERVAL_S`)."""
        self.health.samples_rejected[kind] = self.health.samples_rejected.get(kind, 0) + 1
        say = self._rejected_log.info if expected else self._rejected_log.warning
        # keyed by level too: an expected note must not hold back a warning of the same kind
        say(f"{kind}:{expected}", time.monotonic(), "%s sample not used: %s", kind, reason)

    def _push(self, buffer: AttitudeBuffer | PositionBuffer, sample: Any, kind: str) -> bool:
        """Whether `sample` was buffered (not: out of order, or refused by the buffer as not
        finite or not unit; each counted)."""
        try:
            buffer.push(sample)
        except OutOfOrderSample:
            last = buffer.last_s
            if last is not None and sample.t_s < last - 1.0:
                buffer.clear()  # the autopilot rebooted: its old samples mean nothing now
                buffer.push(sample)
            else:
                self.health.samples_out_of_order += 1
                return False
        except ValueError as exc:
            self._reject(kind, exc)
            return False
        return True

    def _add_attitude(self, sample: AttitudeSample) -> None:
        """Buffers and counts one attitude sample (not buffered where refused or out of
        order, counted as such)."""
        if self._push(self.attitude, sample, "attitude"):
            self.health.attitude_samples += 1

    def _add_position(self, sample: PositionSample) -> None:
        """Buffers and counts one position sample (as `_add_attitude`)."""
        if self._push(self.position, sample, "position"):
            self.health.position_samples += 1

    def _add_range(self, t_s: float, fields: Mapping[str, Any]) -> None:
        """Keeps one DISTANCE_SENSOR reading as `range` where it is of the rangefinder that
        looks down (the first such sensor id heard) and holds a measurement no older than
        the one kept; counts it either way."""
        if int(fields["orientation"]) != RANGE_LOOKS_DOWN:
            return  # an obstacle sensor looking forward or up is not the height
        sensor = int(fields.get("id", 0))
        if self._range_sensor is None:
            self._range_sensor = sensor
        elif sensor != self._range_sensor:
            self.health.ranges_other_sensors += 1
            return
        sample = range_sample(t_s, fields)
        if sample is None:
            self.health.ranges_out_of_range += 1
        elif self.range is not None and sample.t_s < self.range.t_s:
            # (a reboot cannot do this: the clock mapping starts again from our time)
            self.health.ranges_out_of_order += 1
        else:
            self.range = sample
            self.health.range_samples += 1

    def _add_statustext(self, text: str) -> None:
        self.health.statustexts.append(text)
        del self.health.statustexts[:-50]
        self._log.info("autopilot says: %s", text)

    # ---- landing targets

    def _not_sent(self, obs: TargetObservation, key: str, reason: str) -> TargetNotSent:
        self.health.targets_not_sent[key] = self.health.targets_not_sent.get(key, 0) + 1
        return TargetNotSent(obs.t_capture_s, reason)

    @abc.abstractmethod
    def _target_time_usec(self, obs: TargetObservation) -> int:
        """LANDING_TARGET's `time_usec` for `obs`: its capture time in the clock the
        autopilot reads it in; raises `TargetNotSent` where the autopilot reads it and
        there is no such time yet."""

    @abc.abstractmethod
    def _send_target(self, obs: TargetObservation, fields: LandingTargetFields) -> None:
        """Sends (or queues) one encoded LANDING_TARGET; raises `TargetNotSent`."""

    def encode_landing_target(self, obs: TargetObservation) -> LandingTargetFields:
        """The LANDING_TARGET for this observation in the connected autopilot's convention."""
        time_usec = self._target_time_usec(obs)
        try:
            return encode_observation(
                obs,
                flavour=self.flavour,
                frame=self.frame,
                target_num=self.target_num,
                attitude=self.attitude,
                position=self.position,
                time_usec=time_usec,
            )
        except SampleUnavailable as exc:
            raise self._not_sent(obs, type(exc).__name__, str(exc)) from exc
        except ValueError as exc:
            raise self._not_sent(obs, "encoding", str(exc)) from exc

    def send_landing_target(self, obs: TargetObservation) -> LandingTargetFields:
        """Encodes and sends one LANDING_TARGET; raises `TargetNotSent` (link down, no
        attitude or position at the capture time, a fix older than `max_target_age_s` behind
        the newest attitude sample (`stale`), or one captured no later than the last sent
        (`out_of_order`): ArduPilot ignores `time_usec` and takes every target as captured
        PLND_LAG ago, so an old fix would be read, with today's heading, as a new one)."""
        state = self.link_state
        if state is not LinkState.CONNECTED:
            raise self._not_sent(obs, "link", f"link {state.value}")
        newest = self.attitude.last_s
        if newest is not None and newest - obs.t_capture_s > self.max_target_age_s:
            age_s = newest - obs.t_capture_s
            raise self._not_sent(
                obs, "stale", f"captured {age_s:.3f} s before the newest attitude sample"
            )
        last = self._last_target_capture_s
        if last is not None and obs.t_capture_s <= last:
            raise self._not_sent(
                obs, "out_of_order", f"captured at {obs.t_capture_s:.6f} s, not after {last:.6f}"
            )
        fields = self.encode_landing_target(obs)
        self._send_target(obs, fields)
        self._last_target_capture_s = obs.t_capture_s
        self.health.targets_sent += 1
        return fields


# ---------------------------------------------------------------------- pymavlink backend


class MavlinkAutopilot(AutopilotBackend):
    """`Autopilot` over `MavlinkConnection`. An async context manager owning its tasks."""

    def __init__(
        self,
        connection: MavlinkConnection,
        *,
        flavour: Literal["auto", "ardupilot", "px4"] = "auto",
        attitude_rate_hz: float = 50.0,
        position_rate_hz: float = 30.0,
        landing_target_frame: Literal["body_frd", "local_frd"] = "body_frd",
        target_num: int = 0,
        buffer_capacity: int = 2048,
        max_gap_s: float = 0.1,
        request_retries: int = 3,
        request_timeout_s: float = 0.5,
        ask_streams: bool = True,
    ) -> None:
        """`ask_streams=False`: the streams are never asked for (nor watched): for a replayed
        log, which cannot answer (every request would be reported refused, with advice to
        change the autopilot's stream rates)."""
        super().__init__(
            flavour=flavour,
            attitude_rate_hz=attitude_rate_hz,
            position_rate_hz=position_rate_hz,
            landing_target_frame=landing_target_frame,
            target_num=target_num,
            buffer_capacity=buffer_capacity,
            max_gap_s=max_gap_s,
        )
        self.link = connection
        self.request_retries = request_retries
        self.request_timeout_s = request_timeout_s
        self.ask_streams = ask_streams
        self._have_quaternion = False
        self._streams_requested = asyncio.Event()
        self._param_types: dict[str, int] = {}

    @classmethod
    def from_config(
        cls, config: AutopilotConfig, *, buffer_capacity: int = 2048, max_gap_s: float = 0.1
    ) -> MavlinkAutopilot:
        """An autopilot for the `[autopilot]` settings (not yet entered)."""
        key = load_signing_key(config.signing_key_file) if config.signing_key_file else None
        conn = MavlinkConnection(
            config.url,
            baud=config.baud,
            system_id=config.system_id,
            component_id=config.component_id,
            target_system=config.target_system,
            heartbeat_timeout_s=config.heartbeat_timeout_s,
            signing_key=key,
        )
        return cls(
            conn,
            flavour=config.flavour,
            attitude_rate_hz=config.attitude_rate_hz,
            position_rate_hz=config.position_rate_hz,
            landing_target_frame=config.landing_target_frame,
            target_num=config.target_num,
            buffer_capacity=buffer_capacity,
            max_gap_s=max_gap_s,
        )

    # ---- lifecycle

    async def __aenter__(self) -> MavlinkAutopilot:
        await self.link.__aenter__()
        try:
            self._samples = self.link.subscribe(
                [
                    "ATTITUDE",
                    "ATTITUDE_QUATERNION",
                    "LOCAL_POSITION_NED",
                    "DISTANCE_SENSOR",
                    "STATUSTEXT",
                ],
                maxsize=1024,
            )
            await self._open_tasks()
            self._start_task(self._consume(), name="autopilot-samples")
            if self.ask_streams:
                self._start_task(self._streams(), name="autopilot-streams")
            else:
                self._streams_requested.set()
        except BaseException:
            await self.link.__aexit__(None, None, None)
            raise
        return self

    async def __aexit__(self, *exc_info: object) -> None:
        try:
            await self._close_tasks()
        finally:
            # wakes wait_ready(), to a link closed before it runs: it raises LinkClosed
            self._streams_requested.set()
            await self.link.__aexit__(None, None, None)

    def _detected_flavour(self) -> Flavour | None:
        return self.link.vehicle.flavour if self.link.vehicle is not None else None

    @property
    def link_state(self) -> LinkState:
        return self.link.state

    async def wait_ready(self, timeout_s: float | None = None) -> Flavour:
        """Waits for the autopilot and for the stream requests to have been answered
        (`LinkClosed` if the link is not open, or closes meanwhile)."""
        async with asyncio.timeout(timeout_s):
            await self.link.wait_connected()
            await self._streams_requested.wait()
        if self.link.state is LinkState.CLOSED:
            raise LinkClosed("connection is closed")
        flavour = self.flavour
        assert flavour is not None
        return flavour

    # ---- streams

    async def _streams(self) -> None:
        while True:
            await self.link.wait_connected()
            # Ask again after every reconnect (a rebooted autopilot forgets the intervals),
            # a loss while asking included: so listen before asking (the requests take
            # seconds where the autopilot does not answer).
            # A reboot shorter than the heartbeat timeout loses no heartbeat: it is seen in
            # the autopilot's time going back (its TIMESYNC answers go on when it streams
            # nothing), and it asks again the same way.
            lost = asyncio.Event()

            def on_change(state: LinkState, lost: asyncio.Event = lost) -> None:
                if state is not LinkState.CONNECTED:
                    lost.set()

            self.link.on_state_change(on_change)
            self.link.on_reboot(lost.set)
            try:
                self._streams_requested.clear()
                await self._request_streams()
                self._streams_requested.set()
                await self._watching_streams(lost.wait)
            finally:
                self.link.remove_state_listener(on_change)
                self.link.remove_reboot_listener(lost.set)

    async def _set_interval(self, msg_id: int, rate_hz: float) -> bool:
        name = dialect.mavlink_map[msg_id].msgname if msg_id in dialect.mavlink_map else msg_id
        try:
            await self.link.command_long(
                dialect.MAV_CMD_SET_MESSAGE_INTERVAL,
                (float(msg_id), 1e6 / rate_hz),
                tries=self.request_retries,
                timeout_s=self.request_timeout_s,
            )
        except CommandDenied as exc:
            self.health.stream_requests[str(name)] = f"refused ({exc.result})"
            return False
        except CommandFailed as exc:
            self.health.stream_requests[str(name)] = "no answer"
            log.warning("%s: %s", name, exc)
            return False
        except LinkNotReady:
            return False
        self.health.stream_requests[str(name)] = f"{rate_hz:g} Hz"
        return True

    async def _request_streams(self) -> None:
        attq = await self._set_interval(
            dialect.MAVLINK_MSG_ID_ATTITUDE_QUATERNION, self.attitude_rate_hz
        )
        if not attq:
            att = await self._set_interval(dialect.MAVLINK_MSG_ID_ATTITUDE, self.attitude_rate_hz)
            if not att:
                log.warning(
                    "the autopilot refused both ATTITUDE_QUATERNION and ATTITUDE at %g Hz: "
                    "attitude will come only at its default rate, if at all; set its stream "
                    "rates (ArduPilot SRn_EXTRA1, PX4 MAV_n_MODE onboard)",
                    self.attitude_rate_hz,
                )
            else:
                log.info("ATTITUDE_QUATERNION refused; using ATTITUDE")
        if not await self._set_interval(
            dialect.MAVLINK_MSG_ID_LOCAL_POSITION_NED, self.position_rate_hz
        ):
            log.warning(
                "the autopilot refused LOCAL_POSITION_NED at %g Hz%s",
                self.position_rate_hz,
                ": PX4 targets need it" if self.flavour is Flavour.PX4 else "",
            )
        if not await self._set_interval(dialect.MAVLINK_MSG_ID_DISTANCE_SENSOR, RANGE_RATE_HZ):
            log.info("no DISTANCE_SENSOR stream (no rangefinder, or refused)")

    # ---- samples

    async def _consume(self) -> None:
        async for rx in self._samples:
            try:
                self._on_sample(rx.msg)
            except ValueError as exc:  # a message whose fields cannot be used
                self._reject(rx.msg.get_type(), exc)
            except TimeSyncUnavailable as exc:  # before the autopilot's time could be mapped
                self._reject(rx.msg.get_type(), exc, expected=True)

    def _stamp(self, time_boot_ms: int) -> float:
        return self.link.to_local_time(self.link.boot_time.seconds(time_boot_ms))

    def _on_sample(self, msg: Message) -> None:
        kind = msg.get_type()
        if kind == "ATTITUDE_QUATERNION":
            self._have_quaternion = True
            q = (float(msg.q1), float(msg.q2), float(msg.q3), float(msg.q4))
            self._add_attitude(AttitudeSample(self._stamp(msg.time_boot_ms), q))
        elif kind == "ATTITUDE" and not self._have_quaternion:
            rot = Rotation.from_euler("ZYX", [msg.yaw, msg.pitch, msg.roll])
            w, x, y, z = (float(v) for v in rot.as_quat(canonical=True, scalar_first=True))
            self._add_attitude(AttitudeSample(self._stamp(msg.time_boot_ms), (w, x, y, z)))
        elif kind == "LOCAL_POSITION_NED":
            sample = PositionSample(
                self._stamp(msg.time_boot_ms),
                (float(msg.x), float(msg.y), float(msg.z)),
                (float(msg.vx), float(msg.vy), float(msg.vz)),
            )
            self._add_position(sample)
        elif kind == "DISTANCE_SENSOR":
            self._add_range(self._stamp(msg.time_boot_ms), msg.to_dict())
        elif kind == "STATUSTEXT":
            text = msg.text if isinstance(msg.text, str) else msg.text.decode(errors="replace")
            self._add_statustext(text)

    # ---- landing targets

    def _target_time_usec(self, obs: TargetObservation) -> int:
        # The capture time on the companion clock, the clock our TIMESYNC answers carry:
        # PX4 turns it into its own time with the offset it measured from them (ArduPilot
        # ignores it).
        return round(obs.t_capture_s * 1e6)

    def _send_target(self, obs: TargetObservation, fields: LandingTargetFields) -> None:
        try:
            sent = self.link.send(fields.message(), require_connected=True)
        except LinkNotReady as exc:
            raise self._not_sent(obs, "link", str(exc)) from exc
        if not sent:
            raise self._not_sent(obs, "dropped", "the link's output is backed up")

    # ---- parameters

    async def read_params(
        self, names: Sequence[str], timeout_s: float = 1.0, tries: int = 3
    ) -> dict[str, float | None]:
        """Reads parameters by name (PARAM_REQUEST_READ, retried); None where unanswered."""
        flavour = self.flavour or Flavour.OTHER
        out: dict[str, float | None] = {n: None for n in names}
        sub = self.link.subscribe(["PARAM_VALUE"], maxsize=256)
        try:
            pending = set(names)
            for _ in range(tries):
                if not pending:
                    break
                ts, tc = self.link.target
                for name in sorted(pending):
                    self.link.send(
                        dialect.MAVLink_param_request_read_message(ts, tc, name.encode(), -1)
                    )
                with contextlib.suppress(TimeoutError):
                    async with asyncio.timeout(timeout_s):
                        while pending:
                            msg = (await sub.get()).msg
                            pid = msg.param_id
                            pname = pid if isinstance(pid, str) else pid.decode(errors="replace")
                            if pname in pending:
                                self._param_types[pname] = int(msg.param_type)
                                out[pname] = decode_param_value(
                                    flavour, float(msg.param_value), int(msg.param_type)
                                )
                                pending.discard(pname)
        finally:
            sub.close()
        return out

    async def set_param(self, name: str, value: float, timeout_s: float = 1.0) -> float:
        """Sets one parameter (PARAM_SET) and returns the value the autopilot echoes."""
        flavour = self.flavour or Flavour.OTHER
        if name not in self._param_types:
            await self.read_params([name], timeout_s)
        ptype = self._param_types.get(name)
        if ptype is None:
            raise ParamError(name, "the autopilot does not answer for it")
        sub = self.link.subscribe(["PARAM_VALUE"], maxsize=64)
        try:
            for _ in range(3):
                ts, tc = self.link.target
                self.link.send(
                    dialect.MAVLink_param_set_message(
                        ts, tc, name.encode(), encode_param_value(flavour, value, ptype), ptype
                    )
                )
                with contextlib.suppress(TimeoutError):
                    async with asyncio.timeout(timeout_s):
                        while True:
                            msg = (await sub.get()).msg
                            pid = msg.param_id
                            pname = pid if isinstance(pid, str) else pid.decode(errors="replace")
                            if pname == name:
                                got = decode_param_value(
                                    flavour, float(msg.param_value), int(msg.param_type)
                                )
                                if abs(got - value) > 1e-6 * max(1.0, abs(value)):
                                    raise ParamError(name, f"set {value}, autopilot kept {got}")
                                return got
        finally:
            sub.close()
        raise ParamError(name, "no PARAM_VALUE came back")

    @property
    def armed(self) -> bool | None:
        """Whether the last HEARTBEAT said armed (None before any)."""
        hb = self.link.last_heartbeat
        if hb is None:
            return None
        return bool(hb.msg.base_mode & dialect.MAV_MODE_FLAG_SAFETY_ARMED)

    async def reboot(self) -> None:
        """MAV_CMD_PREFLIGHT_REBOOT_SHUTDOWN, only while disarmed (raises `AutopilotError`
        when armed, `CommandDenied` if the autopilot refuses)."""
        armed = self.armed
        if armed is not False:
            why = "it is armed" if armed else "its armed state is unknown"
            raise AutopilotError(f"refusing to reboot the autopilot: {why}")
        await self.link.command_long(dialect.MAV_CMD_PREFLIGHT_REBOOT_SHUTDOWN, (1.0,))


def autopilot_from_config(
    config: AutopilotConfig, *, buffer_capacity: int = 2048, max_gap_s: float = 0.1
) -> Autopilot:
    """The `Autopilot` the `[autopilot]` settings name (`backend`: pymavlink or mavsdk),
    not yet entered."""
    if config.backend == "mavsdk":
        from companion.link.mavsdk_backend import MavsdkAutopilot

        return MavsdkAutopilot.from_config(
            config, buffer_capacity=buffer_capacity, max_gap_s=max_gap_s
        )
    return MavlinkAutopilot.from_config(
        config, buffer_capacity=buffer_capacity, max_gap_s=max_gap_s
    )


def landing_target_messages(messages: Iterable[Message]) -> list[Message]:
    """The LANDING_TARGET messages among `messages` (a helper for logs and tests)."""
    return [m for m in messages if m.get_type() == "LANDING_TARGET"]
