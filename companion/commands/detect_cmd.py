"""`companion detect IMAGE_DIR_OR_VIDEO`: run the helipad detector on images or a video, print
JSON.

One JSON line per image (a folder is read in name order: .jpg, .jpeg, .png, .bmp, .webp, .tif,
.tiff, and OpenCV's other formats, `OTHER_IMAGE_SUFFIXES`):

    {"image": "frames/a.jpg", "ok": true, "width": 640, "height": 480,
     "detections": [{"bbox": [x1, y1, x2, y2], "score": 0.93, "label": "helipad"}, ...]}

A video file, known by its suffix (`VIDEO_SUFFIXES`: .mp4, .avi, .mov, .mkv, .webm, .ts, .3gp,
a Raspberry Pi camera's raw .h264 and more) and read by the FFmpeg inside OpenCV, gives one
line per frame, `--every N` frames (default every frame):

    {"video": "flight.mp4", "frame": 0, "time_s": 0.0, "ok": true, "width": 640, ...}

With `--refine` each detection also gets its refined outline's `outline` summary (quality,
ellipse, point count, `polygon_sides`: 8 where the outline is taken for an octagon's, and
`polygon_recognised`: whether its outline showed it; with `--outline-points` the points
themselves, `points_px`, as `companion localize` takes them) or `outline_error`; the settings'
`pad.shape` says whether the pad is round or an octagon (default: recognised by its outline).
A folder or a video ends with a line on stderr: how many of its frames had a detection.
With `--out DIR` an annotated copy of each image is written there (boxes, scores, refined
outlines), or of a video as one Motion-JPEG `STEM.avi` of the frames read. An unreadable image,
a copy not written, or a video that falls short of the frame count its file declares by more
than 2 frames and 1 % of the count gives the exit status 1; a missing model, bad settings, or a
video that cannot be opened or has no frame that can be read, status 2.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path
from typing import TYPE_CHECKING, Any

import cv2
import numpy as np
import numpy.typing as npt

from companion.commands.argtypes import DefaultsHelpFormatter
from companion.vision.images import ImageReadError, read_image
from companion.vision.training.data import IMAGE_SUFFIXES

if TYPE_CHECKING:
    from companion.config import Config
    from companion.vision.detector import HelipadDetector

#: raw streams, a Raspberry Pi camera's (rpicam-vid, raspivid) and Motion-JPEG: no container,
#: so no frame rate or count (FFmpeg assumes 25 frames a second, and may guess a count from
#: the size)
RAW_STREAM_SUFFIXES = (".h264", ".264", ".h265", ".hevc", ".mjpeg", ".mjpg")
VIDEO_SUFFIXES = (
    ".mp4", ".avi", ".mov", ".mkv", ".webm", ".m4v", ".mpg", ".mpeg",
    ".ts", ".mts", ".m2ts", ".3gp", ".wmv", ".flv", ".ogv",
    *RAW_STREAM_SUFFIXES,
)  # fmt: skip
#: image files OpenCV reads besides the training sets' `IMAGE_SUFFIXES`
OTHER_IMAGE_SUFFIXES = (
    ".pgm", ".ppm", ".pnm", ".pbm", ".pfm", ".jp2", ".sr", ".ras", ".exr", ".hdr", ".pic", ".avif",
)  # fmt: skip
#: the images `detect` reads, alone or in a folder
DETECT_IMAGE_SUFFIXES = (*IMAGE_SUFFIXES, *OTHER_IMAGE_SUFFIXES)
#: the annotated video's frame rate where the source's is unknown
_DEFAULT_FPS = 10.0


def register(sub: Any, common: argparse.ArgumentParser) -> None:
    """Adds the `detect` command."""
    parser = sub.add_parser(
        "detect",
        parents=[common],
        help="find helipads in images or a video (JSON out; annotated copies with --out)",
        description=__doc__,
        formatter_class=DefaultsHelpFormatter,
    )
    parser.add_argument("path", metavar="IMAGE_DIR_OR_VIDEO", type=Path)
    parser.add_argument("--out", type=Path, metavar="DIR", help="write annotated images here")
    parser.add_argument(
        "--refine", action="store_true", help="also refine each box to the pad's outline"
    )
    parser.add_argument(
        "--outline-points",
        action="store_true",
        help="with --refine, each outline's points too (raw pixels: what localize's "
        '"outline" records take)',
    )
    parser.add_argument(
        "--threshold",
        type=float,
        default=None,
        help="score threshold (default: detector.score_threshold, else the model card's)",
    )
    parser.add_argument("--model", type=Path, default=None, help="ONNX model (default: config)")
    parser.add_argument(
        "--every",
        type=int,
        default=1,
        metavar="N",
        help="a video: detect in every N-th frame only (default 1: every frame)",
    )
    parser.set_defaults(run=run)


def is_video(path: Path) -> bool:
    """Whether `path` names a video file (by its suffix; a folder never is one)."""
    return path.suffix.lower() in VIDEO_SUFFIXES and not path.is_dir()


def list_images(path: Path) -> list[Path]:
    """The image itself, or the images of a folder in name order (its sub-folders left
    out, whatever their names)."""
    if path.is_dir():
        return sorted(
            p
            for p in path.iterdir()
            if p.suffix.lower() in DETECT_IMAGE_SUFFIXES and not p.is_dir()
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
    # marks as thick, and text as tall, against the image as on a 640 px one (on a 6000 px
    # photo a 2 px box could not be seen)
    k = max(1.0, max(image.shape[:2]) / 640)
    line = max(1, round(k))
    for rank, (rec, outline) in enumerate(zip(records, outlines, strict=True)):
        x1, y1, x2, y2 = (round(v) for v in rec["bbox"])
        colour = (0, 255, 0) if rank == 0 else (0, 200, 255)
        cv2.rectangle(out, (x1, y1), (x2, y2), colour, 2 * line)
        text = f"{rec['label']} {rec['score']:.2f}"
        origin = (x1, max(round(12 * k), y1 - round(4 * k)))
        cv2.putText(out, text, origin, cv2.FONT_HERSHEY_SIMPLEX, 0.5 * k, colour, line)
        if outline is not None:
            pts = np.round(outline.points_px * 4).astype(np.int32).reshape(-1, 1, 2)
            cv2.polylines(out, [pts], False, (255, 0, 255), line, cv2.LINE_AA, shift=2)
    return out


def _records(
    detector: HelipadDetector,
    image: npt.NDArray[Any],
    refine: bool,
    shape_options: dict[str, Any],
    points: bool = False,
) -> tuple[list[dict[str, Any]], list[Any]]:
    """One frame's detections as JSON records, with their outlines (None where not refined
    or where refinement failed); `points`: each outline's points in its record too."""
    from companion.vision.refine import RefineError, refine_outline

    records: list[dict[str, Any]] = []
    outlines: list[Any] = []
    for d in detector.detect(image):
        rec: dict[str, Any] = {
            "bbox": [round(v, 2) for v in d.bbox],
            "score": round(d.score, 4),
            "label": d.label,
        }
        outline = None
        if refine:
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
                if points:
                    rec["outline"]["points_px"] = np.round(outline.points_px, 2).tolist()
            except RefineError as exc:
                rec["outline_error"] = exc.reason
        records.append(rec)
        outlines.append(outline)
    return records, outlines


