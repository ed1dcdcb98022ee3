"""`companion imu calibrate` and `companion imu stream`: the local MPU9250 IMU.

`calibrate` walks a person through the calibration: keep the IMU still (gyroscope bias), lay
it on each of its six faces (accelerometer offsets and scales), turn it slowly through every
orientation (magnetometer hard and soft iron); then it saves the calibration file that
`attitude.mpu9250.calibration_file` names. Each step waits for Enter on stdin, so it can also
be driven by a script (`yes '' | head -n 8 | companion imu calibrate ...`: eight steps).

`stream` prints the fused attitude, body rates and Fusion's flags at `--print-hz`, then (at
`--seconds`, or at the first Ctrl-C) a summary of the source's health.

With `--emulate` both run against the emulated MPU9250 + AK8963 on simulated time (as fast
as the computer goes): `calibrate` moves the emulated board itself at each step, and
`stream` flies it through a minute of varied motion and also reports its error against the
emulator's truth.
"""

from __future__ import annotations

import argparse
import asyncio
import contextlib
import json
import math
import signal
import sys
from collections.abc import AsyncIterator, Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
from scipy.spatial.transform import Rotation

from companion.clock import Clock, ManualClock, MonotonicClock
from companion.commands.argtypes import (
    DefaultsHelpFormatter,
    non_negative_float,
    non_negative_int,
    positive_float,
    unwritable_file,
)
from companion.config import Config, Mpu9250Config
from companion.estimation.ahrs import (
    AXIS_NAMES,
    AhrsError,
    ImuCalibration,
    ImuSample,
    estimate_gyro_bias,
    fit_accelerometer_six_position,
    fit_magnetometer_ellipsoid,
    load_calibration,
    position_name,
    save_calibration,
)
from companion.estimation.frames import euler_zyx
from companion.link.mpu9250 import (
    Mpu9250AttitudeSource,
    Mpu9250Error,
    Mpu9250Source,
    SmbusLike,
    board_to_body,
    open_smbus,
)
from companion.link.mpu9250_emulator import (
    EmulatedBus,
    Motion,
    SensorErrors,
    SwitchableMotion,
    board_axis_up,
    still,
    tumble,
    varied_motion,
)

DEFAULT_CALIBRATION_FILE = Path("imu-calibration.json")

POSITION_HINTS = {
    "+x": "the board's +X arrow pointing straight up",
    "-x": "the board's +X arrow pointing straight down",
    "+y": "the board's +Y arrow pointing straight up",
    "-y": "the board's +Y arrow pointing straight down",
    "+z": "the board flat, components facing up",
    "-z": "the board flat, components facing down",
}


def register(sub: Any, common: argparse.ArgumentParser) -> None:
    """Adds `imu` with its `calibrate` and `stream` subcommands."""
    parser = sub.add_parser("imu", help="the local MPU9250 IMU: calibrate it, stream attitude")
    inner = parser.add_subparsers(dest="imu_command", required=True, metavar="SUBCOMMAND")

    emulate = argparse.ArgumentParser(add_help=False)
    emulate.add_argument(
        "--emulate",
        action="store_true",
        help="use the emulated MPU9250 on simulated time instead of the chip",
    )
    emulate.add_argument(
        "--seed", type=non_negative_int, default=0, help="emulated sensor noise seed"
    )

    cal = inner.add_parser(
        "calibrate",
        parents=[common, emulate],
        help="walk through the IMU calibration and save the calibration file",
        description=__doc__,
        formatter_class=DefaultsHelpFormatter,
    )
    cal.add_argument(
        "--out",
        type=Path,
        default=None,
        help="calibration file to write (default: attitude.mpu9250.calibration_file, "
        f"else {DEFAULT_CALIBRATION_FILE})",
    )
    cal.add_argument("--still-s", type=positive_float, default=5.0, help="gyroscope step, seconds")
    cal.add_argument("--position-s", type=positive_float, default=2.0, help="each face, seconds")
    cal.add_argument(
        "--tumble-s", type=positive_float, default=40.0, help="magnetometer step, seconds"
    )
    cal.set_defaults(run=run_calibrate)

    stream = inner.add_parser(
        "stream",
        parents=[common, emulate],
        help="print live attitude, rates and Fusion's flags",
        description=__doc__,
        formatter_class=DefaultsHelpFormatter,
    )
    stream.add_argument(
        "--seconds",
        type=positive_float,
        default=None,
        help="stop after this many seconds of samples (default: 60 emulated, else until Ctrl-C)",
    )
    stream.add_argument("--print-hz", type=positive_float, default=10.0, help="lines per second")
    stream.add_argument("--json", action="store_true", help="JSON lines instead of text")
    stream.add_argument(
        "--calibration",
        type=Path,
        default=None,
        help="calibration file (default: attitude.mpu9250.calibration_file)",
    )
    stream.add_argument(
        "--settle-s",
        type=non_negative_float,
        default=15.0,
        help="emulated: errors against the truth are summarised after this long",
    )
    stream.set_defaults(run=run_stream)


