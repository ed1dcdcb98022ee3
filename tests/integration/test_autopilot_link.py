"""The autopilot link against the simulated vehicle, over real UDP on loopback, for both
ArduPilot and PX4: discovery, stream rates, time stamps, link loss, LANDING_TARGET geometry
and frame rules; the lifecycle (cancelled while opening, used outside its `async with`)."""

from __future__ import annotations

import asyncio
import dataclasses
import json
import socket
import time
from collections.abc import AsyncIterator, Callable
from contextlib import asynccontextmanager
from typing import Any

import numpy as np
import pytest

from companion.clock import BOOT_MS_WRAP_S, ManualClock, TimeSyncUnavailable
from companion.link.autopilot import (
    RANGE_LOOKS_DOWN,
    MavlinkAutopilot,
    TargetNotSent,
    TargetObservation,
)
from companion.link.mavlink import (
    Flavour,
    LinkClosed,
    LinkNotReady,
    LinkState,
    MavlinkConnection,
    dialect,
)
from companion.link.mavsdk_backend import MavsdkAutopilot
from companion.sim.vehicle import Land, ModelSettings, SimVehicle

FLAVOURS = [Flavour.ARDUPILOT, Flavour.PX4]
PRECLAND_ON = {"PLND_ENABLED": 1.0, "PLND_TYPE": 1.0}


def _vehicle(flavour: Flavour, **kwargs: Any) -> SimVehicle:
    params = PRECLAND_ON if flavour is Flavour.ARDUPILOT else {"PLD_HACC_RAD": 0.05}
    kwargs.setdefault("clock_drift_ppm", 50.0)
    kwargs.setdefault("timesync_converge_after", 5)  # PX4 waits for 500 (50 s)
    return SimVehicle(flavour, params=params, **kwargs)


BACKENDS = ["pymavlink", "mavsdk"]
AnyAutopilot = MavlinkAutopilot | MavsdkAutopilot


@pytest.fixture(params=BACKENDS)
def backend(request: pytest.FixtureRequest) -> str:
    return str(request.param)


@asynccontextmanager
async def _linked(
    vehicle: SimVehicle, backend: str = "pymavlink", **kwargs: Any
) -> AsyncIterator[tuple[SimVehicle, Any]]:
    heartbeat_timeout_s = kwargs.pop("heartbeat_timeout_s", 1.0)
    async with vehicle:
        ap: AnyAutopilot
        if backend == "pymavlink":
            conn = MavlinkConnection(vehicle.url, heartbeat_timeout_s=heartbeat_timeout_s)
            ap = MavlinkAutopilot(conn, **kwargs)
        else:
            ap = MavsdkAutopilot(vehicle.url, **kwargs)
        async with ap:
            await ap.wait_ready(5.0)
            yield vehicle, ap


async def _until(predicate: Callable[[], bool], timeout_s: float = 10.0) -> None:
    # Generous: a loaded CI machine can take seconds to converge time sync; a pass is as
    # quick as ever, only a failure waits the whole time.
    async with asyncio.timeout(timeout_s):
        while not predicate():  # noqa: ASYNC110 - polls state owned by other tasks
            await asyncio.sleep(0.01)


@pytest.mark.parametrize("flavour", FLAVOURS, ids=lambda f: f.value)
async def test_finds_vehicle_and_gets_attitude_at_the_asked_rate(
    flavour: Flavour, backend: str
) -> None:
    async with _linked(_vehicle(flavour), backend, attitude_rate_hz=50.0) as (vehicle, ap):
        assert ap.flavour is flavour
        assert ap.link_state is LinkState.CONNECTED
        assert vehicle.intervals_s[dialect.MAVLINK_MSG_ID_ATTITUDE_QUATERNION] == pytest.approx(
            0.02
        )
        await asyncio.sleep(0.2)  # the new interval takes effect
        n0, t0 = ap.health.attitude_samples, time.monotonic()
        await asyncio.sleep(1.0)
        rate_hz = (ap.health.attitude_samples - n0) / (time.monotonic() - t0)
        assert 40.0 <= rate_hz <= 55.0
        assert ap.health.stream_requests["ATTITUDE_QUATERNION"] == "50 Hz"
        if backend == "pymavlink":
            assert ap.link.vehicle is not None
            assert (ap.link.vehicle.system_id, ap.link.vehicle.component_id) == (1, 1)
            assert ap.health.stream_requests["DISTANCE_SENSOR"].startswith("refused")


