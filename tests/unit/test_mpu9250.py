"""link.mpu9250: the real driver against the emulated MPU9250 + AK8963, on simulated time.

Only the bus is emulated (`EmulatedBus`, smbus2-shaped); the driver, the async source, the
calibration walkthrough and the fusion are the real code.
"""

from __future__ import annotations

import asyncio
import contextlib
import itertools
import math
import threading
import tomllib
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from companion.clock import ManualClock, MonotonicClock
from companion.commands.imu_cmd import CalibrationWalkthrough, Rig, attitude_errors, emulated_rig
from companion.config import Config, ConfigError, Mpu9250Config, load_config
from companion.estimation.ahrs import ImuCalibration, ImuSample
from companion.link import mpu9250 as drv
from companion.link.mpu9250 import (
    BusError,
    DataTimeoutError,
    I2cAdapter,
    Mpu9250,
    Mpu9250Source,
    ProbeError,
    SourceStopped,
    StuckDataError,
)
from companion.link.mpu9250_emulator import (
    Angle,
    EmulatedBus,
    EulerMotion,
    Faults,
    SensorErrors,
    still,
    varied_motion,
)

REPO = Path(__file__).resolve().parents[2]
G = 9.80665


def _driver(
    config: Mpu9250Config | None = None,
    motion: Any = None,
    errors: SensorErrors | None = None,
    faults: Faults | None = None,
) -> tuple[Mpu9250, EmulatedBus, ManualClock]:
    config = config or Mpu9250Config()
    clock = ManualClock()
    bus = EmulatedBus(
        motion or still(),
        clock,
        address=config.address,
        board_to_body=drv.board_to_body(config),
        errors=errors or SensorErrors.perfect(),
        faults=faults,
    )
    return Mpu9250(I2cAdapter(bus, config.bus), config, clock, sleep=clock.advance), bus, clock


# --- probe and configuration ---------------------------------------------------------------


@pytest.mark.parametrize(("who", "chip"), [(0x71, "MPU9250"), (0x73, "MPU9255")])
def test_probe_accepts_both_chips(who: int, chip: str) -> None:
    d, _, _ = _driver(faults=Faults(who_am_i=who))
    d.open()
    assert d.chip == chip
    assert d.has_magnetometer


@pytest.mark.parametrize("who", [0x68, 0x70, 0x00, 0xFF])
def test_wrong_who_am_i_names_bus_address_and_value(who: int) -> None:
    d, _, _ = _driver(Mpu9250Config(bus=3, address=0x69), faults=Faults(who_am_i=who))
    with pytest.raises(ProbeError) as info:
        d.open()
    message = str(info.value)
    assert "bus 3" in message and "0x69" in message and f"0x{who:02X}" in message
    assert info.value.value == who


def test_nothing_at_the_address_is_a_bus_error_not_an_oserror() -> None:
    d, _, _ = _driver(faults=Faults(absent=True))
    with pytest.raises(BusError) as info:
        d.open()
    assert "NACK" in str(info.value) and "0x68" in str(info.value)
    assert info.value.register == drv.WHO_AM_I
    assert isinstance(info.value.__cause__, OSError)
    assert d.i2c.errors == 1


def test_missing_magnetometer_is_a_bus_error_naming_its_address() -> None:
    d, _, _ = _driver(faults=Faults(mag_absent=True))
    with pytest.raises(BusError, match="0x0C"):
        d.open()
    d2, _, _ = _driver(Mpu9250Config(use_magnetometer=False), faults=Faults(mag_absent=True))
    d2.open()
    assert not d2.has_magnetometer
    assert d2.read_sample().mag_board_ut is None


@pytest.mark.parametrize(
    ("gyro", "accel", "rate"), [(250, 2, 100), (500, 4, 200), (1000, 8, 500), (2000, 16, 1000)]
)
def test_configuration_reaches_the_chip(gyro: Any, accel: Any, rate: int) -> None:
    dlpf = 41 if rate == 100 else 92
    config = Mpu9250Config(
        gyro_range_dps=gyro, accel_range_g=accel, sample_rate_hz=rate, dlpf_bandwidth_hz=dlpf
    )
    d, bus, _ = _driver(config)
    d.open()
    assert (bus.gyro_range_dps, bus.accel_range_g) == (gyro, accel)
    assert bus.sample_rate_hz == pytest.approx(rate)
    samples = [d.read_sample() for _ in range(50)]
    periods = np.diff([s.t_s for s in samples])
    assert np.mean(periods) == pytest.approx(1.0 / rate, rel=0.01)


