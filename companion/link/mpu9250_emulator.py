"""An emulated MPU9250 + AK8963 behind the smbus2 interface the driver uses.

`EmulatedBus` answers `read_byte_data`, `write_byte_data`, `read_i2c_block_data` and `close`
like `smbus2.SMBus` with both chips on it: register maps, hardware reset, the sample-rate
divider and range settings, the data-ready flag (cleared when INT_STATUS is read), the I2C
bypass that makes the AK8963 visible at 0x0C, its fuse ROM (ASA), 16-bit continuous mode at
100 Hz, DRDY/ST2 handshake and overflow flag, a burst read that returns one sample whole,
and the digital low-pass filter's delay (as a pure delay: each sample shows the motion that
long before the chip wrote it; its attenuation is not modelled). The real driver runs against
it unchanged: this is the only layer that is faked. Its register map (`reg`) is its own,
written from the datasheets, not the driver's: a wrong address or unit in the driver shows as
a driver that does not work against it.

Its measurements come from a known `Motion` (attitude, body rates and acceleration as
functions of time) read on a `Clock` (a `ManualClock` in tests: simulated time), turned into
board axes through the true mounting, and spoiled by `SensorErrors` (gyroscope bias with
temperature drift, accelerometer offsets and scales, hard and soft iron, noise). `Faults` can
be switched on at any time: NACKs, a device that stops answering, stuck data registers,
data-ready that never comes, a wrong WHO_AM_I, a missing magnetometer, magnetic overflow.
"""

from __future__ import annotations

import errno
import math
from collections.abc import Callable
from dataclasses import dataclass
from typing import ClassVar, Protocol

import numpy as np
import numpy.typing as npt
from scipy.spatial.transform import Rotation

from companion.clock import Clock

FloatArray = npt.NDArray[np.float64]


class reg:  # noqa: N801 - read as the chips' register map, `reg.WHO_AM_I`
    """The two chips as their datasheets give them: the MPU-9250 register map RM-MPU-9250A-00
    rev 1.6 (addresses, bits, the filters' delays), its product specification PS-MPU-9250A-01
    (the temperature sensor's 333.87 LSB/degC, 21 degC at 0) and the AK8963 datasheet
    (registers, 0.15 uT/LSB at 16 bits)."""

    SMPLRT_DIV = 0x19
    CONFIG = 0x1A
    GYRO_CONFIG = 0x1B
    ACCEL_CONFIG = 0x1C
    ACCEL_CONFIG2 = 0x1D
    INT_PIN_CFG = 0x37
    INT_ENABLE = 0x38
    INT_STATUS = 0x3A
    ACCEL_XOUT_H = 0x3B  # then ACCEL Y, Z, TEMP, GYRO X, Y, Z: 14 bytes, big-endian
    USER_CTRL = 0x6A
    PWR_MGMT_1 = 0x6B
    WHO_AM_I = 0x75
    H_RESET = 0x80  # PWR_MGMT_1
    SLEEP = 0x40  # PWR_MGMT_1
    BYPASS_EN = 0x02  # INT_PIN_CFG
    I2C_MST_EN = 0x20  # USER_CTRL
    RAW_RDY_EN = 0x01  # INT_ENABLE
    RAW_DATA_RDY_INT = 0x01  # INT_STATUS
    INTERNAL_RATE_HZ = 1000.0  # with DLPF_CFG 1-6; the sample rate is this / (1 + SMPLRT_DIV)
    # the filters' delay by DLPF_CFG (CONFIG) and A_DLPFCFG (ACCEL_CONFIG2), 1 to 6, seconds
    GYRO_DELAY_S_BY_CFG: ClassVar[dict[int, float]] = {
        1: 2.9e-3,
        2: 3.9e-3,
        3: 5.9e-3,
        4: 9.9e-3,
        5: 17.85e-3,
        6: 33.48e-3,
    }
    ACCEL_DELAY_S_BY_CFG: ClassVar[dict[int, float]] = {
        1: 1.88e-3,
        2: 2.88e-3,
        3: 4.88e-3,
        4: 8.87e-3,
        5: 16.83e-3,
        6: 32.48e-3,
    }
    TEMP_LSB_PER_C = 333.87  # TEMP_degC = TEMP_OUT / 333.87 + 21
    TEMP_AT_ZERO_C = 21.0

    AK8963_ADDRESS = 0x0C
    AK_WIA = 0x00
    AK_WIA_VALUE = 0x48
    AK_ST1 = 0x02
    AK_ST1_DRDY = 0x01
    AK_HXL = 0x03  # then HXH, HYL, HYH, HZL, HZH, ST2: little-endian
    AK_ST2 = 0x09
    AK_ST2_HOFL = 0x08
    AK_ST2_BITM = 0x10  # 16-bit output
    AK_CNTL1 = 0x0A
    AK_CNTL1_16BIT = 0x10  # CNTL1's BIT: 16-bit output, else 14-bit
    AK_CNTL2 = 0x0B
    AK_SRST = 0x01  # CNTL2
    AK_ASAX = 0x10
    AK_MODE_POWER_DOWN = 0x00
    AK_MODE_CONTINUOUS_100HZ = 0x06
    AK_MODE_FUSE_ROM = 0x0F
    AK_UT_PER_LSB_16BIT = 0.15
    AK_UT_PER_LSB_14BIT = 0.6


