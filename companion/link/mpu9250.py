"""MPU9250 / MPU9255 IMU (with its AK8963 magnetometer) on I2C, through smbus2.

Three layers:

- `I2cAdapter` is the one adapter around the blocking, smbus2-shaped bus object (a real
  `smbus2.SMBus`, or `companion.link.mpu9250_emulator.EmulatedBus` in tests). It translates
  every `OSError` (NACK, timeout, bus gone) into `BusError` naming the bus, address, register
  and operation, and counts them. Nothing above it sees an `OSError`.
- `Mpu9250` is the blocking driver: probe (WHO_AM_I 0x71 MPU9250, 0x73 MPU9255), reset,
  configure ranges, digital low-pass filter and sample rate (1 kHz / (1 + SMPLRT_DIV)), set the
  AK8963 up through the I2C bypass (16-bit continuous mode 2, 100 Hz; factory sensitivity
  adjustment from its fuse ROM), then `read` waits for the data-ready flag, burst-reads the
  14 data bytes, converts them to SI units with the configured range's scale, and stamps the
  sample on the companion `Clock`: when data-ready was seen, less the low-pass filter's delay
  (`DLPF_GYRO_DELAY_S`), which is when the motion it shows happened. Data the burst already
  read before is a duplicate, counted and not returned; samples the chip made while the
  reader was away are counted as skipped (estimated from when data-ready was seen). A
  magnetometer reading with the overflow flag (HOFL) set is dropped and counted. Identical
  raw data for `stuck_samples` samples in a row is a `StuckDataError`; no data-ready within
  `data_timeout_s` is a `DataTimeoutError`; no magnetometer reading for `MAG_TIMEOUT_S` from
  an AK8963 that answered at set-up is a `MagnetometerSilentError`.
- `Mpu9250Source` (async context manager) runs the driver in a worker thread and yields
  `ImuSample`s at the IMU rate; a failing read is retried, after `max_consecutive_errors`
  failures in a row the chip is reset and configured again, and after `max_reinits` of those
  in a row (without a second of good reads after one) the source stops with `SourceStopped`
  naming the reason. Leaving it, or failing to enter
  it, however (an error, a cancellation, a second one while leaving), waits for the worker
  thread, puts the chips to sleep and closes the bus before the exception goes on.
  `Mpu9250AttitudeSource` adds the calibration and fusion (`companion.estimation.ahrs`) and
  yields `AttitudeSample`s.

Exceptions::

    Mpu9250Error (Exception)
     ├─ BusError              an I2C transaction failed: bus, address, register, operation
     ├─ ProbeError            the chip answered, but not as an MPU9250/MPU9255 or AK8963
     ├─ DataError             the chip answers, but its data is wrong
     │   ├─ DataTimeoutError  no new sample within data_timeout_s
     │   ├─ StuckDataError    the same raw sample stuck_samples times in a row
     │   └─ MagnetometerSilentError  no magnetometer reading for MAG_TIMEOUT_S
     └─ SourceStopped         the source gave up: reason, last error, health counters
"""

from __future__ import annotations

import asyncio
import contextlib
import enum
import errno
import logging
import math
import threading
import time
from collections.abc import AsyncGenerator, Callable
from dataclasses import dataclass, replace
from types import TracebackType
from typing import Protocol, Self

import numpy as np
from scipy.spatial.transform import Rotation

from companion.clock import Clock
from companion.config import Mpu9250Config
from companion.estimation.ahrs import (
    AhrsHealth,
    AhrsOutput,
    AttitudeFilter,
    FusionSettings,
    ImuCalibration,
    ImuSample,
)
from companion.link.worker import wait_out
from companion.messages import AttitudeSample

log = logging.getLogger(__name__)

# MPU9250 registers (register map rev 1.6).
SMPLRT_DIV = 0x19
CONFIG = 0x1A
GYRO_CONFIG = 0x1B
ACCEL_CONFIG = 0x1C
ACCEL_CONFIG2 = 0x1D
INT_PIN_CFG = 0x37
INT_ENABLE = 0x38
INT_STATUS = 0x3A
ACCEL_XOUT_H = 0x3B
USER_CTRL = 0x6A
PWR_MGMT_1 = 0x6B
PWR_MGMT_2 = 0x6C
WHO_AM_I = 0x75

H_RESET = 0x80
PWR_SLEEP = 0x40
CLKSEL_PLL = 0x01
BYPASS_EN = 0x02
RAW_RDY_EN = 0x01
RAW_DATA_RDY_INT = 0x01
I2C_MST_EN = 0x20

WHO_AM_I_VALUES = {0x71: "MPU9250", 0x73: "MPU9255"}

# AK8963 registers, on its own address once the bypass is on.
AK8963_ADDRESS = 0x0C
AK_WIA = 0x00
AK_ST1 = 0x02
AK_HXL = 0x03
AK_ST2 = 0x09
AK_CNTL1 = 0x0A
AK_CNTL2 = 0x0B
AK_ASAX = 0x10