@pytest.mark.parametrize("flavour", FLAVOURS, ids=lambda f: f.value)
async def test_a_rangefinder_looking_down_is_read(flavour: Flavour, backend: str) -> None:
    # DISTANCE_SENSOR was asked for at 10 Hz and never read
    vehicle = _vehicle(flavour, rangefinder=True, clock_offset_s=123.456)
    async with _linked(vehicle, backend) as (_, ap):
        # (MAVSDK: asked through mavlink_direct, the answer not read)
        asked = "10 Hz" if backend == "pymavlink" else "asked at 10 Hz"
        assert ap.health.stream_requests["DISTANCE_SENSOR"] == asked
        await _until(lambda: ap.health.range_samples >= 5)
        reading = ap.range
        assert reading is not None and reading.orientation == RANGE_LOOKS_DOWN
        # the simulated vehicle holds 5 m; its rangefinder reads the height over the tilt
        assert reading.distance_m == pytest.approx(5.0, abs=0.1)
        assert (reading.min_distance_m, reading.max_distance_m) == (0.2, 40.0)
        assert reading.variance_m2 is None  # the sensor gives none
        # stamped from its time_boot_ms (the autopilot's clock, 123 s off ours) mapped onto
        # our clock as the attitude is: at the time the vehicle sent it, by its own record.
        # 20 ms: whole milliseconds, the mapping's error (MAVSDK's is arrival-based) and a
        # loaded CI machine (2.1 ms seen with pymavlink) are far inside it, the raw clock
        # 123 s outside
        sent_s = np.array(vehicle.stamped_s[dialect.MAVLINK_MSG_ID_DISTANCE_SENSOR])
        assert np.min(np.abs(sent_s - reading.t_s)) < 0.020
        assert ap.health.ranges_out_of_range == 0 and ap.health.ranges_out_of_order == 0


@pytest.mark.parametrize("flavour", FLAVOURS, ids=lambda f: f.value)
async def test_samples_are_stamped_when_the_autopilot_measured_them(
    flavour: Flavour, backend: str
) -> None:
    # The vehicle's clock is 123 s ahead of boot and drifts 50 ppm. A sample stamped
    # time_boot_ms = T by the autopilot must land on the companion clock when the vehicle's
    # clock read T, not when the message arrived.
    async with _linked(_vehicle(flavour, clock_offset_s=123.456), backend) as (vehicle, ap):
        await asyncio.sleep(1.0)
        sync = ap.link.timesync if backend == "pymavlink" else ap.timesync
        if backend == "pymavlink":
            assert sync.synced  # TIMESYNC round trips (MAVSDK: one-way, arrival-based)
        # TIMESYNC round trips: within 1 ms (0.1 ms measured). MAVSDK's mapping is
        # arrival-based, so its error is the delivery time through mavsdk_server, which
        # scales with the machine: about 1 ms measured on a fast CI machine, 4 ms on one
        # 3.5 times slower; 10 ms still tells a mapped clock from one 123 s off.
        tolerance_s = 0.001 if backend == "pymavlink" else 0.010
        t_now = time.monotonic()
        for t_local in (t_now - 0.5, t_now - 0.1, t_now):
            t_remote = vehicle.autopilot_time_s(t_local)
            assert abs(sync.to_local(t_remote) - t_local) < tolerance_s
        # The newest sample is stamped when the vehicle sent it (time_boot_ms is whole
        # milliseconds, so up to 1 ms early), not when it arrived: compared with the
        # vehicle's own record, so a loaded machine delaying delivery cannot fail it.
        last = ap.attitude.last_s
        # Only the quaternions (the stream the link asked for; ArduPilot's default ATTITUDE
        # is ignored once they come), and only the last 0.3 s of them.
        assert last is not None and last <= time.monotonic() + tolerance_s
        sent_s = np.array(vehicle.stamped_s[dialect.MAVLINK_MSG_ID_ATTITUDE_QUATERNION])
        recent_s = sent_s[sent_s > sent_s[-1] - 0.3]
        assert np.min(np.abs(recent_s - last)) < tolerance_s + 0.001


async def test_samples_are_stamped_right_after_time_boot_ms_wraps(backend: str) -> None:
    # After 49.7 days of uptime the uint32 time_boot_ms wraps to 0 while TIMESYNC's tc1 goes
    # on; read raw (or taken for a reboot), every stamp after it is 49.7 days early and no
    # frame finds an attitude. This vehicle's field wraps 1.5 s after the link is up.
    vehicle = _vehicle(Flavour.PX4, clock_offset_s=BOOT_MS_WRAP_S - 2.5)
    async with _linked(vehicle, backend) as (vehicle, ap):
        await _until(lambda: vehicle.autopilot_time_s(time.monotonic()) > BOOT_MS_WRAP_S + 1.0)
        tolerance_s = 0.001 if backend == "pymavlink" else 0.010
        last = ap.attitude.last_s
        assert last is not None and abs(last - time.monotonic()) < 0.5
        sent_s = np.array(vehicle.stamped_s[dialect.MAVLINK_MSG_ID_ATTITUDE_QUATERNION])
        recent_s = sent_s[sent_s > sent_s[-1] - 0.3]
        assert np.min(np.abs(recent_s - last)) < tolerance_s + 0.001
        # PX4 reads time_usec through its time sync: the target must come out fresh.
        await _until(lambda: vehicle.timesync_converged and len(ap.position) > 2)
        obs = TargetObservation(ap.position.last_s or 0.0, PAD_NED_M - vehicle.model.p)
        ap.send_landing_target(obs)
        await _until(lambda: len(vehicle.targets) == 1)
        assert not vehicle.targets[0].stale


