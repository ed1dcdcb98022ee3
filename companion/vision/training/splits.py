"""The fixed data splits: what is trained on, what selects the model, what is held out.

Real images (YOLO format, read from the data folder at run time, never copied):

- `helipad-yolo/train` (the paper's octagon, 160 frames named `img_NNN.jpg`) and
  `yolo-mark-helipad` (the circle-and-H sheet, 164 frames from two videos named
  `<session>_<NNNNNNNN>.jpg`).
- Neighbouring frames of a video are near duplicates, so frames are split in blocks of
  `BLOCK` consecutive frames: the block `<source>/<session>/<index // BLOCK>` is hashed (SHA-1)
  to u in [0, 1); u < 0.25 is **test** (held out: never trained on, never used to select),
  0.25 <= u < 0.40 is **val** (early stop, best epoch, operating threshold), the rest **train**.

Synthetic frames: `companion.sim.scene.render_random_scene` with the generator
`numpy.random.default_rng([SYNTH_SEEDS[split], index])`, so every frame of every split can be
rendered again on its own; the test seed is used by nothing but the benchmark. Indices from
`PAD_FREE_FROM` on are pad-free, from `HARD_NEGATIVE_FROM` on hard negatives (pad-free,
with pad-like decals only), and from `CLOSE_PAD_FROM` on close pads (a pad partly out of view
in every frame).
"""

from __future__ import annotations

import functools
import hashlib
import re
from dataclasses import dataclass
from importlib import resources
from pathlib import Path
from typing import Literal, cast

import numpy as np

Split = Literal["train", "val", "test"]

BLOCK = 8
TEST_FRACTION = 0.25
VAL_FRACTION = 0.15

#: generator seeds of the synthetic splits (test: the benchmark's only)
SYNTH_SEEDS: dict[str, int] = {"train": 20260101, "val": 20260202, "test": 20260303}
#: one synthetic frame in `PAD_FREE_EVERY` is pad-free (index % PAD_FREE_EVERY == 0), and so is
#: every frame from `PAD_FREE_FROM` on (a pad-free series for false-positive counts)
PAD_FREE_EVERY = 8
PAD_FREE_FROM = 1_000_000
#: frames from `HARD_NEGATIVE_FROM` on are pad-free too, with only the decals a detector
#: confuses with pads (`scene.CONFUSING_DECAL_KINDS`: H sheets, rings, H's on squares, ArUco
#: tags, discs, square outlines), at the pad's scale (`render_random_scene(decals_at_pad_scale)`)
HARD_NEGATIVE_FROM = 2_000_000
#: frames from `CLOSE_PAD_FROM` on show a pad again, always partly out of view
#: (`render_random_scene(partial=True)`): the close range of a descent, which the series
#: below it shows in one frame in about eight
CLOSE_PAD_FROM = 3_000_000

#: the real labelled sources, relative to the data root (`../shared/data`)
REAL_SOURCES = ("helipad-yolo/train", "yolo-mark-helipad")
#: the real flight whose frames the benchmark's detection rate reads (unlabelled: in no split,
#: held out whole), relative to the data root
HELD_OUT_FLIGHT = "helipad-yolo/flight-2020-09-25"


#: every real labelled frame's SHA-256, size in bytes, split and where it lies, and those of
#: the held-out flight (as test), a line each (package data, written by
#: `write_real_frame_digests`): a byte-identical copy of the data, renamed, is known by it
REAL_FRAME_DIGESTS = "real_frames.sha256"


@functools.cache
def _real_frame_digests() -> dict[tuple[int, str], tuple[str, str]]:
    """(size, digest) -> (split, source/file name)."""
    text = resources.files("companion.vision.training").joinpath(REAL_FRAME_DIGESTS).read_text()
    out: dict[tuple[int, str], tuple[str, str]] = {}
    for line in text.splitlines():
        if line.strip() and not line.startswith("#"):
            digest, size, split, where = line.split()
            out[(int(size), digest)] = (split, where)
    return out


@functools.cache
def _real_frame_sizes() -> frozenset[int]:
    return frozenset(size for size, _ in _real_frame_digests())


def real_frame_of(image: Path) -> tuple[Split, str] | None:
    """(split, source/file name) of the real frame, labelled or of the held-out flight,
    whose bytes `image` holds, byte for byte, wherever it lies and whatever it is called;
    None for any other image (only an image of a real frame's size is read)."""
    size = image.stat().st_size
    if size not in _real_frame_sizes():
        return None
    found = _real_frame_digests().get((size, hashlib.sha256(image.read_bytes()).hexdigest()))
    return None if found is None else (cast("Split", found[0]), found[1])


