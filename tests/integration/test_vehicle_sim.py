"""The simulated multirotor (the pure model, stepped here), its clock, its scripted phases
and its MAVLink behaviour (retries, heartbeat rate)."""

from __future__ import annotations

import asyncio
import math

import numpy as np
import pytest

from companion.link.mavlink import Flavour, MavlinkConnection
from companion.sim.vehicle import (
    GRAVITY_M_S2,
    Approach,
    Drift,
    Hover,
    ModelSettings,
    MultirotorModel,
    Phase,
    SimVehicle,
)


def _run(model: MultirotorModel, seconds: float, p_sp: np.ndarray, hold: bool = True) -> None:
    for _ in range(int(seconds / 0.005)):
        model.step(0.005, p_sp, np.zeros(3), hold)


def test_hover_in_a_steady_wind_tilts_into_it_and_holds_position() -> None:
    s = ModelSettings(wind_ned_m_s=(5.0, 0.0, 0.0), drag_per_s=0.35)
    m = MultirotorModel(s)
    p0 = m.p.copy()
    _run(m, 10.0, p0)
    assert np.linalg.norm(m.p - p0) < 1e-3
    # The wind blows north and drags the vehicle north, so thrust must pull south: the
    # body's down axis leans north of vertical by atan(drag * wind / g).
    z_body = m.body_to_ned.apply([0.0, 0.0, 1.0])
    tilt = math.atan2(z_body[0], z_body[2])
    assert tilt == pytest.approx(math.atan(0.35 * 5.0 / GRAVITY_M_S2), abs=1e-3)


def test_attitude_follows_acceleration() -> None:
    m = MultirotorModel(ModelSettings())
    _run(m, 0.3, m.p + np.array([3.0, 0.0, 0.0]))
    _, pitch, _ = m.body_to_ned.as_euler("ZYX")
    assert pitch < -math.radians(5)  # nose down to accelerate north (yaw 0)
    assert m.v[0] > 0.2


def test_drift_goes_with_the_wind_and_keeps_height() -> None:
    m = MultirotorModel(ModelSettings(wind_ned_m_s=(0.0, 3.0, 0.0)))
    p0 = m.p.copy()
    _run(m, 2.0, p0, hold=False)
    assert m.p[1] - p0[1] > 0.5
    assert abs(m.p[2] - p0[2]) < 0.01
    _, pitch, roll = m.body_to_ned.as_euler("ZYX")
    assert abs(pitch) < 1e-6 and abs(roll) < 1e-6  # level


def test_sensor_noise_and_gusts_are_seeded() -> None:
    s = ModelSettings(attitude_noise_rad=0.01, position_noise_m=0.02, gust_sigma_m_s=1.0, seed=4)
    a, b = MultirotorModel(s), MultirotorModel(s)
    _run(a, 0.5, a.p.copy())
    _run(b, 0.5, b.p.copy())
    assert np.array_equal(a.p, b.p)
    assert np.array_equal(a.reported_position(), b.reported_position())
    assert not np.array_equal(a.reported_position(), a.p)


def test_autopilot_clock_has_its_own_offset_and_drift() -> None:
    v = SimVehicle(clock_offset_s=100.0, clock_drift_ppm=50.0)
    t0 = v._boot_local_s
    assert v.autopilot_time_s(t0) == pytest.approx(100.0)
    assert v.autopilot_time_s(t0 + 1000.0) == pytest.approx(100.0 + 1000.0 * (1 + 50e-6))
    assert v.local_time_s(v.autopilot_time_s(t0 + 5.0)) == pytest.approx(t0 + 5.0)


async def test_scripted_hover_approach_drift() -> None:
    goal = (1.0, 0.5, -4.0)
    script: list[Phase] = [Hover(0.1), Approach(goal, speed_m_s=3.0, timeout_s=5.0), Drift(0.3)]
    model = ModelSettings(p0_ned_m=(0.0, 0.0, -4.0), wind_ned_m_s=(0.0, 2.0, 0.0), settle_s=3.0)
    async with SimVehicle(Flavour.PX4, script=script, model=model) as vehicle:
        async with asyncio.timeout(5.0):
            while vehicle.script or isinstance(vehicle._phase, Hover | Approach):  # noqa: ASYNC110
                await asyncio.sleep(0.02)
        assert np.linalg.norm(vehicle.model.p - np.array(goal)) < 0.1  # approached
        y0 = vehicle.model.p[1]
        await asyncio.sleep(0.3)
        assert vehicle.model.p[1] > y0  # drifting downwind


async def test_stream_request_is_retried_when_the_first_commands_are_lost() -> None:
    from companion.link.autopilot import MavlinkAutopilot

    async with SimVehicle(ignore_commands=2) as vehicle:
        conn = MavlinkConnection(vehicle.url)
        ap = MavlinkAutopilot(conn, request_timeout_s=0.2, request_retries=3)
        async with ap:
            await ap.wait_ready(5.0)
        assert ap.health.stream_requests["ATTITUDE_QUATERNION"] == "50 Hz"
        assert vehicle.stats.received["COMMAND_LONG"] >= 3 + 2


async def test_our_heartbeat_is_sent_at_1_hz() -> None:
    async with SimVehicle() as vehicle, MavlinkConnection(vehicle.url) as link:
        await link.wait_connected(3.0)
        n = vehicle.stats.received["HEARTBEAT"]
        await asyncio.sleep(2.05)
        assert vehicle.stats.received["HEARTBEAT"] - n in (2, 3)
