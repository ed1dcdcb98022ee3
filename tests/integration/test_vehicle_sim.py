"""The simulated multirotor (the pure model, stepped here), its clock, its scripted phases
and its MAVLink behaviour (retries, heartbeat rate), and the rules it shares with the real
autopilots, as the SITL logs in ../shared/data recorded them (runs/s30/simcheck)."""

from __future__ import annotations

import asyncio
import math

import numpy as np
import pytest

from companion.clock import ManualClock
from companion.link.mavlink import Flavour, MavlinkCodec, MavlinkConnection, Message, dialect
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


# ---- the rules the SITL logs showed


class _Peer(asyncio.DatagramProtocol):
    """A bare MAVLink peer (1:191) on loopback UDP that keeps what it hears."""

    def __init__(self) -> None:
        self.codec = MavlinkCodec(1, 191)
        self.heard: list[Message] = []
        self.transport: asyncio.DatagramTransport | None = None
        self.vehicle: tuple[str, int] = ("127.0.0.1", 0)

    def datagram_received(self, data: bytes, addr: tuple[str, int]) -> None:
        self.heard.extend(self.codec.decode(data))
        self.codec.reset()

    def send(self, msg: Message) -> None:
        assert self.transport is not None
        self.transport.sendto(self.codec.encode(msg), self.vehicle)

    def heartbeat(self, mav_type: int) -> None:
        self.send(dialect.MAVLink_heartbeat_message(mav_type, 8, 0, 0, 4, 3))

    def kinds(self) -> set[str]:
        return {m.get_type() for m in self.heard}


async def _peer(vehicle: SimVehicle) -> _Peer:
    peer = _Peer()
    peer.vehicle = vehicle.address
    loop = asyncio.get_running_loop()
    transport, _ = await loop.create_datagram_endpoint(lambda: peer, local_addr=("127.0.0.1", 0))
    peer.transport = transport
    return peer


def _target(frame: int, position_valid: int = 1) -> Message:
    return dialect.MAVLink_landing_target_message(
        0, 0, frame, 0.1, -0.1, 5.0, 0.0, 0.0, 0.2, 0.3, 5.0, [1, 0, 0, 0], 2, position_valid
    )


async def test_px4_says_statustext_only_where_a_ground_station_beats() -> None:
    # The recorded PX4 sent its companion link (heartbeats ONBOARD_CONTROLLER) no STATUSTEXT
    # in 85.7 s, while the ground-station link of the same flight got all 8 ("Precision
    # landing", "Landing detected", ...): a companion never hears PX4 refuse its frame.
    text = "Landing target: coordinate frame 12 unsupported"
    async with SimVehicle(Flavour.PX4) as vehicle:
        peer = await _peer(vehicle)
        try:
            peer.heartbeat(dialect.MAV_TYPE_ONBOARD_CONTROLLER)
            peer.send(_target(dialect.MAV_FRAME_BODY_FRD))
            await asyncio.sleep(0.3)
            assert vehicle.stats.statustexts == [text]
            assert "HEARTBEAT" in peer.kinds() and "STATUSTEXT" not in peer.kinds()
            peer.heartbeat(dialect.MAV_TYPE_GCS)
            peer.send(_target(dialect.MAV_FRAME_BODY_FRD))
            await asyncio.sleep(0.3)
            said = [m.text for m in peer.heard if m.get_type() == "STATUSTEXT"]
            assert said == [text]
        finally:
            assert peer.transport is not None
            peer.transport.close()
    # ArduPilot tells every link (the recorded companion link got 25 STATUSTEXTs)
    async with SimVehicle(Flavour.ARDUPILOT, params={"PLND_ENABLED": 1, "PLND_TYPE": 1}) as ap:
        peer = await _peer(ap)
        try:
            peer.heartbeat(dialect.MAV_TYPE_ONBOARD_CONTROLLER)
            peer.send(_target(dialect.MAV_FRAME_LOCAL_NED))
            await asyncio.sleep(0.3)
            said = [m.text for m in peer.heard if m.get_type() == "STATUSTEXT"]
            assert said == ["Plnd: Frame not supported"]
        finally:
            assert peer.transport is not None
            peer.transport.close()


async def test_ardupilot_streams_nothing_until_asked() -> None:
    # The recorded companion link (SR1_* at their defaults) carried ATTITUDE and
    # LOCAL_POSITION_NED only because SET_MESSAGE_INTERVAL asked: a companion whose
    # requests are lost gets no attitude at all, not a slow stream. PX4's onboard mode
    # streams by default.
    async with SimVehicle(Flavour.ARDUPILOT) as vehicle:
        peer = await _peer(vehicle)
        try:
            peer.heartbeat(dialect.MAV_TYPE_ONBOARD_CONTROLLER)
            await asyncio.sleep(1.2)
            assert peer.kinds() == {"HEARTBEAT"}
            peer.send(
                dialect.MAVLink_command_long_message(
                    1, 1, dialect.MAV_CMD_SET_MESSAGE_INTERVAL, 0, 30.0, 20000.0, 0, 0, 0, 0, 0
                )
            )
            await asyncio.sleep(0.3)
            assert {"COMMAND_ACK", "ATTITUDE"} <= peer.kinds()
        finally:
            assert peer.transport is not None
            peer.transport.close()
    async with SimVehicle(Flavour.PX4) as vehicle:
        peer = await _peer(vehicle)
        try:
            peer.heartbeat(dialect.MAV_TYPE_ONBOARD_CONTROLLER)
            await asyncio.sleep(0.5)
            assert {"ATTITUDE_QUATERNION", "LOCAL_POSITION_NED"} <= peer.kinds()
        finally:
            assert peer.transport is not None
            peer.transport.close()