def write_real_frame_digests(data_root: Path | str, path: Path | str) -> int:
    """Writes the `REAL_FRAME_DIGESTS` list of the real frames under `data_root` (the
    labelled sources' and the held-out flight's) to `path`; returns how many (run again only
    if the data or the split rule changes). `ValueError` where it finds none of them."""
    root = Path(data_root)
    frames = [
        (item.image, split, f"{item.source}/{item.image.name}")
        for split in ("train", "val", "test")
        for item in real_images(root, split)
    ]
    frames += [
        (image, "test", f"{HELD_OUT_FLIGHT}/{image.name}")
        for image in sorted((root / HELD_OUT_FLIGHT).glob("*.jpg"))
    ]
    if not frames or not any(where.startswith(HELD_OUT_FLIGHT) for *_, where in frames):
        raise ValueError(f"{root}: not the data folder (no real frames, or no held-out flight)")
    lines = [
        f"{hashlib.sha256(image.read_bytes()).hexdigest()} {image.stat().st_size} {split} {where}"
        for image, split, where in frames
    ]
    if len({line.split()[0] for line in lines}) != len(lines):
        raise ValueError(f"{root}: two real frames with the same bytes")
    header = (
        "# sha256 bytes split source/file: companion.vision.training.splits.REAL_FRAME_DIGESTS\n"
    )
    Path(path).write_text(header + "\n".join(sorted(lines)) + "\n")
    return len(lines)


def real_source_of(folder: Path, data_root: Path | None = None) -> str | None:
    """The real labelled source (`REAL_SOURCES`) whose images `folder` holds, or None: the
    source's `images` folder under `data_root`, or any folder whose path ends as one does
    (`.../yolo-mark-helipad/images`), so that the data is known wherever it is given from."""
    resolved = folder.resolve()
    for source in REAL_SOURCES:
        if data_root is not None and resolved == (data_root / source / "images").resolve():
            return source
        tail = (*source.split("/"), "images")
        if resolved.parts[-len(tail) :] == tail:
            return source
    return None


_FRAME = re.compile(r"^(?P<session>.*?)(?P<index>\d+)$")


@dataclass(frozen=True, slots=True)
class LabelledImage:
    """One real image and its YOLO label file."""

    source: str
    image: Path
    label: Path


def block_key(source: str, stem: str) -> str:
    """The split unit of a frame: its source, its session (the name less the trailing frame
    number) and its frame number // BLOCK."""
    m = _FRAME.match(stem)
    if m is None:
        return f"{source}/{stem}"
    return f"{source}/{m.group('session')}/{int(m.group('index')) // BLOCK}"


def split_of(source: str, stem: str) -> Split:
    """Which split a real frame belongs to (fixed; see the module docstring)."""
    digest = hashlib.sha1(block_key(source, stem).encode()).digest()
    u = int.from_bytes(digest[:8], "big") / 2**64
    if u < TEST_FRACTION:
        return "test"
    if u < TEST_FRACTION + VAL_FRACTION:
        return "val"
    return "train"


def real_images(data_root: Path | str, split: Split) -> list[LabelledImage]:
    """The labelled real images of one split, sorted by path; empty where data is absent."""
    root = Path(data_root)
    out: list[LabelledImage] = []
    for source in REAL_SOURCES:
        images = root / source / "images"
        labels = root / source / "labels"
        if not images.is_dir():
            continue
        for img in sorted(images.glob("*.jpg")):
            label = labels / f"{img.stem}.txt"
            if label.is_file() and split_of(source, img.stem) == split:
                out.append(LabelledImage(source, img, label))
    return out


def beside_training(data_root: Path | str) -> set[Path]:
    """The real images that have a training frame next to them: the frame numbered one less or
    one more in the same session, across a block border (about one test frame in six). Such
    neighbours are alike (the pad moved a little), so the held-out figures are given without
    them too."""
    training = {(i.source, i.image.stem) for i in real_images(data_root, "train")}
    out: set[Path] = set()
    held: tuple[Split, ...] = ("val", "test")
    for split in held:
        for item in real_images(data_root, split):
            m = _FRAME.match(item.image.stem)
            if m is None:
                continue
            digits, index = m.group("index"), int(m.group("index"))
            for k in (index - 1, index + 1):
                stem = f"{m.group('session')}{k:0{len(digits)}d}"
                if (item.source, stem) in training:
                    out.add(item.image)
    return out


def synthetic_rng(split: Split, index: int) -> np.random.Generator:
    """The generator of synthetic frame `index` of a split."""
    return np.random.default_rng([SYNTH_SEEDS[split], index])


def synthetic_is_pad_free(index: int) -> bool:
    """Whether synthetic frame `index` is one of the pad-free frames."""
    if index < PAD_FREE_FROM:
        return index % PAD_FREE_EVERY == 0
    return index < CLOSE_PAD_FROM


def synthetic_is_hard_negative(index: int) -> bool:
    """Whether synthetic frame `index` is a hard negative (pad-free, pad-like decals only)."""
    return HARD_NEGATIVE_FROM <= index < CLOSE_PAD_FROM


def synthetic_is_close_pad(index: int) -> bool:
    """Whether synthetic frame `index` is of the close-pad series (a pad partly out of view)."""
    return index >= CLOSE_PAD_FROM
