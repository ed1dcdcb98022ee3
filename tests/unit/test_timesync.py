"""TimeSync: offset and drift from TIMESYNC round trips, in simulated time (no sleeping)."""

from __future__ import annotations

import numpy as np
import pytest

from companion.clock import BOOT_MS_WRAP_S, BootTime, TimeSync, TimeSyncUnavailable
from tests.conftest import SHARED_DATA


def _exchange(
    sync: TimeSync,
    rng: np.random.Generator,
    *,
    offset_s: float,
    drift_ppm: float,
    jitter_s: float,
    duration_s: float,
    rate_hz: float = 10.0,
    outlier_fraction: float = 0.0,
) -> list[float]:
    """Runs round trips for `duration_s`; returns each raw midpoint estimate's error (s)."""

    def remote(t_local: float) -> float:
        return offset_s + t_local * (1.0 + drift_ppm * 1e-6)

    raw_errors = []
    t = 0.0
    while t < duration_s:
        up = 0.0002 + rng.uniform(0.0, jitter_s)
        down = 0.0002 + rng.uniform(0.0, jitter_s)
        if rng.uniform() < outlier_fraction:
            down += rng.uniform(0.05, 0.3)  # a delayed packet (scheduling, a busy link)
        t_remote = remote(t + up)
        t_back = t + up + down
        sync.add_round_trip(t, t_remote, t_back)
        raw_errors.append(
            (t_remote - 0.5 * (t + t_back)) - (remote(0.5 * (t + t_back)) - 0.5 * (t + t_back))
        )
        t += 1.0 / rate_hz
    return raw_errors


@pytest.mark.parametrize("seed", range(20))
def test_offset_drift_jitter_within_1ms_after_10s(seed: int) -> None:
    rng = np.random.default_rng(seed)
    offset_s = -1234.5678 + rng.uniform(-100, 100)
    drift_ppm = 50.0 if seed % 2 else -50.0
    sync = TimeSync()
    raw = _exchange(
        sync,
        rng,
        offset_s=offset_s,
        drift_ppm=drift_ppm,
        jitter_s=0.005,
        duration_s=10.0,
        outlier_fraction=0.05,
    )
    # The raw samples are worse than 1 ms, so the bound below says something.
    assert max(abs(e) for e in raw) > 0.001
    t_now = 10.0
    true_remote = offset_s + t_now * (1.0 + drift_ppm * 1e-6)
    assert abs(sync.to_local(true_remote) - t_now) < 0.001
    assert abs(sync.to_remote(t_now) - true_remote) < 0.001
    # A stamp from a second ago maps right too (attitude samples are slightly old).
    true_remote_past = offset_s + (t_now - 1.0) * (1.0 + drift_ppm * 1e-6)
    assert abs(sync.to_local(true_remote_past) - (t_now - 1.0)) < 0.001
    assert sync.synced


def test_drift_is_measured_over_a_long_window() -> None:
    rng = np.random.default_rng(1)
    sync = TimeSync()
    _exchange(sync, rng, offset_s=5.0, drift_ppm=50.0, jitter_s=0.001, duration_s=30.0)
    assert sync.drift_ppm == pytest.approx(50.0, abs=15.0)


def test_a_simulators_clock_is_followed() -> None:
    # SITL's time runs at the simulation's pace: the recorded PX4 SITL run was 6.7 % slow of
    # the wall clock, varying by 2 % over seconds. With the drift bound of 1000 ppm and the 30 s
    # window of before, the mapping was 0.27 s off (median) here.
    rng = np.random.default_rng(4)
    sync = TimeSync()
    remote, errors = 100.0, []
    for k in range(900):  # 5 Hz for 3 minutes
        t = 0.2 * k
        remote += 0.2 * (1.0 - 0.067 + 0.02 * np.sin(2 * np.pi * t / 60.0))
        up, down = 0.001 + rng.exponential(0.002), 0.001 + rng.exponential(0.002)
        if k > 100:
            errors.append(abs(sync.to_local(remote) - (t + up)))
        sync.add_round_trip(t, remote, t + up + down)
    assert np.median(errors) < 0.02 and max(errors) < 0.05
    assert sync.resets == 0  # a clock that runs slow is not taken for a restart