@dataclass
class Rig:
    """Where samples come from: the chip, or the emulated one on simulated time."""

    config: Mpu9250Config
    clock: Clock
    open_bus: Callable[[], SmbusLike]
    sleep: Callable[[float], None] | None = None
    emulated: EmulatedBus | None = None
    motion: SwitchableMotion | None = None

    def source_options(self) -> dict[str, Any]:
        """Options of `Mpu9250Source` for this rig."""
        if self.emulated is None:
            return {}
        assert self.sleep is not None
        return {"sleep": self.sleep, "backpressure": True}


def chip_rig(config: Mpu9250Config) -> Rig:
    """The real chip on /dev/i2c-`config.bus`."""
    return Rig(config, MonotonicClock(), lambda: open_smbus(config.bus))


def emulated_rig(config: Mpu9250Config, seed: int = 0, errors: SensorErrors | None = None) -> Rig:
    """An emulated chip, mounted as configured, on a simulated clock, with `errors` (the
    emulator's default bias, offsets, iron and noise where None) and `seed`'s noise."""
    clock = ManualClock()
    motion = SwitchableMotion(still())
    bus = EmulatedBus(
        motion,
        clock,
        address=config.address,
        board_to_body=board_to_body(config),
        errors=errors,
        seed=seed,
    )

    def open_bus() -> SmbusLike:
        bus.closed = False
        return bus

    return Rig(config, clock, open_bus, clock.advance, bus, motion)


def _wrap_deg(angle_deg: float) -> float:
    return (angle_deg + 180.0) % 360.0 - 180.0


def _rpy_deg(rotation: Rotation) -> tuple[float, float, float]:
    yaw, pitch, roll = euler_zyx(rotation)
    return math.degrees(roll), math.degrees(pitch), math.degrees(yaw)


def _error_rpy_deg(estimate: Rotation, truth: Rotation) -> list[float]:
    """The estimate's roll, pitch and yaw less the truth's, degrees, each in [-180, 180)."""
    est, ref = _rpy_deg(estimate), _rpy_deg(truth)
    return [_wrap_deg(e - r) for e, r in zip(est, ref, strict=True)]


async def attitude_errors(
    rig: Rig, calibration: ImuCalibration | None, motion: Motion, seconds: float
) -> np.ndarray:
    """Flies an emulated rig through `motion` for `seconds` with the fusion of the service
    (`Mpu9250AttitudeSource`), and compares each attitude with the emulator's truth at the
    attitude's stamp. Returns one row per attitude: seconds since the first, then the
    absolute roll, pitch and yaw errors in degrees."""
    if rig.emulated is None or rig.motion is None:
        raise ValueError("attitude errors need an emulated rig: the chip has no truth")
    rig.motion.motion = motion
    source = Mpu9250AttitudeSource.from_config(
        rig.config, rig.open_bus, rig.clock, calibration, **rig.source_options()
    )
    rows: list[tuple[float, float, float, float]] = []
    t0: float | None = None
    async with source, contextlib.aclosing(aiter(source)) as stream:
        async for att in stream:
            t0 = att.t_s if t0 is None else t0
            if att.t_s - t0 > seconds:
                break
            err = _error_rpy_deg(att.rotation, rig.emulated.truth(att.t_s).body_to_ned)
            roll, pitch, yaw = (abs(e) for e in err)
            rows.append((att.t_s - t0, roll, pitch, yaw))
    return np.array(rows).reshape(-1, 4)


