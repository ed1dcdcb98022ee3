"""Renders a synthetic split to disk once (YOLO layout: `images/*.jpg`, `labels/*.txt`), so that
training spends its CPU on the network, not on the renderer."""

from __future__ import annotations

import multiprocessing
import re
from collections.abc import Iterable, Iterator, Mapping, Sequence
from pathlib import Path
from typing import cast

import cv2

from companion.files import write_bytes_atomically, write_text_atomically
from companion.sim.scene import (
    CONFUSING_DECAL_KINDS,
    DECAL_KINDS,
    RENDERER_VERSION,
    RenderedScene,
    render_random_scene,
)
from companion.vision.training.data import IMAGE_SUFFIXES, dataset_names, dataset_pairs
from companion.vision.training.splits import (
    CLOSE_PAD_FROM,
    HARD_NEGATIVE_FROM,
    PAD_FREE_FROM,
    Split,
    synthetic_is_close_pad,
    synthetic_is_hard_negative,
    synthetic_is_pad_free,
    synthetic_rng,
)


def synthetic_scene(split: Split, index: int) -> RenderedScene:
    """Synthetic frame `index` of a split, exactly as the training run and benchmark see it."""
    hard = synthetic_is_hard_negative(index)
    return render_random_scene(
        synthetic_rng(split, index),
        pad_free=synthetic_is_pad_free(index),
        decal_kinds=CONFUSING_DECAL_KINDS if hard else DECAL_KINDS,
        decals_at_pad_scale=hard,
        partial=True if synthetic_is_close_pad(index) else None,
    )


def yolo_label(scene: RenderedScene) -> str:
    """The YOLO label text of a scene (empty for a pad-free frame)."""
    if scene.bbox is None:
        return ""
    x1, y1, x2, y2 = scene.bbox
    w, h = scene.camera.width, scene.camera.height
    cx, cy, bw, bh = (x1 + x2) / 2 / w, (y1 + y2) / 2 / h, (x2 - x1) / w, (y2 - y1) / h
    return f"0 {cx:.6f} {cy:.6f} {bw:.6f} {bh:.6f}\n"


class StaleFramesError(ValueError):
    """A folder holds synthetic frames that the current renderer no longer draws."""


def _encoded(scene: RenderedScene) -> bytes:
    ok, buf = cv2.imencode(".jpg", scene.image_bgr, [cv2.IMWRITE_JPEG_QUALITY, 95])
    if not ok:
        raise RuntimeError("JPEG encoding failed")
    return bytes(buf)


def _frame_name(split: Split, index: int) -> str:
    """A stored frame's file stem: `images/STEM.jpg`, `labels/STEM.txt`."""
    return f"{split}_{index:06d}"


def _render_one(job: tuple[Split, int, str]) -> int:
    split, index, out = job
    scene = synthetic_scene(split, index)
    root = Path(out)
    name = _frame_name(split, index)
    # each whole, the label last: a frame counts as stored once its label is there, so a
    # Ctrl-C midway must not leave one cut short (an empty label is a pad-free frame's)
    write_bytes_atomically(root / "images" / f"{name}.jpg", _encoded(scene))
    write_text_atomically(root / "labels" / f"{name}.txt", yolo_label(scene))
    return index


#: a folder's record of the renderer that drew its frames (`RENDERER_VERSION`)
STAMP_NAME = "renderer.txt"

_STORED_FRAME = re.compile(r"^(?P<split>train|val|test)_\d{6,}$")


def stored_split(image: Path) -> Split | None:
    """The split of a frame `render_split` stored (`<folder>/images/<split>_<index>.jpg`, the
    folder stamped with `STAMP_NAME`); None for any other image."""
    found = _STORED_FRAME.match(image.stem)
    if found is None or not (image.parent.parent / STAMP_NAME).is_file():
        return None
    return cast("Split", found.group("split"))


def rendered_folders(roots: Sequence[Path | str]) -> dict[str, int | list[int]]:
    """The names (`data.dataset_names`) of those of `roots` (YOLO folders or list files) whose
    every image is a frame `render_split` stored (`stored_split`): the synthetic ones, each
    with the renderer that drew it (`RENDERER_VERSION`, as its folder's stamp says; a list
    file of frames from folders drawn by several: their versions, sorted). The others hold
    frames of your own (a folder mixing both counts as your own), and the model card says so:
    it called every folder given synthetic, your photos included."""
    rendered: dict[str, int | list[int]] = {}
    for root, name in zip(roots, dataset_names(roots), strict=True):
        images = [image for image, _ in dataset_pairs(root)]
        if images and all(stored_split(image) is not None for image in images):
            # each folder's stamp read once, not once a frame
            folders = {image.parent.parent for image in images}
            versions = sorted({_stamped_version(folder) for folder in folders})
            rendered[name] = versions[0] if len(versions) == 1 else versions
    return rendered


def _stamped_version(root: Path) -> int:
    """The renderer a stamped folder's `STAMP_NAME` names (-1 where it names none: a stamp
    not written by `render_split`)."""
    text = (root / STAMP_NAME).read_text().strip()
    return int(text) if text.isdigit() else -1