def test_ardupilot_uses_targets_only_once_its_estimator_has_initialised() -> None:
    # The recorded flight: "PrecLand: Target Found" 0.005 s after the first LANDING_TARGET,
    # "PrecLand: Init Complete" 2.010 s after it, "PrecLand: Target Lost" 2.009 s after the
    # last. Until Init Complete ArduPilot does not steer to the target (AC_PrecLand's
    # EKF_INIT_TIME_MS 2000, EKF_INIT_SENSOR_MIN_UPDATE_MS 500, LANDING_TARGET_TIMEOUT_MS 2000).
    clock = ManualClock(100.0)
    vehicle = SimVehicle(Flavour.ARDUPILOT, clock=clock, params={"PLND_ENABLED": 1, "PLND_TYPE": 1})
    codec = MavlinkCodec(1, 191)
    frame = codec.encode(_target(dialect.MAV_FRAME_BODY_FRD))

    def stream(seconds: float, period_s: float = 0.05) -> None:
        for _ in range(round(seconds / period_s)):
            vehicle._on_datagram(frame, ("127.0.0.1", 1))
            clock.advance(period_s)
            vehicle.latest_target(max_age_s=1.0)  # its landing controller asks

    stream(1.9)
    assert vehicle.stats.statustexts == ["PrecLand: Target Found"]
    assert vehicle.latest_target(max_age_s=1.0) is None  # still initialising
    stream(0.3)
    assert vehicle.stats.statustexts[-1] == "PrecLand: Init Complete"
    target = vehicle.latest_target(max_age_s=1.0)
    assert target is not None and target[2] == pytest.approx(0.0, abs=0.05)  # 5 m below
    clock.advance(1.9)
    vehicle.latest_target(max_age_s=1.0)
    assert vehicle.precland_acquired
    clock.advance(0.2)
    vehicle.latest_target(max_age_s=1.0)
    assert vehicle.stats.statustexts[-1] == "PrecLand: Target Lost"
    assert not vehicle.precland_acquired
    # a gap of more than 0.5 s while initialising starts it again
    stream(1.0)
    clock.advance(0.6)
    stream(1.0)
    assert vehicle.stats.statustexts[-3:] == [
        "PrecLand: Target Found",
        "PrecLand: Init Failed",
        "PrecLand: Target Found",
    ]
    assert vehicle.latest_target(max_age_s=1.0) is None


def test_px4_time_sync_counts_only_quick_round_trips() -> None:
    # PX4's Timesync takes a round trip only under MAX_RTT_SAMPLE (10 ms): a companion that
    # answers later never gets PX4 converged, and PX4 then stamps every target on arrival.
    # The recorded companion answered within 2.5 ms (median 0.08 ms), all 802 counted.
    clock = ManualClock(50.0)
    vehicle = SimVehicle(Flavour.PX4, clock=clock, timesync_converge_after=3)
    codec = MavlinkCodec(1, 191)

    def answer(delay_s: float) -> None:
        ts1 = int(vehicle.autopilot_time_s(clock.now_s()) * 1e9)  # PX4's request
        clock.advance(delay_s)
        tc1 = int(clock.now_s() * 1e9)
        vehicle._on_datagram(codec.encode(dialect.MAVLink_timesync_message(tc1, ts1)), ("", 1))

    for _ in range(5):
        answer(0.012)
    assert vehicle.timesync_sequence == 0 and vehicle.stats.timesync_slow_answers == 5
    assert not vehicle.timesync_converged
    for _ in range(3):
        answer(0.001)
    assert vehicle.timesync_converged


async def test_stopping_the_vehicle_passes_a_cancellation_on_and_closes_its_socket() -> None:
    # stop() swallowed the cancellation of whoever called it, which then ran on
    import socket

    vehicle = SimVehicle()
    await vehicle.start()
    port = vehicle.port
    went_on = False

    async def stopper() -> None:
        nonlocal went_on
        await vehicle.stop()
        went_on = True

    task = asyncio.create_task(stopper())
    await asyncio.sleep(0)
    task.cancel()
    with pytest.raises(asyncio.CancelledError):
        await task
    assert not went_on
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as again:
        again.bind(("127.0.0.1", port))  # its socket was closed all the same