def test_si_conversion_uses_the_configured_range() -> None:
    """Level, board flat (components up): +1 g on board z, and the same yaw rate in rad/s
    whichever range it is read in."""
    spin = EulerMotion(yaw=Angle(0.0, math.radians(100.0)))
    readings = []
    for gyro_range, accel_range in ((250, 2), (2000, 16)):
        d, _, _ = _driver(
            Mpu9250Config(gyro_range_dps=gyro_range, accel_range_g=accel_range), motion=spin
        )
        d.open()
        s = np.mean([d.read_sample().accel_board_m_s2 for _ in range(20)], axis=0)
        g = np.mean([d.read_sample().gyro_board_rad_s for _ in range(20)], axis=0)
        readings.append((s, g))
    for accel, gyro in readings:
        assert np.allclose(accel, [0.0, 0.0, G], atol=0.02)
        # Body yaw rate +100 deg/s is board z -100 deg/s (board z is body up).
        assert np.allclose(gyro, [0.0, 0.0, -math.radians(100.0)], atol=math.radians(0.1))


def test_temperature_is_converted() -> None:
    d, bus, clock = _driver()
    d.open()
    s = d.read_sample()
    assert s.temperature_c == pytest.approx(bus.temperature_c(clock.now_s()), abs=0.01)


def test_saturation_is_flagged_and_counted() -> None:
    fast = EulerMotion(roll=Angle(0.0, math.radians(300.0)))
    d, _, _ = _driver(Mpu9250Config(gyro_range_dps=250), motion=fast)
    d.open()
    s = d.read_sample()
    assert s.saturated
    assert d.health.saturated_samples == 1
    d2, _, _ = _driver(Mpu9250Config(gyro_range_dps=500), motion=fast)
    d2.open()
    assert not d2.read_sample().saturated


def test_magnetometer_sensitivity_adjustment_and_axes() -> None:
    """The emulated AK8963 has factory ASA values far from 128 and its own axes; the driver
    must undo both to get the field in board axes."""
    rotation = Rotation.from_euler("ZYX", [35, 10, -5], degrees=True)
    hold = still(-5, 10, 35)
    errors = SensorErrors.perfect()
    d, _, _ = _driver(motion=hold, errors=errors)
    d.open()
    assert np.allclose(d.mag_adjust, [(a - 128) / 256 + 1 for a in errors.asa])
    mags = [m for m in (d.read_sample().mag_board_ut for _ in range(30)) if m is not None]
    assert len(mags) >= 25
    mounting = drv.board_to_body(Mpu9250Config())
    expected = mounting.inv().apply(rotation.inv().apply(errors.mag_field_ned_ut))
    assert np.allclose(np.mean(mags, axis=0), expected, atol=0.2)


def test_magnetic_overflow_drops_the_reading() -> None:
    d, _, _ = _driver(faults=Faults(mag_overflow=True))
    d.open()
    # a second of it (100 samples): the chip answers, with HOFL set, so it is not silent
    samples = [d.read_sample() for _ in range(100)]
    assert all(s.mag_board_ut is None for s in samples)
    assert d.health.mag_overflows >= 99
    assert d.health.mag_samples == 0


def test_stuck_registers_are_detected() -> None:
    d, bus, _ = _driver(Mpu9250Config(stuck_samples=10), motion=varied_motion())
    d.open()
    for _ in range(20):
        d.read_sample()
    bus.faults.stuck = True
    with pytest.raises(StuckDataError, match="stuck"):
        for _ in range(20):
            d.read_sample()
    assert d.health.stuck_events == 1


def test_data_ready_that_never_comes_times_out() -> None:
    d, bus, clock = _driver(Mpu9250Config(data_timeout_s=0.2))
    d.open()
    d.read_sample()
    bus.faults.data_ready_never = True
    before = clock.now_s()
    with pytest.raises(DataTimeoutError, match="no new sample"):
        d.read_sample()
    assert 0.2 <= clock.now_s() - before < 0.3
    assert d.health.data_timeouts == 1


def test_timeouts_on_the_bus_are_bus_errors() -> None:
    d, bus, _ = _driver()
    d.open()
    bus.faults.timeout = True
    with pytest.raises(BusError, match="timeout"):
        d.read_sample()


# --- the async source ----------------------------------------------------------------------


async def _take(source: Mpu9250Source, n: int) -> list[ImuSample]:
    out: list[ImuSample] = []
    async with contextlib.aclosing(aiter(source)) as stream:
        async for sample in stream:
            out.append(sample)
            if len(out) >= n:
                break
    return out