def _check_stamp(root: Path) -> None:
    """Refuses a folder of frames whose stamp does not name this renderer (a change may draw
    only a few frames differently, which comparing one frame would not see)."""
    stamp = root / STAMP_NAME
    drawn_by = stamp.read_text().strip() if stamp.is_file() else None
    if drawn_by != str(RENDERER_VERSION):
        by = f"renderer {drawn_by}" if drawn_by else f"a renderer before {STAMP_NAME} was written"
        raise StaleFramesError(
            f"{root} holds frames drawn by {by}, this is renderer {RENDERER_VERSION}: "
            "delete the folder to render it again"
        )


def _check_stored(split: Split, index: int, root: Path) -> None:
    """Renders stored frame `index` again and refuses the folder if it differs: frames from an
    older renderer would otherwise be trained on in silence."""
    name = _frame_name(split, index)
    image, label = root / "images" / f"{name}.jpg", root / "labels" / f"{name}.txt"
    scene = synthetic_scene(split, index)
    if (
        not image.is_file()
        or image.read_bytes() != _encoded(scene)
        or label.read_text() != yolo_label(scene)
    ):
        raise StaleFramesError(
            f"{root} holds frames this renderer does not draw ({name} differs): "
            "delete the folder to render it again"
        )


def render_split(
    split: Split, indices: Iterable[int], out_dir: Path | str, *, workers: int = 1
) -> Iterator[int]:
    """Renders frames `indices` of a split into `out_dir` (skipping those already there);
    yields each index as it is done. A new folder gets the renderer's stamp; in one that holds
    frames the stamp is checked and the first of them rendered again and compared:
    `StaleFramesError` if the renderer has changed since."""
    root = Path(out_dir)
    (root / "images").mkdir(parents=True, exist_ok=True)
    (root / "labels").mkdir(parents=True, exist_ok=True)
    wanted = list(indices)
    stored = [i for i in wanted if (root / "labels" / f"{_frame_name(split, i)}.txt").exists()]
    if any((root / "labels").iterdir()):
        _check_stamp(root)
    else:
        (root / STAMP_NAME).write_text(f"{RENDERER_VERSION}\n")
    if stored:
        _check_stored(split, stored[0], root)
    done = set(stored)
    jobs = [(split, i, str(root)) for i in wanted if i not in done]
    if workers <= 1:
        for job in jobs:
            yield _render_one(job)
        return
    with multiprocessing.get_context("spawn").Pool(workers) as pool:
        yield from pool.imap_unordered(_render_one, jobs, chunksize=8)


def render_frames(
    split: Split, indices: Sequence[int], out_dir: Path | str, *, workers: int = 1
) -> Path:
    """`render_split` to the end, then `rendered_frames`: where a run finds those frames."""
    for _ in render_split(split, indices, out_dir, workers=workers):
        pass
    return rendered_frames(split, indices, out_dir)


#: the synthetic series the training commands render, each into `<synth dir>/<name>`: its
#: split and the index of its first frame
SERIES: dict[str, tuple[Split, int]] = {
    "train": ("train", 0),
    "train_free": ("train", PAD_FREE_FROM),
    "train_hard": ("train", HARD_NEGATIVE_FROM),
    "train_close": ("train", CLOSE_PAD_FROM),
    "val": ("val", 0),
    "val_free": ("val", PAD_FREE_FROM),
}


def render_series(
    synth_dir: Path | str, counts: Mapping[str, int], *, workers: int = 1
) -> dict[str, Path]:
    """`render_frames` of the first `counts[name]` frames of each named series of `SERIES`,
    in the order of `counts`, into `synth_dir/name`; where a run finds each (series with no
    frames asked for are left out)."""
    out = {}
    for name, n in counts.items():
        if n > 0:
            split, first = SERIES[name]
            frames = range(first, first + n)
            out[name] = render_frames(split, frames, Path(synth_dir) / name, workers=workers)
    return out


def rendered_frames(split: Split, indices: Iterable[int], out_dir: Path | str) -> Path:
    """Where a run finds exactly frames `indices` of a split, once `render_split` has put them
    in `out_dir`: the folder itself where it holds no other frames, else a list file of them
    written into it (`data.dataset_pairs` reads either). A folder is a cache that keeps every
    frame any run asked for, so without the list a run asking for fewer frames than an earlier
    one would get all of them."""
    root = Path(out_dir)
    wanted = [_frame_name(split, i) for i in indices]
    if not wanted:
        raise ValueError(f"{root}: no frames asked for")
    held = sum(1 for p in (root / "images").iterdir() if p.suffix.lower() in IMAGE_SUFFIXES)
    if held == len(wanted) and all((root / "images" / f"{n}.jpg").is_file() for n in wanted):
        return root
    listing = root / f"frames-{wanted[0]}-to-{wanted[-1]}-{len(wanted)}.txt"
    listing.write_text("".join(f"images/{n}.jpg\n" for n in wanted))
    return listing
