"""`companion localize`: solve one box, or a JSON-lines file of boxes with attitudes.

Input records (one JSON object per line)::

    {"id": "f1", "bbox": [x1, y1, x2, y2], "q_body_to_ned": [w, x, y, z]}
    {"bbox": [...], "roll_deg": 2.0, "pitch_deg": -1.5, "yaw_deg": 90.0, "method": "paper"}
    {"outline": [[x, y], ...], "q_body_to_ned": [...]}          # method "outline"

A record gives its attitude one way (q_body_to_ned, or any of roll_deg/pitch_deg/yaw_deg, the
others 0) and has no keys but these (id is echoed). Each record gives one output line: the
fix (`ok: true`) or why it failed (`ok: false`).
"""

from __future__ import annotations

import argparse
import contextlib
import json
import math
import sys
from collections.abc import Iterator, Mapping, Sequence
from pathlib import Path
from typing import Any, TextIO

import numpy as np
import numpy.typing as npt
from scipy.spatial.transform import Rotation

from companion.commands.argtypes import DefaultsHelpFormatter, any_finite, finite
from companion.config import Config
from companion.estimation.frames import (
    CameraMounting,
    rotation_from_euler_zyx,
    rotation_from_quaternion_wxyz,
)
from companion.estimation.localize import METHODS, LocalizationError, localize, localize_outline
from companion.messages import TargetFix
from companion.vision.camera import CameraModel


class RecordError(ValueError):
    """An input record is malformed."""


def register(sub: Any, common: argparse.ArgumentParser) -> None:
    """Adds the `localize` command."""
    parser = sub.add_parser(
        "localize",
        parents=[common],
        help="turn a bounding box and an attitude into the pad's position in metres",
        description=__doc__,
        formatter_class=DefaultsHelpFormatter,
    )
    src = parser.add_mutually_exclusive_group(required=True)
    src.add_argument(
        "--box",
        nargs=4,
        type=any_finite,
        metavar=("X1", "Y1", "X2", "Y2"),
        help="the pad's box in raw pixels of frames of the calibration's size (as detect prints)",
    )
    src.add_argument("--input", metavar="FILE", help="JSON-lines records ('-' for stdin)")
    att = parser.add_mutually_exclusive_group()
    att.add_argument(
        "--euler-deg",
        nargs=3,
        type=finite(-360.0, 360.0),
        metavar=("ROLL", "PITCH", "YAW"),
        default=None,
        help="the vehicle's attitude in degrees, body FRD to NED, aerospace Z-Y-X (yaw, then "
        "pitch, then roll, as MAVLink ATTITUDE gives them; default level, facing north)",
    )
    att.add_argument(
        "--quaternion",
        nargs=4,
        type=any_finite,
        metavar=("W", "X", "Y", "Z"),
        help="the same attitude as a body FRD to NED quaternion, scalar first",
    )
    parser.add_argument(
        "--method",
        choices=METHODS,
        default=None,
        help="solver (default: localization.method from the configuration)",
    )
    parser.set_defaults(run=run)


#: the keys a record may have; any other is refused, not ignored (a misspelt "yaw" would
#: leave the yaw at 0 and give a fix turned by the yaw the record meant)
RECORD_KEYS = (
    "id",
    "bbox",
    "outline",
    "q_body_to_ned",
    "roll_deg",
    "pitch_deg",
    "yaw_deg",
    "method",
)
EULER_KEYS = ("roll_deg", "pitch_deg", "yaw_deg")


def _not_numbers(value: Any) -> bool:
    """Whether `value` holds a JSON true/false or a string where numbers belong: float()
    would take true/false as 1/0 and "90" as 90 (a record's strings were read as numbers)."""
    if isinstance(value, list | tuple):
        return any(_not_numbers(v) for v in value)
    return isinstance(value, bool | str)