def _source(config: Mpu9250Config, bus: EmulatedBus, clock: ManualClock) -> Mpu9250Source:
    return Mpu9250Source(config, lambda: bus, clock, sleep=clock.advance, backpressure=True)


def _bus(config: Mpu9250Config, faults: Faults | None = None) -> tuple[EmulatedBus, ManualClock]:
    clock = ManualClock()
    bus = EmulatedBus(
        varied_motion(), clock, board_to_body=drv.board_to_body(config), faults=faults
    )
    return bus, clock


async def test_source_yields_samples_at_the_imu_rate() -> None:
    config = Mpu9250Config(sample_rate_hz=200, dlpf_bandwidth_hz=92)
    bus, clock = _bus(config)
    async with _source(config, bus, clock) as source:
        samples = await _take(source, 400)
        health = source.health
    periods = np.diff([s.t_s for s in samples])
    assert np.all(periods > 0)
    assert np.median(periods) == pytest.approx(0.005, rel=0.02)
    assert health.samples >= 400 and health.bus_errors == 0 and health.dropped == 0
    assert bus.closed


async def test_source_cannot_be_reused() -> None:
    config = Mpu9250Config()
    bus, clock = _bus(config)
    source = _source(config, bus, clock)
    async with source:
        await _take(source, 5)
    with pytest.raises(RuntimeError, match="closed"):
        async with source:
            pass


async def test_transient_nacks_are_retried_and_counted() -> None:
    config = Mpu9250Config(max_consecutive_errors=5)
    bus, clock = _bus(config)
    async with _source(config, bus, clock) as source:
        bus.at(0.5, lambda f: setattr(f, "nack_next", 3))
        samples = await _take(source, 100)
        health = source.health
    assert len(samples) == 100
    assert health.bus_errors == 3 and health.reinits == 0
    assert health.last_error is not None and "NACK" in health.last_error


async def test_many_failures_reinitialise_the_chip() -> None:
    config = Mpu9250Config(max_consecutive_errors=3, max_reinits=2)
    bus, clock = _bus(config)
    async with _source(config, bus, clock) as source:
        # three failed reads in a row, then the bus is fine
        bus.at(0.5, lambda f: setattr(f, "nack_next", 3))
        samples = await _take(source, 100)
        health = source.health
    assert len(samples) == 100
    assert health.reinits == 1 and health.bus_errors == 3


async def test_rare_glitches_each_cured_by_a_reset_never_stop_the_source() -> None:
    # max_reinits counted over the source's whole life: a burst of NACKs every few seconds,
    # each cured by one reset, stopped a service at the fourth with "3 re-initialisations
    # did not help". The budget is for resets in a row with no good second after them.
    config = Mpu9250Config(max_consecutive_errors=3, max_reinits=2)
    bus, clock = _bus(config)
    async with _source(config, bus, clock) as source:
        for t_s in (0.5, 2.5, 4.5, 6.5, 8.5):
            bus.at(t_s, lambda f: setattr(f, "nack_next", 3))
        samples = await _take(source, 1000)  # 10 s at 100 Hz
        health = source.health
    assert len(samples) == 1000
    assert health.reinits == 5 and health.bus_errors == 15


@pytest.mark.parametrize("fault", ["locked", "absent_at_reinit"])
async def test_a_silent_magnetometer_is_cured_by_a_reset(fault: str) -> None:
    # locked: a read that never reached ST2 leaves the real AK8963's data protected, so it
    # never reports data-ready again; absent_at_reinit: it did not answer while the chip was
    # set up again after failed reads. Either way the readings went on without it, for good.
    config = Mpu9250Config(max_consecutive_errors=3, max_reinits=3)
    bus, clock = _bus(config)
    async with _source(config, bus, clock) as source:
        if fault == "locked":
            bus.at(0.5, lambda f: setattr(f, "mag_locked", True))
        else:
            bus.at(0.5, lambda f: (setattr(f, "nack_next", 3), setattr(f, "mag_absent", True)))
            bus.at(0.7, lambda f: setattr(f, "mag_absent", False))
        samples = await _take(source, 300)  # 3 s at 100 Hz
        health = source.health
    late = [s for s in samples if s.t_s > samples[0].t_s + 2.0]
    assert late and all(s.mag_board_ut is not None for s in late)
    assert health.reinits >= 1
    assert health.last_error is not None


async def test_stuck_data_is_cured_by_a_reset() -> None:
    config = Mpu9250Config(stuck_samples=10)
    bus, clock = _bus(config, Faults(stuck_until_reset=True))
    async with _source(config, bus, clock) as source:
        bus.at(0.5, lambda f: setattr(f, "stuck", True))
        samples = await _take(source, 150)
        health = source.health
    assert health.stuck_events == 1 and health.reinits == 1
    raws = {s.accel_board_m_s2.tobytes() for s in samples[-50:]}
    assert len(raws) == 50  # moving again


