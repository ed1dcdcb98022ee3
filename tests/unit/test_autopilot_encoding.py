"""LANDING_TARGET conventions, parameter checks and the position buffer (pure; no I/O)."""

from __future__ import annotations

import math
import struct
from pathlib import Path

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from scipy.spatial.transform import Rotation

from companion.estimation.attitude import (
    AttitudeBuffer,
    AttitudeGap,
    AttitudeOutOfRange,
    PositionBuffer,
    PositionGap,
    PositionOutOfRange,
    SampleUnavailable,
)
from companion.link.autopilot import (
    MAX_TARGET_AGE_S,
    ParamFinding,
    TargetObservation,
    ardupilot_angles,
    check_precland_params,
    decode_param_value,
    encode_ardupilot,
    encode_observation,
    encode_param_value,
    encode_px4,
)
from companion.link.mavlink import Flavour, MavlinkCodec, dialect
from companion.link.tlog import read_tlog
from companion.messages import AttitudeSample, PositionSample

below = st.tuples(st.floats(-20, 20), st.floats(-20, 20), st.floats(0.2, 50)).map(
    lambda t: np.array(t, dtype=np.float64)
)


@settings(max_examples=300, deadline=None)
@given(below)
def test_ardupilot_angles_rebuild_the_line_of_sight_as_ardupilot_does(p: np.ndarray) -> None:
    ax, ay = ardupilot_angles(p)
    # AC_PrecLand_MAVLink: vec_unit = normalise(-tan(angle_y), tan(angle_x), 1)
    los = np.array([-math.tan(ay), math.tan(ax), 1.0])
    los /= np.linalg.norm(los)
    assert np.allclose(los * np.linalg.norm(p), p, atol=1e-9 * max(1.0, np.linalg.norm(p)))


@settings(max_examples=200, deadline=None)
@given(below)
def test_ardupilot_fields_survive_the_wire(p: np.ndarray) -> None:
    fields = encode_ardupilot(p, target_num=3)
    codec = MavlinkCodec(1, 191)
    (msg,) = MavlinkCodec(9, 9).decode(codec.encode(fields.message()))
    assert msg.frame == dialect.MAV_FRAME_BODY_FRD and msg.position_valid == 1
    assert msg.target_num == 3 and msg.type == dialect.LANDING_TARGET_TYPE_VISION_OTHER
    xyz = np.array([msg.x, msg.y, msg.z])
    assert np.allclose(xyz, p, rtol=1e-6, atol=1e-6)
    assert msg.distance == pytest.approx(np.linalg.norm(xyz), rel=1e-6)


def test_the_sitl_recorded_convention_matches() -> None:
    # ../shared/data/sitl/README.md: angle_x = atan2(y_frd, z_frd), angle_y = atan2(-x_frd, z_frd)
    x, y, z = 1.0, -2.0, 4.0
    assert ardupilot_angles([x, y, z]) == (math.atan2(y, z), math.atan2(-x, z))


def test_frames_ardupilot_refuses_are_refused_here_too() -> None:
    with pytest.raises(ValueError, match="BODY_FRD or LOCAL_FRD"):
        encode_ardupilot([0, 0, 1], frame=dialect.MAV_FRAME_LOCAL_NED)
    with pytest.raises(ValueError):
        encode_ardupilot([0, float("nan"), 1])
    f = encode_px4([1, 2, 0], [0.5, 0.5, 3.0], time_usec=123)
    assert f.frame == dialect.MAV_FRAME_LOCAL_NED and (f.x, f.y, f.z) == (1, 2, 0)


def test_px4_integer_params_are_bytewise() -> None:
    ptype = dialect.MAV_PARAM_TYPE_INT32
    wire = encode_param_value(Flavour.PX4, 3, ptype)
    assert wire != 3.0
    assert decode_param_value(Flavour.PX4, wire, ptype) == 3.0
    assert decode_param_value(Flavour.ARDUPILOT, 3.0, dialect.MAV_PARAM_TYPE_INT8) == 3.0


def _signalling_nan(n: int) -> bool:
    bits = n & 0xFFFFFFFF
    return (bits >> 23) & 0xFF == 0xFF and not bits & 0x400000 and bool(bits & 0x3FFFFF)


