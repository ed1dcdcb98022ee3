"""Speed and accuracy of the localization solvers on the same random cases; prints JSON.

Cases: the paper's camera (640x480 with its distortion), a 0.362 m pad wholly in view,
roll and pitch uniform within 35 degrees, any yaw, camera height uniform in 0.5-20 m.
Boxes and outlines come from the pad circle projected densely through the distorted camera;
"noisy" adds Gaussian pixel noise (sigma --noise-px) to each box edge and outline point.

    .venv/bin/python benchmarks/localize.py --cases 500 --out benchmarks/results/localize.json
"""

from __future__ import annotations

import argparse
import time
from pathlib import Path
from typing import Any

import numpy as np
from report import check_out, emit, machine

from companion.commands.argtypes import (
    DefaultsHelpFormatter,
    non_negative_float,
    non_negative_int,
    positive_int,
    whole,
)
from companion.estimation.localize import LocalizationError, localize, localize_outline
from companion.sim.pad_geometry import PadView, random_view
from companion.vision.camera import PAPER_CAMERA
from companion.vision.training.card import git_commit

PAD_M = 0.362
CAMERA = PAPER_CAMERA
METHODS = ("paper", "corners", "tangent", "outline")


def _solve(method: str, view: PadView, box: np.ndarray, outline: np.ndarray) -> np.ndarray:
    if method == "outline":
        return localize_outline(
            outline, camera=CAMERA, cam_to_ned=view.cam_to_ned, pad_diameter_m=PAD_M
        ).p_ned
    return localize(
        box, camera=CAMERA, cam_to_ned=view.cam_to_ned, pad_diameter_m=PAD_M, method=method
    ).p_ned


def _stats(errors: list[float]) -> dict[str, float]:
    e = 100.0 * np.asarray(errors)
    return {
        "median_pct_of_range": float(f"{np.median(e):.4g}"),
        "p90_pct_of_range": float(f"{np.percentile(e, 90):.4g}"),
        "max_pct_of_range": float(f"{np.max(e):.4g}"),
    }


def run(cases: int, noise_px: float, outline_points: int, seed: int) -> dict[str, Any]:
    """Runs the benchmark and returns its JSON-ready result."""
    rng = np.random.default_rng(seed)
    views = [random_view(rng, CAMERA, PAD_M) for _ in range(cases)]
    step = max(1, len(views[0].outline_px) // outline_points)
    exact_inputs = [(np.asarray(v.bbox), v.outline_px[::step]) for v in views]
    noisy_inputs = [
        (box + rng.normal(0.0, noise_px, 4), outline + rng.normal(0.0, noise_px, outline.shape))
        for box, outline in exact_inputs
    ]
    result: dict[str, Any] = {"outline_points_used": len(exact_inputs[0][1])}
    for method in METHODS:
        per_method: dict[str, Any] = {}
        for label, inputs in (("exact", exact_inputs), ("noisy", noisy_inputs)):
            errors, failed = [], 0
            start = time.perf_counter()
            for view, (box, outline) in zip(views, inputs, strict=True):
                try:
                    p = _solve(method, view, box, outline)
                except LocalizationError:
                    failed += 1
                    continue
                errors.append(float(np.linalg.norm(p - view.p_ned) / view.range_m))
            elapsed = time.perf_counter() - start
            per_method[label] = {**_stats(errors), "failed": failed}
            if label == "exact":
                per_method["us_per_solve"] = round(1e6 * elapsed / len(views), 1)
        result[method] = per_method
    result["corners_speedup_over_paper"] = round(
        result["paper"]["us_per_solve"] / result["corners"]["us_per_solve"], 1
    )
    return result


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(
        description=__doc__.split("\n\n")[0], formatter_class=DefaultsHelpFormatter
    )
    parser.add_argument("--cases", type=positive_int, default=500, help="random views")
    parser.add_argument(
        "--noise-px", type=non_negative_float, default=0.5, help="pixel noise (sigma)"
    )
    parser.add_argument(
        "--outline-points",
        type=whole(6),
        default=64,
        help="outline points given to the outline solver (at most the projected outline's)",
    )
    parser.add_argument("--seed", type=non_negative_int, default=20201, help="the cases' seed")
    parser.add_argument("--out", type=Path, help="also write the JSON here")
    args = parser.parse_args(argv)
    check_out(parser, args.out)
    methods = run(args.cases, args.noise_px, args.outline_points, args.seed)
    report = {
        "benchmark": "localize",
        "cases": args.cases,
        "noise_px": args.noise_px,
        # the points used: every n-th of the projected outline, so at most all of them
        "outline_points": methods.pop("outline_points_used"),
        "seed": args.seed,
        "pad_diameter_m": PAD_M,
        # the code the figures came from (+dirty: uncommitted changes where the solvers and
        # the cases live); the figures moved with later changes to the camera and renderer
        "code_commit": git_commit(paths=("companion", "benchmarks/localize.py")),
        "machine": machine(),
        "methods": methods,
    }
    emit(report, args.out)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
