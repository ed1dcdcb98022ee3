"""The training loop: seeded, AdamW with warm-up and cosine decay, an EMA of the weights,
validation mAP every epoch, best checkpoint, early stop, export of the best to ONNX with its
model card.

Reproducible: with the same data, settings and seed, the run is the same (the data order
comes from `numpy.random.default_rng([seed, epoch])`, each batch's augmentation from
`default_rng([seed, epoch, step])`, so that it does not matter which process augments it;
weights from `torch.manual_seed(seed)`). Not with a `time_limit_s`, even one never reached:
the cosine then follows the clock wherever the clock is further along than the steps (so that
a slow machine still ends the run annealed), and a limit reached ends it where the clock says,
so two such runs part from the first step the clock leads (the shipped network's run had a
limit).
"""

from __future__ import annotations

import copy
import json
import logging
import math
import platform
import sys
import time
from collections.abc import Callable, Iterator, Mapping, Sequence
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import numpy.typing as npt
import torch
from tqdm import tqdm

from companion.files import replacing, write_text_atomically
from companion.sim.scene import CONFUSING_DECAL_KINDS, PAD_SCALE_DECAL_RANGE, RENDERER_VERSION
from companion.vision.detector import open_session
from companion.vision.training.anchors import kmeans_anchors, mean_best_iou
from companion.vision.training.card import (
    CardError,
    frame_counts,
    git_commit,
    load_card,
    write_card,
)
from companion.vision.training.data import (
    Augment,
    Sample,
    augment,
    dataset_names,
    dataset_pairs,
    distinct_roots,
    letterbox,
    load_samples,
    scale_boxes,
    to_chw_rgb,
)
from companion.vision.training.device import check_device, describe_device, torch_device
from companion.vision.training.distill import (
    COPIED_LR_RATIO,
    Distiller,
    map_layers,
    prepare_student,
)
from companion.vision.training.export import (
    export_onnx,
    freeze_batch_norm,
    import_onnx,
    model_card,
    onnx_cfg,
    onnx_graph,
)
from companion.vision.training.loss import LossWeights, YoloLoss
from companion.vision.training.metrics import (
    decode_heads,
    detection_metrics,
    nms,
)
from companion.vision.training.model import Darknet, YoloHead, build_model, read_cfg
from companion.vision.training.parallel import can_fork, forking, map_in_workers
from companion.vision.training.precision import (
    Precision,
    autocast,
    check_precision,
    slow_bf16_warning,
)
from companion.vision.training.splits import (
    BLOCK,
    CLOSE_PAD_FROM,
    HARD_NEGATIVE_FROM,
    PAD_FREE_EVERY,
    PAD_FREE_FROM,
    REAL_SOURCES,
    SYNTH_SEEDS,
    TEST_FRACTION,
    VAL_FRACTION,
    Split,
    real_images,
)
from companion.vision.training.synth import rendered_folders
from companion.vision.training.threshold import (
    FP_CONFIDENCE,
    check_limit,
    choose_threshold,
    confidence_shortfall,
    pad_free_false_positives,
    threshold_rule,
)

log = logging.getLogger(__name__)


FloatArray = npt.NDArray[np.float64]


#: the cfg a run trains where none is given
DEFAULT_CFG = "helipad-tiny-3l-s.cfg"


@dataclass(frozen=True, slots=True)
class TrainConfig:
    """Everything a run depends on (written into the run folder and the model card)."""

    #: a shipped cfg's name or a path; None: `DEFAULT_CFG`, or with `init_from` an exported
    #: model, the cfg its card gives
    cfg: str | None = None
    width: int = 320
    height: int = 320
    epochs: int = 40
    batch: int = 32
    lr: float = 2e-3
    weight_decay: float = 5e-4
    warmup_epochs: float = 1.0
    final_lr_ratio: float = 0.02
    patience: int = 10
    seed: int = 0
    threads: int = 2
    loader_workers: int = 1
    """Processes that augment the next batches while the network trains (torch's DataLoader,
    two batches ahead each, forked where the system can fork); 0: the training process
    augments each batch itself. The batches are the same either way. On the README's 2-core
    machine, with 2 torch threads, one worker took a median 5 % off a step of the shipped
    recipe (13 interleaved pairs of 30 steps, 0.4 to 17 %): the augmentation (a fifth of
    the step) then competes with the network for the two cores. Where there are more cores
    than torch threads it is hidden whole."""
    real_repeat: int = 5
    ema_decay: float = 0.999
    time_limit_s: float | None = None
    fp_per_1000: float = 1.0
    """False positives per 1000 new pad-free frames the threshold allows (see
    `choose_threshold`)."""
    fp_confidence: float | None = FP_CONFIDENCE
    """The confidence that the rate is within `fp_per_1000`; None: an expected rate of at
    most that (see `choose_threshold`)."""
    precision: Precision = "fp32"
    """"fp32", or "bf16": the training steps' forward passes under bfloat16 autocast
    (weights, optimiser and loss stay float32; validation, each epoch's and the final one, runs
    the exported network in float32, as it ships: `predict`). About 2.4 times faster a step
    where the CPU has bfloat16 units (AVX512-BF16 / AMX), slower where it has not."""
    device: str = "cpu"
    """Where the training steps run: "cpu", or "cuda" / "cuda:N" (`companion.vision.training.
    device`). The batches are augmented on the CPU either way, and validation and export run
    on it (onnxruntime). On a GPU the run is the same only to float rounding (its kernels sum
    in their own order)."""
    epoch_pad_free_val: int | None = None
    """How many of each validation set's pad-free frames (the first ones) the per-epoch
    validation scores; None: all. The final threshold and metrics always use all of them. Pad-free
    frames are most of the validation time (3000 of 3458 frames in the shipped recipe)."""
    init_from: str | None = None
    distill_from: str | None = None
    """An exported model (.onnx, its card beside it) whose outputs `cfg`'s network learns
    instead of the labels (`companion.vision.training.distill`)."""
    train_dirs: tuple[str, ...] = ()
    val_dirs: tuple[str, ...] = ()
    data_root: str | None = None
    augment: Augment = field(default_factory=Augment)
    loss: LossWeights = field(default_factory=LossWeights)

    def __post_init__(self) -> None:
        if self.loader_workers < 0:
            raise ValueError(f"loader_workers must be >= 0, got {self.loader_workers}")
        counts = {"epochs": self.epochs, "batch": self.batch, "threads": self.threads}
        counts |= {"width": self.width, "height": self.height}
        for name, value in counts.items():
            if value < 1:
                raise ValueError(f"{name} must be at least 1, got {value}")
        if self.seed < 0:  # numpy's generators take no negative seed
            raise ValueError(f"seed must be >= 0, got {self.seed}")
        if not 0.0 <= self.warmup_epochs < math.inf:
            raise ValueError(
                f"warmup_epochs must be a finite number >= 0, got {self.warmup_epochs}"
            )
        if self.real_repeat < 0 or self.patience < 1:
            raise ValueError("real_repeat must be >= 0 and patience >= 1")
        if not (self.lr > 0 and 0 <= self.ema_decay < 1):
            raise ValueError("lr must be > 0, ema_decay in [0, 1)")
        check_limit(self.fp_per_1000, self.fp_confidence)
        if self.time_limit_s is not None and not 0.0 < self.time_limit_s < math.inf:
            raise ValueError(f"time_limit_s must be a finite number > 0, got {self.time_limit_s}")
        if self.epoch_pad_free_val is not None and self.epoch_pad_free_val < 0:
            raise ValueError(f"epoch_pad_free_val must be >= 0, got {self.epoch_pad_free_val}")
        if self.init_from is not None and self.distill_from is not None:
            raise ValueError("init_from and distill_from exclude each other")
        if self.distill_from is not None and Path(self.distill_from).suffix.lower() != ".onnx":
            raise ValueError(f"distill_from must be an exported model (.onnx): {self.distill_from}")
        check_precision(self.precision)
        check_device(self.device)