AK_WIA_VALUE = 0x48
AK_ST1_DRDY = 0x01
AK_ST2_HOFL = 0x08
AK_CNTL1_16BIT = 0x10
AK_MODE_POWER_DOWN = 0x00
AK_MODE_FUSE_ROM = 0x0F
AK_MODE_CONTINUOUS_100HZ = 0x06
AK_SRST = 0x01
#: 16-bit output: 4912 uT over 32760 counts.
AK_UT_PER_LSB_16BIT = 4912.0 / 32760.0

GYRO_FS_SEL = {250: 0, 500: 1, 1000: 2, 2000: 3}
ACCEL_FS_SEL = {2: 0, 4: 1, 8: 2, 16: 3}
#: Gyro DLPF_CFG (CONFIG) and accelerometer A_DLPFCFG (ACCEL_CONFIG2) by bandwidth; with
#: these the internal rate is 1 kHz and SMPLRT_DIV applies.
DLPF_CFG = {184: 1, 92: 2, 41: 3, 20: 4, 10: 5, 5: 6}
#: The low-pass filter's delay by the same key (register map RM-MPU-9250A-00 rev 1.6): the
#: gyroscope's from the CONFIG table (DLPF_CFG 1-6: 2.9, 3.9, 5.9, 9.9, 17.85, 33.48 ms), the
#: accelerometer's from the ACCEL_CONFIG2 table (A_DLPFCFG 1-6, bandwidths 218.1, 99, 44.8,
#: 21.2, 10.2, 5.05 Hz: 1.88, 2.88, 4.88, 8.87, 16.83, 32.48 ms). A sample shows the motion
#: of that long before the chip wrote it; stamps are moved back by the gyroscope's, which
#: carries the attitude between the accelerometer's slow corrections.
DLPF_GYRO_DELAY_S = {184: 2.9e-3, 92: 3.9e-3, 41: 5.9e-3, 20: 9.9e-3, 10: 17.85e-3, 5: 33.48e-3}
DLPF_ACCEL_DELAY_S = {
    184: 1.88e-3,
    92: 2.88e-3,
    41: 4.88e-3,
    20: 8.87e-3,
    10: 16.83e-3,
    5: 32.48e-3,
}
INTERNAL_RATE_HZ = 1000.0

#: How far the chip's sample clock may run slow against ours, as a fraction: its gyroscope's
#: MEMS oscillator (CLKSEL_PLL) varies by 1 % over temperature (product specification
#: PS-MPU-9250A-01 4.15), on top of its initial tolerance. The estimate of the chip's sample
#: times drifts this much later per sample unless a stamp pulls it back, so that a slow chip
#: is not taken for skipped samples.
CHIP_RATE_TOLERANCE = 0.03
#: A sample seen this fraction of a period early against the estimated sample times still
#: counts as the later one (a chip fast by up to CHIP_RATE_TOLERANCE, jitter of the poll).
TICK_MARGIN = 0.1

TEMP_LSB_PER_C = 333.87
TEMP_OFFSET_C = 21.0
GRAVITY_M_S2 = 9.80665

RESET_WAIT_S = 0.1
AK_MODE_WAIT_S = 0.01


class Mpu9250Error(Exception):
    """Base of this module's errors."""


class BusError(Mpu9250Error):
    """An I2C transaction failed (NACK, timeout, the bus went away)."""

    def __init__(
        self,
        bus: int | str,
        address: int | None,
        operation: str,
        register: int | None,
        reason: str,
        errno_: int | None = None,
    ) -> None:
        self.bus = bus
        self.address = address
        self.operation = operation
        self.register = register
        self.reason = reason
        self.errno = errno_
        where = f"I2C bus {bus}"
        if address is not None:
            where += f" address 0x{address:02X}"
        if register is not None:
            where += f" register 0x{register:02X}"
        super().__init__(f"{where}: {operation} failed: {reason}")


class ProbeError(Mpu9250Error):
    """The device answered, but not as the expected chip."""

    def __init__(
        self, bus: int | str, address: int, register: int, value: int, expected: str
    ) -> None:
        self.bus = bus
        self.address = address
        self.register = register
        self.value = value
        super().__init__(
            f"I2C bus {bus} address 0x{address:02X}: register 0x{register:02X} reads "
            f"0x{value:02X}, expected {expected}: not the chip configured (check the address "
            "and the wiring)"
        )


class DataError(Mpu9250Error):
    """The chip answers, but its data cannot be right."""


class DataTimeoutError(DataError):
    """No new sample within the data timeout."""


class MagnetometerSilentError(DataError):
    """The AK8963, which answered when the chip was set up, has given no reading for
    `MAG_TIMEOUT_S`."""


MAG_TIMEOUT_S = 0.5
"""No magnetometer reading for this long (50 of its 100 Hz measurements) is a fault."""


class StuckDataError(DataError):
    """The same raw sample came back too many times in a row."""


class SourceStopped(Mpu9250Error):
    """The source gave up; `reason` says why, `last_error` is the error that ended it."""

    def __init__(
        self, reason: str, last_error: BaseException | None, health: Mpu9250Health
    ) -> None:
        self.reason = reason
        self.last_error = last_error
        self.health = health
        tail = f": {last_error}" if last_error is not None else ""
        super().__init__(f"MPU9250 source stopped: {reason}{tail}")