@pytest.mark.parametrize("flavour", FLAVOURS, ids=lambda f: f.value)
async def test_survives_the_vehicle_going_away_and_coming_back(
    flavour: Flavour, backend: str
) -> None:
    async with _linked(_vehicle(flavour), backend, heartbeat_timeout_s=0.5) as (vehicle, ap):
        await vehicle.stop()
        # MAVSDK's own heartbeat timeout is about 3 s
        await _until(lambda: ap.link_state is LinkState.LOST, 6.0)
        with pytest.raises(TargetNotSent, match="link lost"):
            ap.send_landing_target(TargetObservation(0.0, np.array([0.0, 0.0, 5.0])))
        await vehicle.start()  # same port
        await _until(lambda: ap.link_state is LinkState.CONNECTED, 5.0)
        n = ap.health.attitude_samples
        await _until(lambda: ap.health.attitude_samples > n + 10)
        assert ap.health.targets_not_sent["link"] == 1
        if backend == "pymavlink":
            assert ap.link.stats.link_losses == 1


def _steady(flavour: Flavour) -> SimVehicle:
    # Hovering in a steady wind: tilted, yawed, still; no noise, so the geometry is exact.
    model = ModelSettings(
        p0_ned_m=(0.5, -0.3, -5.0), yaw_deg=30.0, wind_ned_m_s=(4.0, -3.0, 0.0), settle_s=10.0
    )
    return _vehicle(flavour, model=model)


PAD_NED_M = np.array([1.7, -1.0, 0.0])
REL_NED_M = np.array([1.7, -1.0, 10.0])  # vehicle to pad, a fix as the pipeline gives it


@pytest.mark.parametrize(
    ("flavour", "frame"),
    [
        (Flavour.ARDUPILOT, "body_frd"),
        (Flavour.ARDUPILOT, "local_frd"),
        (Flavour.PX4, "body_frd"),
    ],
    ids=["ardupilot-body_frd", "ardupilot-local_frd", "px4-local_ned"],
)
async def test_landing_target_puts_the_pad_where_geometry_says(
    flavour: Flavour, frame: str, backend: str
) -> None:
    async with _linked(_steady(flavour), backend, landing_target_frame=frame) as (vehicle, ap):
        tilt_deg = np.degrees(np.arccos(vehicle.model.body_to_ned.apply([0, 0, 1])[2]))
        assert tilt_deg > 5.0  # the body frame really differs from NED
        await _until(lambda: len(ap.position) > 2 and len(ap.attitude) > 2)
        t_capture = min(ap.attitude.last_s or 0.0, ap.position.last_s or 0.0)
        p_rel_ned = PAD_NED_M - vehicle.truth_at(time.monotonic()).p_ned_m
        sent = ap.send_landing_target(TargetObservation(t_capture, p_rel_ned))
        await _until(lambda: len(vehicle.targets) == 1)
        report = vehicle.targets[0]
        msg = report.msg  # decoded by pymavlink on the vehicle's side
        assert msg.position_valid == 1
        assert msg.type == dialect.LANDING_TARGET_TYPE_VISION_OTHER
        assert report.target_ned_m is not None
        assert np.linalg.norm(report.target_ned_m - PAD_NED_M) < 0.001
        if flavour is Flavour.ARDUPILOT:
            want = (
                dialect.MAV_FRAME_BODY_FRD if frame == "body_frd" else dialect.MAV_FRAME_LOCAL_FRD
            )
            assert msg.frame == want
            assert msg.distance == pytest.approx(np.linalg.norm([msg.x, msg.y, msg.z]), rel=1e-6)
            # angle_x / angle_y alone, in ArduPilot's convention, give the same place
            assert report.target_from_angles_ned_m is not None
            assert np.linalg.norm(report.target_from_angles_ned_m - PAD_NED_M) < 0.001
        else:
            assert msg.frame == dialect.MAV_FRAME_LOCAL_NED
            assert msg.time_usec == sent.time_usec

    if flavour is Flavour.PX4:
        await _px4_reads_our_time_usec_right(backend)


async def _px4_reads_our_time_usec_right(backend: str) -> None:
    # Once PX4's time sync has converged it reads time_usec through the offset it measured
    # from our TIMESYNC answers: our targets must come out fresh, the naive "PX4 boot time"
    # stamp stale.
    async with _linked(_steady(Flavour.PX4), backend) as (vehicle, ap):
        await _until(lambda: vehicle.timesync_converged and len(ap.position) > 2)
        obs = TargetObservation(ap.position.last_s or 0.0, PAD_NED_M - vehicle.model.p)
        fields = ap.send_landing_target(obs)
        await _until(lambda: len(vehicle.targets) == 1)
        report = vehicle.targets[0]
        assert not report.stale
        age_true_s = report.t_rx_s - obs.t_capture_s  # its age when it arrived
        # PX4's offset from our TIMESYNC answers (through MAVSDK, MAVSDK's answers, delayed by
        # mavsdk_server) is as good as their round trips: 10-13 ms off was measured on a slow,
        # loaded machine, far inside PLD_BTOUT (5 s), the bound that decides whether PX4
        # uses the target.
        assert abs(report.age_s - age_true_s) < 0.03
        if backend == "pymavlink":
            # The link answers TIMESYNC with the companion clock, so a target stamped in
            # PX4's boot time (the naive reading of "autopilot time") would be stale.
            assert fields.time_usec == round(obs.t_capture_s * 1e6)
            naive = dataclasses.replace(
                fields, time_usec=round(vehicle.autopilot_time_s(obs.t_capture_s) * 1e6)
            )
            ap.link.send(naive.message())
            await _until(lambda: len(vehicle.targets) == 2)
            assert vehicle.targets[1].stale