GRAVITY_NED_M_S2 = np.array([0.0, 0.0, 9.80665])


@dataclass(frozen=True, slots=True, eq=False)
class MotionState:
    """The vehicle at one instant: attitude (body FRD -> NED matrix), body FRD rates, NED
    acceleration."""

    body_to_ned_m: FloatArray
    rates_body_rad_s: FloatArray
    accel_ned_m_s2: FloatArray

    @property
    def body_to_ned(self) -> Rotation:
        """The attitude as a rotation."""
        return Rotation.from_matrix(self.body_to_ned_m)


class Motion(Protocol):
    """A known motion: the vehicle's state as a function of time."""

    def state(self, t_s: float) -> MotionState:
        """The state at `t_s`."""
        ...


@dataclass(frozen=True, slots=True)
class Angle:
    """One Euler angle over time, radians: offset + rate * t + sum of sines."""

    offset_rad: float = 0.0
    rate_rad_s: float = 0.0
    sines: tuple[tuple[float, float, float], ...] = ()
    """(amplitude_rad, frequency_hz, phase_rad) terms."""

    def value(self, t_s: float) -> tuple[float, float]:
        """(angle, angle rate) at `t_s`."""
        angle = self.offset_rad + self.rate_rad_s * t_s
        rate = self.rate_rad_s
        for amp, freq, phase in self.sines:
            w = 2.0 * math.pi * freq
            angle += amp * math.sin(w * t_s + phase)
            rate += amp * w * math.cos(w * t_s + phase)
        return angle, rate


@dataclass(frozen=True, slots=True)
class EulerMotion:
    """A motion given by aerospace Z-Y-X Euler angles over time, plus NED acceleration
    `accel_sines_ned` ((amplitude_m_s2 x3), frequency_hz) terms."""

    yaw: Angle = Angle()
    pitch: Angle = Angle()
    roll: Angle = Angle()
    accel_sines_ned: tuple[tuple[tuple[float, float, float], float], ...] = ()

    def state(self, t_s: float) -> MotionState:
        """The attitude, its body rates (exact, from the Euler rates) and the acceleration."""
        psi, psi_dot = self.yaw.value(t_s)
        theta, theta_dot = self.pitch.value(t_s)
        phi, phi_dot = self.roll.value(t_s)
        sphi, cphi = math.sin(phi), math.cos(phi)
        sth, cth = math.sin(theta), math.cos(theta)
        rates = np.array(
            [
                phi_dot - psi_dot * sth,
                theta_dot * cphi + psi_dot * sphi * cth,
                -theta_dot * sphi + psi_dot * cphi * cth,
            ]
        )
        accel = np.zeros(3)
        for amp, freq in self.accel_sines_ned:
            accel += np.asarray(amp) * math.sin(2.0 * math.pi * freq * t_s)
        spsi, cpsi = math.sin(psi), math.cos(psi)
        # Rz(psi) @ Ry(theta) @ Rx(phi)
        m = np.array(
            [
                [cpsi * cth, cpsi * sth * sphi - spsi * cphi, cpsi * sth * cphi + spsi * sphi],
                [spsi * cth, spsi * sth * sphi + cpsi * cphi, spsi * sth * cphi - cpsi * sphi],
                [-sth, cth * sphi, cth * cphi],
            ]
        )
        return MotionState(m, rates, accel)