#: Samples in the first moments after the chip's reset are dropped (gyroscope start-up and
#: low-pass filter settling; a first all-zero sample would bias a position's mean).
SETTLE_AFTER_RESET_S = 0.2


async def collect(rig: Rig, seconds: float) -> list[ImuSample]:
    """Opens the source, gathers `seconds` of samples after it settles, closes it."""
    samples: list[ImuSample] = []
    first_s: float | None = None
    async with (
        Mpu9250Source(rig.config, rig.open_bus, rig.clock, **rig.source_options()) as src,
        contextlib.aclosing(aiter(src)) as stream,
    ):
        async for sample in stream:
            first_s = sample.t_s if first_s is None else first_s
            if sample.t_s - first_s < SETTLE_AFTER_RESET_S:
                continue
            samples.append(sample)
            if sample.t_s - samples[0].t_s >= seconds:
                break
    return samples


@dataclass
class CalibrationWalkthrough:
    """The steps of `imu calibrate`. `ask` shows a prompt and waits for the person;
    `say` prints. With an emulated rig, each step moves the emulated board as asked."""

    rig: Rig
    ask: Callable[[str], str]
    say: Callable[[str], None]
    still_s: float = 5.0
    position_s: float = 2.0
    tumble_s: float = 40.0

    def _move(self, motion: Motion) -> None:
        if self.rig.motion is not None:
            self.rig.motion.motion = motion

    def run(self) -> ImuCalibration:
        """Runs every step; raises `AhrsError` (bad data) or `Mpu9250Error` (the chip)."""
        mounting = board_to_body(self.rig.config)
        self.say("IMU calibration: three steps. Press Enter to start each one.")

        self.ask(f"1/3 gyroscope: put the IMU down and keep it still for {self.still_s:g} s. ")
        self._move(board_axis_up("+z", mounting))
        samples = asyncio.run(collect(self.rig, self.still_s))
        gyro_bias = estimate_gyro_bias([s.gyro_board_rad_s for s in samples])
        self.say(f"   gyroscope bias {np.round(np.degrees(gyro_bias), 3).tolist()} deg/s")

        means = []
        for i, axis in enumerate(AXIS_NAMES, start=1):
            self.ask(f"2/3 accelerometer, position {i}/6: {POSITION_HINTS[axis]}; hold still. ")
            self._move(board_axis_up(axis, mounting))
            samples = asyncio.run(collect(self.rig, self.position_s))
            estimate_gyro_bias([s.gyro_board_rad_s for s in samples])  # raises if it moved
            mean = np.mean([s.accel_board_m_s2 for s in samples], axis=0)
            self.say(f"   reads {np.round(mean, 3).tolist()} m/s^2 ({position_name(mean)} up)")
            means.append(mean)
        offset, scale = fit_accelerometer_six_position(means)
        self.say(
            f"   accelerometer offset {np.round(offset, 4).tolist()} m/s^2, "
            f"scale {np.round(scale, 4).tolist()}"
        )

        hard = np.zeros(3)
        soft = np.eye(3)
        if self.rig.config.use_magnetometer:
            self.ask(
                f"3/3 magnetometer: away from steel and magnets, turn the IMU slowly through "
                f"every orientation (all faces up and down, full turns) for {self.tumble_s:g} s. "
            )
            self._move(tumble())
            samples = asyncio.run(collect(self.rig, self.tumble_s))
            mags = [s.mag_board_ut for s in samples if s.mag_board_ut is not None]
            hard, soft = fit_magnetometer_ellipsoid(np.array(mags))
            corrected = (np.array(mags) - hard) @ soft.T
            strength = np.linalg.norm(corrected, axis=1)
            self.say(
                f"   hard iron {np.round(hard, 2).tolist()} uT, field "
                f"{strength.mean():.1f} +- {strength.std():.2f} uT after correction"
            )
        else:
            self.say("3/3 magnetometer: skipped (attitude.mpu9250.use_magnetometer = false)")
        self._move(still())
        return ImuCalibration(
            gyro_bias_board_rad_s=gyro_bias,
            accel_offset_board_m_s2=offset,
            accel_scale_board=scale,
            mag_hard_iron_board_ut=hard,
            mag_soft_iron_board=soft,
        )