async def test_simulated_ardupilot_drops_a_wrong_frame_and_says_so_once(backend: str) -> None:
    async with _linked(_steady(Flavour.ARDUPILOT), backend) as (vehicle, ap):
        ap._flavour_setting = "px4"  # LOCAL_NED, what PX4 wants and ArduPilot refuses
        await _until(lambda: len(ap.position) > 2)
        for _ in range(3):  # three frames: three capture times (a repeat is not sent)
            t = ap.position.last_s or 0.0
            ap.send_landing_target(TargetObservation(t, np.ones(3)))
            await _until(lambda t=t: (ap.position.last_s or 0.0) > t)
        await _until(lambda: vehicle.stats.landing_targets_rejected == 3)
        await _until(lambda: "Plnd: Frame not supported" in ap.health.statustexts)
        assert vehicle.targets == []
        assert vehicle.stats.statustexts.count("Plnd: Frame not supported") == 1


async def test_simulated_px4_refuses_body_frd_on_every_message(backend: str) -> None:
    async with _linked(_steady(Flavour.PX4), backend) as (vehicle, ap):
        ap._flavour_setting = "ardupilot"  # what most published scripts do to PX4
        await _until(lambda: len(ap.attitude) > 2)
        for _ in range(2):  # two frames: two capture times (a repeat is not sent)
            t = ap.attitude.last_s or 0.0
            ap.send_landing_target(TargetObservation(t, np.ones(3)))
            await _until(lambda t=t: (ap.attitude.last_s or 0.0) > t)
        text = "Landing target: coordinate frame 12 unsupported"
        await _until(lambda: vehicle.stats.landing_targets_rejected == 2)
        assert vehicle.stats.statustexts.count(text) == 2
        assert vehicle.targets == []
        # PX4 says so only where a ground station beats: never to a companion (the recorded
        # onboard link carried no STATUSTEXT), so a refused frame is silent on our side.
        await asyncio.sleep(0.2)
        assert text not in ap.health.statustexts


async def test_a_stale_or_repeated_fix_is_not_sent(backend: str) -> None:
    # ArduPilot ignores time_usec: a fix captured seconds ago (a stalled detector, a
    # backlog) would be read as PLND_LAG old and turned with today's heading.
    async with _linked(_steady(Flavour.ARDUPILOT), backend) as (vehicle, ap):
        await _until(lambda: len(ap.position) > 2 and (ap.attitude.last_s or 0.0) > 0.7)
        newest = ap.attitude.last_s or 0.0
        with pytest.raises(TargetNotSent, match="before the newest attitude sample"):
            ap.send_landing_target(TargetObservation(newest - 0.6, REL_NED_M))
        ap.send_landing_target(TargetObservation(newest, REL_NED_M))
        with pytest.raises(TargetNotSent, match="not after"):
            ap.send_landing_target(TargetObservation(newest, REL_NED_M))
        with pytest.raises(TargetNotSent, match="not after"):
            ap.send_landing_target(TargetObservation(newest - 0.1, REL_NED_M))
        assert ap.health.targets_not_sent == {"stale": 1, "out_of_order": 2}
        await _until(lambda: len(vehicle.targets) == 1)