async def test_permanently_stuck_data_stops_the_source_with_a_reason() -> None:
    config = Mpu9250Config(stuck_samples=10, max_reinits=2)
    bus, clock = _bus(config, Faults(stuck_until_reset=False))
    async with _source(config, bus, clock) as source:
        bus.at(0.5, lambda f: setattr(f, "stuck", True))
        with pytest.raises(SourceStopped) as info:
            await _take(source, 1000)
    assert isinstance(info.value.last_error, StuckDataError)
    assert "re-initialisations in a row did not help" in info.value.reason
    assert info.value.health.reinits == 2


async def test_unplugged_chip_stops_the_source_with_a_reason() -> None:
    config = Mpu9250Config(max_consecutive_errors=4, max_reinits=1)
    bus, clock = _bus(config)
    async with _source(config, bus, clock) as source:
        bus.at(0.5, lambda f: setattr(f, "absent", True))
        with pytest.raises(SourceStopped) as info:
            await _take(source, 1000)
    assert isinstance(info.value.last_error, BusError)
    assert "NACK" in str(info.value)
    assert info.value.health.bus_errors >= 4


async def test_wrong_chip_fails_on_entry() -> None:
    config = Mpu9250Config()
    bus, clock = _bus(config, Faults(who_am_i=0x68))
    with pytest.raises(ProbeError, match="0x68"):
        async with _source(config, bus, clock):
            pass
    assert bus.closed


async def test_without_backpressure_a_slow_consumer_drops_samples() -> None:
    config = Mpu9250Config()
    bus, clock = _bus(config)
    source = Mpu9250Source(config, lambda: bus, clock, sleep=clock.advance, queue_size=8)
    async with source:
        await asyncio.sleep(0.3)  # the reader runs on simulated time, far ahead
        samples = await _take(source, 8)
        health = source.health
    assert len(samples) == 8
    assert health.dropped > 0


# --- leaving the source, whatever happens ---------------------------------------------------


class _GatedSleep:
    """The driver's sleep on simulated time, except that the reset wait (`RESET_WAIT_S`, while
    the worker thread opens the chip) holds until the test releases it."""

    def __init__(self, clock: ManualClock) -> None:
        self.clock = clock
        self.entered = threading.Event()
        self.release = threading.Event()

    def __call__(self, dt_s: float) -> None:
        if dt_s == drv.RESET_WAIT_S and not self.release.is_set():
            self.entered.set()
            self.release.wait(5.0)
        self.clock.advance(dt_s)


def _closed_and_asleep(bus: EmulatedBus) -> tuple[bool, bool, int]:
    return bus.closed, bus.asleep, bus.mag_mode


@pytest.mark.parametrize("cancellations", [1, 2])
async def test_a_cancelled_entry_closes_the_bus_and_puts_the_chip_to_sleep(
    cancellations: int,
) -> None:
    """Cancelled while the worker thread resets the chip (a service shutting down as it
    starts): the exception still comes out, and only once the chip is shut and the bus
    closed, not while the thread goes on to open it for no one."""
    config = Mpu9250Config()
    bus, clock = _bus(config)
    gate = _GatedSleep(clock)
    source = Mpu9250Source(config, lambda: bus, clock, sleep=gate, backpressure=True)

    async def user() -> None:
        async with source:
            await asyncio.sleep(10)

    task = asyncio.create_task(user())
    assert await asyncio.to_thread(gate.entered.wait, 5.0)
    for _ in range(cancellations):
        task.cancel()
        for _ in range(3):
            await asyncio.sleep(0)
    gate.release.set()  # the thread finishes opening the chip
    with pytest.raises(asyncio.CancelledError):
        await task
    assert _closed_and_asleep(bus) == (True, True, drv.AK_MODE_POWER_DOWN)
    with pytest.raises(RuntimeError, match="closed"):
        await source.__aenter__()


async def test_a_timeout_during_entry_closes_the_bus() -> None:
    config = Mpu9250Config()
    bus, clock = _bus(config)
    gate = _GatedSleep(clock)
    releaser = threading.Timer(0.2, gate.release.set)  # the reset wait ends, in real time
    releaser.start()
    try:
        with pytest.raises(TimeoutError):
            async with (
                asyncio.timeout(0.05),
                Mpu9250Source(config, lambda: bus, clock, sleep=gate, backpressure=True),
            ):
                pytest.fail("entered")
    finally:
        releaser.cancel()
        gate.release.set()
    assert _closed_and_asleep(bus) == (True, True, drv.AK_MODE_POWER_DOWN)