@settings(max_examples=500, deadline=None)
@given(st.integers(-(2**31), 2**31 - 1).filter(lambda n: not _signalling_nan(n)))
def test_px4_integers_survive_real_param_set_bytes(n: int) -> None:
    # PX4 (mavlink_parameters.cpp) memcpy's PARAM_SET's four float bytes into the INT32.
    ptype = dialect.MAV_PARAM_TYPE_INT32
    msg = dialect.MAVLink_param_set_message(
        1, 1, b"PLD_MAX_SRCH", encode_param_value(Flavour.PX4, n, ptype), ptype
    )
    (back,) = MavlinkCodec(9, 9).decode(MavlinkCodec(1, 191).encode(msg))
    assert struct.unpack("<i", struct.pack("<f", back.param_value))[0] == n
    assert decode_param_value(Flavour.PX4, back.param_value, ptype) == n


@pytest.mark.parametrize("n", [2139095041, 2143289343, -8388607, -4194305])
def test_px4_integers_a_float_cannot_carry_are_refused_not_changed(n: int) -> None:
    # Their bytes are a signalling NaN: as a Python float it turns quiet, and PX4 would
    # store another number.
    with pytest.raises(ValueError, match="signalling NaN"):
        encode_param_value(Flavour.PX4, n, dialect.MAV_PARAM_TYPE_INT32)


def test_real_px4_integer_params_decode(shared_data: Path) -> None:
    # PARAM_VALUE from the real PX4 SITL flight (../shared/data/px4): INT32s bytewise.
    codec = MavlinkCodec(250, 1)
    values: dict[str, tuple[int, float]] = {}
    for record in read_tlog(shared_data / "px4" / "precland_gcs.tlog", strict=True):
        for msg in codec.decode(record.frame):
            if msg.get_type() == "PARAM_VALUE":
                values[msg.param_id] = (int(msg.param_type), float(msg.param_value))
        codec.reset()
    ptype, raw = values["CAL_BARO0_PRIO"]
    assert ptype == dialect.MAV_PARAM_TYPE_INT32 and 0 < raw < 1e-40  # 50 as bytes
    assert decode_param_value(Flavour.PX4, raw, ptype) == 50
    ptype, raw = values["CAL_ACC0_ID"]
    # PX4's simulated IMU: "1310988: DRV_IMU_DEVTYPE_SIM" (mavlink_receiver.cpp)
    assert decode_param_value(Flavour.PX4, raw, ptype) == 1310988


def test_px4_target_timeout_counts_from_the_capture_time() -> None:
    # PX4 stamps a target with its time_usec (Timesync::sync_stamp) and drops it PLD_BTOUT
    # later (precland.cpp): it arrives already as old as the pipeline's latency.
    def btout(value: float, **kwargs: float) -> ParamFinding:
        return check_precland_params(Flavour.PX4, {"PLD_BTOUT": value}, **kwargs)[0]

    late = btout(0.3, measured_latency_s=0.35)  # 0.3 s is six intervals at 20 Hz
    assert not late.ok and "capture time" in late.message
    assert late.wanted is not None and late.wanted >= 0.35 + 5 / 20
    assert btout(0.7, measured_latency_s=0.35).ok
    assert btout(0.3, measured_latency_s=0.02).ok
    # unmeasured: the oldest fix the service sends bounds the latency
    assert not btout(0.6).ok and btout(0.6).wanted == 1.0
    assert btout(MAX_TARGET_AGE_S + 5 / 20).ok
    assert btout(5.0).ok  # PX4's default


