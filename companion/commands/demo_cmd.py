"""`companion demo`: a simulated descent onto the pad, localized by every solver.

Until the end-to-end service exists this is the most complete thing that runs with no drone:
the vehicle descends over the pad with a wobbling attitude; each frame, the configured camera
sees the pad (its exact outline through the lens model, plus pixel noise on the box edges and
outline points); each solver turns that into metres, and the errors against the truth are
summarised.
"""

from __future__ import annotations

import argparse
import json
import sys
from typing import Any

import numpy as np

from companion.commands.argtypes import (
    DefaultsHelpFormatter,
    non_negative_float,
    non_negative_int,
    positive_float,
    positive_int,
)
from companion.commands.localize_cmd import localize_with
from companion.estimation.frames import rotation_from_euler_zyx
from companion.estimation.localize import LocalizationError
from companion.sim.pad_geometry import NotInView, view_of_pad

DEMO_METHODS = ("paper", "corners", "tangent", "outline")
#: the descent's last height where `--end-height-m` is not given, metres
END_HEIGHT_M = 1.5


def register(sub: Any, common: argparse.ArgumentParser) -> None:
    """Adds the `demo` command."""
    parser = sub.add_parser(
        "demo",
        parents=[common],
        help="simulated descent onto the pad, localized by every solver (no drone needed)",
        description=__doc__,
        formatter_class=DefaultsHelpFormatter,
    )
    parser.add_argument("--frames", type=positive_int, default=120, help="frames in the descent")
    parser.add_argument(
        "--start-height-m", type=positive_float, default=12.0, help="the first frame's height"
    )
    parser.add_argument(
        "--end-height-m",
        type=positive_float,
        default=None,
        help=f"the last frame's height, not above the first's (default: {END_HEIGHT_M:g}, "
        "or the first's where that is lower)",
    )
    parser.add_argument(
        "--noise-px", type=non_negative_float, default=0.5, help="pixel noise (sigma)"
    )
    parser.add_argument("--seed", type=non_negative_int, default=7, help="the noise's seed")
    parser.add_argument("--json", action="store_true", help="print the summary as JSON")
    parser.set_defaults(run=run)


def run(args: argparse.Namespace) -> int:
    """Runs the descent and prints per-solver error statistics."""
    from companion.cli import config_from_args

    if args.end_height_m is None:
        # (--start-height-m 1 alone was refused for a default the user never typed)
        args.end_height_m = min(END_HEIGHT_M, args.start_height_m)
    if args.end_height_m > args.start_height_m:
        # (1 m -> 5 m was run, and printed, as a "descent")
        print(
            f"companion demo: --end-height-m {args.end_height_m:g} is above "
            f"--start-height-m {args.start_height_m:g}: the demo is a descent (or a hover)",
            file=sys.stderr,
        )
        return 2
    config = config_from_args(args)
    camera = config.camera.camera_model()
    mounting = config.camera.mounting.camera_mounting()
    diameter = config.pad.diameter_m
    rng = np.random.default_rng(args.seed)
    errors: dict[str, list[float]] = {name: [] for name in DEMO_METHODS}
    failures: dict[str, int] = dict.fromkeys(DEMO_METHODS, 0)
    seen = 0
    for k in range(args.frames):
        s = k / max(args.frames - 1, 1)
        height = args.start_height_m + (args.end_height_m - args.start_height_m) * s
        # Drift toward the pad while rocking a few degrees, as a multirotor does.
        roll, pitch = (
            np.radians(8.0 * np.sin(0.9 * k) * (1 - 0.5 * s)),
            np.radians(6.0 * np.cos(0.7 * k) * (1 - 0.5 * s)),
        )
        yaw = np.radians(30.0 + 20.0 * s)
        body_to_ned = rotation_from_euler_zyx(yaw, pitch, roll)
        offset = (1.0 - s) * 0.25 * height
        p_vehicle_to_pad = np.array([offset, -0.5 * offset, height])
        p_cam = p_vehicle_to_pad - body_to_ned.apply(np.asarray(mounting.offset_body_m))
        try:
            view = view_of_pad(camera, body_to_ned, p_cam, diameter, mounting, n_points=2048)
        except NotInView:
            continue
        seen += 1
        box = np.asarray(view.bbox) + rng.normal(0.0, args.noise_px, 4)
        outline = view.outline_px[::32] + rng.normal(0.0, args.noise_px, (64, 2))
        for name in DEMO_METHODS:
            try:
                fix = localize_with(
                    config,
                    camera,
                    view.cam_to_ned,
                    name,
                    outline=outline if name == "outline" else None,
                    bbox=None if name == "outline" else box,
                )
            except LocalizationError:
                failures[name] += 1
                continue
            errors[name].append(float(np.linalg.norm(fix.p_ned - view.p_ned) / view.range_m))
    summary: dict[str, Any] = {
        "frames": args.frames,
        "start_height_m": args.start_height_m,
        "end_height_m": args.end_height_m,
        "seed": args.seed,
        "frames_with_pad_in_view": seen,
        "pad_diameter_m": diameter,
        "noise_px": args.noise_px,
        "methods": {
            name: {
                "solved": len(errs),
                "failed": failures[name],
                "median_error_pct_of_range": _pct(errs, 50),
                "p90_error_pct_of_range": _pct(errs, 90),
                "max_error_pct_of_range": _pct(errs, 100),
            }
            for name, errs in errors.items()
        },
    }
    if args.json:
        print(json.dumps(summary, indent=2))
        return 0
    print(
        f"simulated descent {args.start_height_m:g} m -> {args.end_height_m:g} m, "
        f"{seen}/{args.frames} frames with the {diameter:g} m pad in view, "
        f"{args.noise_px:g} px noise"
    )
    header = f"{'method':<9} {'solved':>6} {'median %':>9} {'p90 %':>7} {'max %':>7}"
    print(f"{header}  (error, % of range)")
    for name, stats in summary["methods"].items():
        median, p90 = stats["median_error_pct_of_range"], stats["p90_error_pct_of_range"]
        worst = stats["max_error_pct_of_range"]
        print(
            f"{name:<9} {stats['solved']:>6} {_cell(median, 9)} {_cell(p90, 7)} {_cell(worst, 7)}"
        )
    corners_m = config.localization.paper_corner_distance_m
    if corners_m is None:
        print("paper/corners assume the box corners lie a pad diameter apart (the paper's choice);")
    else:  # (the line said the diameter with the setting given)
        print(f"paper/corners assume the box corners lie {corners_m:g} m apart (the setting);")
    print("tangent and outline use the pad's round outline and the attitude.")
    return 0


def _pct(values: list[float], q: float) -> float | None:
    # None (JSON null) where a method never solved: JSON has no NaN
    return None if not values else round(100.0 * float(np.percentile(values, q)), 4)


def _cell(value: float | None, width: int) -> str:
    return f"{'-':>{width}}" if value is None else f"{value:>{width}.3f}"