class _SizeCheck:
    """Warns, once, of frames of another size than the configured camera's: their boxes do
    not fit its calibration, and `localize` would turn them into wrong metres without a word
    (a video at 320x240 with a 640x480 calibration gave 2.3 times the range). Only where the
    settings give a camera of their own, whatever its values (`config/paper-prototype.toml`
    gives the built-in one's, and was not warned of): the built-in one is the paper's."""

    def __init__(self, config: Config) -> None:
        # the mounting turns the camera, it does not calibrate it
        own = bool(config.camera.model_fields_set - {"mounting"})
        self.size = (config.camera.width, config.camera.height) if own else None

    def __call__(self, width: int, height: int, what: Path) -> None:
        if self.size is None or (width, height) == self.size:
            return
        w, h = self.size
        print(
            f"companion detect: {what}: frames of {width}x{height}, the configured camera's "
            f"calibration is for {w}x{h}: boxes from them do not fit it (resize the frames, or "
            "calibrate at their size, before localizing them)",
            file=sys.stderr,
        )
        self.size = None  # once


def _summary(what: Path, scored: int, found: int, unread: int = 0, every: int = 1) -> None:
    """One line on stderr at the end of a folder or a video: how many of the frames detected
    in (every `every`-th of a video's) had a box."""
    share = f" ({100 * found / scored:.1f} %)" if scored else ""
    thinned = "" if every == 1 else f", one in {every} of the video's"
    line = f"companion detect: {what}: a detection in {found} of {scored} frames{share}{thinned}"
    print(line + (f"; {unread} could not be read" if unread else ""), file=sys.stderr)