class SmbusLike(Protocol):
    """The part of `smbus2.SMBus` the driver uses."""

    def read_byte_data(self, i2c_addr: int, register: int) -> int: ...

    def write_byte_data(self, i2c_addr: int, register: int, value: int) -> None: ...

    def read_i2c_block_data(self, i2c_addr: int, register: int, length: int) -> list[int]: ...

    def close(self) -> None: ...


@dataclass(frozen=True, slots=True)
class Mpu9250Health:
    """Counters of one driver or source (a snapshot)."""

    samples: int = 0
    skipped_samples: int = 0
    """Samples the chip made that were never read: the reader came back more than a period
    after the last one (estimated from when data-ready was seen; a failed read starts the
    count again, its loss is in `bus_errors` / `data_timeouts`)."""
    duplicate_samples: int = 0
    """Reads that returned the previous read's data again (data-ready seen again, but the data
    registers held the sample already read, or they are stuck); not emitted."""
    bus_errors: int = 0
    data_timeouts: int = 0
    stuck_events: int = 0
    saturated_samples: int = 0
    mag_samples: int = 0
    mag_overflows: int = 0
    reinits: int = 0
    dropped: int = 0
    last_error: str | None = None


class I2cAdapter:
    """The one adapter around a blocking smbus2-shaped bus: errors become `BusError`."""

    def __init__(self, bus: SmbusLike, bus_name: int | str) -> None:
        self._bus = bus
        self.bus_name = bus_name
        self.errors = 0
        self.last_error: BusError | None = None

    def _fail(self, address: int, op: str, register: int | None, exc: OSError) -> BusError:
        self.errors += 1
        if isinstance(exc, TimeoutError) or exc.errno == errno.ETIMEDOUT:
            reason = "timeout"
        elif exc.errno in (errno.EREMOTEIO, errno.ENXIO, errno.EIO):
            reason = f"no acknowledge (NACK, errno {exc.errno})"
        else:
            reason = exc.strerror or str(exc) or type(exc).__name__
        err = BusError(self.bus_name, address, op, register, reason, exc.errno)
        self.last_error = err
        return err

    def read_byte(self, address: int, register: int) -> int:
        """One register."""
        try:
            return int(self._bus.read_byte_data(address, register)) & 0xFF
        except OSError as exc:
            raise self._fail(address, "read", register, exc) from exc

    def write_byte(self, address: int, register: int, value: int) -> None:
        """Writes one register."""
        try:
            self._bus.write_byte_data(address, register, value & 0xFF)
        except OSError as exc:
            raise self._fail(address, "write", register, exc) from exc

    def read_block(self, address: int, register: int, length: int) -> bytes:
        """`length` consecutive registers (the chip auto-increments) in one transaction."""
        try:
            data = bytes(self._bus.read_i2c_block_data(address, register, length))
        except OSError as exc:
            raise self._fail(address, "block read", register, exc) from exc
        if len(data) != length:
            self.errors += 1
            err = BusError(
                self.bus_name, address, "block read", register, f"{len(data)} of {length} bytes"
            )
            self.last_error = err
            raise err
        return data

    def close(self) -> None:
        """Closes the bus (errors on close are logged, not raised)."""
        try:
            self._bus.close()
        except OSError as exc:
            log.warning("closing I2C bus %s: %s", self.bus_name, exc)


def _int16_be(hi: int, lo: int) -> int:
    v = (hi << 8) | lo
    return v - 0x10000 if v & 0x8000 else v


def rate_divider(sample_rate_hz: float) -> int:
    """SMPLRT_DIV for a rate: 1 kHz / (1 + div); the rate must divide 1 kHz evenly."""
    div = round(INTERNAL_RATE_HZ / sample_rate_hz) - 1
    if not 0 <= div <= 9 or abs(INTERNAL_RATE_HZ / (1 + div) - sample_rate_hz) >= 1.0:
        raise ValueError(
            f"sample rate {sample_rate_hz} Hz is not 1 kHz / n for n in 1..10 "
            "(e.g. 100, 125, 200, 250, 500, 1000)"
        )
    return div


