"""Datasets in YOLO format, letterboxing and augmentation (numpy and OpenCV; no torch).

A YOLO dataset is a folder with `images/` (`IMAGE_SUFFIXES`, in any case) and `labels/*.txt`
(one per image, by its stem; an image without one is pad-free), one line per box, `0 cx cy w h`
with the centre and size fractions of the image's width and height (class 0, the helipad: the
detector has one class), or a list file (`.txt`) naming some of a folder's images, one path a
line (relative to the list's folder, or absolute; `#` starts a comment), each image's labels in
the `labels/` folder beside its `images/` folder. Boxes here are (x1, y1, x2, y2) pixels.

Boxes follow OpenCV's pixel convention, as `companion.sim.scene`'s exact labels do: the centre
of the top-left pixel is (0, 0), so an image of width `w` spans -0.5 .. w - 0.5. Every
transform here moves a box exactly as it moves the pixels under it: a flip maps x to
`w - 1 - x`, a clockwise quarter turn (x, y) to `(h - 1 - y, x)`, and `cv2.resize` by `s`
maps x to `(x + 0.5) * s - 0.5` (`scale_boxes`). (Until this was so, a flip moved a box one
pixel off its pad, and every resize a fraction of one.)
"""

from __future__ import annotations

import logging
import math
import os
from collections.abc import Iterable, Sequence
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np
import numpy.typing as npt

from companion.vision.images import ImageReadError, read_image

FloatArray = npt.NDArray[np.float64]
U8 = npt.NDArray[np.uint8]

log = logging.getLogger(__name__)

PAD_VALUE = 114
IMAGE_SUFFIXES = (".jpg", ".jpeg", ".png", ".bmp", ".webp", ".tif", ".tiff")
#: how far past 0 .. 1 a label's fraction may lie (rounding in the tool that wrote it)
_LABEL_SLACK = 1e-3


class DatasetError(ValueError):
    """A dataset folder or label file that cannot be read."""


@dataclass(frozen=True, slots=True, eq=False)
class Sample:
    """One image (BGR, already scaled to fit the network input) and its boxes (N, 4) in its
    pixels; `source` names where it came from."""

    image: U8
    boxes: FloatArray
    source: str


def scale_boxes(boxes: FloatArray, sx: float, sy: float) -> FloatArray:
    """Boxes (N, 4) of an image resized by (`sx`, `sy`) with `cv2.resize`, which maps pixel
    centres so: x -> (x + 0.5) * sx - 0.5."""
    b = np.asarray(boxes, dtype=np.float64).reshape(-1, 4)
    s = np.array([sx, sy, sx, sy])
    return np.asarray((b + 0.5) * s - 0.5, dtype=np.float64)


def parse_yolo_labels(path: Path) -> list[tuple[float, float, float, float]]:
    """The boxes (cx, cy, w, h), fractions of the image's size, of a YOLO label file; a
    `DatasetError` naming the file and line for anything else: a line not of five numbers, a
    class other than 0 (a dataset of several classes would train each as a helipad), a box
    of no size, or a fraction outside 0 .. 1 (pixels, say, which were clipped to the
    image's border and trained as a box of no width; an edge past the border is fine: the
    box is clipped to the image). A UTF-8 byte-order mark is allowed."""
    try:
        text = path.read_text(encoding="utf-8-sig")
    except UnicodeDecodeError:
        # PowerShell's `>` writes UTF-16
        raise DatasetError(f"{path}: not UTF-8 text (saved as UTF-16?)") from None
    rows: list[tuple[float, float, float, float]] = []
    for number, line in enumerate(text.splitlines(), start=1):
        parts = line.split()
        if not parts:
            continue
        if len(parts) != 5:
            raise DatasetError(f"{path}:{number}: expected 'class cx cy w h', got {line!r}")
        try:
            cls, cx, cy, w, h = (float(p) for p in parts)
        except ValueError:
            raise DatasetError(f"{path}:{number}: not five numbers: {line!r}") from None
        if cls != 0.0:
            raise DatasetError(
                f"{path}:{number}: class {parts[0]}: the detector has one class, the helipad, "
                "labelled 0 (of a dataset of several classes keep the helipad's lines, as 0)"
            )
        if not all(math.isfinite(v) for v in (cx, cy, w, h)) or w <= 0.0 or h <= 0.0:
            # a NaN or inverted box could never be matched: validation's recall fell, unsaid
            raise DatasetError(f"{path}:{number}: a box needs finite numbers, w, h > 0: {line!r}")
        if not all(-_LABEL_SLACK <= v <= 1.0 + _LABEL_SLACK for v in (cx, cy, w, h)):
            raise DatasetError(
                f"{path}:{number}: {line!r}: cx, cy, w and h are fractions of the image's "
                "width and height, 0 to 1 (pixels?)"
            )
        rows.append((cx, cy, w, h))
    return rows