async def test_a_second_cancellation_while_leaving_still_stops_and_closes() -> None:
    """The first cancellation ends the iteration and starts `__aexit__`, which waits for the
    reader thread; a second one (a TaskGroup, then an impatient shutdown) arrives meanwhile.
    The reader still stops, the chip is still shut and the bus closed before it comes out."""
    config = Mpu9250Config()
    bus, clock = _bus(config)
    held, release = threading.Event(), threading.Event()

    def hold(_: Faults) -> None:  # the reader thread, in a transaction, held up
        held.set()
        release.wait(5.0)

    bus.at(0.5, hold)
    source = _source(config, bus, clock)
    taken = 0

    async def user() -> None:
        nonlocal taken
        async with source:
            async for _ in source:
                taken += 1

    task = asyncio.create_task(user())
    assert await asyncio.to_thread(held.wait, 5.0)
    for _ in range(2):
        task.cancel()
        for _ in range(3):
            await asyncio.sleep(0)
    release.set()
    with pytest.raises(asyncio.CancelledError):
        await task
    assert taken > 0
    assert _closed_and_asleep(bus) == (True, True, drv.AK_MODE_POWER_DOWN)
    transactions = bus.transactions
    await asyncio.sleep(0.1)
    assert bus.transactions == transactions  # nothing reads the chip any more


async def test_an_unexpected_error_while_opening_still_closes_the_bus() -> None:
    config = Mpu9250Config()
    bus, clock = _bus(config)

    def explode(_: Faults) -> None:
        raise ValueError("a bug while opening")

    bus.at(0.0, explode)
    with pytest.raises(ValueError, match="a bug while opening"):
        async with _source(config, bus, clock):
            pytest.fail("entered")
    assert bus.closed


def test_closing_puts_the_imu_to_sleep_when_the_magnetometer_does_not_answer() -> None:
    d, bus, _ = _driver()
    d.open()
    d.read_sample()
    bus.faults.mag_absent = True  # a loose wire: the AK8963 NACKs the power-down
    d.close()
    assert bus.closed and bus.asleep


# --- samples skipped or read twice ----------------------------------------------------------


class _PreemptibleBus(EmulatedBus):
    """The emulated chip, with a record of the sample (`data_tick`) each burst read got, and a
    reader that loses the CPU for `stall_s`, once, between seeing data-ready and its burst
    read reaching the chip."""

    def __init__(self, *args: Any, **kwargs: Any) -> None:
        super().__init__(*args, **kwargs)
        self.stall_s = 0.0
        self.burst_ticks: list[int] = []

    def read_i2c_block_data(self, i2c_addr: int, register: int, length: int) -> list[int]:
        if i2c_addr == self.address and register == drv.ACCEL_XOUT_H and self.stall_s:
            assert isinstance(self.clock, ManualClock)
            self.clock.advance(self.stall_s)
            self.stall_s = 0.0
        data = super().read_i2c_block_data(i2c_addr, register, length)
        if i2c_addr == self.address and register == drv.ACCEL_XOUT_H:
            self.burst_ticks.append(self.data_tick)
        return data

    def counted_truth(self) -> tuple[int, int]:
        """(samples skipped, samples read twice) by the bursts so far."""
        gaps = np.diff(self.burst_ticks)
        return int(np.clip(gaps - 1, 0, None).sum()), int((gaps == 0).sum())


def _preemptible(config: Mpu9250Config) -> tuple[_PreemptibleBus, ManualClock]:
    clock = ManualClock()
    bus = _PreemptibleBus(
        varied_motion(), clock, board_to_body=drv.board_to_body(config), errors=SensorErrors()
    )
    return bus, clock


def _assert_no_sample_twice(samples: list[ImuSample]) -> None:
    raw = [np.concatenate([s.gyro_board_rad_s, s.accel_board_m_s2]).tobytes() for s in samples]
    assert all(a != b for a, b in itertools.pairwise(raw))
    assert np.all(np.diff([s.t_s for s in samples]) > 0)