@dataclass(frozen=True, slots=True, eq=False)
class Hold:
    """Holding still at an attitude given as a body FRD -> NED matrix (any attitude, no
    Euler angles, so no gimbal lock)."""

    body_to_ned_m: FloatArray

    def state(self, t_s: float) -> MotionState:
        """The same attitude at every time, at rest."""
        return MotionState(np.asarray(self.body_to_ned_m), np.zeros(3), np.zeros(3))


def board_axis_up(axis: str, board_to_body: Rotation) -> Hold:
    """Holding still with a board axis ("+x", "-z", ...) pointing up."""
    sign = 1.0 if axis[0] == "+" else -1.0
    board = np.zeros(3)
    board["xyz".index(axis[1])] = sign
    body = board_to_body.apply(board)
    body_to_ned, _ = Rotation.align_vectors([[0.0, 0.0, -1.0]], [body])
    return Hold(body_to_ned.as_matrix())


def still(roll_deg: float = 0.0, pitch_deg: float = 0.0, yaw_deg: float = 0.0) -> EulerMotion:
    """Holding still at an attitude."""
    return EulerMotion(
        yaw=Angle(math.radians(yaw_deg)),
        pitch=Angle(math.radians(pitch_deg)),
        roll=Angle(math.radians(roll_deg)),
    )


def varied_motion() -> EulerMotion:
    """About a minute's worth of varied flying: yawing right round, rolling and pitching by
    up to about 35 degrees at several frequencies, with the gentle accelerations (up to
    about 0.4 m/s^2) of a vehicle holding station."""
    return EulerMotion(
        yaw=Angle(
            0.3,
            math.radians(6.0),
            ((math.radians(40.0), 0.05, 0.0), (math.radians(10.0), 0.31, 1.0)),
        ),
        pitch=Angle(0.0, 0.0, ((math.radians(20.0), 0.11, 0.3), (math.radians(8.0), 0.53, 2.0))),
        roll=Angle(0.0, 0.0, ((math.radians(25.0), 0.07, 1.1), (math.radians(8.0), 0.43, 0.2))),
        accel_sines_ned=(((0.2, 0.15, 0.1), 0.2), ((0.1, 0.1, 0.1), 0.9)),
    )


def tumble() -> EulerMotion:
    """Turning slowly through (nearly) all orientations: for the magnetometer calibration."""
    return EulerMotion(
        yaw=Angle(0.0, math.radians(37.0)),
        pitch=Angle(0.0, 0.0, ((math.radians(80.0), 0.043, 0.0),)),
        roll=Angle(0.0, 0.0, ((math.radians(175.0), 0.029, 0.5),)),
    )


class SwitchableMotion:
    """A motion that can be switched to another at any time (a person moving the board)."""

    def __init__(self, motion: Motion) -> None:
        self.motion = motion

    def state(self, t_s: float) -> MotionState:
        return self.motion.state(t_s)