async def test_a_target_the_transport_drops_is_not_counted_as_sent(
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    # The OS refusing the frame (a serial line or TCP peer backed up) is the lowest layer;
    # the transports' own drops are in test_mavlink_transports.
    async with _linked(_steady(Flavour.ARDUPILOT)) as (vehicle, ap):
        await _until(lambda: len(ap.position) > 2 and (ap.attitude.last_s or 0.0) > 0.2)
        monkeypatch.setattr(ap.link.transport, "send", lambda data: False)
        t = ap.attitude.last_s or 0.0
        with pytest.raises(TargetNotSent, match="backed up"):
            ap.send_landing_target(TargetObservation(t, REL_NED_M))
        assert ap.health.targets_sent == 0
        assert ap.health.targets_not_sent == {"dropped": 1}
        assert ap.link.stats.send_dropped >= 1
        monkeypatch.undo()
        # a fix dropped is not a fix sent: the next one of the same capture time goes out
        ap.send_landing_target(TargetObservation(t, REL_NED_M))
        assert ap.health.targets_sent == 1
        await _until(lambda: len(vehicle.targets) == 1)


@pytest.mark.parametrize("flavour", [Flavour.ARDUPILOT, Flavour.PX4])
async def test_a_pad_not_below_the_vehicle_is_not_sent(flavour: Flavour) -> None:
    # ArduPilot drops a line of sight without a down component without a word: a fix
    # level with the vehicle or above it (a bad solve, a sign error) looked sent
    async with _linked(_steady(flavour)) as (vehicle, ap):
        await _until(lambda: len(ap.position) > 2 and (ap.attitude.last_s or 0.0) > 0.2)
        # PX4's targets are placed with positions, which come at their own rate: a capture
        # time after the newest of them has no position yet (this test failed so once in 281
        # runs on a loaded machine)
        t = min(ap.attitude.last_s or 0.0, ap.position.last_s or 0.0)
        for down_m in (0.0, -2.0):
            with pytest.raises(TargetNotSent, match="not below the vehicle"):
                ap.send_landing_target(TargetObservation(t, np.array([1.0, 0.5, down_m])))
        with pytest.raises(TargetNotSent, match="finite"):  # not "not below": it is no number
            ap.send_landing_target(TargetObservation(t, np.array([1.0, 0.5, np.nan])))
        assert ap.health.targets_not_sent == {"encoding": 3}
        ap.send_landing_target(TargetObservation(t, REL_NED_M))
        await _until(lambda: len(vehicle.targets) == 1)
        await asyncio.sleep(0.1)
        assert len(vehicle.targets) == 1


async def test_mavsdk_sends_px4_no_target_before_it_has_a_capture_time_in_px4s_clock() -> None:
    # time_usec went out 0 where MAVSDK's clock mapping had no sample yet (at the start, or
    # after a reboot reset it): PX4 read it as captured long ago, and the target was lost
    async with _linked(_steady(Flavour.PX4), "mavsdk") as (vehicle, ap):
        await _until(lambda: len(ap.position) > 2 and (ap.attitude.last_s or 0.0) > 0.2)
        t = ap.position.last_s or 0.0
        ap.timesync.reset()  # as a reboot seen in the attitude stamps does
        with pytest.raises(TargetNotSent, match="no capture time in PX4's clock yet"):
            ap.send_landing_target(TargetObservation(t, REL_NED_M))
        assert ap.health.targets_not_sent == {"TimeSyncUnavailable": 1}

        def mapped() -> bool:
            try:
                ap.timesync.to_remote(t)
            except TimeSyncUnavailable:
                return False
            return True

        await _until(mapped)  # the next attitude sample maps it again
        sent = ap.send_landing_target(TargetObservation(ap.position.last_s or 0.0, REL_NED_M))
        assert sent.time_usec > 0
        await _until(lambda: len(vehicle.targets) == 1)


async def test_no_target_without_attitude_at_capture_time() -> None:
    async with _linked(_steady(Flavour.ARDUPILOT)) as (_, ap):
        with pytest.raises(TargetNotSent, match="no attitude"):
            ap.send_landing_target(TargetObservation(-100.0, np.ones(3)))
        assert ap.health.targets_not_sent == {"AttitudeOutOfRange": 1}


async def test_refused_quaternion_stream_falls_back_to_attitude() -> None:
    vehicle = _vehicle(
        Flavour.ARDUPILOT,
        refuse_intervals=frozenset({dialect.MAVLINK_MSG_ID_ATTITUDE_QUATERNION}),
    )
    async with _linked(vehicle) as (_, ap):
        assert ap.health.stream_requests["ATTITUDE_QUATERNION"].startswith("refused")
        assert ap.health.stream_requests["ATTITUDE"] == "50 Hz"
        await asyncio.sleep(0.2)
        n0 = ap.health.attitude_samples
        await asyncio.sleep(0.5)
        assert ap.health.attitude_samples - n0 >= 18  # ~25 expected at 50 Hz


@pytest.mark.parametrize("flavour", FLAVOURS, ids=lambda f: f.value)
async def test_vehicle_lands_on_the_pad_from_the_targets_it_is_sent(
    flavour: Flavour, backend: str
) -> None:
    model = ModelSettings(p0_ned_m=(0.0, 0.0, -0.8), gust_sigma_m_s=0.3, seed=3)
    vehicle = _vehicle(flavour, model=model, script=[Land(descent_m_s=1.2, wait_for_target_s=5.0)])
    pad = np.array([0.35, -0.25, 0.0])
    async with _linked(vehicle, backend) as (_, ap):
        while not vehicle.model.landed:
            await asyncio.sleep(0.05)  # 20 Hz, as a camera pipeline would
            t = min(ap.attitude.last_s or 0.0, ap.position.last_s or 0.0)
            truth = vehicle.truth_at(time.monotonic())
            try:
                ap.send_landing_target(TargetObservation(t, pad - truth.p_ned_m))
            except TargetNotSent:
                continue
        assert np.linalg.norm(vehicle.model.p[:2] - pad[:2]) < 0.1
        await _until(lambda: not vehicle.armed)  # disarms on touchdown, as autopilots do


async def test_streams_are_asked_for_again_after_a_reboot_while_they_were_asked_for(
    backend: str, monkeypatch: pytest.MonkeyPatch
) -> None:
    # The autopilot reboots (and forgets the intervals) just as the companion finishes
    # asking for them: the requests that it answered are void, and the link must ask again.
    # pymavlink: a heartbeat timeout well over the gaps of the default streams, so that
    # nothing but the reboot makes the link lost; MAVSDK: its own timeout (about 3 s).
    reboot_s = 2.0 if backend == "pymavlink" else 4.5
    async with _vehicle(Flavour.ARDUPILOT, reboot_s=reboot_s) as vehicle:
        ap: AnyAutopilot
        if backend == "pymavlink":
            conn = MavlinkConnection(vehicle.url, heartbeat_timeout_s=1.2)
            ap = MavlinkAutopilot(conn)
        else:
            ap = MavsdkAutopilot(vehicle.url)
        asking = ap._request_streams
        calls = 0

        async def asking_through_a_reboot() -> None:
            nonlocal calls
            calls += 1
            await asking()
            if calls == 1:
                vehicle.reboot()
                if backend == "pymavlink":
                    await _until(lambda: conn.state is LinkState.LOST, 5.0)
                    await _until(lambda: conn.state is LinkState.CONNECTED, 5.0)
                else:
                    await asyncio.sleep(3.6)  # lost by now; back about 1 s later

        monkeypatch.setattr(ap, "_request_streams", asking_through_a_reboot)
        async with ap:
            await _until(lambda: calls == 2, 15.0)
            await ap.wait_ready(5.0)
            await asyncio.sleep(1.0 if backend == "mavsdk" else 0.2)
            assert vehicle.boots == 1
            n0 = ap.health.attitude_samples
            await asyncio.sleep(0.5)
            assert ap.health.attitude_samples - n0 >= 18  # ~25 at 50 Hz; none without asking


async def test_streams_are_asked_for_again_after_a_reboot_too_short_to_lose_the_link() -> None:
    # Rebooted in less than the heartbeat timeout, the autopilot is never lost, but it has
    # forgotten the intervals: attitude stopped for good (0 samples in the 2 s after a 0.5 s
    # reboot). Its TIMESYNC answers, which go on, show its time going back.
    async with _vehicle(Flavour.ARDUPILOT, reboot_s=0.5) as vehicle:
        conn = MavlinkConnection(vehicle.url, heartbeat_timeout_s=3.0)
        async with MavlinkAutopilot(conn) as ap:
            await ap.wait_ready(5.0)
            await _until(lambda: ap.health.attitude_samples > 10)
            vehicle.reboot()
            await _until(lambda: vehicle.boots == 1)
            await _until(lambda: conn.stats.autopilot_reboots == 1)
            n0 = ap.health.attitude_samples
            await _until(lambda: ap.health.attitude_samples > n0 + 20)
            assert conn.stats.link_losses == 0


async def test_streams_are_asked_for_again_when_attitude_stops_with_the_link_up(
    backend: str,
) -> None:
    # The autopilot stops streaming with the link up (another component turned the streams
    # off; a request lost on a lossy link does the same): attitude stopped for good.
    vehicle = _vehicle(Flavour.ARDUPILOT)
    async with _linked(vehicle, backend, heartbeat_timeout_s=3.0) as (vehicle, ap):
        await _until(lambda: ap.health.attitude_samples > 10)
        vehicle.intervals_s.clear()
        await asyncio.sleep(0.3)  # what was on its way has come
        n0 = ap.health.attitude_samples
        await _until(lambda: ap.health.attitude_samples > n0 + 20, 5.0)
        assert ap.health.streams_asked_again == 1
        assert ap.link_state is LinkState.CONNECTED and vehicle.boots == 0
        await asyncio.sleep(1.5)
        assert ap.health.streams_asked_again == 1  # not again while samples come


async def test_mavsdk_streams_come_back_after_a_reboot_too_short_to_lose_the_link() -> None:
    # MAVSDK's link stays up through a 0.5 s reboot, and it shows no boot time but the
    # attitude's, which had stopped: attitude stopped for good
    async with (
        _vehicle(Flavour.ARDUPILOT, reboot_s=0.5) as vehicle,
        MavsdkAutopilot(vehicle.url) as ap,
    ):
        await ap.wait_ready(5.0)
        await _until(lambda: ap.health.attitude_samples > 10)
        vehicle.reboot()
        await _until(lambda: vehicle.boots == 1)
        n0 = ap.health.attitude_samples
        await _until(lambda: ap.health.attitude_samples > n0 + 20)
        assert ap.link_state is LinkState.CONNECTED and ap.health.streams_asked_again >= 1


def _free_udp_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


async def test_mavsdk_cancelled_while_adding_its_connection_frees_it() -> None:
    # MAVSDK adds the connection in a worker thread; cancelled there, the entry used to
    # leave MAVSDK running (its threads, and the bound port) until the process ended.
    port = _free_udp_port()
    ap = MavsdkAutopilot(f"udpin:127.0.0.1:{port}")

    async def run() -> None:
        async with ap:
            await asyncio.sleep(30)

    task = asyncio.create_task(run())
    await asyncio.sleep(0)  # entering: the connection is being added
    task.cancel()
    with pytest.raises(asyncio.CancelledError):
        await task
    assert ap.state is LinkState.UNOPENED
    await asyncio.sleep(0.3)  # a connection added after all would be bound by now
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("127.0.0.1", port))  # OSError (in use) while MAVSDK holds it