def _ask_stdin(prompt: str) -> str:
    print(prompt, end="", flush=True)
    line = sys.stdin.readline()
    if not line:
        raise EOFError("no answer on stdin")
    print()
    return line


def run_calibrate(args: argparse.Namespace) -> int:
    """Runs the walkthrough and writes the calibration file; exit status 1 on failure."""
    from companion.cli import config_from_args

    config: Config = config_from_args(args)
    mpu = config.attitude.mpu9250
    out: Path = args.out or mpu.calibration_file or DEFAULT_CALIBRATION_FILE
    problem = unwritable_file(Path(out))
    if problem is not None:  # said now, not after the whole walkthrough
        print(f"companion imu calibrate: cannot write the calibration: {problem}", file=sys.stderr)
        return 2
    rig = emulated_rig(mpu, args.seed) if args.emulate else chip_rig(mpu)
    walk = CalibrationWalkthrough(
        rig,
        ask=_ask_stdin,
        say=print,
        still_s=args.still_s,
        position_s=args.position_s,
        tumble_s=args.tumble_s,
    )
    try:
        calibration = walk.run()
        save_calibration(calibration, out)
    except EOFError:
        print("companion imu calibrate: stdin ended before the last step", file=sys.stderr)
        return 1
    except (AhrsError, Mpu9250Error) as exc:
        print(f"companion imu calibrate: {exc}", file=sys.stderr)
        return 1
    print(f"calibration written to {out}")
    if args.out is not None and (
        mpu.calibration_file is None or mpu.calibration_file.resolve() != Path(out).resolve()
    ):
        print(f"use it with: --set attitude.mpu9250.calibration_file='\"{out}\"'")
    return 0


@contextlib.asynccontextmanager
async def _first_ctrl_c_stops() -> AsyncIterator[asyncio.Event]:
    """An event that the first Ctrl-C (SIGINT) sets, so that a stream run "until Ctrl-C"
    ends with its summary; a second Ctrl-C interrupts as usual (a stalled source)."""
    stop = asyncio.Event()
    loop = asyncio.get_running_loop()
    interrupted = False

    def on_sigint() -> None:
        nonlocal interrupted
        if interrupted:
            return  # a third: the shutdown under way (the chip put to sleep) goes on
        if stop.is_set():
            interrupted = True
            raise KeyboardInterrupt
        stop.set()

    try:
        loop.add_signal_handler(signal.SIGINT, on_sigint)
    except (NotImplementedError, RuntimeError, ValueError):  # not the main thread, or Windows
        yield stop
        return
    try:
        yield stop
    finally:
        if not interrupted:
            loop.remove_signal_handler(signal.SIGINT)
        # else kept, ignoring any more, until the loop closes: three quick Ctrl-Cs broke
        # the source's shutdown ("Event loop is closed", a reader task destroyed pending)