@dataclass(frozen=True, slots=True, eq=False)
class SensorErrors:
    """What the emulated sensors get wrong (board axes)."""

    gyro_bias_dps: tuple[float, float, float] = (0.8, -1.3, 0.5)
    gyro_drift_dps_per_c: tuple[float, float, float] = (0.02, -0.01, 0.015)
    gyro_noise_dps: float = 0.05
    accel_offset_m_s2: tuple[float, float, float] = (0.25, -0.18, 0.35)
    accel_scale: tuple[float, float, float] = (1.02, 0.985, 1.01)
    accel_noise_m_s2: float = 0.02
    mag_field_ned_ut: tuple[float, float, float] = (40.0, 0.0, 30.0)
    mag_hard_iron_ut: tuple[float, float, float] = (18.0, -25.0, 9.0)
    mag_soft_iron: tuple[tuple[float, float, float], ...] = (
        (1.08, 0.04, -0.02),
        (0.04, 0.94, 0.03),
        (-0.02, 0.03, 1.02),
    )
    mag_noise_ut: float = 0.3
    asa: tuple[int, int, int] = (176, 178, 165)
    temperature_start_c: float = 25.0
    temperature_rate_c_per_s: float = 0.05

    @classmethod
    def perfect(cls) -> SensorErrors:
        """No bias, offsets, iron or drift; only the chip's own noise (0.01 deg/s/sqrt(Hz)
        and 300 ug/sqrt(Hz), product specification 3.1 and 3.2, over about 60 Hz: more than a
        count even at 2000 deg/s and 16 g, so that, as on the chip, two samples in a row are
        never the same and a repeated one is a re-read)."""
        return cls(
            gyro_bias_dps=(0.0, 0.0, 0.0),
            gyro_drift_dps_per_c=(0.0, 0.0, 0.0),
            gyro_noise_dps=0.08,
            accel_offset_m_s2=(0.0, 0.0, 0.0),
            accel_scale=(1.0, 1.0, 1.0),
            accel_noise_m_s2=0.023,
            mag_hard_iron_ut=(0.0, 0.0, 0.0),
            mag_soft_iron=((1.0, 0.0, 0.0), (0.0, 1.0, 0.0), (0.0, 0.0, 1.0)),
            mag_noise_ut=0.05,
            temperature_rate_c_per_s=0.0,
        )


@dataclass(slots=True)
class Faults:
    """Faults to inject; change them at any time."""

    who_am_i: int = 0x71
    nack_next: int = 0
    """The next N transactions (any address) are not acknowledged."""
    absent: bool = False
    """Nothing answers at the MPU9250's address (unplugged, wrong address)."""
    timeout: bool = False
    """Every transaction times out (SCL held low)."""
    stuck: bool = False
    """The data registers stop updating."""
    stuck_until_reset: bool = True
    """A hardware reset (PWR_MGMT_1 H_RESET) clears `stuck`."""
    data_ready_never: bool = False
    """INT_STATUS never reports new data."""
    mag_absent: bool = False
    """The AK8963 does not answer."""
    mag_overflow: bool = False
    """Every magnetometer reading has the overflow flag (HOFL) set."""
    mag_locked: bool = False
    """The AK8963 never reports data-ready again until its soft reset (CNTL2 SRST): as the
    real chip's data protection does after a read that never reached ST2."""


def _nack() -> OSError:
    return OSError(errno.EREMOTEIO, "Remote I/O error")


def _be16(value: int) -> tuple[int, int]:
    v = value & 0xFFFF
    return v >> 8, v & 0xFF


def _clamp16(value: float) -> int:
    return int(max(-32768, min(32767, round(value))))