def _fail(message: str) -> int:
    print(f"companion detect: {message}", file=sys.stderr)
    return 2


def _make_out(out: Path, source: Path) -> str | None:
    """Makes the folder `out`; the reason it cannot be used, or None."""
    folder = source if source.is_dir() else source.parent
    if out.resolve() == folder.resolve():
        what = "video's" if is_video(source) else "images'"
        return (
            f"--out {out} is the {what} own folder: the annotated copies could replace them; "
            "give another folder"
        )
    try:
        out.mkdir(parents=True, exist_ok=True)
    except OSError as exc:  # a file of that name, a read-only place
        return f"--out {out}: cannot make the folder: {exc}"
    return None


def run(args: argparse.Namespace) -> int:
    """Detects in every image, or in a video's frames; prints one JSON line each."""
    from companion.cli import config_from_args
    from companion.vision.detector import DetectorError, HelipadDetector

    config = config_from_args(args)
    settings = config.detector
    updates: dict[str, Any] = {}
    if args.model is not None:
        updates["model_path"] = args.model
    if args.threshold is not None:
        if not 0 < args.threshold < 1:
            return _fail("--threshold must be in (0, 1)")
        updates["score_threshold"] = args.threshold
    if args.every < 1:
        return _fail(f"--every must be 1 or more, got {args.every}")
    if args.outline_points and not args.refine:
        return _fail("--outline-points needs --refine")
    if updates:
        settings = settings.model_copy(update=updates)
    try:
        detector = HelipadDetector.from_config(settings)
    except DetectorError as exc:
        return _fail(str(exc))
    with detector:  # closed on every return, the refusals below too
        return _detect(args, config, detector)


def _detect(args: argparse.Namespace, config: Config, detector: HelipadDetector) -> int:
    """`run` once the detector is loaded."""
    from companion.vision.refine import pad_shape_options

    if not args.path.exists():
        return _fail(f"{args.path}: no such file or folder")
    shape_options = pad_shape_options(config.pad.shape)
    check_size = _SizeCheck(config)
    if is_video(args.path):
        return _run_video(args, detector, shape_options, check_size)
    if args.every != 1:
        return _fail("--every is for a video")
    if not args.path.is_dir() and args.path.suffix.lower() not in DETECT_IMAGE_SUFFIXES:
        # (a raw .mjpeg was read as its first frame, the others lost without a word)
        return _fail(
            f"{args.path}: neither an image ({', '.join(DETECT_IMAGE_SUFFIXES)}) nor a video "
            f"({', '.join(VIDEO_SUFFIXES)}) by its suffix: rename it to what it holds"
        )
    images = list_images(args.path)
    if not images:
        suffixes = ", ".join(sorted(DETECT_IMAGE_SUFFIXES))
        hint = ""
        if (args.path / "images").is_dir():  # a YOLO dataset folder
            hint = f"; its images are in {args.path / 'images'}: give that"
        elif videos := sorted(p.name for p in args.path.iterdir() if is_video(p)):
            hint = f"; a video is read on its own: companion detect {args.path / videos[0]}"
        return _fail(f"{args.path}: no images ({suffixes}) in it{hint}")
    names = copy_names(images)
    if args.out is not None and (reason := _make_out(args.out, args.path)) is not None:
        return _fail(reason)
    failed = unread = found = 0
    done = 0  # the images finished, for an interruption's note
    try:
        for path in images:
            try:
                image = read_image(path)
            except ImageReadError as exc:
                failed += 1
                unread += 1
                done += 1
                print(json.dumps({"image": str(path), "ok": False, "reason": exc.reason}))
                continue
            records, outlines = _records(
                detector, image, args.refine, shape_options, args.outline_points
            )
            h, w = image.shape[:2]
            check_size(w, h, path)
            found += bool(records)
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
            done += 1
    except KeyboardInterrupt:
        where = f"; their annotated copies are in {args.out}" if args.out is not None else ""
        print(
            f"companion detect: interrupted after {done} of {len(images)} images{where}",
            file=sys.stderr,
        )
        raise
    if args.path.is_dir():
        _summary(args.path, len(images) - unread, found, unread)
    return 1 if failed else 0