def read_yolo_labels(path: Path, width: int, height: int) -> FloatArray:
    """Boxes (N, 4) in pixels from a YOLO label file (`parse_yolo_labels`) of an image of
    `width` x `height`, clipped to the image."""
    return yolo_boxes(parse_yolo_labels(path), width, height)


def yolo_boxes(
    rows: Sequence[tuple[float, float, float, float]], width: int, height: int
) -> FloatArray:
    """Boxes (N, 4) in pixels from YOLO boxes (cx, cy, w, h), fractions of an image of
    `width` x `height` (`parse_yolo_labels`), clipped to the image."""
    boxes = np.array(
        [[cx - w / 2, cy - h / 2, cx + w / 2, cy + h / 2] for cx, cy, w, h in rows],
        dtype=np.float64,
    ).reshape(-1, 4) * np.array([width, height, width, height], dtype=np.float64)
    # the image spans -0.5 .. width - 0.5 (the centre of its first pixel is 0)
    boxes[:, [0, 2]] = boxes[:, [0, 2]].clip(-0.5, width - 0.5)
    boxes[:, [1, 3]] = boxes[:, [1, 3]].clip(-0.5, height - 0.5)
    return boxes


def _label_files(labels: Path) -> dict[str, Path]:
    """A labels folder's label files by stem (`.txt`, the suffix in any case); none if it
    is absent."""
    if not labels.is_dir():
        return {}
    return {p.stem: p for p in sorted(labels.iterdir()) if p.suffix.lower() == ".txt"}


def _some(names: Sequence[str]) -> str:
    """The first three of `names`, for a message."""
    return ", ".join(names[:3]) + (", ..." if len(names) > 3 else "")


def _tell_no_labels(base: Path, n_images: int) -> None:
    near = [p.name for p in base.iterdir() if p.is_dir() and p.name.lower() == "labels"]
    hint = f" (there is {near[0]}/: the name is labels/)" if near else ""
    log.warning(
        "%s: no labels/ folder, so its images (%d) are taken as pad-free%s", base, n_images, hint
    )


def _tell_shared(pairs: Sequence[tuple[Path, Path]]) -> None:
    by_label: dict[Path, list[str]] = {}
    for img, label in pairs:
        by_label.setdefault(label, []).append(img.name)
    shared = [
        f"{' and '.join(names)} ({label.name})"
        for label, names in by_label.items()
        if len(names) > 1 and label.is_file()
    ]
    if shared:
        log.warning(
            "%d label files are each read for several images of one name: %s",
            len(shared),
            _some(shared),
        )


def _tell_unread(
    base: Path,
    entries: Sequence[Path],
    labels: dict[str, Path],
    pairs: list[tuple[Path, Path]],
) -> None:
    """Warns of what in a YOLO folder is not read or not as it seems: no labels/ folder
    (every image pad-free), sub-folders and other files in images/ (its `entries`), label
    files (`labels`, by stem) with no image, a label file that images of one stem share."""
    images = base / "images"
    if not (base / "labels").is_dir():
        _tell_no_labels(base, len(pairs))
    folders = sorted(p.name for p in entries if p.is_dir())
    if folders:
        log.warning(
            "%s: %d sub-folders are not read (%s): images/ holds the images itself",
            images,
            len(folders),
            _some(folders),
        )
    others = sorted(
        p.name for p in entries if not p.is_dir() and p.suffix.lower() not in IMAGE_SUFFIXES
    )
    if others:
        log.warning(
            "%s: %d files are not images (%s) and are not read (images: %s)",
            images,
            len(others),
            _some(others),
            " ".join(IMAGE_SUFFIXES),
        )
    stems = {img.stem for img, _ in pairs}
    orphans = sorted(p.name for stem, p in labels.items() if stem not in stems)
    if orphans:
        log.warning(
            "%s: %d label files have no image of their name in images/ (%s)",
            base / "labels",
            len(orphans),
            _some(orphans),
        )
    _tell_shared(pairs)