@pytest.mark.parametrize("rate", [100, 500])
def test_samples_skipped_by_a_late_reader_are_counted(rate: int) -> None:
    config = Mpu9250Config(sample_rate_hz=rate, dlpf_bandwidth_hz=41)
    bus, clock = _preemptible(config)
    d = Mpu9250(I2cAdapter(bus, 1), config, clock, sleep=clock.advance)
    d.open()
    period_s = 1.0 / rate
    samples = []
    for late in (0.0, 1.5, 0.3, 2.5, 0.0, 7.2, 0.9, 3.4, 0.0):
        for _ in range(5):
            samples.append(d.read_sample())
        clock.advance(late * period_s)  # the reader thread held up (the GIL, the kernel)
    skipped, twice = bus.counted_truth()
    # back x periods after a sample, the reader finds the newest: floor(x) - 1 went by unread
    assert skipped == 1 + 6 + 2 and twice == 0
    assert d.health.skipped_samples == skipped
    assert d.health.duplicate_samples == 0
    _assert_no_sample_twice(samples)


def test_a_sample_read_twice_is_counted_and_not_emitted() -> None:
    """The reader sees data-ready, then loses the CPU past the chip's next sample: its burst
    reads that next sample, and the next data-ready is for the sample it already has."""
    config = Mpu9250Config()
    bus, clock = _preemptible(config)
    d = Mpu9250(I2cAdapter(bus, 1), config, clock, sleep=clock.advance)
    d.open()
    samples = [d.read_sample() for _ in range(10)]
    for stall in (1.2, 0.5, 1.7):  # periods; 0.5 stays within the sample it is for
        bus.stall_s = stall * d.period_s
        samples += [d.read_sample() for _ in range(10)]
    skipped, twice = bus.counted_truth()
    assert twice == 2 and skipped == 2
    assert d.health.duplicate_samples == twice
    assert d.health.skipped_samples == skipped
    assert d.health.samples == len(samples) == len(bus.burst_ticks) - twice
    _assert_no_sample_twice(samples)


async def test_the_source_counts_skipped_and_repeated_samples() -> None:
    config = Mpu9250Config()
    bus, clock = _preemptible(config)
    bus.at(0.5, lambda _: clock.advance(0.035))  # the reader thread held up for 35 ms
    bus.at(1.0, lambda _: setattr(bus, "stall_s", 0.012))
    bus.at(1.5, lambda _: setattr(bus, "stall_s", 0.016))
    async with _source(config, bus, clock) as source:
        samples = await _take(source, 200)
    health = source.health
    skipped, twice = bus.counted_truth()
    assert skipped >= 4 and twice == 2
    assert (health.skipped_samples, health.duplicate_samples) == (skipped, twice)
    _assert_no_sample_twice(samples)


def test_stuck_registers_are_not_emitted_while_they_are_counted() -> None:
    config = Mpu9250Config(stuck_samples=10)
    d, bus, _ = _driver(config, motion=varied_motion())
    d.open()
    samples = [d.read_sample() for _ in range(20)]
    bus.faults.stuck = True
    with pytest.raises(StuckDataError):
        for _ in range(20):
            samples.append(d.read_sample())
    assert len(samples) == 20  # the stuck data never came out as samples
    assert d.health.duplicate_samples == 9 and d.health.stuck_events == 1


# --- the low-pass filter's delay ----------------------------------------------------------


def test_the_delay_tables_cover_every_setting() -> None:
    settings = set(Mpu9250Config.model_fields["dlpf_bandwidth_hz"].annotation.__args__)
    assert set(drv.DLPF_CFG) == set(drv.DLPF_GYRO_DELAY_S) == set(drv.DLPF_ACCEL_DELAY_S)
    assert set(drv.DLPF_CFG) == settings
    assert drv.DLPF_GYRO_DELAY_S[41] == pytest.approx(5.9e-3)
    assert drv.DLPF_ACCEL_DELAY_S[41] == pytest.approx(4.88e-3)


def test_the_emulator_has_its_own_register_map_and_the_driver_agrees_with_it() -> None:
    """The emulator is written from the datasheets, not from the driver, so that a wrong
    address, bit or unit in the driver makes it fail against the emulator (when the emulator
    read the driver's map, a wrong WHO_AM_I address or temperature scale passed every test)."""
    import companion.link.mpu9250_emulator as emulator

    source = Path(emulator.__file__).read_text()
    assert "import mpu9250" not in source and "link.mpu9250 import" not in source
    chip = emulator.reg
    shared = [
        name
        for name in vars(chip)
        if name.isupper() and hasattr(drv, name) and name != "AK_UT_PER_LSB_16BIT"
    ]
    assert len(shared) >= 30
    for name in shared:
        assert getattr(drv, name) == getattr(chip, name), name
    by_cfg = {cfg: bw for bw, cfg in drv.DLPF_CFG.items()}
    assert {cfg: drv.DLPF_GYRO_DELAY_S[bw] for cfg, bw in by_cfg.items()} == (
        chip.GYRO_DELAY_S_BY_CFG
    )
    assert {cfg: drv.DLPF_ACCEL_DELAY_S[bw] for cfg, bw in by_cfg.items()} == (
        chip.ACCEL_DELAY_S_BY_CFG
    )
    assert drv.TEMP_LSB_PER_C == chip.TEMP_LSB_PER_C and drv.TEMP_OFFSET_C == chip.TEMP_AT_ZERO_C
    # 4912 uT over 32760 counts (the driver) is the datasheet's 0.15 uT/LSB to 0.05 %
    assert abs(drv.AK_UT_PER_LSB_16BIT / chip.AK_UT_PER_LSB_16BIT - 1.0) < 5e-4