async def test_mavsdk_outside_its_async_with_or_before_an_autopilot() -> None:
    ap = MavsdkAutopilot(f"udpin:127.0.0.1:{_free_udp_port()}")  # nobody there
    with pytest.raises(LinkClosed):  # was AttributeError
        await ap.read_params(["PLND_ENABLED"])
    async with ap:
        # the sender task used to find no mavlink_direct plugin yet: AttributeError, and the
        # `async with` ended in an ExceptionGroup
        with pytest.raises(LinkNotReady):
            ap.send_raw("STATUSTEXT", {"severity": 6, "text": "hello"})
        with pytest.raises(LinkNotReady):
            await ap.read_params(["PLND_ENABLED"])
        await asyncio.sleep(0.2)
    with pytest.raises(LinkClosed):  # was queued for no one
        ap.send_raw("STATUSTEXT", {"severity": 6, "text": "hello"})
    with pytest.raises(LinkClosed):  # was a wait for ever
        await ap.wait_ready()
    with pytest.raises(RuntimeError, match="entered once"):
        await ap.__aenter__()


async def test_wait_ready_ends_when_the_autopilot_closes(backend: str) -> None:
    # pymavlink: the autopilot answers no command, so the stream requests never end;
    # MAVSDK: no autopilot at all. wait_ready() used to wait for ever.
    async with SimVehicle(ignore_commands=10**6) as vehicle:
        ap: AnyAutopilot
        if backend == "pymavlink":
            ap = MavlinkAutopilot(MavlinkConnection(vehicle.url), request_timeout_s=5.0)
        else:
            ap = MavsdkAutopilot(f"udpin:127.0.0.1:{_free_udp_port()}")
        async with ap:
            waiting = asyncio.create_task(ap.wait_ready())
            await asyncio.sleep(0.3)
            assert not waiting.done()
        async with asyncio.timeout(2.0):
            with pytest.raises(LinkClosed):
                await waiting