class EmulatedBus:
    """An I2C bus with an emulated MPU9250 (at `address`) and its AK8963 (at 0x0C).

    Measurements are taken at the chip's sample ticks (k / rate on `clock`), of `motion`,
    seen through `board_to_body` (the true mounting), with `errors` and `seed`'s noise.
    """

    def __init__(
        self,
        motion: Motion,
        clock: Clock,
        *,
        address: int = 0x68,
        board_to_body: Rotation | None = None,
        errors: SensorErrors | None = None,
        faults: Faults | None = None,
        seed: int = 0,
    ) -> None:
        self.motion = motion
        self.clock = clock
        self.address = address
        self.board_to_body = (
            board_to_body
            if board_to_body is not None
            else Rotation.from_euler("x", 180, degrees=True)
        )
        self._body_to_board_m = self.board_to_body.inv().as_matrix()
        self.errors = errors or SensorErrors()
        self.faults = faults or Faults()
        self._rng = np.random.default_rng(seed)
        self.transactions = 0
        self.closed = False
        self._mpu = bytearray(128)
        self._ak = bytearray(32)
        self._reset_mpu()
        self._reset_ak()
        self._status_tick = -1
        self._data_tick = -1
        self._mag_tick_read = -1
        self._mag_tick_latched = -1
        self._data_cache: bytes = bytes(14)
        self._burst: bytes | None = None
        self._mag_cache: bytes = bytes(7)
        self._scheduled: list[tuple[float, Callable[[Faults], None]]] = []

    def at(self, t_s: float, change: Callable[[Faults], None]) -> None:
        """Applies `change` to the faults at the first transaction at or after `t_s` on the
        clock (deterministic, whatever thread the driver runs in)."""
        self._scheduled.append((t_s, change))
        self._scheduled.sort(key=lambda item: item[0])

    # --- register state -------------------------------------------------------------------

    def _reset_mpu(self) -> None:
        self._mpu[:] = bytes(128)
        self._mpu[reg.PWR_MGMT_1] = 0x01
        self._mpu[reg.WHO_AM_I] = self.faults.who_am_i & 0xFF
        if self.faults.stuck_until_reset:
            self.faults.stuck = False

    def _reset_ak(self) -> None:
        self._ak[:] = bytes(32)
        self._ak[reg.AK_WIA] = reg.AK_WIA_VALUE
        self._ak_mode = reg.AK_MODE_POWER_DOWN

    @property
    def sample_rate_hz(self) -> float:
        """The rate the chip is set to (1 kHz / (1 + SMPLRT_DIV))."""
        return reg.INTERNAL_RATE_HZ / (1 + self._mpu[reg.SMPLRT_DIV])

    @property
    def gyro_range_dps(self) -> int:
        return (250, 500, 1000, 2000)[(self._mpu[reg.GYRO_CONFIG] >> 3) & 3]

    @property
    def accel_range_g(self) -> int:
        return (2, 4, 8, 16)[(self._mpu[reg.ACCEL_CONFIG] >> 3) & 3]

    def _bypass(self) -> bool:
        return bool(self._mpu[reg.INT_PIN_CFG] & reg.BYPASS_EN) and not (
            self._mpu[reg.USER_CTRL] & reg.I2C_MST_EN
        )

    def _asleep(self) -> bool:
        return bool(self._mpu[reg.PWR_MGMT_1] & reg.SLEEP)

    @property
    def asleep(self) -> bool:
        """The MPU's SLEEP bit (PWR_MGMT_1): what closing the driver sets."""
        return self._asleep()

    @property
    def mag_mode(self) -> int:
        """The AK8963's mode (CNTL1 low bits): 0x00 powered down, 0x06 continuous 100 Hz."""
        return self._ak_mode & 0x0F

    def temperature_c(self, t_s: float) -> float:
        """The chip's temperature at `t_s`."""
        e = self.errors
        return e.temperature_start_c + e.temperature_rate_c_per_s * t_s

    # --- measurements ----------------------------------------------------------------------

    @property
    def data_tick(self) -> int:
        """The sample the data registers hold, as k of its time k / rate (-1 before the first):
        the truth against which skipped and repeated reads are counted in tests."""
        return self._data_tick

    def _filter_delays_s(self) -> tuple[float, float]:
        """The gyroscope's and the accelerometer's low-pass filter delay as configured (none
        for a DLPF_CFG the driver does not use)."""
        return (
            reg.GYRO_DELAY_S_BY_CFG.get(self._mpu[reg.CONFIG] & 0x07, 0.0),
            reg.ACCEL_DELAY_S_BY_CFG.get(self._mpu[reg.ACCEL_CONFIG2] & 0x07, 0.0),
        )

    def _tick(self, rate_hz: float) -> int:
        return math.floor(self.clock.now_s() * rate_hz + 1e-9)

    def truth(self, t_s: float) -> MotionState:
        """The true motion at `t_s` (what the test compares against)."""
        return self.motion.state(t_s)

    def _measure(self, tick: int) -> bytes:
        e = self.errors
        t_s = tick / self.sample_rate_hz
        gyro_delay_s, accel_delay_s = self._filter_delays_s()
        gyro_st = self.motion.state(t_s - gyro_delay_s)
        st = self.motion.state(t_s - accel_delay_s)
        body_to_board = self._body_to_board_m
        rates_board = body_to_board @ gyro_st.rates_body_rad_s
        specific_ned = st.accel_ned_m_s2 - GRAVITY_NED_M_S2
        accel_board = body_to_board @ (st.body_to_ned_m.T @ specific_ned)
        temp_c = self.temperature_c(t_s)
        gyro_dps = (
            np.degrees(rates_board)
            + np.asarray(e.gyro_bias_dps)
            + np.asarray(e.gyro_drift_dps_per_c) * (temp_c - e.temperature_start_c)
            + self._rng.normal(0.0, e.gyro_noise_dps, 3)
        )
        accel = (
            accel_board * np.asarray(e.accel_scale)
            + np.asarray(e.accel_offset_m_s2)
            + self._rng.normal(0.0, e.accel_noise_m_s2, 3)
        )
        gyro_lsb = 32768.0 / self.gyro_range_dps
        accel_lsb = 32768.0 / (self.accel_range_g * 9.80665)
        words = [_clamp16(a * accel_lsb) for a in accel]
        words.append(_clamp16((temp_c - reg.TEMP_AT_ZERO_C) * reg.TEMP_LSB_PER_C))
        words += [_clamp16(g * gyro_lsb) for g in gyro_dps]
        out = bytearray()
        for w in words:
            out += bytes(_be16(w))
        return bytes(out)

    def _measure_mag(self, tick: int) -> bytes:
        e = self.errors
        t_s = tick / 100.0
        st = self.motion.state(t_s)
        field_board = self._body_to_board_m @ (st.body_to_ned_m.T @ np.asarray(e.mag_field_ned_ut))
        measured = np.asarray(e.mag_soft_iron) @ field_board + np.asarray(e.mag_hard_iron_ut)
        measured = measured + self._rng.normal(0.0, e.mag_noise_ut, 3)
        ak = np.array([measured[1], measured[0], -measured[2]])
        adjust = np.array([(a - 128) * 0.5 / 128.0 + 1.0 for a in e.asa])
        # the output width CNTL1 asked for: a driver that forgot 16 bits reads 4x the field
        wide = bool(self._ak_mode & reg.AK_CNTL1_16BIT)
        ut_per_lsb = reg.AK_UT_PER_LSB_16BIT if wide else reg.AK_UT_PER_LSB_14BIT
        limit = 32760 if wide else 8190
        counts = ak / (ut_per_lsb * adjust)
        overflow = bool(np.any(np.abs(counts) > limit)) or self.faults.mag_overflow
        out = bytearray()
        for c in counts:
            v = int(max(-limit, min(limit, round(c)))) & 0xFFFF
            out += bytes((v & 0xFF, v >> 8))  # little-endian, HXL first
        st2 = (reg.AK_ST2_BITM if wide else 0) | (reg.AK_ST2_HOFL if overflow else 0)
        out.append(st2)
        return bytes(out)

    def _mpu_data(self) -> bytes:
        tick = self._tick(self.sample_rate_hz)
        if not self.faults.stuck and tick != self._data_tick and not self._asleep():
            self._data_cache = self._measure(tick)
            self._data_tick = tick
        return self._data_cache

    # --- smbus2 interface --------------------------------------------------------------------

    def _enter(self, op: str, address: int, register: int) -> None:
        if self.closed:
            raise OSError(errno.EBADF, "Bad file descriptor")
        self.transactions += 1
        now_s = self.clock.now_s()
        while self._scheduled and self._scheduled[0][0] <= now_s:
            self._scheduled.pop(0)[1](self.faults)
        if self.faults.timeout:
            raise TimeoutError(errno.ETIMEDOUT, "Connection timed out")
        if self.faults.nack_next > 0:
            self.faults.nack_next -= 1
            raise _nack()
        if address == self.address:
            if self.faults.absent:
                raise _nack()
            return
        if address == reg.AK8963_ADDRESS and self._bypass() and not self.faults.mag_absent:
            return
        raise _nack()

    def _read_mpu(self, register: int) -> int:
        if reg.ACCEL_XOUT_H <= register < reg.ACCEL_XOUT_H + 14:
            data = self._burst if self._burst is not None else self._mpu_data()
            return data[register - reg.ACCEL_XOUT_H]
        if register == reg.INT_STATUS:
            tick = self._tick(self.sample_rate_hz)
            ready = tick > self._status_tick and not self.faults.data_ready_never
            enabled = bool(self._mpu[reg.INT_ENABLE] & reg.RAW_RDY_EN)
            ready = ready and not self._asleep() and enabled
            if ready:
                self._status_tick = tick
            return reg.RAW_DATA_RDY_INT if ready else 0
        if register == reg.WHO_AM_I:
            return self.faults.who_am_i & 0xFF
        return self._mpu[register]

    def _read_ak(self, register: int) -> int:
        continuous = (self._ak_mode & 0x0F) == reg.AK_MODE_CONTINUOUS_100HZ
        if register == reg.AK_ST1:
            if not continuous or self.faults.mag_locked:
                return 0
            tick = self._tick(100.0)
            if tick > self._mag_tick_read:
                if tick != self._mag_tick_latched:
                    self._mag_cache = self._measure_mag(tick)
                    self._mag_tick_latched = tick
                return reg.AK_ST1_DRDY
            return 0
        if reg.AK_HXL <= register <= reg.AK_ST2:
            if register == reg.AK_ST2:
                self._mag_tick_read = self._mag_tick_latched
            return self._mag_cache[register - reg.AK_HXL]
        if reg.AK_ASAX <= register <= reg.AK_ASAX + 2:
            if (self._ak_mode & 0x0F) != reg.AK_MODE_FUSE_ROM:
                return 0
            return self.errors.asa[register - reg.AK_ASAX]
        if register == reg.AK_CNTL1:
            return self._ak_mode
        return self._ak[register]

    def read_byte_data(self, i2c_addr: int, register: int) -> int:
        """smbus2: read one register."""
        self._enter("read", i2c_addr, register)
        return self._read_mpu(register) if i2c_addr == self.address else self._read_ak(register)

    def read_i2c_block_data(self, i2c_addr: int, register: int, length: int) -> list[int]:
        """smbus2: read `length` registers from `register` on (auto-increment)."""
        self._enter("block read", i2c_addr, register)
        if i2c_addr != self.address:
            return [self._read_ak(register + i) for i in range(length)]
        # The chip copies its data registers to the ones read while the bus is idle: a burst
        # that spans one of its samples still reads one sample, whole.
        if register < reg.ACCEL_XOUT_H + 14 and register + length > reg.ACCEL_XOUT_H:
            self._burst = self._mpu_data()
        try:
            return [self._read_mpu(register + i) for i in range(length)]
        finally:
            self._burst = None

    def write_byte_data(self, i2c_addr: int, register: int, value: int) -> None:
        """smbus2: write one register."""
        self._enter("write", i2c_addr, register)
        if i2c_addr == self.address:
            if register == reg.PWR_MGMT_1 and value & reg.H_RESET:
                self._reset_mpu()  # the AK8963 keeps its state (it has its own reset)
                return
            if register == reg.WHO_AM_I:
                return
            self._mpu[register] = value & 0xFF
            return
        if register == reg.AK_CNTL2 and value & reg.AK_SRST:
            self._reset_ak()
            self.faults.mag_locked = False
            return
        if register == reg.AK_CNTL1:
            self._ak_mode = value & 0x1F
            self._mag_tick_read = self._tick(100.0)
            return
        self._ak[register] = value & 0xFF

    def close(self) -> None:
        """smbus2: close the bus."""
        self.closed = True
