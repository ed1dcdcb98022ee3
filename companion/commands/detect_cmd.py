"""`companion detect IMAGE_OR_DIR`: run the helipad detector on images, print JSON.

One JSON line per image (a folder is read in name order: .jpg, .jpeg, .png, .bmp):

    {"image": "frames/a.jpg", "ok": true, "width": 640, "height": 480,
     "detections": [{"bbox": [x1, y1, x2, y2], "score": 0.93, "label": "helipad"}, ...]}

With `--refine` each detection also gets its refined outline's `outline` summary (quality,
ellipse, point count, `polygon_sides`: 8 where the outline is taken for an octagon's, and
`polygon_recognised`: whether its outline showed it) or `outline_error`; the settings'
`pad.shape` says whether the pad is round or an octagon (default: recognised by its outline).
With `--out DIR` an annotated copy of each image is written there (boxes, scores, refined
outlines). An unreadable image gives `"ok": false` and the exit status 1; a missing model or
bad settings, status 2.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path
from typing import Any

import cv2
import numpy as np
import numpy.typing as npt

IMAGE_SUFFIXES = (".jpg", ".jpeg", ".png", ".bmp")


def register(sub: Any, common: argparse.ArgumentParser) -> None:
    """Adds the `detect` command."""
    parser = sub.add_parser(
        "detect",
        parents=[common],
        help="find helipads in images (JSON out; annotated copies with --out)",
        description=__doc__,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    parser.add_argument("path", metavar="IMAGE_OR_DIR", type=Path)
    parser.add_argument("--out", type=Path, metavar="DIR", help="write annotated images here")
    parser.add_argument(
        "--refine", action="store_true", help="also refine each box to the pad's outline"
    )
    parser.add_argument(
        "--threshold",
        type=float,
        default=None,
        help="score threshold (default: detector.score_threshold, else the model card's)",
    )
    parser.add_argument("--model", type=Path, default=None, help="ONNX model (default: config)")
    parser.set_defaults(run=run)


def list_images(path: Path) -> list[Path]:
    """The image itself, or the images of a folder in name order (its sub-folders left
    out, whatever their names)."""
    if path.is_dir():
        return sorted(
            p for p in path.iterdir() if p.suffix.lower() in IMAGE_SUFFIXES and not p.is_dir()
        )
    return [path]


def copy_names(images: list[Path]) -> dict[Path, str]:
    """The file name of each image's annotated copy: `STEM.jpg`, or `STEM_SUFFIX.jpg` where
    two images share a stem (`b.jpg`, `b.png`), so that no copy replaces another."""
    stems: dict[str, int] = {}
    for path in images:
        stems[path.stem] = stems.get(path.stem, 0) + 1
    names: dict[Path, str] = {}
    taken: set[str] = set()
    for path in images:
        base = path.stem if stems[path.stem] == 1 else f"{path.stem}_{path.suffix.lstrip('.')}"
        name, k = f"{base}.jpg", 1
        while name in taken:
            k += 1
            name = f"{base}_{k}.jpg"
        taken.add(name)
        names[path] = name
    return names


def _annotate(
    image: npt.NDArray[Any], records: list[dict[str, Any]], outlines: list[Any]
) -> npt.NDArray[Any]:
    out = image.copy()
    for rank, (rec, outline) in enumerate(zip(records, outlines, strict=True)):
        x1, y1, x2, y2 = (round(v) for v in rec["bbox"])
        colour = (0, 255, 0) if rank == 0 else (0, 200, 255)
        cv2.rectangle(out, (x1, y1), (x2, y2), colour, 2)
        text = f"{rec['label']} {rec['score']:.2f}"
        cv2.putText(out, text, (x1, max(12, y1 - 4)), cv2.FONT_HERSHEY_SIMPLEX, 0.5, colour, 1)
        if outline is not None:
            pts = np.round(outline.points_px * 4).astype(np.int32).reshape(-1, 1, 2)
            cv2.polylines(out, [pts], False, (255, 0, 255), 1, cv2.LINE_AA, shift=2)
    return out


def run(args: argparse.Namespace) -> int:
    """Detects in every image; prints one JSON line each."""
    from companion.cli import config_from_args
    from companion.vision.detector import DetectorError, HelipadDetector
    from companion.vision.refine import RefineError, pad_shape_options, refine_outline

    config = config_from_args(args)
    settings = config.detector
    updates: dict[str, Any] = {}
    if args.model is not None:
        updates["model_path"] = args.model
    if args.threshold is not None:
        if not 0 < args.threshold < 1:
            print("companion detect: --threshold must be in (0, 1)", file=sys.stderr)
            return 2
        updates["score_threshold"] = args.threshold
    if updates:
        settings = settings.model_copy(update=updates)
    try:
        detector = HelipadDetector.from_config(settings)
    except DetectorError as exc:
        print(f"companion detect: {exc}", file=sys.stderr)
        return 2
    if not args.path.exists():
        print(f"companion detect: {args.path}: no such file or folder", file=sys.stderr)
        return 2
    images = list_images(args.path)
    if not images:
        suffixes = ", ".join(sorted(IMAGE_SUFFIXES))
        print(f"companion detect: {args.path}: no images ({suffixes}) in it", file=sys.stderr)
        return 2
    names = copy_names(images)
    if args.out is not None:
        folder = args.path if args.path.is_dir() else args.path.parent
        if args.out.resolve() == folder.resolve():
            print(
                f"companion detect: --out {args.out} is the images' own folder: the annotated "
                "copies would replace them; give another folder",
                file=sys.stderr,
            )
            return 2
        try:
            args.out.mkdir(parents=True, exist_ok=True)
        except OSError as exc:  # a file of that name, a read-only place
            print(
                f"companion detect: --out {args.out}: cannot make the folder: {exc}",
                file=sys.stderr,
            )
            return 2
    shape_options = pad_shape_options(config.pad.shape)
    failed = 0
    with detector:
        for path in images:
            image = cv2.imread(str(path), cv2.IMREAD_COLOR)
            if image is None:
                failed += 1
                print(json.dumps({"image": str(path), "ok": False, "reason": "unreadable"}))
                continue
            dets = detector.detect(image)
            records: list[dict[str, Any]] = []
            outlines: list[Any] = []
            for d in dets:
                rec: dict[str, Any] = {
                    "bbox": [round(v, 2) for v in d.bbox],
                    "score": round(d.score, 4),
                    "label": d.label,
                }
                outline = None
                if args.refine:
                    try:
                        outline = refine_outline(image, d.bbox, **shape_options)
                        e = outline.ellipse
                        rec["outline"] = {
                            "quality": round(outline.quality, 3),
                            "points": len(outline.points_px),
                            "rms_px": round(outline.rms_px, 3),
                            "centre_px": [round(v, 2) for v in e.centre_px],
                            "semi_axes_px": [round(v, 2) for v in e.semi_axes_px],
                            "angle_deg": round(e.angle_deg, 2),
                            "polygon_sides": outline.polygon_sides,
                            "polygon_recognised": outline.polygon_recognised,
                        }
                    except RefineError as exc:
                        rec["outline_error"] = exc.reason
                records.append(rec)
                outlines.append(outline)
            h, w = image.shape[:2]
            print(
                json.dumps(
                    {"image": str(path), "ok": True, "width": w, "height": h, "detections": records}
                ),
                flush=True,
            )
            if args.out is not None:
                copy = args.out / names[path]
                if not cv2.imwrite(str(copy), _annotate(image, records, outlines)):
                    failed += 1
                    print(f"companion detect: could not write {copy}", file=sys.stderr)
    return 1 if failed else 0