class Mpu9250:
    """Blocking MPU9250/MPU9255 + AK8963 driver over an `I2cAdapter`.

    `sleep` is how the driver waits (`time.sleep`; a simulated clock's `advance` in tests).
    Call `open` (probe, reset, configure), then `read_sample` repeatedly.
    """

    def __init__(
        self,
        i2c: I2cAdapter,
        config: Mpu9250Config,
        clock: Clock,
        sleep: Callable[[float], None] = time.sleep,
    ) -> None:
        self.i2c = i2c
        self.config = config
        self.clock = clock
        self.sleep = sleep
        self.divider = rate_divider(config.sample_rate_hz)
        self.sample_rate_hz = INTERNAL_RATE_HZ / (1 + self.divider)
        self.period_s = 1.0 / self.sample_rate_hz
        self.gyro_delay_s = DLPF_GYRO_DELAY_S[config.dlpf_bandwidth_hz]
        """The low-pass filter's delay, subtracted from every stamp."""
        self.gyro_rad_s_per_lsb = math.radians(config.gyro_range_dps / 32768.0)
        self.accel_m_s2_per_lsb = config.accel_range_g * GRAVITY_M_S2 / 32768.0
        self.chip: str | None = None
        self._closed = False
        self.mag_adjust = np.ones(3)
        self.has_magnetometer = False
        self._mag_expected = False  # it answered once: a silence from it is a fault
        self._last_mag_t_s = 0.0
        self._mag_heard = False
        self._last_raw: bytes | None = None
        self._repeats = 0
        self._last_sample_t_s: float | None = None
        self._tick_s: float | None = None
        self.health = Mpu9250Health()

    @property
    def address(self) -> int:
        return self.config.address

    def _count(self, **changes: int) -> None:
        h = self.health
        self.health = replace(h, **{k: getattr(h, k) + v for k, v in changes.items()})

    def open(self) -> None:
        """Probes, resets and configures the IMU (and the magnetometer if configured)."""
        bus, addr = self.i2c.bus_name, self.address
        self.chip = None
        self._closed = False
        who = self.i2c.read_byte(addr, WHO_AM_I)
        if who not in WHO_AM_I_VALUES:
            raise ProbeError(bus, addr, WHO_AM_I, who, "0x71 (MPU9250) or 0x73 (MPU9255)")
        self.chip = WHO_AM_I_VALUES[who]
        self.i2c.write_byte(addr, PWR_MGMT_1, H_RESET)
        self.sleep(RESET_WAIT_S)
        self.i2c.write_byte(addr, PWR_MGMT_1, CLKSEL_PLL)
        self.i2c.write_byte(addr, PWR_MGMT_2, 0x00)
        dlpf = DLPF_CFG[self.config.dlpf_bandwidth_hz]
        self.i2c.write_byte(addr, CONFIG, dlpf)
        self.i2c.write_byte(addr, SMPLRT_DIV, self.divider)
        self.i2c.write_byte(addr, GYRO_CONFIG, GYRO_FS_SEL[self.config.gyro_range_dps] << 3)
        self.i2c.write_byte(addr, ACCEL_CONFIG, ACCEL_FS_SEL[self.config.accel_range_g] << 3)
        self.i2c.write_byte(addr, ACCEL_CONFIG2, dlpf)
        self.i2c.write_byte(addr, USER_CTRL, 0x00)  # I2C master off: the bypass needs it
        self.i2c.write_byte(addr, INT_PIN_CFG, BYPASS_EN)
        self.i2c.write_byte(addr, INT_ENABLE, RAW_RDY_EN)
        gyro_config = GYRO_FS_SEL[self.config.gyro_range_dps] << 3
        value = self.i2c.read_byte(addr, GYRO_CONFIG)  # a write that did not take is a fault
        if value != gyro_config:
            raise ProbeError(bus, addr, GYRO_CONFIG, value, f"0x{gyro_config:02X} as written")
        self.has_magnetometer = False
        if self.config.use_magnetometer:
            self._open_magnetometer()
        self._mag_expected = self._mag_expected or self.has_magnetometer
        self._last_mag_t_s = self.clock.now_s()
        self._last_raw = None
        self._repeats = 0
        self._last_sample_t_s = None
        self._tick_s = None
        log.debug(
            "%s on I2C bus %s at 0x%02X: %g Hz, gyro %d dps, accel %d g, DLPF %d Hz, mag %s",
            self.chip,
            bus,
            addr,
            self.sample_rate_hz,
            self.config.gyro_range_dps,
            self.config.accel_range_g,
            self.config.dlpf_bandwidth_hz,
            "on" if self.has_magnetometer else "off",
        )

    def _open_magnetometer(self) -> None:
        bus = self.i2c.bus_name
        wia = self.i2c.read_byte(AK8963_ADDRESS, AK_WIA)
        if wia != AK_WIA_VALUE:
            raise ProbeError(bus, AK8963_ADDRESS, AK_WIA, wia, "0x48 (AK8963)")
        self.i2c.write_byte(AK8963_ADDRESS, AK_CNTL2, AK_SRST)
        self.sleep(AK_MODE_WAIT_S)
        self.i2c.write_byte(AK8963_ADDRESS, AK_CNTL1, AK_MODE_POWER_DOWN)
        self.sleep(AK_MODE_WAIT_S)
        self.i2c.write_byte(AK8963_ADDRESS, AK_CNTL1, AK_MODE_FUSE_ROM)
        self.sleep(AK_MODE_WAIT_S)
        asa = self.i2c.read_block(AK8963_ADDRESS, AK_ASAX, 3)
        # Datasheet 8.3.11: Hadj = H * ((ASA - 128) * 0.5 / 128 + 1).
        self.mag_adjust = np.array([(a - 128) * 0.5 / 128.0 + 1.0 for a in asa])
        self.i2c.write_byte(AK8963_ADDRESS, AK_CNTL1, AK_MODE_POWER_DOWN)
        self.sleep(AK_MODE_WAIT_S)
        self.i2c.write_byte(AK8963_ADDRESS, AK_CNTL1, AK_CNTL1_16BIT | AK_MODE_CONTINUOUS_100HZ)
        self.sleep(AK_MODE_WAIT_S)
        cntl1 = self.i2c.read_byte(AK8963_ADDRESS, AK_CNTL1)
        if cntl1 != AK_CNTL1_16BIT | AK_MODE_CONTINUOUS_100HZ:
            raise ProbeError(bus, AK8963_ADDRESS, AK_CNTL1, cntl1, "0x16 as written")
        self.has_magnetometer = True

    def _wait_data_ready(self) -> float:
        """Polls INT_STATUS until a new sample is ready; returns the time it was seen."""
        start_s = self.clock.now_s()
        if self._last_sample_t_s is not None:
            # Sleep through most of the period, then poll finely.
            ahead_s = self._last_sample_t_s + 0.9 * self.period_s - start_s
            if ahead_s > 0:
                self.sleep(ahead_s)
        poll_s = self.period_s / 20.0
        while True:
            status = self.i2c.read_byte(self.address, INT_STATUS)
            now_s = self.clock.now_s()
            if status & RAW_DATA_RDY_INT:
                return now_s
            if now_s - start_s > self.config.data_timeout_s:
                self._count(data_timeouts=1)
                raise DataTimeoutError(
                    f"I2C bus {self.i2c.bus_name} address 0x{self.address:02X}: no new sample "
                    f"for {now_s - start_s:.3f} s (data-ready never set; expected every "
                    f"{self.period_s * 1e3:.1f} ms)"
                )
            self.sleep(poll_s)

    def read_sample(self) -> ImuSample:
        """Waits for the next new sample and returns it in SI units, board axes (duplicates,
        see `read`, are counted and passed over)."""
        while (sample := self.read()) is None:
            pass
        return sample

    def read(self) -> ImuSample | None:
        """Waits for data-ready and reads the sample: in SI units, board axes, stamped with the
        time data-ready was seen less the low-pass filter's delay (`gyro_delay_s`); or None
        when the data registers still held the sample read before (`duplicate_samples`)."""
        try:
            return self._read()
        except Mpu9250Error:
            self._tick_s = None  # what a failed read lost is counted where it failed
            raise

    def _read(self) -> ImuSample | None:
        seen_s = self._wait_data_ready()
        raw = self.i2c.read_block(self.address, ACCEL_XOUT_H, 14)
        self._last_sample_t_s = seen_s
        if raw == self._last_raw:
            # Data-ready again, but no new data: the previous burst read, late, already got
            # the sample this flag is for (or the registers are stuck). Emitted, it would be
            # the same measurement twice, stamped a period apart.
            self._repeats += 1
            self._count(duplicate_samples=1)
            if self._repeats + 1 >= self.config.stuck_samples:
                self._count(stuck_events=1)
                self._repeats = 0
                raise StuckDataError(
                    f"I2C bus {self.i2c.bus_name} address 0x{self.address:02X}: the same raw "
                    f"sample {self.config.stuck_samples} times in a row ({raw.hex()}): the "
                    "chip's data registers are stuck"
                )
            return None
        self._repeats = 0
        self._last_raw = raw
        self._count_skipped(seen_s)
        values = [_int16_be(raw[i], raw[i + 1]) for i in range(0, 14, 2)]
        accel = np.array(values[0:3], dtype=np.float64)
        temp = values[3]
        gyro = np.array(values[4:7], dtype=np.float64)
        saturated = bool(np.any(np.abs(accel) >= 32767) or np.any(np.abs(gyro) >= 32767))
        self._mag_heard = False
        mag = self._read_magnetometer() if self.has_magnetometer else None
        if self._mag_heard:
            self._last_mag_t_s = seen_s
        elif self._mag_expected and seen_s - self._last_mag_t_s > MAG_TIMEOUT_S:
            # The AK8963 went silent: locked by a read that never reached ST2, or not set up
            # again by a re-initialisation it did not answer. Heading would drift unseen:
            # a fault, which the source retries and then cures by re-initialising.
            raise MagnetometerSilentError(
                f"I2C bus {self.i2c.bus_name}: no magnetometer reading for "
                f"{seen_s - self._last_mag_t_s:.2f} s (the AK8963 answered before)"
            )
        self._count(samples=1, saturated_samples=int(saturated), mag_samples=int(mag is not None))
        return ImuSample(
            t_s=seen_s - self.gyro_delay_s,
            gyro_board_rad_s=gyro * self.gyro_rad_s_per_lsb,
            accel_board_m_s2=accel * self.accel_m_s2_per_lsb,
            mag_board_ut=mag,
            temperature_c=temp / TEMP_LSB_PER_C + TEMP_OFFSET_C,
            saturated=saturated,
        )

    def _count_skipped(self, seen_s: float) -> None:
        """Counts the samples the chip made since the one read before, unread.

        Data-ready is one flag, whatever number of samples went by, so this is estimated:
        `_tick_s` follows when the chip made the sample read last, on its grid of periods,
        as early as the times data-ready was seen allow (each is at most a period after the
        sample it reads). It moves by whole periods, so a sample seen late and the next seen
        early even out rather than add up.
        """
        if self._tick_s is None:
            self._tick_s = seen_s
            return
        periods = max(1, math.floor((seen_s - self._tick_s) / self.period_s + TICK_MARGIN))
        grid_s = self._tick_s + periods * self.period_s * (1.0 + CHIP_RATE_TOLERANCE)
        self._tick_s = min(grid_s, seen_s)
        if periods > 1:
            self._count(skipped_samples=periods - 1)

    def _read_magnetometer(self) -> np.ndarray | None:
        st1 = self.i2c.read_byte(AK8963_ADDRESS, AK_ST1)
        if not st1 & AK_ST1_DRDY:
            return None
        # HXL..HZH then ST2: reading ST2 ends the read and unlocks the next measurement.
        try:
            data = self.i2c.read_block(AK8963_ADDRESS, AK_HXL, 7)
        except BusError:
            # a read cut short never reached ST2, which leaves the chip's data locked
            with contextlib.suppress(BusError):
                self.i2c.read_byte(AK8963_ADDRESS, AK_ST2)
            raise
        self._mag_heard = True  # an overflowed reading is the chip answering: not silent
        if data[6] & AK_ST2_HOFL:
            self._count(mag_overflows=1)
            return None
        ak = np.array(
            [_int16_be(data[1], data[0]), _int16_be(data[3], data[2]), _int16_be(data[5], data[4])],
            dtype=np.float64,
        )
        ak_ut = ak * AK_UT_PER_LSB_16BIT * self.mag_adjust
        # AK8963 axes in the MPU9250's: x_mpu = y_ak, y_mpu = x_ak, z_mpu = -z_ak.
        return np.array([ak_ut[1], ak_ut[0], -ak_ut[2]])

    def close(self) -> None:
        """Puts the magnetometer and the IMU to sleep (best effort) and closes the bus; again,
        does nothing (it wrote to the closed bus, whose error escaped as a TypeError)."""
        if self._closed:
            return
        self._closed = True
        # Each on its own: an AK8963 that does not answer must not keep the MPU awake.
        if self.has_magnetometer:
            with contextlib.suppress(BusError):
                self.i2c.write_byte(AK8963_ADDRESS, AK_CNTL1, AK_MODE_POWER_DOWN)
        if self.chip is not None:  # never write to a device that failed the probe
            with contextlib.suppress(BusError):
                self.i2c.write_byte(self.address, PWR_MGMT_1, PWR_SLEEP)
        self.i2c.close()