def _attitude(record: Mapping[str, Any]) -> Rotation:
    keys = EULER_KEYS
    if "q_body_to_ned" in record:
        if any(k in record for k in keys):
            # as --quaternion with --euler-deg: one of the two would be silently ignored
            raise RecordError("give q_body_to_ned or roll_deg/pitch_deg/yaw_deg, not both")
        if _not_numbers(record["q_body_to_ned"]):
            raise RecordError("q_body_to_ned must be numbers, not true/false or strings")
        try:
            return rotation_from_quaternion_wxyz(record["q_body_to_ned"])
        except (TypeError, ValueError) as exc:
            raise RecordError(f"q_body_to_ned: {exc}") from exc
    if any(k in record for k in keys):
        if any(_not_numbers(record.get(k)) for k in keys):
            raise RecordError(
                "roll_deg/pitch_deg/yaw_deg must be numbers, not true/false or strings"
            )
        try:
            roll, pitch, yaw = (float(record.get(k, 0.0)) for k in keys)
        except (TypeError, ValueError) as exc:
            raise RecordError(f"roll_deg/pitch_deg/yaw_deg must be numbers: {exc}") from exc
        if not all(math.isfinite(a) for a in (roll, pitch, yaw)):
            raise RecordError("roll_deg/pitch_deg/yaw_deg must be finite")
        return rotation_from_euler_zyx(*np.radians([yaw, pitch, roll]))
    raise RecordError("needs q_body_to_ned [w, x, y, z] or roll_deg/pitch_deg/yaw_deg")


def _numbers(value: Any, shape: tuple[int, ...], name: str) -> np.ndarray[Any, Any]:
    if _not_numbers(value):
        raise RecordError(f"{name} must be numbers, not true/false or strings")
    try:
        arr = np.asarray(value, dtype=np.float64)
    except (TypeError, ValueError) as exc:
        raise RecordError(f"{name} must be numbers") from exc
    if arr.ndim != len(shape) or any(
        s != -1 and s != a for s, a in zip(shape, arr.shape, strict=True)
    ):
        raise RecordError(f"{name} has shape {arr.shape}, expected {shape}")
    return arr


def localize_with(
    config: Config,
    camera: CameraModel,
    cam_to_ned: Rotation,
    method: str,
    *,
    bbox: Sequence[float] | npt.NDArray[np.float64] | None = None,
    outline: npt.ArrayLike | None = None,
) -> TargetFix:
    """`localize` of `bbox`, or `localize_outline` of `outline` (method "outline"), with the
    pad and the `[localization]` settings of `config`."""
    loc = config.localization
    if method == "outline":
        if outline is None:
            raise ValueError("method 'outline' needs an outline")
        return localize_outline(
            outline,
            camera=camera,
            cam_to_ned=cam_to_ned,
            pad_diameter_m=config.pad.diameter_m,
            pixel_sigma_px=loc.pixel_sigma_px,
            max_range_m=loc.max_range_m,
        )
    if bbox is None:
        raise ValueError(f"method {method!r} needs a box")
    return localize(
        bbox,
        camera=camera,
        cam_to_ned=cam_to_ned,
        pad_diameter_m=config.pad.diameter_m,
        method=method,
        pixel_sigma_px=loc.pixel_sigma_px,
        corner_distance_m=loc.paper_corner_distance_m,
        border_margin_px=loc.border_margin_px,
        max_range_m=loc.max_range_m,
    )