def dataset_pairs(root: Path | str, *, tell: bool = False) -> list[tuple[Path, Path]]:
    """(image, label) pairs of a YOLO folder, or of a list file (see the module docstring) in
    its order; an image without a label file is pad-free. With `tell`, warns of what is not
    read or not as it seems (a folder without labels/, whose images are then all pad-free, a
    `Labels/` named; sub-folders and other files in images/; label files with no image; a
    label that images of one stem share): the commands tell once, where they check their
    folders before a run."""
    base = Path(root)
    if base.is_file():
        return _listed_pairs(base, tell)
    images = base / "images"
    if not images.is_dir():
        raise DatasetError(f"{base}: no images/ folder")
    labels = _label_files(base / "labels")
    entries = sorted(images.iterdir())
    pairs = []
    for img in entries:
        if img.suffix.lower() in IMAGE_SUFFIXES and not img.is_dir():
            pairs.append((img, labels.get(img.stem, base / "labels" / f"{img.stem}.txt")))
    if tell:
        _tell_unread(base, entries, labels, pairs)
    return pairs


def _listed_pairs(listing: Path, tell: bool) -> list[tuple[Path, Path]]:
    pairs = []
    labels: dict[Path, dict[str, Path]] = {}  # each labels folder listed once
    for n, line in enumerate(listing.read_text().splitlines(), 1):
        entry = line.split("#", 1)[0].strip()
        if not entry:
            continue
        img = listing.parent / entry  # an absolute entry stays itself
        if img.suffix.lower() not in IMAGE_SUFFIXES or not img.is_file():
            raise DatasetError(f"{listing}:{n}: {entry}: no such image")
        if img.parent.name != "images":
            raise DatasetError(f"{listing}:{n}: {entry}: not in an images/ folder")
        folder = img.parent.parent / "labels"
        if folder not in labels:
            labels[folder] = _label_files(folder)
        pairs.append((img, labels[folder].get(img.stem, folder / f"{img.stem}.txt")))
    if not pairs:
        raise DatasetError(f"{listing}: lists no image")
    if tell:
        for folder in labels:
            if not folder.is_dir():
                _tell_no_labels(folder.parent, sum(lab.parent == folder for _, lab in pairs))
        _tell_shared(pairs)
    return pairs


def dataset_name(root: Path | str) -> str:
    """The name a dataset goes by in cards and metrics: its folder's; for a list file, the
    name of the folder holding it (the dataset folder whose images it lists, in the way
    `companion train` writes them)."""
    base = Path(root)
    return base.parent.name if base.is_file() else base.name


def distinct_roots(roots: Sequence[Path | str], what: str = "folder") -> list[Path | str]:
    """`roots` with each path that resolves to one already given left out, with a warning (a
    `--val` folder that is also the rendered `--synthetic-val` one): its frames were read
    twice, counted once under one name, and `rethreshold_model` failed after its whole pass."""
    seen: set[Path] = set()
    out: list[Path | str] = []
    for root in roots:
        resolved = Path(root).resolve()
        if resolved in seen:
            log.warning("%s %s given twice: its frames are read once", what, root)
            continue
        seen.add(resolved)
        out.append(root)
    return out


def dataset_names(roots: Sequence[Path | str]) -> list[str]:
    """`dataset_name` of each of `roots`, but where two have one name (`mypad/train` beside
    `runs/synth/train`), each such root's folder by as many of its last path parts as tell
    them apart (`mypad/train`, `synth/train`): so that the card counts each folder on its own
    (they were counted as one), whichever comes first. Where no tail tells them apart (one
    folder given twice), the root's path as given."""
    names = [dataset_name(root) for root in roots]
    # as given (made absolute), not resolved: a link's own name, not its target's
    folders = [
        Path(os.path.abspath(Path(r).parent if Path(r).is_file() else Path(r))).parts for r in roots
    ]
    out: list[str] = []
    for k, (root, name) in enumerate(zip(roots, names, strict=True)):
        twins = [folders[j] for j, n in enumerate(names) if n == name and j != k]
        if not twins:
            out.append(name)
            continue
        mine = folders[k]
        for depth in range(2, len(mine) + 1):
            tail = mine[-depth:]
            if all(t[-depth:] != tail for t in twins):
                out.append("/".join(tail).lstrip("/"))
                break
        else:
            out.append(str(root))
    return out


def read_labelled(image: Path, label: Path) -> tuple[U8, FloatArray]:
    """An image (BGR uint8) and its labels' boxes in its pixels ((0, 4) where it has no label
    file: pad-free); `DatasetError` naming the file that cannot be read."""
    try:
        img = read_image(image)
    except ImageReadError as exc:
        raise DatasetError(f"{image}: cannot read image ({exc.reason})") from None
    h, w = img.shape[:2]
    return img, read_yolo_labels(label, w, h) if label.is_file() else np.zeros((0, 4))