@pytest.mark.skipif(
    not (SHARED_DATA / "px4" / "precland_companion.tlog").is_file(),
    reason="../shared/data/px4 absent",
)
def test_the_recorded_px4_sitl_clock_is_followed() -> None:
    # PX4 asked, the companion answered: PX4's time at its request against the companion's
    # at the answer, fed as round trips as long as the recorded answer delay, both ways
    from companion.link.mavlink import MavlinkCodec
    from companion.link.tlog import read_tlog

    codec, asked, pairs = MavlinkCodec(250, 250), {}, []
    for rec in read_tlog(SHARED_DATA / "px4" / "precland_companion.tlog"):
        for m in codec.decode(rec.frame):
            if m.get_type() != "TIMESYNC":
                continue
            if m.get_srcComponent() == 1:
                asked[m.ts1] = rec.t_unix_s
            elif m.ts1 in asked:
                pairs.append((m.ts1 * 1e-9, rec.t_unix_s, rec.t_unix_s - asked[m.ts1] + 5e-5))
        codec.reset()
    assert len(pairs) > 500
    sync, errors = TimeSync(), []
    for k, (remote, local, delay) in enumerate(pairs):
        if k > 50:
            errors.append(abs(sync.to_local(remote) - local))
        sync.add_round_trip(local - delay, remote, local + delay)
    # 0.26 s with the bound and window before
    assert np.median(errors) < 0.04 and sync.resets == 0


def test_unavailable_before_any_observation() -> None:
    with pytest.raises(TimeSyncUnavailable):
        TimeSync().to_local(1.0)


def test_one_way_observations_give_the_least_delayed_bound() -> None:
    sync = TimeSync()
    for i, delay in enumerate([0.02, 0.004, 0.03, 0.002, 0.05]):
        t_remote = 100.0 + 0.02 * i
        sync.add_one_way(t_remote, t_remote - 100.0 + 7.0 + delay)
    assert not sync.synced
    # offset remote - local = 93.0 - min delay (0.002)
    assert sync.to_local(150.0) == pytest.approx(150.0 - 93.0 + 0.002, abs=1e-9)


def test_remote_restart_resets_after_three_jumps() -> None:
    sync = TimeSync()
    for i in range(20):
        t = 0.1 * i
        sync.add_round_trip(t, t + 50.0 + 0.001, t + 0.002)
    assert sync.to_local(51.0) == pytest.approx(1.0, abs=1e-3)
    # one wild sample is ignored
    assert not sync.add_round_trip(2.1, 3.0, 2.102)
    assert sync.to_local(51.0) == pytest.approx(1.0, abs=1e-3)
    # the remote rebooted: its clock now reads ~0 at local 2.2 s
    for i in range(3):
        t = 2.2 + 0.1 * i
        sync.add_round_trip(t, 0.001 + 0.1 * i, t + 0.002)
    assert sync.resets == 1
    assert sync.to_local(0.0) == pytest.approx(2.2, abs=2e-3)


def test_replies_held_up_by_the_link_are_no_restart() -> None:
    # A radio that holds the answers back 1.2 s: each reply's offset is off by half its round
    # trip (0.6 s, over jump_s), three in a row reset the fit and it took the late one,
    # stamps 0.6 s in the future. A reply bounds the offset only to half its round trip.
    sync = TimeSync()
    for i in range(40):
        t = 0.1 * i
        sync.add_round_trip(t, t + 50.001, t + 0.002)
    for i in range(5):
        t = 4.0 + 0.1 * i
        assert sync.add_round_trip(t, t + 50.0, t + 1.2)  # stamped on arrival, answer late
    assert sync.resets == 0 and sync.rejected == 0
    assert sync.to_local(55.0) == pytest.approx(5.0 - 0.001, abs=1e-3)
    # a restart still shows, however slow its answers
    for i in range(3):
        t = 5.0 + 0.1 * i
        sync.add_round_trip(t, 0.5 + 0.1 * i, t + 1.2)
    assert sync.resets == 1


# --- the autopilot's uint32 boot time ---------------------------------------------------


def test_boot_time_unwraps_the_uint32_milliseconds() -> None:
    wrap_ms = 2**32
    boot = BootTime()
    assert boot.observe(wrap_ms - 20) == (pytest.approx(BOOT_MS_WRAP_S - 0.02), False)
    assert boot.observe(10) == (pytest.approx(BOOT_MS_WRAP_S + 0.01), False)  # wrapped
    # a message stamped just before the wrap and read after it
    assert boot.seconds(wrap_ms - 5) == pytest.approx(BOOT_MS_WRAP_S - 0.005)
    assert boot.observe(2000) == (pytest.approx(BOOT_MS_WRAP_S + 2.0), False)
    assert boot.wraps == 1
    # a reboot after the wrap: back to the raw field
    assert boot.observe(300) == (pytest.approx(0.3), True)
    assert boot.wraps == 0
    assert boot.seconds(400) == pytest.approx(0.4)