# In a child process: a regression hangs that process for good, not the test run.
_MAVSDK_EXIT_DURING_A_CALL = """
import asyncio, threading
from companion.link.mavlink import Flavour
from companion.link.mavsdk_backend import MavsdkAutopilot
from companion.sim.vehicle import SimVehicle

async def main():
    async with SimVehicle(Flavour.ARDUPILOT, params={"PLND_ENABLED": 1.0}) as vehicle:
        async with MavsdkAutopilot(vehicle.url) as ap:
            await ap.wait_ready(8.0)
            reading = asyncio.create_task(ap.read_params(["NO_SUCH_PARAM"], timeout_s=5.0))
            await asyncio.sleep(0.3)
            reading.cancel()  # its MAVSDK call goes on in a thread, retrying for seconds
            try:
                await reading
            except asyncio.CancelledError:
                pass
        # left while that call was still running: MAVSDK was destroyed under it

asyncio.run(main())
print("exited", [t.name for t in threading.enumerate()])
"""


def test_leaving_the_mavsdk_backend_during_a_call_waits_it_out_and_exits() -> None:
    # the process could not be stopped even by a second Ctrl-C: only SIGKILL
    import subprocess
    import sys

    done = subprocess.run(
        [sys.executable, "-c", _MAVSDK_EXIT_DURING_A_CALL],
        capture_output=True,
        text=True,
        timeout=60,
    )
    assert done.returncode == 0, done.stderr[-2000:]
    assert "exited ['MainThread']" in done.stdout


def test_mavsdk_distance_readings_without_a_field_are_passed_over() -> None:
    # a reading without min_distance raised KeyError out of the reader: the task group, and
    # with it the link, went down
    from types import SimpleNamespace

    from companion.link.mavsdk_backend import _DISTANCE_FIELDS, _fields

    full = {"time_boot_ms": 1, "orientation": 25, "min_distance": 10, "max_distance": 4000}
    full["current_distance"] = 120
    assert _fields(SimpleNamespace(fields_json=json.dumps(full)), _DISTANCE_FIELDS) == full
    for key in full:
        partial = {k: v for k, v in full.items() if k != key}
        assert _fields(SimpleNamespace(fields_json=json.dumps(partial)), _DISTANCE_FIELDS) is None
    for text in ("[1, 2]", "not json", "null"):
        assert _fields(SimpleNamespace(fields_json=text), _DISTANCE_FIELDS) is None