def load_sample(image: Path, label: Path, fit: tuple[int, int], source: str) -> Sample:
    """Reads an image and its labels, scaled (aspect kept) to fit `fit` = (width, height)."""
    img, boxes = read_labelled(image, label)
    h, w = img.shape[:2]
    s = min(fit[0] / w, fit[1] / h)
    nw, nh = max(1, round(w * s)), max(1, round(h * s))
    if (nw, nh) != (w, h):
        img = np.asarray(cv2.resize(img, (nw, nh), interpolation=cv2.INTER_AREA), np.uint8)
    boxes = scale_boxes(boxes, nw / w, nh / h)
    return Sample(np.ascontiguousarray(img), boxes, source)


def load_samples(
    pairs: Iterable[tuple[Path, Path]], fit: tuple[int, int], source: str
) -> list[Sample]:
    """Reads many (image, label) pairs."""
    return [load_sample(i, lab, fit, source) for i, lab in pairs]


def letterbox(
    image: U8, size: tuple[int, int]
) -> tuple[U8, tuple[float, float], tuple[float, float]]:
    """Scales (aspect kept) and centres an image on a `size` = (width, height) canvas filled
    with 114: returns (canvas, (scale_x, scale_y), (pad_x, pad_y)), the scales those of the
    rounded size; a box moves to `scale_boxes(box, scale_x, scale_y) + pad`."""
    h, w = image.shape[:2]
    s = min(size[0] / w, size[1] / h)
    nw, nh = round(w * s), round(h * s)
    px, py = (size[0] - nw) / 2, (size[1] - nh) / 2
    out = np.full((size[1], size[0], 3), PAD_VALUE, np.uint8)
    resized = (
        cv2.resize(image, (nw, nh), interpolation=cv2.INTER_AREA) if (nw, nh) != (w, h) else image
    )
    x0, y0 = round(px - 0.1), round(py - 0.1)
    out[y0 : y0 + nh, x0 : x0 + nw] = resized
    return out, (nw / w, nh / h), (float(x0), float(y0))


def _hsv(rng: np.random.Generator, img: U8, gains: tuple[float, float, float]) -> U8:
    r = rng.uniform(-1, 1, 3) * np.asarray(gains) + 1
    hue, sat, val = cv2.split(cv2.cvtColor(img, cv2.COLOR_BGR2HSV))
    x = np.arange(256, dtype=np.float64)
    lut_h = ((x * r[0]) % 180).astype(np.uint8)
    lut_s = np.clip(x * r[1], 0, 255).astype(np.uint8)
    lut_v = np.clip(x * r[2], 0, 255).astype(np.uint8)
    hsv = cv2.merge((cv2.LUT(hue, lut_h), cv2.LUT(sat, lut_s), cv2.LUT(val, lut_v)))
    return np.asarray(cv2.cvtColor(hsv, cv2.COLOR_HSV2BGR), np.uint8)


@dataclass(frozen=True, slots=True)
class Augment:
    """Augmentation settings (probabilities and ranges)."""

    scale: tuple[float, float] = (0.6, 1.4)
    translate: float = 0.2
    flip: float = 0.5
    rot90: float = 0.5
    hsv: tuple[float, float, float] = (0.015, 0.6, 0.4)
    mosaic: float = 0.25
    blur: float = 0.1
    gray: float = 0.05
    min_visible: float = 0.45