def test_param_findings() -> None:
    good = {"PLND_ENABLED": 1.0, "PLND_TYPE": 1.0, "PLND_LAG": 0.1, "PLND_EST_TYPE": 1.0}
    assert all(f.ok for f in check_precland_params(Flavour.ARDUPILOT, dict(good)))
    found = {
        f.name: f
        for f in check_precland_params(
            Flavour.ARDUPILOT, {**good, "PLND_TYPE": 2.0, "PLND_LAG": None}, measured_latency_s=0.5
        )
    }
    assert not found["PLND_TYPE"].ok and found["PLND_TYPE"].needs_reboot
    assert found["PLND_LAG"].value is None and not found["PLND_LAG"].ok
    lag = check_precland_params(Flavour.ARDUPILOT, good, measured_latency_s=0.5)[2]
    assert lag.wanted == 0.25  # clamped to ArduPilot's range
    px4 = check_precland_params(Flavour.PX4, {"PLD_BTOUT": 5.0, "PLD_HACC_RAD": 0.0})
    assert [f.name for f in px4 if not f.ok][:1] == ["PLD_HACC_RAD"]


@pytest.mark.parametrize("flavour", [Flavour.ARDUPILOT, Flavour.PX4])
def test_a_fix_that_is_no_number_is_refused_before_the_buffers_are_read(
    flavour: Flavour,
) -> None:
    """A NaN or a vector not of three axes is the fix's own fault: said so ("finite"), not
    "no position" or "no attitude" where the buffers hold nothing at its capture time."""
    empty = {"attitude": AttitudeBuffer(), "position": PositionBuffer()}
    kw = {"flavour": flavour, "frame": dialect.MAV_FRAME_BODY_FRD, "target_num": 0}
    for bad in ([1.0, 0.5, np.nan], [np.inf, 0.0, 3.0], [1.0, 3.0]):
        with pytest.raises(ValueError, match="3 finite numbers"):
            encode_observation(TargetObservation(5.0, np.array(bad)), **empty, **kw, time_usec=0)
    # a good fix then needs the buffers: refused for want of a sample
    with pytest.raises(SampleUnavailable):
        encode_observation(
            TargetObservation(5.0, np.array([1.0, 0.5, 3.0])), **empty, **kw, time_usec=0
        )


def test_position_buffer_interpolates_and_says_why_not() -> None:
    buf = PositionBuffer(capacity=4, max_gap_s=0.1)
    buf.push(PositionSample(1.0, (0.0, 0.0, -5.0)))
    buf.push(PositionSample(1.05, (1.0, 2.0, -4.0)))
    assert np.allclose(buf.at(1.025), [0.5, 1.0, -4.5])
    with pytest.raises(PositionOutOfRange):
        buf.at(2.0)
    buf.push(PositionSample(1.5, (0.0, 0.0, 0.0)))
    with pytest.raises(PositionGap):
        buf.at(1.2)
    assert isinstance(PositionGap(0, 1, 0.1), SampleUnavailable)


def test_attitude_buffer_behaviour_kept_after_the_refactor() -> None:
    buf = AttitudeBuffer(capacity=3, max_gap_s=0.1)
    r0, r1 = Rotation.from_euler("z", 0.0), Rotation.from_euler("z", 0.2)
    buf.push(AttitudeSample(0.0, tuple(r0.as_quat(scalar_first=True))))  # type: ignore[arg-type]
    buf.push(AttitudeSample(0.1, tuple(r1.as_quat(scalar_first=True))))  # type: ignore[arg-type]
    assert buf.at(0.05).as_euler("ZYX")[0] == pytest.approx(0.1)
    with pytest.raises(AttitudeOutOfRange, match="after the newest"):
        buf.at(0.2)
    buf.push(AttitudeSample(0.5, (1.0, 0.0, 0.0, 0.0)))
    with pytest.raises(AttitudeGap):
        buf.at(0.3)
    assert isinstance(AttitudeGap(0, 1, 0.1), LookupError)


def test_an_out_of_order_sample_is_not_counted_as_a_sample() -> None:
    from companion.link.autopilot import MavlinkAutopilot
    from companion.link.mavlink import MavlinkConnection
    from companion.messages import AttitudeSample

    ap = MavlinkAutopilot(MavlinkConnection("udpin:127.0.0.1:0"))
    for t in (1.0, 1.02, 1.01, 1.015, 1.04):
        ap._add_attitude(AttitudeSample(t, (1.0, 0.0, 0.0, 0.0)))
    assert (ap.health.attitude_samples, ap.health.samples_out_of_order) == (3, 2)
    assert len(ap.attitude) == 3