def open_smbus(bus: int) -> SmbusLike:
    """A real `smbus2.SMBus` on /dev/i2c-`bus`; a missing or forbidden device is a `BusError`."""
    import smbus2

    try:
        handle: SmbusLike = smbus2.SMBus(bus)
    except OSError as exc:
        hint = (
            " (enable I2C: dtparam=i2c_arm=on in /boot/firmware/config.txt, then reboot)"
            if isinstance(exc, FileNotFoundError)
            else " (is the user in the i2c group?)"
            if isinstance(exc, PermissionError)
            else ""
        )
        raise BusError(
            bus, None, "open", None, f"/dev/i2c-{bus}: {exc.strerror or exc}{hint}"
        ) from exc
    return handle


async def _close_in_thread(driver: Mpu9250) -> asyncio.CancelledError | None:
    """Closes the driver in a worker thread, to the end; returns a cancellation that arrived."""
    closing = asyncio.create_task(asyncio.to_thread(driver.close), name="mpu9250-close")
    cancelled = await wait_out(closing)
    if not closing.cancelled():
        closing.result()
    return cancelled


class _State(enum.Enum):
    UNOPENED = "unopened"
    OPEN = "open"
    CLOSED = "closed"


@dataclass(frozen=True, slots=True)
class _End:
    error: SourceStopped | None


