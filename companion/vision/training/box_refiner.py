"""Training the box refiner (`companion.vision.box_refiner`): data, network, loop, export.

Each labelled pad of the training folders gives `crops_per_box` crops around boxes jittered
from its label (each edge moved by a normal draw of sigma 0.03, 0.06, 0.1 or 0.2 of the
box's longer side, one sigma per crop: the spread of the detector's own boxes, whose median
IoU is 0.88, and of its worst ones, on small pads), cut by the runtime's own `crop_box`;
the target is the label's `edge_offsets` from the jittered box. Training flips and
transposes the crops (the offsets with them) and varies their gain and brightness; the loss
is the smooth L1 of the offsets, times `OFFSET_GAIN` so that it sees numbers near 1.
Seeded: the same data and seed give the same weights.

With `verify` (the default) the network has a fifth output, the logit that the crop's box
holds a pad, and trains on the detector's own candidates as well: its boxes (refine_boxes
off, score >= `mine_score`) on every training frame, pad-free and hard-negative frames too.
A candidate that overlaps a label (IoU >= 0.5) is a pad, cropped once, its offsets a target
too; one that overlaps none (IoU < 0.3) is not, cropped `negative_crops` times around boxes
jittered as above; those between are left out. The loss adds a binary cross-entropy whose
pads and non-pads each weigh half in every batch. Exported, the logit goes through a sigmoid
to the output `pad_probability`, named by the card's `verifier.output`.

Validation runs a detector (by default the shipped one) on the validation frames, refines
its best box where it overlaps the label (IoU >= 0.3), and sets the card's
`max_box_side_px`: boxes longer than the lower edge of the first size bin (`SIZE_BINS_PX`,
the detector's box's longer side over the frame's `frame_scale`, as the runtime's limit
reads it: pixels of a frame of at most 640 px a side) of at least `MIN_BIN_BOXES` boxes where
the refined boxes' median IoU falls below the detector's are left as the detector gave
them; 0 (refine none) where that is the first such bin.
Then it sets the card's `passes` (`choose_passes`): from 1 up to `MAX_PASSES`, each further
pass from the last one's box as the runtime makes them, one more only where it raises the
refined boxes' median IoU by at least `MIN_PASS_GAIN`.
"""

from __future__ import annotations

import hashlib
import itertools
import json
import logging
import math
import time
import warnings
from collections.abc import Callable, Iterator, Sequence
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

import numpy as np
import numpy.typing as npt
import torch
from torch import nn

from companion.vision.box_refiner import (
    MIN_SIDE_PX,
    REFINER_FORMAT,
    BoxRefiner,
    apply_offsets,
    crop_box,
    edge_offsets,
    frame_scale,
)
from companion.vision.detector import HelipadDetector, verified_score
from companion.vision.metrics import box_iou
from companion.vision.training.card import git_commit, move_tied_trigger, write_card
from companion.vision.training.data import dataset_pairs, read_labelled
from companion.vision.training.device import check_device, torch_device
from companion.vision.training.parallel import map_in_workers
from companion.vision.training.precision import (
    Precision,
    autocast,
    check_precision,
    slow_bf16_warning,
)
from companion.vision.training.splits import Split, real_images

__all__ = [
    "OFFSET_GAIN",
    "SIZE_BINS_PX",
    "CropNorm",
    "CropSet",
    "RefinerConfig",
    "box_side_limit",
    "build_refiner",
    "dihedral",
    "export_refiner",
    "jittered_crops",
    "mined_candidates",
    "train_refiner",
    "validate_refiner",
    "validate_run",
]

log = logging.getLogger(__name__)

FloatArray = npt.NDArray[np.float64]
#: the network's outputs are the offsets times this (offsets are a few hundredths)
OFFSET_GAIN = 10.0
#: jitter of each box edge, in units of the box's longer side (one drawn per crop)
JITTER_SIGMAS = (0.03, 0.06, 0.1, 0.2)
#: bins of the label's longer side (source pixels) for validation and `max_box_side_px`
SIZE_BINS_PX = (16, 32, 64, 128, 256, 512)
#: the most passes validation tries (see `BoxRefinerCard.passes`)
MAX_PASSES = 3
#: `CropNorm`'s floor on a crop's deviation, in the input's 0..1 scale (5 grey levels of 255)
CROP_NORM_FLOOR = 0.02


def _check_max_passes(max_passes: int) -> None:
    if not 1 <= max_passes <= MAX_PASSES:
        raise ValueError(f"max_passes must be 1..{MAX_PASSES}, got {max_passes}")