def _place(
    rng: np.random.Generator, sample: Sample, size: tuple[int, int], aug: Augment
) -> tuple[U8, FloatArray]:
    """One sample under a random rot90/flip, scale and shift on the canvas."""
    img, boxes = sample.image, sample.boxes.copy()
    h, w = img.shape[:2]
    if rng.random() < aug.rot90:
        k = int(rng.integers(1, 4))
        for _ in range(k):  # 90 degrees clockwise each time: pixel (x, y) -> (h - 1 - y, x)
            img = np.ascontiguousarray(np.rot90(img, -1))
            x1, y1, x2, y2 = boxes.T.copy()
            boxes = np.column_stack((h - 1 - y2, x1, h - 1 - y1, x2))
            h, w = w, h
        s_fit = min(size[0] / w, size[1] / h)
        if s_fit < 1:
            nw, nh = max(1, round(w * s_fit)), max(1, round(h * s_fit))
            img = np.asarray(cv2.resize(img, (nw, nh), interpolation=cv2.INTER_AREA), np.uint8)
            boxes = scale_boxes(boxes, nw / w, nh / h)
            h, w = img.shape[:2]
    if rng.random() < aug.flip:  # pixel x -> w - 1 - x
        img = np.ascontiguousarray(img[:, ::-1])
        boxes = np.column_stack(
            (w - 1 - boxes[:, 2], boxes[:, 1], w - 1 - boxes[:, 0], boxes[:, 3])
        )
    if rng.random() < aug.flip:
        img = np.ascontiguousarray(img[::-1])
        boxes = np.column_stack(
            (boxes[:, 0], h - 1 - boxes[:, 3], boxes[:, 2], h - 1 - boxes[:, 1])
        )
    s = float(np.exp(rng.uniform(np.log(aug.scale[0]), np.log(aug.scale[1]))))
    tx = (size[0] - s * w) / 2 + rng.uniform(-aug.translate, aug.translate) * size[0]
    ty = (size[1] - s * h) / 2 + rng.uniform(-aug.translate, aug.translate) * size[1]
    # warpAffine maps pixel centres by the matrix itself, so boxes take it unchanged
    m = np.array([[s, 0, tx], [0, s, ty]], np.float64)
    interp = cv2.INTER_AREA if s < 1 else cv2.INTER_LINEAR
    out = cv2.warpAffine(
        img, m, size, flags=interp, borderMode=cv2.BORDER_CONSTANT, borderValue=(PAD_VALUE,) * 3
    )
    placed = boxes * s + np.array([tx, ty, tx, ty])
    return np.asarray(out, np.uint8), placed


def _clip(boxes: FloatArray, size: tuple[int, int], min_visible: float) -> FloatArray:
    if len(boxes) == 0:
        return boxes
    area = (boxes[:, 2] - boxes[:, 0]) * (boxes[:, 3] - boxes[:, 1])
    c = boxes.copy()
    c[:, [0, 2]] = c[:, [0, 2]].clip(-0.5, size[0] - 0.5)  # the canvas's extent
    c[:, [1, 3]] = c[:, [1, 3]].clip(-0.5, size[1] - 0.5)
    w, h = c[:, 2] - c[:, 0], c[:, 3] - c[:, 1]
    keep = (w > 3) & (h > 3) & (w * h >= min_visible * np.maximum(area, 1e-9))
    return c[keep]


def augment(
    rng: np.random.Generator,
    samples: list[Sample],
    index: int,
    size: tuple[int, int],
    aug: Augment,
) -> tuple[U8, FloatArray]:
    """A training image (BGR, `size` = (width, height)) and its boxes: sample `index` placed
    at random, or a 2x2 mosaic of it and three others at half scale."""
    if rng.random() < aug.mosaic:
        half = (size[0] // 2, size[1] // 2)
        canvas = np.full((size[1], size[0], 3), PAD_VALUE, np.uint8)
        all_boxes = []
        picks = [index, *rng.integers(0, len(samples), 3).tolist()]
        for q, i in enumerate(picks):
            img, boxes = _place(rng, samples[i], size, aug)
            small = cv2.resize(img, half, interpolation=cv2.INTER_AREA)
            ox, oy = (q % 2) * half[0], (q // 2) * half[1]
            canvas[oy : oy + half[1], ox : ox + half[0]] = small
            b = scale_boxes(
                _clip(boxes, size, aug.min_visible), half[0] / size[0], half[1] / size[1]
            ) + np.array([ox, oy, ox, oy])
            all_boxes.append(b)
        img, boxes = canvas, np.vstack(all_boxes)
    else:
        img, boxes = _place(rng, samples[index], size, aug)
        boxes = _clip(boxes, size, aug.min_visible)
    img = _hsv(rng, img, aug.hsv)
    if rng.random() < aug.blur:
        img = np.asarray(cv2.GaussianBlur(img, (0, 0), rng.uniform(0.5, 1.5)), np.uint8)
    if rng.random() < aug.gray:
        img = np.asarray(
            cv2.cvtColor(cv2.cvtColor(img, cv2.COLOR_BGR2GRAY), cv2.COLOR_GRAY2BGR), np.uint8
        )
    return img, boxes


def to_chw_rgb(image_bgr: U8) -> npt.NDArray[np.float32]:
    """An HxWx3 BGR uint8 image as the network's 3xHxW RGB float32 in 0..1 (each value
    float32(v) / float32(255))."""
    out = np.empty((3, *image_bgr.shape[:2]), dtype=np.float32)
    # channel by channel, then scaled in place: the same values as converting the reversed,
    # transposed view in one go, in a seventh of the time (0.3 against 2.2 ms at 384x288 on a
    # 2-core EPYC), which a training batch's 16 frames and each validation frame pay
    for k in range(3):
        out[k] = image_bgr[:, :, 2 - k]
    out /= np.float32(255.0)
    return out