def _frames_in(video: Path) -> int:
    """The frames a video file says it holds (0 where it cannot be opened)."""
    check = cv2.VideoCapture(str(video))
    try:
        return int(check.get(cv2.CAP_PROP_FRAME_COUNT)) if check.isOpened() else 0
    finally:
        check.release()


def _run_video(
    args: argparse.Namespace,
    detector: HelipadDetector,
    shape_options: dict[str, Any],
    check_size: _SizeCheck,
) -> int:
    """`run` for a video file: every `--every`-th frame, one JSON line each."""
    capture = cv2.VideoCapture(str(args.path))
    if not capture.isOpened():
        return _fail(f"{args.path}: cannot open the video (damaged, or no codec for it here)")
    writer: Any = None
    failed = False
    written = 0
    copy: Path | None = None
    try:
        fps = float(capture.get(cv2.CAP_PROP_FPS))
        declared = int(capture.get(cv2.CAP_PROP_FRAME_COUNT))
        if args.path.suffix.lower() in RAW_STREAM_SUFFIXES:
            declared = 0  # a guess, not the file's: no "truncated" from it
        if args.out is not None and (reason := _make_out(args.out, args.path)) is not None:
            return _fail(reason)
        copy = None if args.out is None else args.out / f"{args.path.stem}.avi"
        index = scored = found = 0
        while True:
            if index % args.every:
                if not capture.grab():
                    break
                index += 1
                continue
            ok, frame = capture.read()
            if not ok:
                break
            time_s = float(capture.get(cv2.CAP_PROP_POS_MSEC)) / 1000.0
            records, outlines = _records(
                detector, frame, args.refine, shape_options, args.outline_points
            )
            h, w = frame.shape[:2]
            check_size(w, h, args.path)
            scored += 1
            found += bool(records)
            print(
                json.dumps(
                    {
                        "video": str(args.path),
                        "frame": index,
                        "time_s": round(time_s, 4),
                        "ok": True,
                        "width": w,
                        "height": h,
                        "detections": records,
                    }
                ),
                flush=True,
            )
            if copy is not None and not failed:
                if writer is None:
                    rate = fps / args.every if fps > 0 else _DEFAULT_FPS
                    fourcc = cv2.VideoWriter.fourcc(*"MJPG")
                    writer = cv2.VideoWriter(str(copy), fourcc, rate, (w, h))
                if writer.isOpened():
                    writer.write(_annotate(frame, records, outlines))
                    written += 1
                else:  # the detections still come, as for an image whose copy fails
                    failed = True
                    print(f"companion detect: could not write {copy}", file=sys.stderr)
            index += 1
    except KeyboardInterrupt:
        if writer is not None and copy is not None:
            writer.release()  # a playable copy of what was done
            writer = None
            print(
                f"companion detect: interrupted: {copy} holds the first {written} frames",
                file=sys.stderr,
            )
        raise
    finally:
        if writer is not None:
            writer.release()
        capture.release()
    if copy is not None and written and (held := _frames_in(copy)) != written:
        # VideoWriter says nothing of a write that failed (a full disk): read the copy back
        failed = True
        print(
            f"companion detect: {copy}: holds {held} of the {written} frames written "
            "(a full disk?)",
            file=sys.stderr,
        )
    if index == 0:
        return _fail(f"{args.path}: not one frame of the video could be read")
    _summary(args.path, scored, found, every=args.every)
    if declared > index:
        # A file's frame count can be an estimate (from its duration and rate) a frame or
        # two over; more than that missing is a file cut short or damaged.
        cut = declared - index > max(2, declared // 100)
        print(
            f"companion detect: {args.path}: the file declares {declared} frames, "
            f"{index} could be read"
            + (" (truncated or damaged?)" if cut else " (its count may be an estimate)"),
            file=sys.stderr,
        )
        failed = failed or cut
    return 1 if failed else 0