@dataclass(slots=True)
class EvalSet:
    """A validation set: letterboxed network inputs and the true boxes in input pixels."""

    name: str
    images: list[npt.NDArray[np.uint8]]
    truths: list[FloatArray]


def _steps_per_epoch(n_samples: int, batch: int) -> int:
    """Whole batches an epoch, the rest of the samples left out; one (partial) batch where
    there are fewer samples than a batch."""
    return max(1, n_samples // batch)


class TrainBatches(torch.utils.data.Dataset[tuple[torch.Tensor, torch.Tensor]]):
    """One epoch's training batches, augmented: item `step` is (images, targets), the images
    float32 RGB in [0, 1] of shape (batch, 3, height, width), channels-last, the targets rows
    of (image in the batch, class, cx, cy, w, h) in input pixels. An item depends only on the
    samples, the config, the epoch and the step, not on which process makes it or what it
    made before."""

    def __init__(
        self,
        samples: list[Sample],
        config: TrainConfig,
        epoch: int,
    ) -> None:
        self.samples = samples
        self.config = config
        self.epoch = epoch
        self.order = np.random.default_rng([config.seed, epoch]).permutation(len(samples))
        self.steps = _steps_per_epoch(len(samples), config.batch)

    def __len__(self) -> int:
        return self.steps

    def __getitem__(self, step: int) -> tuple[torch.Tensor, torch.Tensor]:
        if not 0 <= step < self.steps:
            raise IndexError(step)
        c = self.config
        rng = np.random.default_rng([c.seed, self.epoch, step])
        imgs, targets = [], []
        for bi, k in enumerate(self.order[step * c.batch : (step + 1) * c.batch]):
            img, boxes = augment(rng, self.samples, int(k), (c.width, c.height), c.augment)
            imgs.append(to_chw_rgb(img))
            for x1, y1, x2, y2 in boxes:
                targets.append([bi, 0, (x1 + x2) / 2, (y1 + y2) / 2, x2 - x1, y2 - y1])
        # channels-last here, in the worker, not in the training process (see train)
        x = torch.from_numpy(np.stack(imgs)).contiguous(memory_format=torch.channels_last)
        return x, torch.tensor(targets, dtype=torch.float32).reshape(-1, 6)


def _loader(
    batches: TrainBatches, workers: int, *, pin: bool = False
) -> Iterator[tuple[torch.Tensor, torch.Tensor]]:
    """The epoch's batches, made by `workers` processes ahead of the steps (0: here, as they
    are taken); `pin`: in page-locked memory, which a copy to a GPU can overlap."""
    if workers == 0:
        return (batches[i] for i in range(len(batches)))
    # Forked where the system can (Python 3.14 starts workers by forkserver by default,
    # which would pickle every training frame to each epoch's worker).
    fork = can_fork()
    loader = torch.utils.data.DataLoader(
        batches,
        batch_size=None,  # the items are batches already
        shuffle=False,
        num_workers=workers,
        prefetch_factor=2,
        timeout=300.0,  # seconds for a batch (they take under one): a stuck worker is an error
        multiprocessing_context="fork" if fork else None,
        pin_memory=pin,
    )
    with forking():  # (the DataLoader forks its workers when iterated)
        return iter(loader)


def _eval_set(name: str, samples: Sequence[Sample], size: tuple[int, int]) -> EvalSet:
    images, truths = [], []
    for s in samples:
        img, (sx, sy), (px, py) = letterbox(s.image, size)
        images.append(img)
        truths.append(scale_boxes(s.boxes, sx, sy) + np.array([px, py, px, py]))
    return EvalSet(name, images, truths)


class ModelEMA:
    """Exponential moving average of the weights (decay ramps up over the first steps)."""

    def __init__(self, model: Darknet, decay: float) -> None:
        self.model = copy.deepcopy(model).eval()
        self.decay = decay
        self.updates = 0
        for p in self.model.parameters():
            p.requires_grad_(False)

    def update(self, model: Darknet) -> None:
        self.updates += 1
        d = self.decay * (1 - math.exp(-self.updates / 500))
        with torch.no_grad():
            src = model.state_dict()
            for k, v in self.model.state_dict().items():
                if v.dtype.is_floating_point:
                    v.mul_(d).add_(src[k].detach(), alpha=1 - d)
                else:
                    v.copy_(src[k])


def predict(
    model: Darknet, images: Sequence[npt.NDArray[np.uint8]], *, conf: float = 0.001
) -> list[FloatArray]:
    """Detections (N, 5) per image letterboxed to the network's input size, after NMS (IoU
    0.45), in input pixels.

    The network runs as it would ship: exported (`onnx_graph`) and run by onnxruntime, in
    float32 whatever the training's precision: what is scored is what ships. On a 2-core AVX2
    EPYC, onnxruntime's forward pass of a 384x288 frame took 3.9 to 4.8 ms where torch's took
    7.4 to 8.3 (float32, batches of 32, three interleaved runs; bfloat16 autocast, without
    bfloat16 units, some 60). See `predict_sets` for the processes it runs in."""
    return predict_sets(model, [images], conf=conf)[0]


class _Predictor:
    """The exported network in an onnxruntime session, with its decoding and NMS."""

    def __init__(self, graph: bytes, threads: int, heads: Sequence[YoloHead], conf: float):
        self.session = open_session(Path("<the network validated>"), threads, graph)
        self.name = self.session.get_inputs()[0].name
        self.strides = [h.stride for h in heads]
        self.anchors = [h.anchors for h in heads]
        self.xy_scales = [h.xy_scale for h in heads]
        self.conf = conf

    def __call__(self, image: npt.NDArray[np.uint8]) -> FloatArray:
        heads = self.session.run(None, {self.name: to_chw_rgb(image)[None]})
        dets = decode_heads(
            [h[0] for h in heads],
            self.strides,
            self.anchors,
            conf=self.conf,
            xy_scales=self.xy_scales,
        )
        return nms(dets, 0.45) if len(dets) else dets


def predict_sets(
    model: Darknet,
    image_sets: Sequence[Sequence[npt.NDArray[np.uint8]]],
    *,
    conf: float = 0.001,
    workers: int | None = None,
) -> list[list[FloatArray]]:
    """`predict` on each of several sets of images, the network exported once for them all.

    Up to `workers` (default: torch's thread count, `--threads`) forked processes run it,
    sharing that many onnxruntime threads, where each gets 64 frames or more (on Linux); else
    one process with that many threads (`parallel.map_in_workers`). The decoding and NMS, in
    Python, are half of a frame's time, and only processes share them out: on the 2-core AVX2
    EPYC, 2 processes took two thirds of the time of 1 process with 2 threads for a network
    still learning (6.6 to 7.4 against 9.6 to 10.6 ms a 384x288 frame) and four fifths for the
    shipped one (docs/detector-log.md, session 43); on a GPU machine's many cores, where
    validation would be most of an epoch, more. The detections are the same to the bit either
    way (a test checks it)."""
    want = (model.height, model.width, 3)
    for images in image_sets:
        for k, im in enumerate(images):
            if im.shape != want:
                raise ValueError(
                    f"image {k} has shape {im.shape}, the network takes {want} (letterbox it first)"
                )
    graph = onnx_graph(model)
    flat = [im for images in image_sets for im in images]
    found = map_in_workers(
        lambda threads: _Predictor(graph, threads, model.heads, conf),
        flat,
        torch.get_num_threads() if workers is None else workers,
    )
    out, at = [], 0
    for images in image_sets:
        out.append(found[at : at + len(images)])
        at += len(images)
    return out


def _val_sets(
    folder_samples: Sequence[Sample],
    real: Sequence[Sample],
    rendered: Mapping[str, int | list[int]],
    size: tuple[int, int],
) -> list[EvalSet]:
    """The validation sets that have frames: the rendered validation folders' frames
    (`rendered`, `synth.rendered_folders`: `--synthetic-val`, `--pad-free-val` and any `--val`
    folder of stored frames) as `synthetic_val`, your own folders' as `own_val`, the real
    validation split as `real_val`. Each set with a labelled pad counts once in the best
    epoch's `fitness`. Where one of the two folder sets has frames but no labelled pad (footage
    of your site without the pad beside rendered frames, or rendered pad-free frames beside
    your labelled ones), both are one set, `val`: a set without a pad has no mAP and would
    count for the threshold alone, its false positives no longer lowering the mAP the best
    epoch is chosen by. (Your own frames were pooled into `synthetic_val` and named so.)"""
    synthetic = [s for s in folder_samples if s.source in rendered]
    own = [s for s in folder_samples if s.source not in rendered]
    if synthetic and own and not all(any(len(s.boxes) for s in part) for part in (synthetic, own)):
        folder_sets = [_eval_set("val", list(folder_samples), size)]
    else:
        folder_sets = [_eval_set("synthetic_val", synthetic, size), _eval_set("own_val", own, size)]
    return [s for s in (*folder_sets, _eval_set("real_val", real, size)) if s.images]


def with_pad_free(s: EvalSet, n: int | None) -> EvalSet:
    """`s` with only its first `n` pad-free frames (every frame with a pad kept); None: all."""
    if n is None:
        return s
    keep, free = [], 0
    for i, t in enumerate(s.truths):
        if len(t) == 0:
            free += 1
            if free > n:
                continue
        keep.append(i)
    return EvalSet(s.name, [s.images[i] for i in keep], [s.truths[i] for i in keep])


def evaluate(
    model: Darknet, sets: Sequence[EvalSet], workers: int | None = None
) -> dict[str, dict[str, float]]:
    """mAP@0.5, mAP@0.5:0.95 and median IoU on each set (`predict_sets`' `workers`)."""
    found = predict_sets(model, [s.images for s in sets], workers=workers)
    return {s.name: detection_metrics(dets, s.truths) for s, dets in zip(sets, found, strict=True)}


def fitness(metrics: dict[str, dict[str, float]]) -> float:
    """What the best epoch is chosen by: 0.1 mAP@0.5 + 0.9 mAP@0.5:0.95, averaged over the
    validation sets that have labelled pads. A set of pad-free frames only (a `--val` folder
    of footage without the pad beside the real validation split) has no mAP (NaN) and counts
    for the threshold alone: averaged in, it made every epoch's fitness NaN, so that no epoch
    was ever the best and the run failed at its end with no `best.pt`."""
    scores = [
        0.1 * m["map50"] + 0.9 * m["map50_95"]
        for m in metrics.values()
        if not (math.isnan(m["map50"]) or math.isnan(m["map50_95"]))
    ]
    return float(np.mean(scores)) if scores else float("nan")


def _lr_factor(step: int, total: int, warmup: int, final: float) -> float:
    if step < warmup:
        return (step + 1) / warmup
    progress = (step - warmup) / max(1, total - warmup)
    return final + (1 - final) * 0.5 * (1 + math.cos(math.pi * progress))


def _load_dirs(dirs: Sequence[str], size: tuple[int, int]) -> list[Sample]:
    out: list[Sample] = []
    for d, name in zip(dirs, dataset_names(dirs), strict=True):
        out.extend(load_samples(dataset_pairs(d), size, name))
    return out


def _real_samples(data_root: str, split: Split, size: tuple[int, int]) -> list[Sample]:
    """The real labelled images of one split (see `splits`), loaded for the network."""
    return [
        sample
        for item in real_images(data_root, split)
        for sample in load_samples([(item.image, item.label)], size, item.source)
    ]


def train(
    config: TrainConfig,
    run_dir: Path | str,
    *,
    progress: bool = True,
    on_epoch: Callable[[int, dict[str, Any]], None] | None = None,
) -> dict[str, Any]:
    """Runs training; writes `best.pt`, `last.pt`, `history.jsonl`, `model.onnx`, `model.json`
    into `run_dir`. Returns the summary (also the card's `metrics` and `training`)."""
    t_start = time.monotonic()
    # a missing model or device is an error now, not after minutes of loading the data
    device = torch_device(config.device)
    for what, start_from in (
        ("init_from", config.init_from),
        ("distill_from", config.distill_from),
    ):
        if start_from is not None:
            check_model_file(Path(start_from), what)
    commit = git_commit()
    out = Path(run_dir)
    out.mkdir(parents=True, exist_ok=True)
    torch.set_num_threads(config.threads)
    torch.manual_seed(config.seed)
    size = (config.width, config.height)
    slow = slow_bf16_warning(config.precision, device)
    if slow is not None:
        log.warning(slow)

    # ---- data
    train_dirs = [str(d) for d in distinct_roots(config.train_dirs, "--train")]
    val_dirs = [str(d) for d in distinct_roots(config.val_dirs, "--val")]
    train_samples = _load_dirs(train_dirs, size)
    val_folders = _load_dirs(val_dirs, size)
    real_train: list[Sample] = []
    real_val: list[Sample] = []
    if config.data_root is not None:
        real_train = _real_samples(config.data_root, "train", size)
        real_val = _real_samples(config.data_root, "val", size)
    samples = train_samples + real_train * config.real_repeat
    if not samples:
        where = ", ".join(train_dirs) or "none"
        raise ValueError(f"no training images (train folders: {where}; no real data)")
    if config.distill_from is None and not any(len(s.boxes) for s in samples):
        # a labels/ folder misnamed made every frame pad-free, and the run trained to find
        # nothing, its card counting them all as pad-free
        raise ValueError(
            f"the {len(samples)} training frames have no labelled pad (is each folder's "
            "labels/ folder there, named so?)"
        )
    rendered_train = rendered_folders(train_dirs)
    rendered_val = rendered_folders(val_dirs)
    n_synth_train = sum(s.source in rendered_train for s in train_samples)
    n_synth_val = sum(s.source in rendered_val for s in val_folders)
    log.info(
        "data: %d synthetic + %d own + %d real (x%d) train, %d synthetic + %d own + %d real val",
        n_synth_train,
        len(train_samples) - n_synth_train,
        len(real_train),
        config.real_repeat,
        n_synth_val,
        len(val_folders) - n_synth_val,
        len(real_val),
    )
    sets = _val_sets(val_folders, real_val, rendered_val, size)
    if not sets:
        # once the first training frames stood in: the best epoch and the threshold chosen
        # on frames trained on, without a word
        raise ValueError(
            "no validation frames to choose the best epoch and the threshold on: give "
            "val_dirs or the real data"
        )
    if not any(len(t) for s in sets for t in s.truths):
        # no mAP to choose the best epoch by (nor recall for the threshold): refused now, not
        # after the whole run with no best checkpoint
        frames = sum(len(s.images) for s in sets)
        raise ValueError(
            f"the {frames} validation frames have no labelled pad: give a labelled --val "
            "folder (pad-free frames are welcome beside it) or the real data"
        )
    epoch_sets = [with_pad_free(s, config.epoch_pad_free_val) for s in sets]

    # ---- model and anchors
    cfg_name, cfg_text = read_cfg(config.cfg or DEFAULT_CFG)
    model = build_model(cfg_text, width=config.width, height=config.height)
    wh = np.vstack(
        [s.boxes[:, 2:] - s.boxes[:, :2] for s in train_samples + real_train if len(s.boxes)]
        or [np.zeros((0, 2))]
    )
    n_anchors = sum(len(h.anchors) for h in model.heads)
    distinct_sizes = len(np.unique(wh[(wh > 0).all(axis=1)], axis=0))  # k-means needs n_anchors
    frozen_bn = False
    distiller: Distiller | None = None
    new_layers: set[int] = set()
    box_map = "pixel_centres"  # the labels move with their pixels (data.scale_boxes)
    distilled: dict[str, Any] | None = None
    if config.init_from is not None:
        # continue from a checkpoint, or an exported model: its network, weights and anchors
        init = Path(config.init_from)
        if init.suffix.lower() == ".onnx":
            # its batch norms are folded into the convolutions: trained frozen (import_onnx)
            # a cfg given, by name or path, is the one (a shipped cfg's name was ignored)
            cfg_name, cfg_text = onnx_cfg(init) if config.cfg is None else read_cfg(config.cfg)
            start = import_onnx(init, cfg=cfg_text)
            frozen_bn = True
        else:
            start = load_checkpoint(init)
            saved = torch.load(str(init), map_location="cpu", weights_only=False)
            cfg_name, cfg_text = saved["cfg_name"], saved["cfg"]
            # a fine-tune of an exported model: its batch norms still hold the folded form
            frozen_bn = saved.get("batch_norm") == "frozen"
        if (start.width, start.height) != (model.width, model.height):
            raise ValueError(f"{config.init_from}: trained at {start.width}x{start.height}")
        model = start.train()
        anchors_from = f"those of {config.init_from}, continued from"
        log.info("starting from %s (%s), anchors %s", config.init_from, cfg_name, model.anchors)
    elif config.distill_from is not None:
        teacher_path = Path(config.distill_from)
        teacher_card = load_card(teacher_path.with_suffix(".json"))
        teacher = import_onnx(teacher_path)  # the network its card's cfg names
        layer_map = map_layers(teacher, model)
        new_layers = set(prepare_student(teacher, model, layer_map))
        distiller = Distiller(teacher, model, layer_map)
        frozen_bn = True  # the copied layers' batch norms are folded; the new ones start so
        anchors_from = f"the teacher's, {teacher_path}"
        box_map = str(teacher_card.get("input", {}).get("box_map", "scaled"))
        distilled = {
            "model": str(teacher_path),
            "cfg": teacher_card.get("cfg"),
            "code_commit": teacher_card.get("code_commit"),
            "training": {
                k: teacher_card.get("training", {}).get(k) for k in ("epochs", "seconds", "machine")
            },
            "datasets": teacher_card.get("datasets", {}).get("train"),
            "layers": {
                "copied": len(layer_map.copied),
                "new": sorted(new_layers),
                "trunk": layer_map.trunk,
                "feature_matched": [list(m) for m in layer_map.matched],
            },
        }
        log.info(
            "distilling %s: %d layers copied (the first %d frozen), new %s",
            teacher_path,
            len(layer_map.copied),
            layer_map.trunk,
            sorted(new_layers),
        )
    elif len(wh) >= 4 * n_anchors and distinct_sizes >= n_anchors:
        anchors = kmeans_anchors(wh, n_anchors, seed=config.seed)
        model.set_anchors([(float(a), float(b)) for a, b in anchors])
        best_iou = mean_best_iou(wh, anchors)
        anchors_from = (
            f"k-means (1 - IoU) on the {len(wh)} training boxes, mean best IoU {best_iou:.3f}"
        )
        log.info("anchors %s (mean best IoU %.3f)", np.round(anchors, 1).tolist(), best_iou)
    else:
        # too few boxes for k-means to mean anything: said, here and in the card, since the
        # cfg's anchors are for its own input size and data, not this run's
        anchors_from = (
            f"the cfg's: {len(wh)} training boxes, k-means takes {4 * n_anchors} or more "
            "(4 per anchor)"
            if len(wh) < 4 * n_anchors
            else f"the cfg's: {len(wh)} training boxes of {distinct_sizes} distinct sizes, "
            f"k-means takes {n_anchors} or more"
        )
        log.warning("anchors: %s", anchors_from)
    # Channels-last (NHWC) is oneDNN's own layout on the CPU: about a fifth less time a
    # training step and half the time of a validation pass of the shipped cfg (2-core
    # Skylake-SP, float32), the same network to float rounding. Checkpoints load into either.
    # (Module.to takes memory_format, as documented; torch's overloads leave it out)
    # (Module.to takes a device and a memory format at once, as documented)
    model.to(device, memory_format=torch.channels_last)  # type: ignore[call-overload]
    if distiller is not None:
        distiller.teacher.to(device, memory_format=torch.channels_last)  # type: ignore[call-overload]
    criterion = YoloLoss(model.heads, config.loss)
    ema = ModelEMA(model, config.ema_decay)
    # (weight decay, learning-rate ratio) -> parameters; with a teacher, the layers copied
    # from it train at a fifth of the rate of the new ones, and its trunk not at all
    groups: dict[tuple[float, float], list[torch.nn.Parameter]] = {}
    for name, p in model.named_parameters():
        if not p.requires_grad:
            continue
        wd = 0.0 if p.ndim <= 1 or name.endswith(".bias") else config.weight_decay
        layer = int(name.split(".")[1])
        ratio = 1.0 if distiller is None or layer in new_layers else COPIED_LR_RATIO
        groups.setdefault((wd, ratio), []).append(p)
    opt = torch.optim.AdamW(
        [
            {"params": ps, "weight_decay": wd, "lr": config.lr * ratio, "lr_ratio": ratio}
            for (wd, ratio), ps in groups.items()
        ],
        lr=config.lr,
        betas=(0.937, 0.999),
    )
    # distillation: box, objectness and class (against the teacher's), feature terms
    part_names = ("box", "obj", "cls") if distiller is None else ("box", "obj_cls", "feature")
    steps_per_epoch = _steps_per_epoch(len(samples), config.batch)
    total_steps = steps_per_epoch * config.epochs
    warmup = max(1, int(config.warmup_epochs * steps_per_epoch))
    if warmup >= total_steps and total_steps > 1:
        log.warning(
            "the warm-up (%g epochs) is the whole run (%d): the learning rate never decays",
            config.warmup_epochs,
            config.epochs,
        )

    history = out / "history.jsonl"
    history.write_text("")
    best_fit, best_epoch, stale, step = -1.0, -1, 0, 0
    stopped = "epochs"
    t_steps: float | None = None  # when the first step began
    epochs_run = 0  # those with a training step
    for epoch in range(config.epochs):
        model.train()
        if frozen_bn:
            freeze_batch_norm(model)
        t_epoch = time.monotonic()
        batches = _loader(
            TrainBatches(samples, config, epoch), config.loader_workers, pin=device.type == "cuda"
        )
        running = np.zeros(3)
        epoch_steps = 0
        bar = tqdm(
            range(steps_per_epoch),
            desc=f"epoch {epoch + 1}/{config.epochs}",
            disable=not progress,
            mininterval=1.0 if sys.stderr.isatty() else 30.0,
            file=sys.stderr,
        )
        for it in bar:
            x, t = next(batches)
            x, t = x.to(device, non_blocking=True), t.to(device, non_blocking=True)  # (CPU: as is)
            sched_step = step
            if config.time_limit_s is not None:
                now = time.monotonic()
                if t_steps is None:
                    t_steps = now
                if now - t_start >= config.time_limit_s:  # the limit is the whole run's
                    stopped = "time limit"
                    break
                # with a time budget, the schedule follows whichever is further along: steps
                # or the time left for them at the first step, so that a slow machine still
                # ends the run annealed (from the first step: the clock once started before
                # the data was read, and the loading's minutes cut the warm-up short)
                left_s = config.time_limit_s - (t_steps - t_start)
                sched_step = max(step, int((now - t_steps) / left_s * total_steps))
            for g in opt.param_groups:
                g["lr"] = (
                    config.lr
                    * g["lr_ratio"]
                    * _lr_factor(sched_step, total_steps, warmup, config.final_lr_ratio)
                )
            if distiller is None:
                with autocast(config.precision, device.type):
                    heads = model(x)
                loss, parts = criterion([h.float() for h in heads], t)
            else:
                with autocast(config.precision, device.type):
                    loss, parts = distiller.loss(x)
            opt.zero_grad(set_to_none=True)
            loss.backward()
            torch.nn.utils.clip_grad_norm_(model.parameters(), 10.0)
            opt.step()
            ema.update(model)
            step += 1
            epoch_steps += 1
            part_values = parts.cpu().numpy()
            running = 0.9 * running + 0.1 * part_values if it else part_values
            bar.set_postfix(
                box=f"{running[0]:.3f}",
                obj=f"{running[1]:.4f}",
                **({} if distiller is None else {"feature": f"{running[2]:.4f}"}),
                lr=f"{opt.param_groups[0]['lr']:.1e}",
                refresh=False,
            )
        bar.close()
        del batches  # a time limit leaves batches unread: their workers stop now
        if step == 0 and config.time_limit_s is not None:
            # the network as initialised was validated, exported and given a threshold
            raise ValueError(
                f"the time limit ({config.time_limit_s:g} s) passed before the first "
                "training step (loading the data took it): nothing trained, nothing exported"
            )
        if epoch_steps == 0:
            # the limit passed between epochs: the last one's network is the one validated
            # (validating it again cost an epoch's validation, and the card counted an epoch
            # that trained nothing)
            break
        epochs_run = epoch + 1
        t_val = time.monotonic()
        metrics = evaluate(ema.model, epoch_sets, config.threads)
        fit = fitness(metrics)
        t_end = time.monotonic()
        record = {
            "epoch": epoch + 1,
            "seconds": round(t_end - t_start, 1),  # since the run began
            # this epoch's steps (with its batch loader's start) and its validation
            "train_seconds": round(t_val - t_epoch, 1),
            "val_seconds": round(t_end - t_val, 1),
            "loss": dict(zip(part_names, map(float, running), strict=True)),
            "val": metrics,
            "val_frames": {e.name: len(e.images) for e in epoch_sets},
            "fitness": fit,
        }
        with history.open("a") as f:
            f.write(json.dumps(record) + "\n")
        log.info("epoch %d: %s fitness %.4f", epoch + 1, json.dumps(metrics), fit)
        ckpt = {
            # on the CPU, so that a checkpoint of a GPU's run loads on any machine
            "model": {k: v.cpu() for k, v in ema.model.state_dict().items()},
            "anchors": [list(a) for h in model.heads for a in h.anchors],
            "cfg": cfg_text,
            "cfg_name": cfg_name,
            "batch_norm": "frozen" if frozen_bn else "trained",
            "width": config.width,
            "height": config.height,
            "epoch": epoch + 1,
            "metrics": metrics,
        }
        # each whole: a Ctrl-C or a full disk while one is saved keeps the one before
        with replacing(out / "last.pt") as tmp:
            torch.save(ckpt, tmp)
        if fit > best_fit:
            best_fit, best_epoch, stale = fit, epoch + 1, 0
            with replacing(out / "best.pt") as tmp:
                torch.save(ckpt, tmp)
        else:
            stale += 1
        if on_epoch is not None:
            on_epoch(epoch + 1, record)
        if stale >= config.patience:
            stopped = "early stop"
            break
        if stopped == "time limit":
            break

    # ---- the best epoch, its threshold, export
    best = load_checkpoint(out / "best.pt")
    threshold, validation, n_free, let_through = _threshold_and_metrics(
        best, sets, config.fp_per_1000, config.fp_confidence, config.threads
    )
    seconds = time.monotonic() - t_start
    metrics_out: dict[str, Any] = {
        "validation": validation,
        "best_epoch": best_epoch,
        "threshold_rule": threshold_rule(
            config.fp_per_1000, n_free, config.fp_confidence, let_through
        ),
    }
    training_out: dict[str, Any] = {
        "epochs": epochs_run,
        "best_epoch": best_epoch,
        "stopped": stopped,
        "seconds": round(seconds, 1),
        "machine": _machine(config.threads, device),
        "seed": config.seed,
        "torch": torch.__version__,
        # the cfg trained, not the default or the one a checkpoint's own replaced
        "config": _jsonable(asdict(config) | {"cfg": cfg_name}),
        "batch_norm": "frozen (from an exported model)" if frozen_bn else "trained",
        "anchors": anchors_from,
    }
    if distilled is not None:
        training_out["distilled_from"] = distilled
    summary: dict[str, Any] = {
        "metrics": metrics_out,
        "training": training_out,
        "operating_threshold": threshold,
        "cfg": cfg_name,
    }
    export_onnx(best, out / "model.onnx")
    card = model_card(
        best,
        cfg_name=cfg_name,
        cfg_text=cfg_text,
        operating_threshold=threshold,
        metrics=metrics_out,
        training=training_out,
        code_commit=commit,
        onnx_path=out / "model.onnx",
        box_map=box_map,
        # the threshold was chosen on frames letterboxed as training letterboxes them
        resize="area",
        datasets=describe_datasets(
            train=_counts(train_samples, real_train, rendered=rendered_train),
            val=_counts(val_folders, real_val, val_dirs, rendered=rendered_val),
            real_repeat=config.real_repeat,
            sources=sorted({s.source for s in train_samples + real_train}),
        ),
    )
    write_card(card, out / "model.json")
    write_text_atomically(out / "summary.json", json.dumps(summary, indent=2) + "\n")
    return summary


def check_model_file(path: Path, what: str) -> None:
    """Refuses a checkpoint or exported model (`what` names it) that is missing, or, for an
    .onnx, has no card beside it: before the data is loaded, not after."""
    if not path.is_file():
        raise ValueError(f"{what} {path}: no such file")
    if path.suffix.lower() == ".onnx" and not path.with_suffix(".json").is_file():
        raise ValueError(f"{what} {path}: no model card beside it ({path.with_suffix('.json')})")


def check_run_dir(run_dir: Path | str) -> None:
    """Refuses a folder that is not a finished run (its `best.pt` and `model.json`), or one
    whose card links a verifying box refiner (`rethreshold` scores the network alone, in
    torch; that threshold is for the runtime's verified scores: `rethreshold_model`)."""
    out = Path(run_dir)
    if not out.is_dir():
        raise ValueError(f"{out}: no such run folder")
    missing = [name for name in ("best.pt", "model.json") if not (out / name).is_file()]
    if missing:
        raise ValueError(f"{out}: not a finished training run (no {' nor '.join(missing)} in it)")
    card = load_card(out / "model.json")  # one that is not JSON, named, before any frame is read
    named = card.get("box_refiner")
    if named:
        model = named.get("model") if isinstance(named, dict) else None
        try:
            verifies = bool(load_card((out / str(model)).with_suffix(".json")).get("verifier"))
        except CardError:
            verifies = True  # its card unreadable: as if it did
        if verifies:
            # its threshold is for verified scores (and a search pass runs on them), which
            # torch's network alone would be scored against: a threshold chosen so would
            # silently drop nearly every pad
            raise ValueError(
                f"{out}: its card links a verifying box refiner ({model}), whose scores "
                f"only the runtime gives: give --rethreshold {out / 'model.onnx'}"
            )


def _threshold_and_metrics(
    model: Darknet,
    sets: Sequence[EvalSet],
    fp_per_1000: float,
    fp_confidence: float | None,
    workers: int,
) -> tuple[float, dict[str, dict[str, float]], int, int]:
    """One pass of `model` over the validation sets (in `workers` processes): the operating
    threshold, each set's metrics, how many pad-free frames the threshold was chosen on, and
    how many false positives on them it lets through."""
    per_set = predict_sets(model, [s.images for s in sets], workers=workers)
    dets = [d for found in per_set for d in found]
    truths = [t for s in sets for t in s.truths]
    threshold = choose_threshold(dets, truths, fp_per_1000=fp_per_1000, confidence=fp_confidence)
    n_free = sum(len(t) == 0 for t in truths)
    shortfall = confidence_shortfall(fp_per_1000, n_free, fp_confidence)
    if shortfall is not None:
        log.warning(shortfall)
    metrics = {
        s.name: detection_metrics(found, s.truths) for s, found in zip(sets, per_set, strict=True)
    }
    return threshold, metrics, n_free, pad_free_false_positives(dets, truths, threshold)


def rethreshold(
    run_dir: Path | str,
    *,
    val_dirs: Sequence[str],
    data_root: str | None,
    fp_per_1000: float = 1.0,
    fp_confidence: float | None = FP_CONFIDENCE,
    workers: int = 1,
) -> dict[str, Any]:
    """Chooses the operating threshold of a finished run again (`choose_threshold` on the
    best epoch's detections), on the validation folders given and the real validation split,
    for example with a longer pad-free validation series than training had; rescores the
    validation sets and rewrites the run's `model.json` (dropping its held-out figures, which
    were taken at the old threshold) and `summary.json`; the frames in `workers` processes
    (`predict_sets`). Returns the card."""
    check_limit(fp_per_1000, fp_confidence)
    out = Path(run_dir)
    check_run_dir(out)
    card_path = out / "model.json"
    card = load_card(card_path)
    best = load_checkpoint(out / "best.pt")
    size = (best.width, best.height)
    val_dirs = [str(d) for d in distinct_roots(val_dirs, "--val")]
    val_folders = _load_dirs(val_dirs, size)
    real_val = _real_samples(data_root, "val", size) if data_root is not None else []
    rendered = rendered_folders(val_dirs)
    sets = _val_sets(val_folders, real_val, rendered, size)
    if not sets:
        raise ValueError("no validation images")
    threshold, validation, n_free, let_through = _threshold_and_metrics(
        best, sets, fp_per_1000, fp_confidence, workers
    )
    card["operating_threshold"] = threshold
    card["metrics"]["validation"] = validation
    card["metrics"].pop("held_out", None)
    card["metrics"]["threshold_rule"] = threshold_rule(
        fp_per_1000, n_free, fp_confidence, let_through
    )
    card["metrics"]["rethreshold"] = {
        "fp_per_1000": fp_per_1000,
        "fp_confidence": fp_confidence,
        "val_dirs": list(val_dirs),
        "real_val": data_root is not None,
        "code_commit": git_commit(),
    }
    card["datasets"]["val"] = _counts(val_folders, real_val, val_dirs, rendered=rendered)
    write_card(card, card_path)  # and the summary's threshold and metrics
    return card


def _counts(
    folder_samples: Sequence[Sample],
    real: Sequence[Sample],
    folders: Sequence[str] = (),
    *,
    rendered: Mapping[str, int | list[int]],
) -> dict[str, Any]:
    return frame_counts(
        ((s.source, len(s.boxes) == 0) for s in folder_samples),
        len(real),
        folders,
        rendered=rendered,
    )


def describe_datasets(
    *,
    train: dict[str, Any],
    val: dict[str, Any],
    real_repeat: int,
    sources: Sequence[str],
) -> dict[str, Any]:
    """The card's `datasets`: what was trained on, what selected the model, what is held out."""
    return {
        "train": {**train, "real_repeat_per_epoch": real_repeat, "folders": list(sources)},
        "val": val,
        "real_sources": list(REAL_SOURCES),
        "real_split": (
            f"blocks of {BLOCK} consecutive frames (source/session/frame//{BLOCK}) hashed with "
            f"SHA-1 to u in [0,1): test u<{TEST_FRACTION}, val u<{TEST_FRACTION + VAL_FRACTION}, "
            "else train (companion/vision/training/splits.py)"
        ),
        "synthetic": (
            f"companion.sim.scene.render_random_scene (renderer {RENDERER_VERSION}) with "
            "numpy.random.default_rng([seed, index]), "
            f"seeds {SYNTH_SEEDS}; every {PAD_FREE_EVERY}th frame and every index >= "
            f"{PAD_FREE_FROM} pad-free, from {HARD_NEGATIVE_FROM} with only the pad-like decals "
            f"{list(CONFUSING_DECAL_KINDS)}, each {PAD_SCALE_DECAL_RANGE[0]:g}-"
            f"{PAD_SCALE_DECAL_RANGE[1]:g} times the absent pad's diameter and the first where the "
            "pad would have been (hard negatives), from "
            f"{CLOSE_PAD_FROM} a pad partly out of view in every frame (close pads)"
        ),
        "held_out": "real test split, synthetic test seed, flight-2020-09-25 (never trained on)",
    }


def _machine(threads: int, device: torch.device | None = None) -> str:
    cpu = platform.processor() or platform.machine()
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                cpu = line.split(":", 1)[1].strip()
                break
    except OSError:
        pass
    import os

    machine = f"{cpu}, {os.cpu_count()} CPUs, {threads} torch threads"
    gpu = None if device is None else describe_device(device)
    return machine if gpu is None else f"{machine}; steps on {gpu}"


def _jsonable(value: Any) -> Any:
    if isinstance(value, dict):
        return {k: _jsonable(v) for k, v in value.items()}
    if isinstance(value, list | tuple):
        return [_jsonable(v) for v in value]
    return value


def load_checkpoint(path: Path | str) -> Darknet:
    """The network saved in a checkpoint (eval mode, anchors restored)."""
    ckpt = torch.load(str(path), map_location="cpu", weights_only=False)
    model = build_model(ckpt["cfg"], width=ckpt["width"], height=ckpt["height"])
    model.set_anchors([(float(a), float(b)) for a, b in ckpt["anchors"]])
    model.load_state_dict(ckpt["model"])
    return model.eval()