class Mpu9250Source:
    """Async source of `ImuSample`s from an MPU9250, read in one worker thread.

    `open_bus` makes the smbus2-shaped bus (`lambda: open_smbus(config.bus)` for the chip, an
    `EmulatedBus` in tests). Samples reach the event loop through a queue of `queue_size`;
    when the consumer falls behind, new samples are dropped and counted, unless
    `backpressure` is set (simulated time: the reader then waits for the consumer).

        async with Mpu9250Source(config, open_bus, clock) as source:
            async for sample in source:
                ...

    Iteration ends with `SourceStopped` when the chip cannot be read any more.
    """

    def __init__(
        self,
        config: Mpu9250Config,
        open_bus: Callable[[], SmbusLike],
        clock: Clock,
        *,
        sleep: Callable[[float], None] = time.sleep,
        queue_size: int = 256,
        backpressure: bool = False,
    ) -> None:
        self.config = config
        self._open_bus = open_bus
        self.clock = clock
        self._sleep = sleep
        self._queue_size = queue_size
        self._backpressure = backpressure
        self._state = _State.UNOPENED
        self._stop = threading.Event()
        self._space = threading.Semaphore(queue_size) if backpressure else None
        self._queue: asyncio.Queue[ImuSample | _End] | None = None
        self._task: asyncio.Task[None] | None = None
        self._driver: Mpu9250 | None = None
        self._dropped = 0
        self._reinits = 0
        self._ended = False

    @property
    def driver(self) -> Mpu9250:
        """The blocking driver (once open)."""
        if self._driver is None:
            raise RuntimeError("Mpu9250Source is not open")
        return self._driver

    @property
    def health(self) -> Mpu9250Health:
        """Counters so far (bus errors, timeouts, stuck data, drops, ...)."""
        if self._driver is None:
            return Mpu9250Health(dropped=self._dropped, reinits=self._reinits)
        d = self._driver
        last = d.health.last_error
        return replace(
            d.health,
            bus_errors=d.i2c.errors,
            dropped=self._dropped,
            reinits=self._reinits,
            last_error=last,
        )

    def _open_blocking(self) -> Mpu9250 | None:
        """Opens the chip (in a worker thread); None when the source was given up meanwhile
        (the chip closed again here, in case no one is left to close it)."""
        i2c = I2cAdapter(self._open_bus(), self.config.bus)
        driver = Mpu9250(i2c, self.config, self.clock, self._sleep)
        try:
            driver.open()
        except BaseException:
            driver.close()
            raise
        if self._stop.is_set():
            driver.close()
            return None
        return driver

    async def __aenter__(self) -> Self:
        if self._state is not _State.UNOPENED:
            raise RuntimeError(f"Mpu9250Source cannot be entered when {self._state.value}")
        self._state = _State.OPEN
        opening = asyncio.create_task(asyncio.to_thread(self._open_blocking), name="mpu9250-open")
        # The thread cannot be stopped half-way: a cancellation waits for it, then closes
        # what it opened, so that no failed entry leaves the bus open or the chip running.
        cancelled = await wait_out(opening, on_cancel=self._stop.set)
        try:
            if cancelled is not None:
                if not opening.cancelled() and opening.exception() is None:
                    driver = opening.result()
                    if driver is not None:
                        await _close_in_thread(driver)
                raise cancelled
            driver = opening.result()
        except BaseException:
            self._state = _State.CLOSED
            raise
        assert driver is not None  # only a cancellation sets the stop before this
        self._driver = driver
        # With backpressure the semaphore bounds the queue; without, the queue drops.
        self._queue = asyncio.Queue(0 if self._backpressure else self._queue_size)
        loop = asyncio.get_running_loop()
        self._task = asyncio.create_task(asyncio.to_thread(self._run, loop), name="mpu9250-reader")
        return self

    async def __aexit__(
        self,
        exc_type: type[BaseException] | None,
        exc: BaseException | None,
        tb: TracebackType | None,
    ) -> None:
        """Stops the reader and closes the chip, both to the end whatever cancellations
        arrive meanwhile; the first of those is raised after."""
        self._state = _State.CLOSED
        self._stop.set()
        cancelled: asyncio.CancelledError | None = None
        if self._task is not None:
            cancelled = await wait_out(self._task)
        if self._driver is not None:
            closing_cancelled = await _close_in_thread(self._driver)
            cancelled = cancelled or closing_cancelled
        if cancelled is not None:
            raise cancelled
        if self._task is not None:
            self._task.result()  # what `_run` does not catch (it ends the stream on the rest)

    def _deliver(self, item: ImuSample | _End) -> None:
        assert self._queue is not None
        if isinstance(item, _End):
            # The end marker must get through: make room for it.
            if self._queue.full():
                self._queue.get_nowait()
                self._dropped += 1
            self._queue.put_nowait(item)
        elif self._queue.full():
            self._dropped += 1
        else:
            self._queue.put_nowait(item)

    def _hand_over(self, loop: asyncio.AbstractEventLoop, item: ImuSample | _End) -> None:
        if self._space is not None and not isinstance(item, _End):
            # Backpressure: wait for the consumer to take an item (or for the stop).
            while not self._space.acquire(timeout=0.05):
                if self._stop.is_set():
                    return
        loop.call_soon_threadsafe(self._deliver, item)

    def _run(self, loop: asyncio.AbstractEventLoop) -> None:
        """The reader thread: reads until stopped; the consumer always gets the end marker."""
        error: SourceStopped | None = None
        try:
            error = self._read_loop(loop)
        except Exception as exc:  # a bug must end the stream, not hang the consumer
            log.exception("MPU9250 reader failed")
            error = SourceStopped("unexpected error in the reader", exc, self.health)
        finally:
            self._hand_over(loop, _End(error))

    def _read_loop(self, loop: asyncio.AbstractEventLoop) -> SourceStopped | None:
        """Read, retry, re-initialise, or stop (returning why)."""
        driver = self.driver
        failures = 0
        # re-initialisations with no second of good reads after them: a glitch an hour
        # that one reset cures must not use up a budget meant for a chip that will not work
        unhelped = 0
        good = 0
        good_run = max(1, round(INTERNAL_RATE_HZ / (1 + rate_divider(self.config.sample_rate_hz))))
        while not self._stop.is_set():
            try:
                sample = driver.read()
            except (BusError, DataError) as exc:
                failures += 1
                driver.health = replace(driver.health, last_error=str(exc))
                log.warning("MPU9250 read failed (%d in a row): %s", failures, exc)
                if failures < self.config.max_consecutive_errors and not isinstance(
                    exc, StuckDataError
                ):
                    continue
                good = 0
                if unhelped >= self.config.max_reinits:
                    return SourceStopped(
                        f"{failures} failed reads in a row and {unhelped} "
                        "re-initialisations in a row did not help",
                        exc,
                        self.health,
                    )
                unhelped += 1
                self._reinits += 1
                log.warning(
                    "re-initialising the MPU9250 (%d of %d in a row)",
                    unhelped,
                    self.config.max_reinits,
                )
                try:
                    driver.open()
                except Mpu9250Error as reinit_exc:
                    log.warning("re-initialising the MPU9250 failed: %s", reinit_exc)
                    driver.health = replace(driver.health, last_error=str(reinit_exc))
                    if isinstance(reinit_exc, ProbeError) or unhelped >= self.config.max_reinits:
                        return SourceStopped("re-initialisation failed", reinit_exc, self.health)
                failures = 0
                continue
            failures = 0
            good += 1
            if good >= good_run:
                unhelped = 0
            if sample is not None:  # None: the previous sample again, counted, not emitted
                self._hand_over(loop, sample)
        return None

    def __aiter__(self) -> AsyncGenerator[ImuSample, None]:
        return self._samples()

    async def _samples(self) -> AsyncGenerator[ImuSample, None]:
        if self._queue is None or self._state is not _State.OPEN:
            raise RuntimeError("iterate an Mpu9250Source inside `async with`")
        while not self._ended:
            item = await self._queue.get()
            if isinstance(item, _End):
                self._ended = True
                if item.error is not None:
                    raise item.error
                return
            if self._space is not None:
                self._space.release()
            yield item


