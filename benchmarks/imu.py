"""Accuracy of the local IMU's attitude (MPU9250 + AK8963) on the emulated chip; prints JSON.

The real driver, calibration and fusion run against `companion.link.mpu9250_emulator` on
simulated time, the attitude compared at each stamp with the emulator's truth:

- varied flight: for each noise seed, the calibration walkthrough (`imu calibrate`'s
  steps), then `--seconds` of varied motion (yaw through a full circle, roll and pitch up to
  about 35 degrees, accelerations up to about 0.4 m/s^2) with the emulator's bias, drift,
  offsets, scale errors, hard and soft iron and noise; the same flight on raw sensors as the
  baseline. Errors after `--settle-s`.
- turning: rolling 10 degrees at 2 Hz (up to 126 deg/s), perfect sensors (the chip's own
  noise only), the default fusion, at two low-pass filter settings: how far the attitude is
  from the one at its stamp while turning fast.

    .venv/bin/python benchmarks/imu.py --out benchmarks/results/imu.json
"""

from __future__ import annotations

import argparse
import asyncio
import math
import sys
from pathlib import Path
from typing import Any

import numpy as np
from report import check_out, emit, machine

from companion.commands.argtypes import (
    DefaultsHelpFormatter,
    non_negative_float,
    positive_float,
    positive_int,
)
from companion.commands.imu_cmd import CalibrationWalkthrough, attitude_errors, emulated_rig
from companion.config import Mpu9250Config
from companion.link.mpu9250_emulator import Angle, EulerMotion, SensorErrors, varied_motion
from companion.vision.training.card import git_commit

AXES = ("roll", "pitch", "yaw")
#: The turning case's filter settings (Hz): the default and the slowest in common use.
TURNING_DLPF_HZ = (41, 10)
TURNING_SECONDS = 10.0
#: Fusion's start-up (3 s, its gain high) and a margin, before the turning case is scored.
TURNING_SETTLE_S = 5.0


def _axes(values: np.ndarray) -> dict[str, float]:
    return {axis: round(float(v), 3) for axis, v in zip(AXES, values, strict=True)}


def _stats(errors_deg: np.ndarray) -> dict[str, Any]:
    """Max and RMS per axis of (n, 3) absolute errors in degrees."""
    return {
        "max_deg": _axes(errors_deg.max(axis=0)),
        "rms_deg": _axes(np.sqrt(np.mean(errors_deg**2, axis=0))),
    }


def _settled(rows: np.ndarray, settle_s: float) -> np.ndarray:
    settled = rows[rows[:, 0] >= settle_s, 1:]
    if len(settled) == 0:
        raise RuntimeError(f"no attitude after {settle_s:g} s to score")
    return settled


def varied_flight(seeds: int, seconds: float, settle_s: float) -> dict[str, Any]:
    """The calibrated and the raw flight for seeds 0 to `seeds` - 1."""
    config = Mpu9250Config()
    per_seed: list[dict[str, Any]] = []
    pooled: dict[str, list[np.ndarray]] = {"calibrated": [], "raw": []}
    for seed in range(seeds):
        rig = emulated_rig(config, seed)
        calibration = CalibrationWalkthrough(rig, ask=lambda _: "", say=lambda _: None).run()
        record: dict[str, Any] = {"seed": seed}
        for label, cal in (("calibrated", calibration), ("raw", None)):
            flown = emulated_rig(config, seed) if cal is None else rig
            rows = asyncio.run(attitude_errors(flown, cal, varied_motion(), seconds))
            settled = _settled(rows, settle_s)
            pooled[label].append(settled)
            record[label] = {**_stats(settled), "samples": len(settled)}
        per_seed.append(record)
    overall = {label: _stats(np.concatenate(runs)) for label, runs in pooled.items()}
    return {
        "seconds": seconds,
        "settle_s": settle_s,
        "seeds": seeds,
        "sample_rate_hz": config.sample_rate_hz,
        "dlpf_bandwidth_hz": config.dlpf_bandwidth_hz,
        # max: the largest over every seed's flight; rms: over all their samples together
        "overall": overall,
        "per_seed": per_seed,
    }


def turning() -> dict[str, Any]:
    """Rolling 10 degrees at 2 Hz on perfect sensors, at each of `TURNING_DLPF_HZ`."""
    roll = EulerMotion(roll=Angle(0.0, 0.0, ((math.radians(10.0), 2.0, 0.0),)))
    result: dict[str, Any] = {
        "motion": "roll 10 deg at 2 Hz (up to 126 deg/s)",
        "seconds": TURNING_SECONDS,
        "settle_s": TURNING_SETTLE_S,
    }
    for dlpf_hz in TURNING_DLPF_HZ:
        rig = emulated_rig(
            Mpu9250Config(dlpf_bandwidth_hz=dlpf_hz), seed=0, errors=SensorErrors.perfect()
        )
        rows = asyncio.run(attitude_errors(rig, None, roll, TURNING_SECONDS))
        result[f"dlpf_{dlpf_hz}_hz"] = _stats(_settled(rows, TURNING_SETTLE_S))
    return result


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(
        description=__doc__.split("\n\n")[0], formatter_class=DefaultsHelpFormatter
    )
    parser.add_argument("--seeds", type=positive_int, default=8, help="noise seeds 0 to N-1")
    parser.add_argument(
        "--seconds", type=positive_float, default=60.0, help="each varied flight, seconds"
    )
    parser.add_argument(
        "--settle-s",
        type=non_negative_float,
        default=15.0,
        help="errors are scored from this long into each flight",
    )
    parser.add_argument("--out", type=Path, help="also write the JSON here")
    args = parser.parse_args(argv)
    if args.settle_s >= args.seconds:
        parser.error(f"--settle-s {args.settle_s:g} leaves nothing of --seconds {args.seconds:g}")
    check_out(parser, args.out)
    report = {
        "benchmark": "imu",
        # the code the figures came from (+dirty: uncommitted changes where the driver, the
        # emulator, the calibration and the fusion live)
        "code_commit": git_commit(
            paths=("companion", "benchmarks/imu.py"),
        ),
        "machine": machine(),
        "varied_flight": varied_flight(args.seeds, args.seconds, args.settle_s),
        "turning": turning(),
    }
    emit(report, args.out)
    return 0


if __name__ == "__main__":
    sys.exit(main())