async def _stream(
    args: argparse.Namespace, rig: Rig, calibration: ImuCalibration | None, seconds: float | None
) -> dict[str, Any]:
    source = Mpu9250AttitudeSource.from_config(
        rig.config, rig.open_bus, rig.clock, calibration, **rig.source_options()
    )
    period_s = 1.0 / args.print_hz
    next_print_s = -math.inf
    t0: float | None = None
    max_err = np.zeros(3)
    compared = 0
    fused = 0
    async with (
        source,
        contextlib.aclosing(source.outputs()) as outputs,
        _first_ctrl_c_stops() as stop,
    ):
        async for out in outputs:
            t = out.attitude.t_s
            if t0 is None:
                t0 = t
            if stop.is_set() or (seconds is not None and t - t0 >= seconds):
                break
            fused += 1
            err = None
            if rig.emulated is not None:
                truth = rig.emulated.truth(t).body_to_ned
                err = _error_rpy_deg(out.attitude.rotation, truth)
                if t - t0 >= args.settle_s:
                    max_err = np.maximum(max_err, np.abs(err))
                    compared += 1
            if t < next_print_s:
                continue
            # on a fixed schedule: from each line's own time, every line's lateness (up to a
            # sample period) was added to the next wait (95 lines in 10 s at 10 Hz)
            next_print_s = t + period_s if next_print_s + period_s <= t else next_print_s + period_s
            roll, pitch, yaw = _rpy_deg(out.attitude.rotation)
            rates = np.degrees(out.rates_body_rad_s)
            h = out.health
            if args.json:
                record: dict[str, Any] = {
                    "t_s": round(t - t0, 4),
                    "roll_deg": round(roll, 3),
                    "pitch_deg": round(pitch, 3),
                    "yaw_deg": round(yaw, 3),
                    "rates_body_dps": [round(float(r), 3) for r in rates],
                    "q_body_to_ned": [round(v, 6) for v in out.attitude.q_body_to_ned],
                    "valid": h.valid,
                    "flags": list(h.flags()),
                    "acceleration_error_deg": round(h.acceleration_error_deg, 3),
                    "magnetic_error_deg": round(h.magnetic_error_deg, 3),
                }
                if err is not None:
                    record["error_rpy_deg"] = [round(e, 3) for e in err]
                print(json.dumps(record), flush=True)
            else:
                flags = ",".join(h.flags()) or "-"
                print(
                    f"t={t - t0:8.3f} s  roll {roll:7.2f}  pitch {pitch:7.2f}  yaw {yaw:7.2f} deg"
                    f"  rates {rates[0]:7.2f} {rates[1]:7.2f} {rates[2]:7.2f} deg/s  {flags}",
                    flush=True,
                )
    health = source.health
    summary: dict[str, Any] = {
        "fused_samples": fused,
        "samples_read": health.samples,
        "skipped_samples": health.skipped_samples,
        "duplicate_samples": health.duplicate_samples,
        "sample_rate_hz": round(source.source.driver.sample_rate_hz, 3),
        "bus_errors": health.bus_errors,
        "data_timeouts": health.data_timeouts,
        "stuck_events": health.stuck_events,
        "saturated_samples": health.saturated_samples,
        "mag_samples": health.mag_samples,
        "mag_overflows": health.mag_overflows,
        "reinits": health.reinits,
        "dropped": health.dropped,
        "fusion_restarts": source.filter.restarts,
        "calibrated": calibration is not None,
    }
    if rig.emulated is not None:
        summary["settle_s"] = args.settle_s
        summary["compared_samples"] = compared
        # none compared (the stream ended before --settle-s): no figure, not a perfect 0
        summary["max_error_rpy_deg"] = [round(float(e), 3) for e in max_err] if compared else None
    return summary


def run_stream(args: argparse.Namespace) -> int:
    """Streams until `--seconds` (or Ctrl-C); exit status 1 if the source stopped."""
    from companion.cli import config_from_args

    config: Config = config_from_args(args)
    mpu = config.attitude.mpu9250
    calibration_file = args.calibration or mpu.calibration_file
    calibration = None
    if calibration_file is not None:
        try:
            calibration = load_calibration(calibration_file)
        except AhrsError as exc:
            print(f"companion imu stream: {exc}", file=sys.stderr)
            return 2
    else:
        # a note: where stderr cannot take it (2>/dev/full), the stream still runs
        with contextlib.suppress(OSError):
            print(
                "companion imu stream: no calibration file, raw sensors "
                "(run `companion imu calibrate`)",
                file=sys.stderr,
            )
    seconds = args.seconds
    if args.emulate:
        rig = emulated_rig(mpu, args.seed)
        assert rig.motion is not None
        rig.motion.motion = varied_motion()
        seconds = 60.0 if seconds is None else seconds
    else:
        rig = chip_rig(mpu)
    try:
        summary = asyncio.run(_stream(args, rig, calibration, seconds))
    except Mpu9250Error as exc:
        print(f"companion imu stream: {exc}", file=sys.stderr)
        return 1
    if args.json:
        print(json.dumps({"summary": summary}))
    else:
        print("summary: " + ", ".join(f"{k} {v}" for k, v in summary.items()))
    return 0