@pytest.mark.parametrize("dlpf_hz", [41, 10])
def test_stamps_are_when_the_measured_motion_happened(dlpf_hz: int) -> None:
    """The emulated chip's samples show the motion its filter's delay before it wrote them
    (as the chip's do). Rolling 10 degrees at 2 Hz (up to 126 deg/s, 1600 deg/s^2), the rate
    read matches the true rate at the sample's stamp; at the time data-ready was seen it is
    off by the angular acceleration times the delay (9.5 deg/s at 41 Hz, 28 at 10 Hz)."""
    config = Mpu9250Config(dlpf_bandwidth_hz=dlpf_hz)
    roll = EulerMotion(roll=Angle(0.0, 0.0, ((math.radians(10.0), 2.0, 0.0),)))
    d, bus, _ = _driver(config, motion=roll)
    d.open()
    mounting = drv.board_to_body(config)
    samples = [d.read_sample() for _ in range(200)]
    rates = [mounting.apply(s.gyro_board_rad_s) for s in samples]
    at_stamp = [
        np.abs(r - bus.truth(s.t_s).rates_body_rad_s).max()
        for s, r in zip(samples, rates, strict=True)
    ]
    assert math.degrees(max(at_stamp)) < 1.0
    assert d.gyro_delay_s == {41: 5.9e-3, 10: 17.85e-3}[dlpf_hz]  # the register map's table
    at_seen = [
        np.abs(r - bus.truth(s.t_s + d.gyro_delay_s).rates_body_rad_s).max()
        for s, r in zip(samples, rates, strict=True)
    ]
    assert math.degrees(max(at_seen)) > 5.0


def test_a_burst_read_returns_one_sample_whole() -> None:
    """The emulator's data registers, read in one burst while the chip samples (a clock that
    moves 0.7 ms at every reading, a 1 kHz chip), give one sample, not bytes of several."""

    class BusyClock(ManualClock):
        def now_s(self) -> float:
            self.advance(0.0007)
            return super().now_s()

    clock = BusyClock()
    bus = EmulatedBus(varied_motion(), clock, errors=SensorErrors())
    measured: set[bytes] = set()
    measure = bus._measure

    def recording(tick: int) -> bytes:
        out = measure(tick)
        measured.add(out)
        return out

    bus._measure = recording  # type: ignore[method-assign]
    for _ in range(50):
        assert bytes(bus.read_i2c_block_data(0x68, drv.ACCEL_XOUT_H, 14)) in measured


# --- driver + calibration + fusion ----------------------------------------------------------


def _calibrate(rig: Rig) -> ImuCalibration:
    walk = CalibrationWalkthrough(rig, ask=lambda _: "\n", say=lambda _: None)
    return walk.run()


def test_calibrated_attitude_over_a_minute_of_varied_motion() -> None:
    """The issue's figure: after convergence (15 s), roll and pitch within 1 degree and yaw
    within 3 degrees of the truth, with bias, temperature drift, offsets, scale errors, hard
    and soft iron and noise all present in the emulated chip."""
    rig = emulated_rig(Mpu9250Config(), seed=11)
    calibration = _calibrate(rig)
    errors = asyncio.run(attitude_errors(rig, calibration, varied_motion(), 60.0))
    settled = errors[errors[:, 0] >= 15.0]
    assert len(settled) > 4000
    max_roll, max_pitch, max_yaw = settled[:, 1:].max(axis=0)
    assert max_roll < 1.0 and max_pitch < 1.0 and max_yaw < 3.0, settled[:, 1:].max(axis=0)


def test_without_calibration_the_same_flight_misses() -> None:
    """The same flight on raw sensors: hard iron alone throws the heading well off, so the
    test above is not passing by construction."""
    rig = emulated_rig(Mpu9250Config(), seed=11)
    errors = asyncio.run(attitude_errors(rig, None, varied_motion(), 30.0))
    settled = errors[errors[:, 0] >= 15.0]
    assert settled[:, 3].max() > 10.0