def solve_record(
    record: Mapping[str, Any],
    config: Config,
    camera: CameraModel,
    mounting: CameraMounting,
    method: str | None = None,
) -> dict[str, Any]:
    """Solves one record; returns the output record (raises `RecordError` if malformed)."""
    unknown = [k for k in record if k not in RECORD_KEYS]
    if unknown:
        raise RecordError(
            f"unknown key(s) {', '.join(map(repr, unknown))}; a record has {', '.join(RECORD_KEYS)}"
        )
    body_to_ned = _attitude(record)
    cam_to_ned = mounting.cam_to_ned(body_to_ned)
    loc = config.localization
    chosen = method or record.get("method") or ("outline" if "outline" in record else loc.method)
    if chosen not in METHODS:
        raise RecordError(f"method must be one of {METHODS}, got {chosen!r}")
    if chosen == "outline":
        if "outline" not in record:
            raise RecordError("method 'outline' needs an 'outline' list of [x, y] points")
        outline = _numbers(record["outline"], (-1, 2), "outline")
        fix = localize_with(config, camera, cam_to_ned, chosen, outline=outline)
    else:
        if "bbox" not in record:
            raise RecordError("needs 'bbox': [x1, y1, x2, y2]")
        bbox = _numbers(record["bbox"], (4,), "bbox")
        fix = localize_with(config, camera, cam_to_ned, chosen, bbox=bbox)
    p_body = mounting.target_from_vehicle_body(fix.p_ned, body_to_ned)
    return {
        "ok": True,
        "method": fix.method,
        "p_ned_m": [round(float(v), 6) for v in fix.p_ned],
        "p_body_frd_m": [round(float(v), 6) for v in p_body],
        "range_m": round(fix.range_m, 6),
        "sigma_ned_m": [round(float(v), 6) for v in np.sqrt(np.diag(fix.cov_ned))],
        "residual": fix.residual,
        "edges_used": list(fix.edges_used),
    }


def _records(stream: TextIO, name: str) -> Iterator[tuple[int, dict[str, Any] | RecordError]]:
    for lineno, line in enumerate(stream, start=1):
        if not line.strip():
            continue
        try:
            value = json.loads(line)
        except json.JSONDecodeError as exc:
            yield lineno, RecordError(f"{name}:{lineno}: not JSON: {exc.msg}")
            continue
        except (ValueError, RecursionError) as exc:  # a 5000-digit number, 100000 nested lists
            yield lineno, RecordError(f"{name}:{lineno}: not a record: {exc}")
            continue
        if not isinstance(value, dict):
            yield lineno, RecordError(f"{name}:{lineno}: a record must be a JSON object")
            continue
        yield lineno, value


def run(args: argparse.Namespace) -> int:
    """Prints one JSON line per box; exit status 1 if any record failed."""
    from companion.cli import config_from_args

    if args.input is not None and (args.euler_deg is not None or args.quaternion is not None):
        # each record carries its own attitude: the flag would be silently ignored
        print(
            "companion localize: --euler-deg and --quaternion go with --box; "
            "with --input each record gives its attitude",
            file=sys.stderr,
        )
        return 2
    if args.quaternion is not None and not any(args.quaternion):
        print("companion localize: --quaternion 0 0 0 0 is no rotation", file=sys.stderr)
        return 2
    config = config_from_args(args)
    camera = config.camera.camera_model()
    mounting = config.camera.mounting.camera_mounting()
    with contextlib.ExitStack() as stack:
        if args.box is not None:
            record: dict[str, Any] = {"bbox": args.box}
            if args.quaternion is not None:
                record["q_body_to_ned"] = args.quaternion
            else:
                roll, pitch, yaw = args.euler_deg or (0.0, 0.0, 0.0)
                record.update(roll_deg=roll, pitch_deg=pitch, yaw_deg=yaw)
            items: Iterator[tuple[int, dict[str, Any] | RecordError]] = iter([(1, record)])
        else:
            name = args.input
            try:
                stream = (
                    sys.stdin
                    if name == "-"
                    # a line that is not UTF-8 becomes a bad record, not the batch's end
                    else stack.enter_context(Path(name).open(encoding="utf-8", errors="replace"))
                )
            except OSError as exc:
                print(f"companion localize: cannot read {name}: {exc}", file=sys.stderr)
                return 2
            items = _records(stream, name)
        failed = 0
        for lineno, item in items:
            out: dict[str, Any]
            if isinstance(item, RecordError):
                out = {"ok": False, "line": lineno, "error": "RecordError", "reason": str(item)}
            else:
                try:
                    out = solve_record(item, config, camera, mounting, args.method)
                except (RecordError, LocalizationError) as exc:
                    out = {"ok": False, "error": type(exc).__name__, "reason": str(exc)}
                if "id" in item:
                    out = {"id": item["id"], **out}
                if args.input is not None:  # (--box has no input whose line it would be)
                    out.setdefault("line", lineno)
            failed += not out["ok"]
            print(json.dumps(out), flush=True)
    return 1 if failed else 0