@pytest.mark.parametrize(
    ("setting", "says"),
    [
        ({"target_system": 3}, "autopilot.target_system: supported by the pymavlink backend only"),
        ({"signing_key_file": "link.key"}, "autopilot.signing_key_file: supported by the pymav"),
        ({"heartbeat_timeout_s": 10.0}, r"heartbeat_timeout_s: .*; 10 is supported by the pymav"),
    ],
)
def test_mavsdk_refuses_settings_of_a_pymavlink_configuration_it_cannot_keep(
    setting: dict[str, Any], says: str
) -> None:
    # a configuration validated for the pymavlink backend, handed to the MAVSDK one: its
    # heartbeat timeout was silently MAVSDK's own
    from companion.config import AutopilotConfig
    from companion.link.autopilot import AutopilotError

    config = AutopilotConfig(url="udpin:127.0.0.1:14550", **setting)
    with pytest.raises(AutopilotError, match=says):
        MavsdkAutopilot.from_config(config)
    assert MavsdkAutopilot.from_config(AutopilotConfig(heartbeat_timeout_s=3.0)) is not None


async def _lockstep(clock: ManualClock, seconds: float, step_s: float = 0.05) -> None:
    # the vehicle and the link share a ManualClock; real UDP between them on loopback, each
    # step given a little real time to cross
    for _ in range(round(seconds / step_s)):
        clock.advance(step_s)
        await asyncio.sleep(0.002)


@asynccontextmanager
async def _lockstep_link(vehicle: SimVehicle) -> AsyncIterator[MavlinkAutopilot]:
    async with vehicle:
        conn = MavlinkConnection(vehicle.url, heartbeat_timeout_s=3.0, clock=vehicle.clock)
        async with MavlinkAutopilot(conn) as ap:
            await _lockstep(vehicle.clock, 3.0)
            assert ap.link_state is LinkState.CONNECTED and ap.link.timesync.synced
            yield ap


def _stamps_true(ap: MavlinkAutopilot, vehicle: SimVehicle) -> bool:
    # the newest attitude sample mapped onto our clock where the vehicle stamped it
    last = ap.attitude.last_s
    sent_s = vehicle.stamped_s[dialect.MAVLINK_MSG_ID_ATTITUDE_QUATERNION]
    return last is not None and min(abs(t - last) for t in list(sent_s)[-20:]) < 0.001


@pytest.mark.parametrize("flavour", FLAVOURS, ids=lambda f: f.value)
async def test_a_companion_started_after_the_wrap_takes_the_wrap_count_from_timesync(
    flavour: Flavour,
) -> None:
    # The companion (re)started while the autopilot had been up 49.7 days and an hour: its
    # time_boot_ms had wrapped where nothing here saw it, and every stamp was 49.7 days
    # early (no target sent again). TIMESYNC's 64-bit tc1 says how often it wrapped.
    vehicle = _vehicle(flavour, clock=ManualClock(100.0), clock_offset_s=BOOT_MS_WRAP_S + 3600)
    async with _lockstep_link(vehicle) as ap:
        assert ap.link.boot_time.wraps == 1
        assert _stamps_true(ap, vehicle)
        assert ap.link.stats.autopilot_reboots == 0


async def test_a_link_down_across_the_wrap_is_no_reboot() -> None:
    # Silent for 120 s across the wrap (out of radio range): the step back was taken for a
    # reboot (outside the 60 s window around the wrap) and the stamps were 49.7 days early.
    vehicle = _vehicle(
        Flavour.ARDUPILOT, clock=ManualClock(100.0), clock_offset_s=BOOT_MS_WRAP_S - 70
    )
    async with _lockstep_link(vehicle) as ap:
        assert ap.link.boot_time.wraps == 0
        vehicle.silent = True
        await _lockstep(vehicle.clock, 120.0)
        assert ap.link_state is LinkState.LOST
        vehicle.silent = False
        await _lockstep(vehicle.clock, 5.0)
        assert ap.link_state is LinkState.CONNECTED
        assert ap.link.boot_time.wraps == 1
        assert ap.link.stats.autopilot_reboots == 0
        assert _stamps_true(ap, vehicle)


async def test_a_reboot_during_an_outage_longer_than_the_uptime_is_seen() -> None:
    # Up 10 s, then down 40 s and booted again: its new stamps (40 s on) are past the old
    # ones, so no step back; the clock sync was off by 30 s until three answers disagreed,
    # and then reset quietly (no reboot counted, the streams not asked again).
    vehicle = _vehicle(
        Flavour.ARDUPILOT, clock=ManualClock(100.0), clock_offset_s=7.0, reboot_s=40.0
    )
    async with _lockstep_link(vehicle) as ap:
        vehicle.reboot()
        await _lockstep(vehicle.clock, 45.0)
        assert ap.link_state is LinkState.CONNECTED
        assert ap.link.stats.autopilot_reboots == 1
        uptime_s = vehicle.autopilot_time_s(vehicle.clock.now_s())
        assert ap.link.boot_time.last_s == pytest.approx(uptime_s, abs=0.5)
        assert _stamps_true(ap, vehicle)