def test_boot_time_tells_a_reboot_from_a_wrap() -> None:
    boot = BootTime()
    boot.observe(3_000_000_000)  # 34.7 days up: far from the wrap
    assert boot.observe(1500) == (pytest.approx(1.5), True)
    boot.observe(2**32 - 120_000)  # two minutes before the wrap, then a reboot
    assert boot.observe(500)[1]
    boot.observe(10_000)
    assert boot.observe(9_500) == (pytest.approx(9.5), False)  # under a second back: jitter


async def test_a_manual_clock_sleeps_on_its_own_time() -> None:
    import asyncio
    import threading

    from companion.clock import ManualClock

    clock = ManualClock(10.0)
    woke: list[float] = []

    async def sleeper(dt_s: float) -> None:
        await clock.sleep(dt_s)
        woke.append(clock.now_s())

    tasks = [asyncio.create_task(sleeper(dt)) for dt in (2.0, 1.0, 5.0)]
    await asyncio.sleep(0.05)
    assert woke == []  # the machine's time passing moves nothing
    clock.advance(1.5)
    await asyncio.sleep(0.01)
    assert woke == [11.5]
    # moved from another thread (an emulated sensor's), woken through the loop
    mover = threading.Thread(target=clock.set, args=(16.0,))
    mover.start()
    mover.join()
    await asyncio.wait_for(asyncio.gather(*tasks), 1.0)
    assert sorted(woke) == [11.5, 16.0, 16.0]


def test_a_cancelled_sleep_leaves_nothing_behind() -> None:
    import asyncio

    from companion.clock import ManualClock

    clock = ManualClock()

    async def cancelled() -> None:
        task = asyncio.create_task(clock.sleep(1.0))
        await asyncio.sleep(0)
        task.cancel()

    asyncio.run(cancelled())
    clock.advance(2.0)  # its loop closed: raised RuntimeError("Event loop is closed")
    assert clock.now_s() == 2.0


def test_boot_time_takes_the_wrap_count_from_a_full_time_since_boot() -> None:
    # A companion started 49.7 days and an hour into the autopilot's uptime has seen no wrap:
    # TIMESYNC's 64-bit tc1 says it happened.
    boot = BootTime()
    assert boot.observe(3_600_000) == (pytest.approx(3600.0), False)
    assert not boot.observe_since_boot(BOOT_MS_WRAP_S + 3600.05)
    assert boot.wraps == 1
    assert boot.observe(3_600_100) == (pytest.approx(BOOT_MS_WRAP_S + 3600.1), False)
    # a stamp just past the wrap came before an answer stamped just before it
    late = BootTime()
    late.observe(2**32 - 100)
    late.observe(50)
    assert late.wraps == 1
    assert not late.observe_since_boot(BOOT_MS_WRAP_S - 0.02)
    assert late.wraps == 1 and late.seconds(60) == pytest.approx(BOOT_MS_WRAP_S + 0.06)
    # and where it goes back, the autopilot rebooted
    assert late.observe_since_boot(12.0)
    assert (late.wraps, late.last_s) == (0, 12.0)


def test_boot_time_takes_a_long_outage_across_the_wrap_for_a_wrap_where_expected() -> None:
    # Silent 120 s across the wrap: the step back is outside the 60 s window either side
    boot = BootTime()
    boot.observe(2**32 - 70_000)
    assert boot.observe(50_000, expected_s=BOOT_MS_WRAP_S + 50.3, tolerance_s=1.0) == (
        pytest.approx(BOOT_MS_WRAP_S + 50.0),
        False,
    )
    assert boot.wraps == 1
    # the same step with no clock sync to say where it should be: a reboot, as before
    guess = BootTime()
    guess.observe(2**32 - 70_000)
    assert guess.observe(50_000) == (pytest.approx(50.0), True)
    # a reboot during it: its stamps are far from where the sync expects a wrapped clock
    rebooted = BootTime()
    rebooted.observe(2**32 - 70_000)
    assert rebooted.observe(30_000, expected_s=BOOT_MS_WRAP_S + 50.3, tolerance_s=1.0)[1]