@dataclass(frozen=True, slots=True)
class RefinerConfig:
    """A box refiner's training run."""

    train: tuple[str, ...]
    """YOLO folders or list files; each folder's name is its source in the card."""
    val: tuple[str, ...] = ()
    data_root: str | None = None
    """Where the real labelled sources lie (`splits.REAL_SOURCES`): their train split is
    trained on, their val split validated on; None: none."""
    out_dir: str = "runs/box-refiner"
    size_px: int = 64
    context: float = 2.0
    width: int = 16
    """Filters of the first convolution (the others are multiples of it)."""
    epochs: int = 10
    batch: int = 128
    lr: float = 2e-3
    seed: int = 0
    threads: int = 2
    crops_per_box: int = 6
    real_crops_per_box: int = 40
    """Crops per box of the real images: few images, many crops."""
    detector: str | None = None
    """The detector whose candidates are mined and whose boxes validation refines (None: the
    shipped model)."""
    verify: bool = True
    """Train the verifier output too (see the module docstring)."""
    mine_score: float = 0.05
    """The lowest network score of a mined candidate."""
    negative_crops: int = 4
    """Crops per false candidate."""
    jitter_sigmas: tuple[float, ...] = JITTER_SIGMAS
    """The jitter of each box edge, in units of the box's longer side: one of these drawn
    per crop as the standard deviation."""
    max_passes: int = MAX_PASSES
    """The most passes validation may give the card (each costs the detector one more run
    of the refiner per frame); all `MAX_PASSES` are scored either way."""
    crop_norm: bool = False
    """Each crop scaled to zero mean and unit deviation inside the network (`CropNorm`), so
    that a faint pad's crop reaches the first layer with the contrast of a clear one."""
    precision: Precision = "fp32"
    """"fp32", or "bf16": the training steps' forward passes in bfloat16 autocast (the
    weights, optimiser and loss float32; validation runs the exported float32 graph)."""
    device: str = "cpu"
    """Where the training steps run: "cpu", or "cuda" / "cuda:N" (`companion.vision.training.
    device`); the crops are mined, augmented and validated on the CPU either way."""

    def __post_init__(self) -> None:
        # checked before the frames are rendered and mined and hours of training, not when
        # they fail with a ZeroDivisionError or torch's own words
        _check_max_passes(self.max_passes)
        check_precision(self.precision)
        check_device(self.device)
        counts = {"width": self.width, "epochs": self.epochs, "batch": self.batch}
        counts |= {"threads": self.threads, "crops_per_box": self.crops_per_box}
        counts |= {"real_crops_per_box": self.real_crops_per_box}
        counts |= {"negative_crops": self.negative_crops}
        for name, value in counts.items():
            if value < 1:
                raise ValueError(f"{name} must be at least 1, got {value}")
        if self.seed < 0:  # numpy's generators take no negative seed
            raise ValueError(f"seed must be >= 0, got {self.seed}")
        if self.size_px < 16 or self.size_px % 16:  # four 2x2 pools, then at least a cell
            raise ValueError(f"size_px must be a multiple of 16 (16 or more), got {self.size_px}")
        for name, number in (("context", self.context), ("lr", self.lr)):
            if not 0.0 < number < math.inf:
                raise ValueError(f"{name} must be a finite number > 0, got {number}")
        if not 0.0 < self.mine_score < 1.0:
            raise ValueError(f"mine_score must be in (0, 1), got {self.mine_score}")
        if not self.jitter_sigmas or not all(0.0 < v < 1.0 for v in self.jitter_sigmas):
            raise ValueError(f"jitter_sigmas must be numbers in (0, 1), got {self.jitter_sigmas}")


@dataclass(frozen=True)
class CropSet:
    """Crops (N, S, S, 3) uint8 BGR, their offsets (N, 4) float32 (zeros where not a pad)
    and whether each shows a pad (N,), with their sources."""

    crops: npt.NDArray[np.uint8]
    offsets: npt.NDArray[np.float32]
    counts: dict[str, dict[str, int]]
    is_pad: npt.NDArray[np.bool_]

    def __add__(self, other: CropSet) -> CropSet:
        counts = dict(self.counts)
        for k, v in other.counts.items():
            counts[k] = {**counts.get(k, {}), **v}
        return CropSet(
            np.concatenate([self.crops, other.crops]),
            np.concatenate([self.offsets, other.offsets]),
            counts,
            np.concatenate([self.is_pad, other.is_pad]),
        )


def _crop_set(
    crops: Sequence[npt.NDArray[np.uint8]],
    offsets: Sequence[FloatArray],
    is_pad: Sequence[bool],
    counts: dict[str, dict[str, int]],
    size_px: int,
) -> CropSet:
    return CropSet(
        np.asarray(crops, dtype=np.uint8).reshape(-1, size_px, size_px, 3),
        np.asarray(offsets, dtype=np.float32).reshape(-1, 4),
        counts,
        np.asarray(is_pad, dtype=bool).reshape(-1),
    )


class CropNorm(nn.Module):
    """Each crop minus its mean, over the square root of its variance plus `floor`
    squared (all channels together, so colours keep their ratios): a crop whose pixels
    vary by less than `floor` (in the input's 0..1 scale) is scaled by at most 1 / `floor`,
    which bounds how far sensor noise on a flat floor is blown up."""

    def __init__(self, floor: float = CROP_NORM_FLOOR) -> None:
        super().__init__()
        self.floor2 = float(floor) ** 2

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        mean = x.mean(dim=(1, 2, 3), keepdim=True)
        centred = x - mean
        var = (centred * centred).mean(dim=(1, 2, 3), keepdim=True)
        return centred / torch.sqrt(var + self.floor2)