def board_to_body(config: Mpu9250Config) -> Rotation:
    """The configured board -> body FRD mounting (intrinsic Z-Y-X angles)."""
    return Rotation.from_euler(
        "ZYX",
        [
            config.board_to_body_yaw_deg,
            config.board_to_body_pitch_deg,
            config.board_to_body_roll_deg,
        ],
        degrees=True,
    )


def fusion_settings(config: Mpu9250Config) -> FusionSettings:
    """The fusion settings of an `attitude.mpu9250` configuration."""
    rate_hz = INTERNAL_RATE_HZ / (1 + rate_divider(config.sample_rate_hz))
    return FusionSettings(
        sample_rate_hz=rate_hz,
        gain=config.fusion_gain,
        gyro_range_dps=float(config.gyro_range_dps),
        acceleration_rejection_deg=config.acceleration_rejection_deg,
        magnetic_rejection_deg=config.magnetic_rejection_deg,
        recovery_trigger_period_s=config.recovery_trigger_period_s,
        use_magnetometer=config.use_magnetometer,
        magnetic_declination_deg=config.magnetic_declination_deg,
        max_sample_gap_s=max(config.data_timeout_s, 5.0 / rate_hz),
    )


class Mpu9250AttitudeSource:
    """Async source of attitude from an MPU9250: `Mpu9250Source` + calibration + fusion.

    `async for sample in source` yields `AttitudeSample`s at the IMU rate;
    `source.outputs()` yields the full `AhrsOutput`s (rates and Fusion's flags too);
    `source.health` / `source.ahrs_health` report the chip's and the fusion's health.
    """

    def __init__(self, source: Mpu9250Source, attitude_filter: AttitudeFilter) -> None:
        self.source = source
        self.filter = attitude_filter
        self.last: AhrsOutput | None = None

    @classmethod
    def from_config(
        cls,
        config: Mpu9250Config,
        open_bus: Callable[[], SmbusLike],
        clock: Clock,
        calibration: ImuCalibration | None = None,
        *,
        sleep: Callable[[float], None] = time.sleep,
        queue_size: int = 256,
        backpressure: bool = False,
    ) -> Mpu9250AttitudeSource:
        """A source with the fusion settings and mounting of `config` (options as for
        `Mpu9250Source`)."""
        source = Mpu9250Source(
            config, open_bus, clock, sleep=sleep, queue_size=queue_size, backpressure=backpressure
        )
        filt = AttitudeFilter(fusion_settings(config), calibration, board_to_body(config))
        return cls(source, filt)

    @property
    def health(self) -> Mpu9250Health:
        """The chip's counters."""
        return self.source.health

    @property
    def ahrs_health(self) -> AhrsHealth | None:
        """Fusion's flags after the latest sample (None before the first)."""
        return None if self.last is None else self.last.health

    async def __aenter__(self) -> Self:
        await self.source.__aenter__()
        return self

    async def __aexit__(
        self,
        exc_type: type[BaseException] | None,
        exc: BaseException | None,
        tb: TracebackType | None,
    ) -> None:
        await self.source.__aexit__(exc_type, exc, tb)

    async def outputs(self) -> AsyncGenerator[AhrsOutput, None]:
        """Every fused sample, in order."""
        async for sample in self.source:
            self.last = self.filter.update(sample)
            yield self.last

    def __aiter__(self) -> AsyncGenerator[AttitudeSample, None]:
        return self._attitudes()

    async def _attitudes(self) -> AsyncGenerator[AttitudeSample, None]:
        async for out in self.outputs():
            yield out.attitude