def test_calibration_recovers_the_emulated_errors() -> None:
    rig = emulated_rig(Mpu9250Config(), seed=3)
    cal = _calibrate(rig)
    e = rig.emulated.errors if rig.emulated is not None else SensorErrors()
    # Gyro bias at the calibration's temperature (it drifts with temperature).
    assert np.allclose(np.degrees(cal.gyro_bias_board_rad_s), e.gyro_bias_dps, atol=0.05)
    assert np.allclose(cal.accel_offset_board_m_s2, e.accel_offset_m_s2, atol=0.01)
    assert np.allclose(cal.accel_scale_board, e.accel_scale, atol=0.002)
    assert np.allclose(cal.mag_hard_iron_board_ut, e.mag_hard_iron_ut, atol=0.3)


# --- configuration -------------------------------------------------------------------------


def test_default_toml_section_equals_the_built_in_defaults() -> None:
    with (REPO / "config" / "default.toml").open("rb") as fh:
        section = tomllib.load(fh)["attitude"]["mpu9250"]
    assert Mpu9250Config.model_validate(section) == Config().attitude.mpu9250
    documented = set(section) | {"calibration_file"}
    assert documented == set(Mpu9250Config.model_fields)


@pytest.mark.parametrize(
    ("override", "needle"),
    [
        ("attitude.mpu9250.sample_rate_hz=150", "1000 / n"),
        ("attitude.mpu9250.dlpf_bandwidth_hz=92", "half"),
        ("attitude.mpu9250.gyro_range_dps=300", "gyro_range_dps"),
        ("attitude.mpu9250.fusion_gain=-1", "fusion_gain"),
    ],
)
def test_bad_mpu9250_settings_are_reported(override: str, needle: str) -> None:
    with pytest.raises(ConfigError, match=needle):
        load_config(None, [override])


def test_mpu9250_source_validates() -> None:
    config = load_config(None, ["attitude.source=mpu9250", "attitude.mpu9250.sample_rate_hz=250"])
    assert config.attitude.source == "mpu9250"
    assert drv.rate_divider(config.attitude.mpu9250.sample_rate_hz) == 3


def test_closing_twice_writes_nothing_the_second_time() -> None:
    # a second close wrote to the closed bus (smbus2 then raises TypeError, which escaped)
    d, bus, _ = _driver()
    d.open()
    d.close()
    writes: list[int] = []

    def write(i2c_addr: int, register: int, value: int) -> None:
        writes.append(register)

    bus.write_byte_data = write  # type: ignore[method-assign]
    d.close()
    assert writes == []


def test_a_wrong_chip_is_never_written_to() -> None:
    d, bus, _ = _driver(faults=Faults(who_am_i=0x12))
    writes: list[int] = []
    real_write = bus.write_byte_data

    def write(i2c_addr: int, register: int, value: int) -> None:
        writes.append(register)
        real_write(i2c_addr, register, value)

    bus.write_byte_data = write  # type: ignore[method-assign]
    with pytest.raises(ProbeError):
        d.open()
    d.close()
    assert writes == [] and bus.closed


async def test_an_unexpected_error_in_the_reader_ends_the_stream() -> None:
    config = Mpu9250Config()
    bus, clock = _bus(config)

    def explode(_: Faults) -> None:
        raise ValueError("emulator bug")

    bus.at(0.5, explode)
    async with _source(config, bus, clock) as source:
        with pytest.raises(SourceStopped, match="unexpected error") as info:
            await _take(source, 1000)
    assert isinstance(info.value.last_error, ValueError)


@pytest.mark.hardware
def test_a_real_chip_on_the_bus() -> None:
    """On a Pi with an MPU9250 wired as in the README: 1 s of samples, at rest."""
    config = load_config(None, []).attitude.mpu9250
    if not Path(f"/dev/i2c-{config.bus}").exists():
        pytest.skip(f"no /dev/i2c-{config.bus} on this machine (no MPU9250 to read)")

    async def read() -> tuple[list[ImuSample], int]:
        source = Mpu9250Source(config, lambda: drv.open_smbus(config.bus), MonotonicClock())
        async with source:
            samples = await _take(source, 100)
        return samples, source.health.bus_errors

    samples, bus_errors = asyncio.run(read())
    gravity = np.linalg.norm(np.mean([s.accel_board_m_s2 for s in samples], axis=0))
    assert gravity == pytest.approx(G, rel=0.1)
    assert np.median(np.diff([s.t_s for s in samples])) == pytest.approx(0.01, rel=0.1)
    assert bus_errors == 0