def build_refiner(
    width: int = 16, size_px: int = 64, *, verify: bool = False, crop_norm: bool = False
) -> nn.Sequential:
    """The refiner: five 3x3 convolutions (batch norm, leaky ReLU), four 2x2 max pools,
    two fully connected layers, four outputs (five with `verify`: the pad logit last). About
    113k weights at width 16. With `crop_norm`, `CropNorm` first (no weights)."""
    if size_px % 16:
        raise ValueError(f"size_px must be a multiple of 16, got {size_px}")
    w = width

    def conv(i: int, o: int) -> list[nn.Module]:
        return [nn.Conv2d(i, o, 3, padding=1, bias=False), nn.BatchNorm2d(o), nn.LeakyReLU(0.1)]

    cells = (size_px // 16) ** 2
    return nn.Sequential(
        *([CropNorm()] if crop_norm else []),
        *conv(3, w),
        nn.MaxPool2d(2),
        *conv(w, 2 * w),
        nn.MaxPool2d(2),
        *conv(2 * w, 4 * w),
        nn.MaxPool2d(2),
        *conv(4 * w, 4 * w),
        nn.MaxPool2d(2),
        *conv(4 * w, 3 * w),
        nn.Flatten(),
        nn.Linear(3 * w * cells, 2 * w),
        nn.LeakyReLU(0.1),
        nn.Linear(2 * w, 5 if verify else 4),
    )


def _jitter(
    rng: np.random.Generator, box: FloatArray, sigmas: Sequence[float] = JITTER_SIGMAS
) -> FloatArray:
    side = max(box[2] - box[0], box[3] - box[1])
    for _ in range(10):
        b = box + rng.normal(0.0, float(rng.choice(sigmas)), 4) * side
        if b[2] - b[0] > 2.0 and b[3] - b[1] > 2.0:
            return np.asarray(b, dtype=np.float64)
    return box.copy()


Pairs = Sequence[tuple[Path, Path]]


def labelled_sources(
    folders: Sequence[str], data_root: str | None, split: Split
) -> list[tuple[str, Pairs, bool]]:
    """(name, image and label pairs, real) of each folder and, under `data_root`, of each
    real source's `split`."""
    from companion.vision.training.data import dataset_names, distinct_roots

    roots = distinct_roots(folders)
    out: list[tuple[str, Pairs, bool]] = [
        (name, dataset_pairs(f), False) for f, name in zip(roots, dataset_names(roots), strict=True)
    ]
    if data_root is not None:
        images = real_images(data_root, split)
        for source in sorted({i.source for i in images}):
            pairs = [(i.image, i.label) for i in images if i.source == source]
            out.append((source, pairs, True))
    return out


def jittered_crops(
    sources: Sequence[tuple[str, Pairs, bool]],
    *,
    size_px: int,
    context: float,
    crops_per_box: int,
    rng: np.random.Generator,
    real_crops_per_box: int = 40,
    jitter_sigmas: Sequence[float] = JITTER_SIGMAS,
) -> CropSet:
    """The training crops of every labelled box of `sources` (see `labelled_sources`)."""
    crops: list[npt.NDArray[np.uint8]] = []
    offsets: list[FloatArray] = []
    counts: dict[str, dict[str, int]] = {}
    for name, pairs, real in sources:
        per = real_crops_per_box if real else crops_per_box
        n_images = n_boxes = 0
        for image, labels in _labelled_images(pairs):
            if not len(labels):
                continue
            n_images += 1
            for label in labels:
                n_boxes += 1
                for _ in range(per):
                    box = _jitter(rng, label, jitter_sigmas)
                    crops.append(crop_box(image, box, size_px, context))
                    offsets.append(edge_offsets(box, label)[0])
        counts[name] = {"images": n_images, "boxes": n_boxes, "crops": n_boxes * per}
    return _crop_set(crops, offsets, [True] * len(crops), counts, size_px)


def _labelled_images(
    pairs: Pairs,
) -> Iterator[tuple[npt.NDArray[np.uint8], FloatArray]]:
    """Each image (BGR uint8) of `pairs` with its labels in its pixels ((0, 4) where it has
    no label file: pad-free)."""
    for image_path, label_path in pairs:
        yield read_labelled(image_path, label_path)


#: opens the detectors a pass runs, with the onnxruntime threads given (in each worker)
DetectorsFactory = Callable[[int], Sequence[HelipadDetector]]


def mined_candidates(
    sources: Sequence[tuple[str, Pairs, bool]],
    open_detectors: DetectorsFactory,
    *,
    size_px: int,
    context: float,
    negative_crops: int,
    rng: np.random.Generator,
    jitter_sigmas: Sequence[float] = JITTER_SIGMAS,
    workers: int = 1,
) -> CropSet:
    """Crops of the candidates of the detectors `open_detectors` opens on every image of
    `sources` (see the module docstring): a true one (IoU >= 0.5 with a label) once, with its
    offsets; a false one (IoU < 0.3 with every label) `negative_crops` times, jittered.
    Several detectors (a model at its own input size and at its search pass's): the
    candidates of each. The detectors run in `workers` processes (`parallel`), the crops are
    cut here, in the frames' order, each frame read again: the same crops and jitter either
    way (the random draws stay here, in order)."""

    def make_job(threads: int) -> Callable[[tuple[Path, Path]], FloatArray]:
        detectors = open_detectors(threads)

        def candidates(pair: tuple[Path, Path]) -> FloatArray:
            image, _ = read_labelled(*pair)
            found = [[*d.bbox, d.score] for det in detectors for d in det.detect(image)]
            return np.array(found, dtype=np.float64).reshape(-1, 5)

        return candidates

    items = [pair for _, pairs, _ in sources for pair in pairs]
    found = iter(map_in_workers(make_job, items, workers))
    crops: list[npt.NDArray[np.uint8]] = []
    offsets: list[FloatArray] = []
    is_pad: list[bool] = []
    counts: dict[str, dict[str, int]] = {}
    for name, pairs, _ in sources:
        n_images = n_true = n_false = 0
        for image, labels in _labelled_images(pairs):
            n_images += 1
            for row in next(found):
                box = row[:4].copy()
                ious = box_iou(box, labels) if len(labels) else np.zeros(1)
                best = int(np.argmax(ious))
                if ious[best] >= 0.5:
                    n_true += 1
                    crops.append(crop_box(image, box, size_px, context))
                    offsets.append(edge_offsets(box, labels[best])[0])
                    is_pad.append(True)
                elif ious[best] < 0.3:
                    n_false += 1
                    for _ in range(negative_crops):
                        crops.append(
                            crop_box(image, _jitter(rng, box, jitter_sigmas), size_px, context)
                        )
                        offsets.append(np.zeros(4))
                        is_pad.append(False)
        counts[name] = {
            "candidate_images": n_images,
            "true_candidates": n_true,
            "false_candidates": n_false,
            "candidate_crops": n_true + n_false * negative_crops,
        }
    return _crop_set(crops, offsets, is_pad, counts, size_px)


def dihedral(
    x: npt.NDArray[np.float32],
    y: npt.NDArray[np.float32],
    *,
    left_right: bool,
    up_down: bool,
    transpose: bool,
) -> tuple[npt.NDArray[np.float32], npt.NDArray[np.float32]]:
    """Crops (N, S, S, C) mirrored and/or transposed about their centre (where their box is
    centred), and their offsets (N, 4) with them."""
    if left_right:  # x1' = -x2, x2' = -x1
        x, y = x[:, :, ::-1], y[:, [2, 1, 0, 3]] * np.array([-1, 1, -1, 1], np.float32)
    if up_down:
        x, y = x[:, ::-1], y[:, [0, 3, 2, 1]] * np.array([1, -1, 1, -1], np.float32)
    if transpose:
        x, y = x.transpose(0, 2, 1, 3), y[:, [1, 0, 3, 2]]
    return x, y


def _augment(
    rng: np.random.Generator, x: npt.NDArray[np.float32], y: npt.NDArray[np.float32]
) -> tuple[npt.NDArray[np.float32], npt.NDArray[np.float32]]:
    """One dihedral transform of the batch (the offsets moved with it), gain and offset."""
    lr, ud, tr = (bool(rng.random() < 0.5) for _ in range(3))
    x, y = dihedral(x, y, left_right=lr, up_down=ud, transpose=tr)
    n = len(x)
    gain = rng.uniform(0.7, 1.3, (n, 1, 1, 1)).astype(np.float32)
    bias = rng.uniform(-0.1, 0.1, (n, 1, 1, 1)).astype(np.float32)
    return np.clip(x * gain + bias, 0.0, 1.0), y


def _to_input(x: npt.NDArray[np.float32]) -> torch.Tensor:
    """(N, S, S, 3) BGR in [0, 1] to the network's (N, 3, S, S) RGB, channels-last in memory
    (the pixels' order as they are: one copy, for the channels' flip)."""
    return torch.from_numpy(np.ascontiguousarray(x[..., ::-1])).permute(0, 3, 1, 2)


def train_refiner(
    config: RefinerConfig, *, on_epoch: Callable[[int, float], None] | None = None
) -> dict[str, Any]:
    """Trains a refiner on `config.train`, exports it to `out_dir/box-refiner.onnx` with its
    card (validated on `config.val` where given), and returns the card."""
    device = torch_device(config.device)  # one this machine lacks: said before any mining
    torch.manual_seed(config.seed)
    torch.set_num_threads(config.threads)
    slow = slow_bf16_warning(config.precision, device)
    if slow is not None:
        log.warning(slow)
    rng = np.random.default_rng(config.seed)
    started = time.monotonic()
    sources = labelled_sources(config.train, config.data_root, "train")
    data = jittered_crops(
        sources,
        size_px=config.size_px,
        context=config.context,
        crops_per_box=config.crops_per_box,
        rng=rng,
        real_crops_per_box=config.real_crops_per_box,
        jitter_sigmas=config.jitter_sigmas,
    )
    if len(data.crops) == 0:
        raise ValueError("no labelled boxes in the training folders")
    search = None
    if config.verify:
        with HelipadDetector(
            config.detector, score_threshold=config.mine_score, refine_boxes=False
        ) as probe:  # (the miners below, opened in each worker process, are the same)
            search = probe.card.search

        def open_miners(threads: int) -> list[HelipadDetector]:
            def miner(size: tuple[int, int] | None) -> HelipadDetector:
                return HelipadDetector(
                    config.detector,
                    score_threshold=config.mine_score,
                    refine_boxes=False,
                    input_size_px=size,
                    threads=threads,
                )

            # the search pass's candidates too, which the verifier scores where it runs
            sizes = [None] if search is None else [None, (search.width_px, search.height_px)]
            return [miner(size) for size in sizes]

        data = data + mined_candidates(
            sources,
            open_miners,
            size_px=config.size_px,
            context=config.context,
            negative_crops=config.negative_crops,
            rng=rng,
            jitter_sigmas=config.jitter_sigmas,
            workers=config.threads,
        )
        if data.is_pad.all():
            raise ValueError(
                "the detector has no false candidates on the training frames to verify "
                "against: add pad-free frames, or train without the verifier"
            )
    n = len(data.crops)
    steps = max(1, n // config.batch)
    net = build_refiner(
        config.width, config.size_px, verify=config.verify, crop_norm=config.crop_norm
    )
    # channels-last: oneDNN runs a step some 1.25 times faster so (0.15 s against 0.19 s a
    # batch of 128 in float32 on 2 cores), the same float32 sums in another order
    net.to(device, memory_format=torch.channels_last)  # type: ignore[call-overload]
    opt = torch.optim.AdamW(net.parameters(), config.lr, weight_decay=1e-4)
    sched = torch.optim.lr_scheduler.OneCycleLR(
        opt, config.lr, total_steps=config.epochs * steps, pct_start=0.1
    )
    history = []
    for epoch in range(config.epochs):
        net.train()
        order = rng.permutation(n)
        total = 0.0
        for step in range(steps):
            idx = order[step * config.batch : (step + 1) * config.batch]
            x, y = _augment(rng, data.crops[idx].astype(np.float32) / 255.0, data.offsets[idx])
            target = torch.from_numpy(np.ascontiguousarray(y)).to(device) * OFFSET_GAIN
            with autocast(config.precision, device.type):
                out = net(_to_input(x).to(device))
            loss = _loss(out.float(), target, torch.from_numpy(data.is_pad[idx]).to(device))
            opt.zero_grad()
            loss.backward()  # type: ignore[no-untyped-call]
            opt.step()
            sched.step()
            total += float(loss.detach())
        history.append(round(total / steps, 5))
        log.info("epoch %d: loss %.4f", epoch + 1, history[-1])
        if on_epoch is not None:
            on_epoch(epoch + 1, history[-1])
    net.eval().to("cpu", memory_format=torch.contiguous_format)  # type: ignore[call-overload]
    out = Path(config.out_dir)
    out.mkdir(parents=True, exist_ok=True)
    card: dict[str, Any] = {
        "format": REFINER_FORMAT,
        "input": {
            "name": "crops",
            "size_px": config.size_px,
            "context": config.context,
            "scale": 1.0 / 255.0,
            "pad": 114,
            "color": "RGB",
        },
        "output": {"name": "offsets", "units": "edge offsets / the box's longer side"},
        "verifier": (
            {
                "output": "pad_probability",
                "units": "probability that the box holds a pad",
                "mine_score": config.mine_score,
                "negative_crops": config.negative_crops,
                "detector": config.detector or "the shipped model",
                "search_size_px": None if search is None else [search.width_px, search.height_px],
            }
            if config.verify
            else None
        ),
        "max_box_side_px": None,
        "training": {
            "config": asdict(config),
            "crops": data.counts,
            "loss_by_epoch": history,
            "jitter_sigmas": list(config.jitter_sigmas),
            "train_seconds": round(time.monotonic() - started, 1),
        },
        "code_commit": git_commit(),
    }
    path = export_refiner(net, out / "box-refiner.onnx", card)
    return validate_run(path, config, card)


def validate_run(path: Path, config: RefinerConfig, card: dict[str, Any]) -> dict[str, Any]:
    """`validate_refiner` of the refiner at `path` (whose card is `card`) on the run's
    validation sources (`config.val` and the real val split), with its detector and
    `max_passes`; `card` as it is where there are none."""
    val = labelled_sources(config.val, config.data_root, "val")
    if not val:
        return card
    return validate_refiner(
        path, val, detector=config.detector, max_passes=config.max_passes, workers=config.threads
    )


def _loss(out: torch.Tensor, target: torch.Tensor, is_pad: torch.Tensor) -> torch.Tensor:
    """Smooth L1 of the pads' offsets; with a fifth output, plus the cross-entropy of the
    pad logit, pads and non-pads each weighing half (either alone where the batch lacks
    the other)."""
    pads = is_pad.nonzero().flatten()
    zero = out.sum() * 0.0  # keeps the graph where a batch holds no pad
    box = nn.functional.smooth_l1_loss(out[pads, :4], target[pads], beta=0.1) if len(pads) else zero
    if out.shape[1] == 4:
        return box
    bce = nn.functional.binary_cross_entropy_with_logits(
        out[:, 4], is_pad.float(), reduction="none"
    )
    parts = [bce[m].mean() for m in (is_pad, ~is_pad) if bool(m.any())]
    return box + sum(parts, zero) / len(parts)


class _Exported(nn.Module):
    """The network with its output in offsets (not times OFFSET_GAIN) and, where it
    verifies, the pad probability."""

    def __init__(self, net: nn.Sequential) -> None:
        super().__init__()
        self.net = net
        last = net[-1]
        self.verify = isinstance(last, nn.Linear) and last.out_features == 5

    def forward(self, x: torch.Tensor) -> torch.Tensor | tuple[torch.Tensor, torch.Tensor]:
        out: torch.Tensor = self.net(x)
        if not self.verify:
            return out / OFFSET_GAIN
        return out[:, :4] / OFFSET_GAIN, torch.sigmoid(out[:, 4])


def export_refiner(net: nn.Sequential, path: Path | str, card: dict[str, Any]) -> Path:
    """Writes `net` (eval mode) as ONNX (opset 17, dynamic batch) and `card` beside it;
    checks onnxruntime against torch on random crops first."""
    import onnxruntime as ort

    p = Path(path)
    p.parent.mkdir(parents=True, exist_ok=True)
    size = int(card["input"]["size_px"])
    wrapped = _Exported(net).eval()
    example = torch.rand(3, 3, size, size, generator=torch.Generator().manual_seed(0))
    names = [card["input"]["name"], card["output"]["name"]]
    if card.get("verifier"):
        names.append(card["verifier"]["output"])
    with warnings.catch_warnings():
        # torch's TorchScript exporter (dynamo=False, as export_onnx uses) is deprecated
        warnings.simplefilter("ignore", DeprecationWarning)
        torch.onnx.export(
            wrapped,
            (example,),
            str(p),
            input_names=names[:1],
            output_names=names[1:],
            dynamic_axes={name: {0: "n"} for name in names},
            opset_version=17,
            dynamo=False,
        )
    session = ort.InferenceSession(str(p), providers=["CPUExecutionProvider"])
    got = session.run(names[1:], {names[0]: example.numpy()})
    with torch.no_grad():
        out = wrapped(example)
    want = [t.numpy() for t in (out if isinstance(out, tuple) else (out,))]
    for g, w in zip(got, want, strict=True):
        if not np.allclose(g, w, atol=1e-4):
            raise RuntimeError(f"{p}: onnxruntime differs from torch by {np.abs(g - w).max()}")
    write_card(card, p.with_suffix(".json"))
    return p


def _size_bins() -> list[tuple[str, float, float]]:
    """(name, lower edge, upper edge) of each bin of `SIZE_BINS_PX`."""
    edges = (0, *SIZE_BINS_PX)
    bins = [(f"{lo}-{hi}", float(lo), float(hi)) for lo, hi in itertools.pairwise(edges)]
    return [*bins, (f"{edges[-1]}+", float(edges[-1]), float("inf"))]


def _medians(rows: Sequence[tuple[str, float, float, float]]) -> tuple[float, float]:
    """Median IoU of the detector's boxes and of the refined ones."""
    return float(np.median([r[2] for r in rows])), float(np.median([r[3] for r in rows]))


def _figures(n: int, medians: tuple[float, float]) -> dict[str, float | int]:
    return {
        "boxes": n,
        "median_iou_detector": round(medians[0], 4),
        "median_iou_refined": round(medians[1], 4),
    }


#: the fewest validation boxes a size bin needs to set `max_box_side_px`: two refiners of a
#: fast recipe validated 1 box in their 0-16 px bin, 0.05 and 0.005 worse refined, and so
#: refined no box at all (session 46), where their four bins of 68 to 96 boxes above it
#: were 0.02 to 0.12 better
MIN_BIN_BOXES = 10


def box_side_limit(
    bins: Sequence[tuple[float, float, float, int]], min_boxes: int = MIN_BIN_BOXES
) -> float | None:
    """`max_box_side_px` from (lower edge, median IoU of the detector's boxes, of the refined
    ones, boxes) per size bin, smallest first: the lower edge of the first bin of at least
    `min_boxes` boxes where refining is worse; 0 where no bin before it had that many (it
    helps nowhere it was measured); None where it is never worse. Bins of fewer boxes decide
    nothing: a median of a handful is noise."""
    measured = False
    for lower, detector, refined, boxes in bins:
        if boxes < min_boxes:
            continue
        if refined < detector:
            return lower if measured else 0.0
        measured = True
    return None


#: the least gain in validation median IoU for which `choose_passes` takes one more pass: a
#: pass costs a run of the refiner per detection kept (about 0.065 of the 384x288 pipeline's
#: time per 640x480 frame, measured beside it), and the shipped refiner's third pass gained
#: 0.0001 on 395 validation boxes (0.9226 -> 0.9227), well within their noise
MIN_PASS_GAIN = 0.001


#: the card's words for how `choose_passes` chose its passes
PASSES_RULE = f"from 1 pass, one more while it raises the median IoU by at least {MIN_PASS_GAIN:g}"


def choose_passes(median_iou_by_passes: dict[str, float], min_gain: float = MIN_PASS_GAIN) -> int:
    """The passes a refiner's card gets from its validation median IoU after 1, 2, ...
    passes (keys "1", "2", ...): from 1 on, one more while that raises the median by at least
    `min_gain` (>= 0)."""
    if not min_gain >= 0.0:
        raise ValueError(f"min_gain must be >= 0, got {min_gain}")
    if "1" not in median_iou_by_passes:
        raise ValueError(f"no median IoU after 1 pass in {median_iou_by_passes}")
    passes = 1
    while (
        str(passes + 1) in median_iou_by_passes
        and median_iou_by_passes[str(passes + 1)] - median_iou_by_passes[str(passes)]
        >= min_gain - 1e-12
    ):
        passes += 1
    return passes


def _side(box: FloatArray) -> float:
    """A box's longer side as the runtime's limit sees it."""
    return max(float(box[2] - box[0]), float(box[3] - box[1]), MIN_SIDE_PX)


def _median_after(
    chains: Sequence[tuple[Sequence[FloatArray], FloatArray, float]],
    passes: int,
    limit: float | None,
) -> float:
    """The median IoU of the boxes after `passes` passes as the runtime makes them: a pass
    moves a box only while its longer side is within `limit` times its frame's
    `frame_scale`; `chains` holds each box and the box after each pass, unlimited, with the
    labels and that scale."""
    ious = []
    for chain, labels, scale in chains:
        k = 0
        while k < passes and (limit is None or _side(chain[k]) <= limit * scale):
            k += 1
        ious.append(float(box_iou(chain[k], labels).max()))
    return float(np.median(ious)) if ious else float("nan")


#: network scores at which validation counts the verifier's true and false candidates
VERIFIER_SCORES = (0.5, 0.7, 0.8, 0.85, 0.9, 0.94)


def _verifier_figures(
    rows: Sequence[tuple[bool, float, float]], n_pads: int, n_pad_free: int, mine_score: float
) -> dict[str, Any]:
    """For candidates (true, network score, probability): at each score t of
    `VERIFIER_SCORES`, the true and false candidates the network scores >= t, and those
    whose verified score is >= t."""
    by_score = {}
    for t in VERIFIER_SCORES:
        net = [r for r in rows if r[1] >= t]
        ver = [r for r in rows if verified_score(r[1], r[2]) >= t]
        by_score[f"{t:g}"] = {
            "true_network": sum(r[0] for r in net),
            "false_network": sum(not r[0] for r in net),
            "true_verified": sum(r[0] for r in ver),
            "false_verified": sum(not r[0] for r in ver),
        }
    return {
        "rule": (
            f"the detector's candidates at network score >= {mine_score:g}: true where IoU "
            ">= 0.5 with a label, false where < 0.3 with every one; counted at each score t "
            "by the network's score and by the verified one (geometric mean with the "
            "verifier's probability)"
        ),
        "pads": n_pads,
        "pad_free_images": n_pad_free,
        "by_score": by_score,
    }


#: what `validate_refiner` takes from a frame: its labels' count, the verified candidates
#: (true, network score, probability), and where the detector's best box overlaps a label,
#: the chain of its refined boxes with the labels and the frame's scale, with (side, IoU
#: before, IoU after one pass)
_FrameFigures = tuple[
    int,
    list[tuple[bool, float, float]],
    tuple[tuple[list[FloatArray], FloatArray, float], tuple[float, float, float]] | None,
]


def _validate_frame(
    det: HelipadDetector,
    refiner: BoxRefiner,
    mine_score: float,
    image: npt.NDArray[np.uint8],
    labels: FloatArray,
) -> _FrameFigures:
    dets = det.detect(image)
    candidates = []
    if refiner.verifies:
        cands = [d for d in dets if d.score >= mine_score]
        _, probs = refiner.run(image, [d.bbox for d in cands])
        for d, prob in zip(cands, probs, strict=True):
            iou = float(box_iou(d.bbox, labels).max()) if len(labels) else 0.0
            if iou >= 0.5 or iou < 0.3:
                candidates.append((iou >= 0.5, d.score, float(prob)))
    if not dets or not len(labels):
        return len(labels), candidates, None
    box = np.asarray(dets[0].bbox, dtype=np.float64)
    before = float(box_iou(box, labels).max())
    if before < 0.3:
        return len(labels), candidates, None
    chain = [box]
    for _ in range(MAX_PASSES):
        chain.append(apply_offsets(chain[-1], refiner.offsets(image, chain[-1]))[0])
    scale = frame_scale(image.shape[1], image.shape[0])
    after = float(box_iou(chain[1], labels).max())
    # binned by the box's side as the runtime's limit reads it: over the frame's scale, so
    # that a 1280x720 frame's 100 px box falls with a 640x360 frame's 50 px one
    side = max(box[2] - box[0], box[3] - box[1]) / scale
    return len(labels), candidates, ((chain, labels, scale), (float(side), before, after))


def validate_refiner(
    model: Path | str,
    val: Sequence[tuple[str, Pairs, bool]],
    *,
    detector: str | None = None,
    max_passes: int = MAX_PASSES,
    workers: int = 1,
    min_bin_boxes: int = MIN_BIN_BOXES,
) -> dict[str, Any]:
    """Scores the refiner at `model` on the detector's best boxes of `val` (see
    `labelled_sources`), sets `max_box_side_px` (size bins of at least `min_bin_boxes`
    boxes deciding) and `passes` (at most `max_passes`) in its card from them (see the
    module docstring), writes the card and returns it. A verifying
    refiner is also scored on the detector's candidates of every frame of `val` (`verifier`
    in the card's validation). The frames are shared out to `workers` processes
    (`parallel`): the same figures either way."""
    _check_max_passes(max_passes)

    refiner = BoxRefiner(model)
    mine_score = float((refiner.card.raw.get("verifier") or {}).get("mine_score", 0.3))

    def make_job(threads: int) -> Callable[[tuple[Path, Path]], _FrameFigures]:
        det = HelipadDetector(detector, score_threshold=0.001, refine_boxes=False, threads=threads)
        frame_refiner = BoxRefiner(model, threads=threads)
        return lambda pair: _validate_frame(det, frame_refiner, mine_score, *read_labelled(*pair))

    items = [(name, pair) for name, pairs, _ in val for pair in pairs]
    figures = map_in_workers(make_job, [pair for _, pair in items], workers)
    rows: list[tuple[str, float, float, float]] = []  # source, side, IoU before, after
    candidates: list[tuple[bool, float, float]] = []  # true, network score, probability
    # each pass's box, the labels, the frame's scale
    chains: list[tuple[list[FloatArray], FloatArray, float]] = []
    n_pads = n_pad_free = 0
    for (name, _), (n_labels, verified, refined) in zip(items, figures, strict=True):
        n_pads += n_labels
        n_pad_free += not n_labels
        candidates.extend(verified)
        if refined is not None:
            chains.append(refined[0])
            rows.append((name, *refined[1]))
    card = dict(refiner.card.raw)
    by_bin: dict[str, dict[str, float | int]] = {}
    edges: list[tuple[float, float, float, int]] = []
    for key, lo, hi in _size_bins():
        sel = [r for r in rows if lo <= r[1] < hi]
        if sel:
            medians = _medians(sel)
            by_bin[key] = _figures(len(sel), medians)
            edges.append((lo, *medians, len(sel)))
    limit = box_side_limit(edges, min_bin_boxes)
    by_source = {}
    for name in sorted({r[0] for r in rows}):
        sel = [r for r in rows if r[0] == name]
        by_source[name] = _figures(len(sel), _medians(sel))
    card["max_box_side_px"] = limit
    by_passes = {
        str(k): round(_median_after(chains, k, limit), 4) for k in range(1, MAX_PASSES + 1)
    }
    card["passes"] = min(choose_passes(by_passes), max_passes)
    card["validation"] = {
        "detector": detector or "the shipped model",
        "rule": (
            "the detector's best box where it overlaps a label (IoU >= 0.3); boxes longer "
            f"than the lower edge of the first size bin of at least {min_bin_boxes} boxes "
            "where the refined median IoU falls below the detector's are left as they are; "
            "sides over the frame's longer side / 640 where that is over 1, as the runtime "
            "scales the limit"
        ),
        "by_size_px": by_bin,
        "by_source": by_source,
        "median_iou_by_passes": by_passes,
        "passes_rule": PASSES_RULE
        + ("" if max_passes == MAX_PASSES else f", at most {max_passes}"),
    }
    if refiner.verifies:
        card["validation"]["verifier"] = _verifier_figures(
            candidates, n_pads, n_pad_free, mine_score
        )
    write_card(card, Path(model).with_suffix(".json"))
    return card


def link_refiner(detector_onnx: Path | str, refiner_onnx: Path | str) -> dict[str, Any]:
    """Names the refiner (which must lie in the same folder) in the detector's card. The
    card's threshold goes back to the network's own (`operating_threshold_unrefined`, where
    a verifying refiner was linked before), and its validation figures and threshold rule
    with it (the network's own, as `rethreshold_model` wrote them beside the verified ones;
    dropped where it wrote none), and a search trigger that was the threshold with it: a
    verifying refiner needs the threshold chosen again (`evaluate.rethreshold_model`).
    `metrics.link` records the refiner, its SHA-256 and the threshold before."""
    det, ref = Path(detector_onnx), Path(refiner_onnx)
    if det.resolve().parent != ref.resolve().parent:
        raise ValueError(f"{ref} must lie in the folder of {det}")
    card_path = det.with_suffix(".json")
    card = json.loads(card_path.read_text(encoding="utf-8"))
    old = card.get("box_refiner") or {}
    previous = card.get("operating_threshold")
    metrics = card.setdefault("metrics", {})
    if "operating_threshold_unrefined" in old:
        card["operating_threshold"] = old["operating_threshold_unrefined"]
        # a trigger tied to the threshold stays tied, so that the choice of both thresholds
        # that follows moves it too (`evaluate.rethreshold_model`)
        move_tied_trigger(card, previous, card["operating_threshold"])
        # the figures there were the verified scores' at the threshold left behind
        again = metrics.pop("rethreshold", None)
        own = again.get("unrefined") if isinstance(again, dict) else None
        for key in ("validation", "threshold_rule"):
            if isinstance(own, dict) and key in own:
                metrics[key] = own[key]
            else:
                metrics.pop(key, None)
        metrics.pop("held_out", None)
    metrics["link"] = {
        "refiner": ref.name,
        "sha256": hashlib.sha256(ref.read_bytes()).hexdigest(),
        "previous_refiner": old.get("model"),
        "previous_threshold": previous,
        "code_commit": git_commit(),
    }
    card["box_refiner"] = {"model": ref.name}
    write_card(card, card_path)
    return dict(card)
