"""`companion train`: train the helipad detector, export it to ONNX with its model card.

Training needs the `[train]` extra (torch); `--rethreshold MODEL.onnx` and `--evaluate-only`
run on the runtime alone. `--resize MODEL.onnx --size WxH --export OUT.onnx` writes an exported
model's network at another input size (torch) and chooses its threshold again. Data: any
number of YOLO folders (`--train DIR`, `--val DIR`: `images/`, `labels/`), the real labelled
images under `--data-root` split as in `companion.vision.training.splits` (train and val
only; the test split is never read here), and synthetic frames rendered once into
`--synth-dir` (`--synthetic N` training frames, `--synthetic-val N` validation frames, from
the fixed split seeds).

Example (your own pad, labelled in YOLO format, plus synthetic frames)::

    companion train --train mypad/train --val mypad/val --no-real --out runs/mypad \\
        --export runs/mypad/helipad.onnx
    companion detect photos/ --model runs/mypad/helipad.onnx

Settings, paths and the folders' label files are checked before any frame is rendered: a path
that cannot be read or written, or a label line that is not `0 cx cy w h` with fractions of the
image's size, is a `PathError` (a `ValueError`), one line on stderr and exit status 2, as every
other refused setting.
"""

from __future__ import annotations

import argparse
import dataclasses
import hashlib
import json
import logging
import sys
import tempfile
from collections.abc import Sequence
from pathlib import Path
from typing import TYPE_CHECKING, Any, Literal

from companion.commands.argtypes import (
    DefaultsHelpFormatter,
    fraction,
    non_negative_float,
    non_negative_int,
    positive_float,
    positive_int,
    size_wxh,
    training_device,
)
from companion.commands.errors import report
from companion.files import copy_atomically
from companion.vision.training.precision import PRECISIONS

if TYPE_CHECKING:  # torch, from the [train] extra, is imported only when a run trains
    from companion.vision.training.train import TrainConfig

log = logging.getLogger(__name__)

#: what a training run writes into its --out folder (an --export there would overwrite one)
RUN_FILES = ("model.onnx", "model.json", "summary.json", "best.pt", "last.pt", "history.jsonl")


def _search_size(text: str) -> tuple[int, int] | Literal["off"]:
    return "off" if text.lower() == "off" else size_wxh(text)


def _confidence(text: str) -> float | None:
    if text.strip() in ("0", "0.0"):
        return None
    try:
        value = float(text)
    except ValueError:
        value = float("nan")
    if not 0.0 < value < 1.0:
        raise argparse.ArgumentTypeError(f"must be a number in (0, 1), or 0, got {text!r}")
    return value


def add_render_arguments(parser: argparse.ArgumentParser) -> None:
    """`--synth-dir` and `--workers`, where and how frames are rendered, for `train` and
    `train-refiner`."""
    parser.add_argument(
        "--synth-dir",
        type=Path,
        default=Path("runs/synth"),
        help="where rendered frames are kept between runs (relative to the working folder)",
    )
    parser.add_argument(
        "--workers", type=positive_int, default=2, help="processes rendering frames"
    )


def add_fp_limit_arguments(parser: argparse.ArgumentParser, what: str = "the threshold") -> None:
    """`--fp-per-1000` and `--fp-confidence`, the false-positive limit of `choose_threshold`
    (`companion.vision.training.threshold`), for `train` and `train-refiner`."""
    parser.add_argument(
        "--fp-per-1000",
        # finite: infinity passed here and failed after the whole run (1000 allows every one)
        type=non_negative_float,
        default=1.0,
        help=f"false positives per 1000 new pad-free frames {what} allows (1000: any number)",
    )
    parser.add_argument(
        "--fp-confidence",
        type=_confidence,
        default=0.95,
        help="the confidence that the rate on new pad-free frames is within --fp-per-1000 "
        "(0: an expected rate of at most that, the rule before 2026-12-22)",
    )


def register(sub: Any, common: argparse.ArgumentParser) -> None:
    """Adds the `train` command."""
    parser = sub.add_parser(
        "train",
        parents=[common],
        help="train the helipad detector and export it to ONNX (training needs the [train] extra)",
        description=__doc__,
        formatter_class=DefaultsHelpFormatter,
    )
    parser.add_argument(
        "--cfg",
        default=None,
        help="shipped cfg name or path (default helipad-tiny-3l-s.cfg; with --init-from "
        "MODEL.onnx, the cfg its card gives)",
    )
    parser.add_argument(
        "--size", type=size_wxh, default=None, help="input WIDTHxHEIGHT (default 320x320)"
    )
    parser.add_argument(
        "--epochs", type=int, default=40, help="most epochs (early stop: --patience)"
    )
    parser.add_argument("--batch", type=int, default=32, help="frames a step")
    parser.add_argument("--lr", type=float, default=2e-3, help="AdamW's peak learning rate")
    parser.add_argument("--patience", type=int, default=10, help="early stop after N flat epochs")
    parser.add_argument("--seed", type=non_negative_int, default=0)
    parser.add_argument(
        "--threads",
        type=positive_int,
        default=2,
        help="torch threads; and the processes that validation, the threshold and the "
        "held-out scoring share their frames out to (one onnxruntime thread each)",
    )
    parser.add_argument(
        "--loader-workers",
        type=int,
        default=1,
        help="processes augmenting the next batches while the network trains (0: none)",
    )
    for flag in ("--train", "--val"):
        parser.add_argument(
            flag, action="append", default=[], metavar="DIR", help="YOLO folder or list file"
        )
    parser.add_argument(
        "--data-root", type=Path, default=Path("../shared/data"), help="real data (see splits)"
    )
    parser.add_argument("--no-real", action="store_true", help="do not use the real data sets")
    parser.add_argument(
        "--real-repeat", type=non_negative_int, default=5, help="real images per epoch, x"
    )
    parser.add_argument(
        "--synthetic", type=non_negative_int, default=5000, help="synthetic training frames"
    )
    parser.add_argument(
        "--synthetic-val", type=non_negative_int, default=400, help="synthetic val frames"
    )
    parser.add_argument(
        "--pad-free-train",
        type=non_negative_int,
        default=1200,
        help="extra pad-free synthetic training frames",
    )
    parser.add_argument(
        "--hard-negatives",
        type=non_negative_int,
        default=1600,
        help="extra pad-free training frames with only pad-like decals (H sheets, rings, H's on "
        "squares, ArUco tags, discs, square outlines) at the sizes and places pads are seen at",
    )
    parser.add_argument(
        "--close-pads",
        type=non_negative_int,
        default=0,
        help="extra training frames that each show a pad partly out of view, as at the close "
        "range of a descent (one frame in about eight of the others does)",
    )
    parser.add_argument(
        "--pad-free-val",
        type=non_negative_int,
        default=3000,
        help="pad-free synthetic validation frames, for the operating threshold",
    )
    add_fp_limit_arguments(parser)
    add_render_arguments(parser)
    parser.add_argument(
        "--time-limit-min",
        type=positive_float,
        default=None,
        help="stop after this; the cosine then follows the clock where it leads the steps, "
        "so the run is no longer reproducible",
    )
    parser.add_argument(
        "--out",
        type=Path,
        default=Path("runs/train"),
        help="run folder (one that holds a run is refused, unless --overwrite)",
    )
    parser.add_argument(
        "--overwrite",
        action="store_true",
        help="train into an --out folder that holds a run, replacing its model and card",
    )
    parser.add_argument(
        "--export", type=Path, default=None, metavar="ONNX", help="copy the model (and .json) here"
    )
    parser.add_argument(
        "--init-from",
        type=Path,
        default=None,
        metavar="PT_OR_ONNX",
        help="start from a checkpoint (.pt), or from an exported model (.onnx, its card beside "
        "it: the shipped one, to fine-tune it on your own pad; its batch norms stay frozen)",
    )
    parser.add_argument(
        "--distill-from",
        type=Path,
        default=None,
        metavar="ONNX",
        help="train --cfg's network to reproduce this exported model's outputs (its card "
        "beside it) instead of the labels: a cheaper network in a fraction of a training run; "
        "the layers the two cfgs share start with its weights, those before the first change "
        "frozen (see companion.vision.training.distill)",
    )
    parser.add_argument(
        "--warmup-epochs", type=non_negative_float, default=1.0, help="linear warm-up, epochs"
    )
    parser.add_argument(
        "--epoch-pad-free-val",
        type=int,
        default=None,
        metavar="N",
        help="score only the first N pad-free frames of each validation set each epoch (all "
        "of them for the final threshold and metrics; default: all each epoch)",
    )
    parser.add_argument(
        "--precision",
        choices=PRECISIONS,
        default="fp32",
        help="bf16: training's forward passes in bfloat16 autocast (2.4x faster a step with AMX, "
        "1.1x an epoch with AVX512-BF16, slower without either); validation runs in fp32",
    )
    parser.add_argument(
        "--device",
        type=training_device,
        default="cpu",
        help="where the training steps run: cpu, cuda or cuda:N (a GPU, torch built with "
        "CUDA); the batches are augmented, and validation and export run, on the CPU",
    )
    parser.add_argument(
        "--iou-ratio",
        type=fraction,
        default=None,
        help="share of the box's IoU in the objectness target (default 0.7; 0: 1 for a positive)",
    )
    parser.add_argument("--no-progress", action="store_true", help="no progress bar")
    parser.add_argument(
        "--rethreshold",
        type=Path,
        default=None,
        metavar="RUN_OR_ONNX",
        help=(
            "train nothing: choose the threshold again on the validation data, of a finished "
            "run (its best.pt, in torch; rewrites its model.json and summary.json; --export "
            "copies the result; refused where its card links a verifying box refiner: give "
            "RUN/model.onnx) or of an exported MODEL.onnx and its card, scored by the "
            "runtime without torch (rewrites the card; with --export, the copy's only)"
        ),
    )
    parser.add_argument(
        "--resize",
        type=Path,
        default=None,
        metavar="ONNX",
        help="train nothing: write this exported model's network at --size (same weights; "
        "fewer pixels are faster, and lose small pads) to --export, and choose its threshold "
        "again on the validation data, as --rethreshold does",
    )
    parser.add_argument(
        "--letterbox-resize",
        # detector.RESIZES, repeated: importing the detector (onnxruntime, OpenCV) here would
        # slow every command's start; a test keeps the two the same
        choices=("area", "area_fast", "linear"),
        default=None,
        help="with --rethreshold MODEL.onnx or --resize: the letterbox resize to choose the "
        "threshold at, recorded in the card (input.resize) as the runtime's default; "
        "default: the card's",
    )
    parser.add_argument(
        "--search",
        type=_search_size,
        default=None,
        metavar="WxH|off",
        help="with --rethreshold MODEL.onnx: give the model a search pass at this input size "
        "(the same network, run on a frame where the first pass finds no pad; see the "
        "detector) before the threshold is chosen again; off: remove it",
    )
    parser.add_argument(
        "--search-trigger",
        type=float,
        default=None,
        help="with --search WxH: the verified score under which the search pass runs "
        "(default: the card's search trigger where it names a search pass, else its operating "
        "threshold before, the first pass's own)",
    )
    parser.add_argument(
        "--search-score-scale",
        type=float,
        default=None,
        help="with --search WxH: the factor, in (0, 1], on the search pass's verified scores "
        "(default: the card's, else 1)",
    )
    parser.add_argument(
        "--held-out",
        action="store_true",
        help="after training, score the exported model on the held-out data into its card",
    )
    parser.add_argument(
        "--evaluate-only",
        type=Path,
        default=None,
        metavar="ONNX",
        help="train nothing: score this model (its card beside it) on the held-out data, "
        "into its card (with --export, into the copy's only)",
    )
    parser.add_argument(
        "--synthetic-test",
        type=non_negative_int,
        default=600,
        help="synthetic test frames (held out)",
    )
    parser.add_argument(
        "--pad-free-test",
        type=non_negative_int,
        default=1000,
        help="pad-free test frames (held out)",
    )
    parser.set_defaults(run=run)


class PathError(ValueError):
    """A path option names what the command cannot read or write: the option, the path and
    why (the message says all three)."""

    def __init__(self, flag: str, path: Path, reason: str) -> None:
        self.flag = flag
        self.path = path
        self.reason = reason
        super().__init__(f"{flag} {path}: {reason}")


def check_folder(folder: Path, flag: str, shown: Path | None = None) -> None:
    """Refuses `folder` unless it is a folder, or can be made one, that a file can be
    written in: the missing folders are made and a file written there to find out (the
    rights alone do not say it: root may write anywhere but on /proc or a read-only mount),
    then what was made is removed again, so that a refused run leaves nothing behind. The
    error names `shown` (default: `folder`)."""
    named = folder if shown is None else shown
    if folder.exists() and not folder.is_dir():
        raise PathError(
            flag, named, "not a folder" if named == folder else f"{folder}: not a folder"
        )
    made: list[Path] = []  # the deepest first
    up = folder
    while not up.exists() and up != up.parent:
        made.append(up)
        up = up.parent
    try:
        folder.mkdir(parents=True, exist_ok=True)
        with tempfile.NamedTemporaryFile(dir=folder):
            pass
    except OSError as exc:
        reason = f"cannot make this folder or write in it ({exc.strerror or exc})"
        raise PathError(flag, named, reason if named == folder else f"{folder}: {reason}") from exc
    finally:
        for folder_made in made:
            try:
                folder_made.rmdir()
            except OSError:
                break  # not empty (another process's) or gone: its parents are not ours to remove


def check_run_over(out: Path, overwrite: bool) -> None:
    """Refuses an `--out` folder that holds a run, unless `overwrite`: its model, card and
    checkpoints would be replaced, and a box refiner linked in its card unlinked."""
    # a history alone is what a run that failed or was stopped in its first epoch leaves
    there = [name for name in RUN_FILES if name != "history.jsonl" and (out / name).exists()]
    if there and not overwrite:
        raise PathError(
            "--out",
            out,
            f"holds a run ({', '.join(there)}): give another --out, or --overwrite to train "
            "over it (its model and card are replaced, and a refiner linked in the card is "
            "no longer linked)",
        )


def check_output_file(path: Path, flag: str, *, not_over: dict[Path, str] | None = None) -> None:
    """Refuses a model file to write (with its card, the .json beside it) that is a folder,
    that lies where no file can be written, or that, or whose card, is one of `not_over`
    (a file the run writes or reads, and what it is)."""
    if path.suffix.lower() == ".json":
        raise PathError(flag, path, "a model file, not a card: its card goes beside it (.json)")
    if path.is_dir():
        raise PathError(flag, path, "a folder: name the model file (.onnx)")
    for target in (path, path.with_suffix(".json")):
        for other, what in (not_over or {}).items():
            if target.resolve() == other.resolve():
                raise PathError(flag, path, f"would overwrite {other}, {what}")
    check_folder(path.parent, flag, shown=path)


def check_inputs(flag: str, paths: Sequence[Path | str]) -> None:
    """Refuses a `--train` or `--val` folder or list file that does not exist."""
    for given in paths:
        if not Path(given).exists():
            raise PathError(flag, Path(given), "no such folder or list file")


def check_splits(flag: str, paths: Sequence[Path | str], split: str, data_root: Path) -> None:
    """Refuses a `--train` (`split` "train") or `--val` ("val") folder or list file that holds
    a frame of another split: a real labelled frame of one of the sources (under `data_root`,
    or anywhere its folder's path ends as a source's does: `splits.real_source_of`; split by
    `splits.split_of`, whatever `--no-real` says; or a byte-identical copy of one, or of a
    frame of the held-out flight, by its SHA-256: `splits.real_frame_of`) or a synthetic frame
    that `companion train` rendered (`synth.stored_split`). Above all the held-out test
    frames, which nothing may train or select on: given as `--train
    ../shared/data/yolo-mark-helipad`, or `--val runs/synth/test`, they were read like any
    other frames (and a real source was known only under `data_root`, relative to the working
    directory, so from another folder, with `--no-real`, it was not)."""
    from companion.vision.training.data import dataset_pairs
    from companion.vision.training.splits import real_frame_of, real_source_of, split_of
    from companion.vision.training.synth import stored_split

    sources: dict[Path, str | None] = {}  # a folder's source, resolved once, not per image
    for given in paths:
        for image, _ in dataset_pairs(given):
            copy = real_frame_of(image)
            if image.parent not in sources:
                sources[image.parent] = real_source_of(image.parent, data_root)
            source = sources[image.parent]
            if copy is not None and (source is None or copy[1] != f"{source}/{image.name}"):
                # a copy of a real frame (or of the held-out flight's), known by its bytes
                # whatever it is called and wherever it lies (a renamed copy of the data was
                # taken for frames of one's own, or split by its new name)
                other: str | None = copy[0]
                source = f"{copy[1].rsplit('/', 1)[0]} (a copy of {copy[1]})"
            elif source is not None:
                other = split_of(source, image.stem)
            else:
                other = stored_split(image)
            if other is not None and other != split:
                what = f"a real {source}" if source is not None else "a synthetic"
                raise PathError(
                    flag,
                    Path(given),
                    f"holds {image.name}, {what} frame of the {other} split"
                    + (" (held out: never trained or selected on)" if other == "test" else ""),
                )


def check_labels(flag: str, paths: Sequence[Path | str]) -> int:
    """Reads every label file of the `--train` or `--val` folders and list files
    (`data.parse_yolo_labels`: a bad line is refused with its file and line before any frame
    is rendered, not after) and warns of what in them is not read
    (`data.dataset_pairs`); returns how many boxes they label."""
    from companion.vision.training.data import DatasetError, dataset_pairs, parse_yolo_labels

    boxes = 0
    for given in paths:
        for _, label in dataset_pairs(given, tell=True):
            if label.is_file():
                try:
                    boxes += len(parse_yolo_labels(label))
                except DatasetError as exc:
                    raise PathError(flag, Path(given), str(exc)) from None
    return boxes


def check_apart(train: Sequence[Path | str], val: Sequence[Path | str]) -> int:
    """Warns of `--val` frames that are also `--train` frames, byte for byte (the training
    folder, or a copy of it, given for validation too): the best epoch and the threshold are
    then chosen on frames trained on (too high a recall, too low a threshold), which a run on
    a handful of photos may mean to do. Only files of a size found on both sides are read;
    returns how many."""
    from companion.vision.training.data import dataset_pairs

    def by_size(paths: Sequence[Path | str]) -> dict[int, list[Path]]:
        out: dict[int, list[Path]] = {}
        for given in paths:
            for image, _ in dataset_pairs(given):
                out.setdefault(image.stat().st_size, []).append(image)
        return out

    train_sizes, val_sizes = by_size(train), by_size(val)
    both = sorted(train_sizes.keys() & val_sizes.keys())
    digests: dict[str, Path] = {}
    for size in both:
        for image in train_sizes[size]:
            digests.setdefault(hashlib.sha256(image.read_bytes()).hexdigest(), image)
    same = [
        (image, digests[digest])
        for size in both
        for image in val_sizes[size]
        if (digest := hashlib.sha256(image.read_bytes()).hexdigest()) in digests
    ]
    if same:
        image, twin = same[0]
        log.warning(
            "%d of the --val images are --train images (%s is %s): the best epoch and the "
            "threshold are chosen on frames trained on",
            len(same),
            image,
            twin,
        )
    return len(same)


def check_real_data(data_root: Path) -> None:
    """Refuses a --data-root without the real labelled sources (`splits.REAL_SOURCES`): the
    run would read none of their frames, and its card still name them."""
    from companion.vision.training.splits import REAL_SOURCES

    if not data_root.is_dir():
        raise PathError("--data-root", data_root, "no such folder (or --no-real)")
    for source in REAL_SOURCES:
        if not (data_root / source / "images").is_dir():
            raise PathError(
                "--data-root", data_root, f"no {source}/images folder in it (or --no-real)"
            )


def check_detector(path: Path, flag: str, *, refiner: bool = True) -> None:
    """Opens an exported model and its card as the runtime will, and closes it again: a
    missing, unreadable or mismatched one (`DetectorError`, naming the file) is refused
    before any frame is rendered. `refiner=False`: the network alone, not the box refiner its
    card names (for a model whose refiner is to be replaced, or is not used)."""
    from companion.vision.detector import HelipadDetector

    if not path.is_file():
        raise PathError(flag, path, "no such model")
    if not path.with_suffix(".json").is_file():
        raise PathError(flag, path, f"no model card beside it ({path.with_suffix('.json')})")
    with HelipadDetector(path, refine_boxes=refiner) as model:
        search = model.card.search
    if not refiner and search is not None:
        # the search pass's network, which a verifying model builds and this one does not
        size = (search.width_px, search.height_px)
        HelipadDetector(path, refine_boxes=False, input_size_px=size).close()


def check_data(
    args: argparse.Namespace, *, renders: bool, train: bool = True, val: bool = True
) -> int:
    """The data a `train` or `train-refiner` run reads and renders: its `--train` and
    `--val` folders exist, hold no frame of another split (`check_splits`) and no label line
    that cannot be read (`check_labels`, which also warns of what in them is not read), with
    a warning for `--val` images that are `--train` images (`check_apart`); the real sources
    under `--data-root` (unless `--no-real`); and, where it `renders`, `--synth-dir` can be
    written. Returns how many boxes the `--train` folders label (0 where not checked)."""
    train_boxes = 0
    if train:
        check_inputs("--train", args.train)
        check_splits("--train", args.train, "train", args.data_root)
        train_boxes = check_labels("--train", args.train)
    if val:
        check_inputs("--val", args.val)
        check_splits("--val", args.val, "val", args.data_root)
        check_labels("--val", args.val)
    if train and val:
        check_apart(args.train, args.val)
    if not args.no_real:
        check_real_data(args.data_root)
    if renders:
        check_folder(args.synth_dir, "--synth-dir")
    return train_boxes


def _onnx_rethreshold(args: argparse.Namespace) -> bool:
    return args.rethreshold is not None and args.rethreshold.suffix.lower() == ".onnx"


def run(args: argparse.Namespace) -> int:
    """Renders what is missing, trains, exports; prints the summary as JSON."""
    if args.evaluate_only is None and not _onnx_rethreshold(args):
        try:
            import companion.vision.training.train  # noqa: F401  (torch: the [train] extra)
        except ModuleNotFoundError as exc:
            if (exc.name or "").partition(".")[0] == "companion":
                raise  # our own import broken: not a missing extra
            print(f"companion train needs the [train] extra: {exc}", file=sys.stderr)
            return 2
    from companion.cli import config_from_args
    from companion.vision.detector import DetectorError

    # no setting shapes training (its flags say everything), but a --config or --set given
    # is checked, so that a mistyped one is not silently ignored, and [logging] applies
    config_from_args(args)
    logging.getLogger("companion.vision.training").setLevel(logging.INFO)
    try:
        return _run(args)
    except (ValueError, DetectorError, OSError) as exc:
        # bad settings, no images, stale frames (StaleFramesError), a model or card unusable,
        # a path refused (PathError); OSError: what the checks before any work could not
        # foresee (a full disk, a file removed meanwhile); raised inside a library, with its
        # traceback
        report("train", exc)
        return 2


def _run(args: argparse.Namespace) -> int:
    from companion.vision.training.synth import render_series

    if args.overwrite and (
        args.evaluate_only is not None or args.rethreshold is not None or args.resize is not None
    ):
        raise ValueError("--overwrite is for a training run's --out; this run trains nothing")
    if args.evaluate_only is not None:
        check_detector(args.evaluate_only, "--evaluate-only")
        model = args.evaluate_only
        if args.export is not None and args.export.resolve() != model.resolve():
            check_output_file(args.export, "--export")
        check_data(args, renders=True, train=False, val=False)  # the held-out frames only
        if args.export is not None:
            # the figures go into the copy's card, the model's own left as it is (it was
            # rewritten in place, --export ignored)
            _export(model, args.export)
            model = args.export
        card = held_out(args, model)
        print(json.dumps(card["metrics"]["held_out"], indent=2))
        return 0
    train_dirs = [str(d) for d in args.train]
    val_dirs = [str(d) for d in args.val]
    counts = {
        "train": args.synthetic,
        "train_free": args.pad_free_train,
        "train_hard": args.hard_negatives,
        "train_close": args.close_pads,
        "val": args.synthetic_val,
        "val_free": args.pad_free_val,
    }
    if args.letterbox_resize is not None and not (
        _onnx_rethreshold(args) or args.resize is not None
    ):
        raise ValueError("--letterbox-resize needs --rethreshold MODEL.onnx or --resize")
    if args.resize is not None:
        if args.rethreshold is not None:
            raise ValueError("--resize and --rethreshold exclude each other")
        if args.size is None or args.export is None:
            raise ValueError("--resize needs --size WIDTHxHEIGHT and --export OUT.onnx")
        if not args.resize.is_file() or not args.resize.with_suffix(".json").is_file():
            raise ValueError(f"{args.resize}: no such model, or no model card beside it (.json)")
        _check_size(args.resize, args.size)
        check_detector(args.resize, "--resize")
    if (args.search is not None or args.search_trigger is not None) and not _onnx_rethreshold(args):
        raise ValueError("--search and --search-trigger need --rethreshold MODEL.onnx")
    if (args.search_trigger, args.search_score_scale) != (None, None) and not isinstance(
        args.search, tuple
    ):
        raise ValueError("--search-trigger and --search-score-scale need --search WIDTHxHEIGHT")
    if isinstance(args.search, tuple):
        _check_size(args.rethreshold, args.search, "--search")
    # the card refused them, after the validation frames were rendered
    if args.search_trigger is not None and not 0.0 < args.search_trigger < 1.0:
        raise ValueError(f"--search-trigger {args.search_trigger:g}: must be in (0, 1)")
    if args.search_score_scale is not None and not 0.0 < args.search_score_scale <= 1.0:
        raise ValueError(f"--search-score-scale {args.search_score_scale:g}: must be in (0, 1]")
    if args.rethreshold is not None or args.resize is not None:
        counts = {k: n for k, n in counts.items() if k.startswith("val")}
    if args.rethreshold is not None:
        if not args.rethreshold.exists():
            raise ValueError(f"{args.rethreshold}: no such run or model")
        if _onnx_rethreshold(args) and not args.rethreshold.with_suffix(".json").is_file():
            raise ValueError(f"{args.rethreshold}: no model card beside it (.json)")
    # everything the run reads and writes, checked before any frame is rendered
    config = None
    if _onnx_rethreshold(args):
        check_detector(args.rethreshold, "--rethreshold")
    elif args.rethreshold is not None:
        from companion.vision.training.train import check_run_dir

        check_run_dir(args.rethreshold)
    elif args.resize is None:
        config = _train_config(args)
    train_boxes = check_data(
        args,
        renders=any(n > 0 for n in counts.values()) or (config is not None and args.held_out),
        train=config is not None,
    )
    if config is not None:
        check_val_labels(args)
        check_folder(args.out, "--out")
        check_run_over(args.out, args.overwrite)
    if args.export is not None:
        if config is not None:
            run_files = {args.out / name: "a file of the --out run" for name in RUN_FILES}
            check_output_file(args.export, "--export", not_over=run_files)
        elif args.rethreshold is not None and not _onnx_rethreshold(args):
            # the run's own model.onnx: chosen again in place, as an exported model's is
            if args.export.resolve() != (args.rethreshold / "model.onnx").resolve():
                run_files = {
                    args.rethreshold / n: "a file of the --rethreshold run" for n in RUN_FILES
                }
                check_output_file(args.export, "--export", not_over=run_files)
        else:  # --rethreshold MODEL.onnx, --resize: naming the model itself is in place
            check_output_file(args.export, "--export")
    if config is not None:
        check_train_labels(args, train_boxes)
    for name, where in render_series(args.synth_dir, counts, workers=args.workers).items():
        (val_dirs if name.startswith("val") else train_dirs).append(str(where))
    if _onnx_rethreshold(args) or args.resize is not None:
        from companion.vision.training.evaluate import rethreshold_model

        if args.resize is not None:
            from companion.vision.training.export import resize_onnx

            resize_onnx(args.resize, args.export, *args.size)
            model = args.export
        else:
            model = args.rethreshold
        if args.export is not None and args.export.resolve() != model.resolve():
            _export(model, args.export)
            model = args.export
        if args.search is not None:
            _set_search(model, args.search, args.search_trigger, args.search_score_scale)
        card = rethreshold_model(
            model,
            val_dirs=val_dirs,
            data_root=None if args.no_real else args.data_root,
            fp_per_1000=args.fp_per_1000,
            fp_confidence=args.fp_confidence,
            resize=args.letterbox_resize,
            # a trigger given is the user's own, even where it is the threshold before
            tie_search=args.search_trigger is None,
            workers=args.threads,
        )
        print(json.dumps({"operating_threshold": card["operating_threshold"]}))
        return 0
    from companion.vision.training.train import rethreshold, train

    if config is None:  # --rethreshold RUN
        card = rethreshold(
            args.rethreshold,
            val_dirs=val_dirs,
            data_root=None if args.no_real else str(args.data_root),
            fp_per_1000=args.fp_per_1000,
            fp_confidence=args.fp_confidence,
            workers=args.threads,
        )
        if args.export is not None:
            _export(args.rethreshold / "model.onnx", args.export)
        print(json.dumps({"operating_threshold": card["operating_threshold"]}))
        return 0
    config = dataclasses.replace(config, train_dirs=tuple(train_dirs), val_dirs=tuple(val_dirs))
    summary = train(config, args.out, progress=not args.no_progress)
    if args.held_out:
        summary["held_out"] = held_out(args, args.out / "model.onnx")["metrics"]["held_out"]
    if args.export is not None:
        _export(args.out / "model.onnx", args.export)
    print(json.dumps(summary, indent=2))
    return 0


NO_VALIDATION = (
    "no validation frames to choose the best epoch and the threshold on: give a labelled "
    "--val folder, --synthetic-val N or the real data (no --no-real)"
)


def _train_config(args: argparse.Namespace) -> TrainConfig:
    """The run's `TrainConfig`, its folders still to come: its settings, its cfg at its
    size and the model it starts from are checked here, before any frame is rendered."""
    from companion.vision.training.device import torch_device
    from companion.vision.training.loss import LossWeights
    from companion.vision.training.model import build_model, read_cfg
    from companion.vision.training.train import DEFAULT_CFG, TrainConfig, check_model_file

    width, height = args.size or (320, 320)
    config = TrainConfig(
        cfg=args.cfg,
        width=width,
        height=height,
        epochs=args.epochs,
        batch=args.batch,
        lr=args.lr,
        patience=args.patience,
        seed=args.seed,
        threads=args.threads,
        loader_workers=args.loader_workers,
        real_repeat=args.real_repeat,
        time_limit_s=None if args.time_limit_min is None else 60.0 * args.time_limit_min,
        fp_per_1000=args.fp_per_1000,
        fp_confidence=args.fp_confidence,
        loss=LossWeights() if args.iou_ratio is None else LossWeights(iou_ratio=args.iou_ratio),
        init_from=None if args.init_from is None else str(args.init_from),
        distill_from=None if args.distill_from is None else str(args.distill_from),
        warmup_epochs=args.warmup_epochs,
        precision=args.precision,
        device=args.device,
        epoch_pad_free_val=args.epoch_pad_free_val,
        data_root=None if args.no_real else str(args.data_root),
    )
    if not args.val and args.synthetic_val == 0 and args.no_real:
        # the best epoch and the threshold were chosen on training frames, without a word
        raise ValueError(NO_VALIDATION)
    torch_device(config.device)  # a GPU this machine lacks: said before anything is rendered
    student = build_model(
        read_cfg(config.cfg or DEFAULT_CFG)[1], width=config.width, height=config.height
    )
    for flag, start_from in (
        ("--init-from", args.init_from),
        ("--distill-from", args.distill_from),
    ):
        if start_from is not None:
            check_model_file(start_from, flag)
            # both were refused only after the frames were rendered and loaded
            trained_at = _input_size(start_from)
            if trained_at != (width, height):
                raise ValueError(
                    f"{flag} {start_from}: its input is {trained_at[0]}x{trained_at[1]}, the "
                    f"run's {width}x{height} (give --size {trained_at[0]}x{trained_at[1]})"
                )
    if args.init_from is not None and args.init_from.suffix.lower() == ".onnx":
        from companion.vision.training.export import import_onnx

        # its graph against the cfg given (or its card's), as training reads it: a --cfg of
        # another network was refused only after every frame was rendered
        try:
            import_onnx(args.init_from, cfg=args.cfg)
        except ValueError as exc:
            given = "its card's cfg" if args.cfg is None else f"--cfg {args.cfg}"
            raise ValueError(f"--init-from {args.init_from} with {given}: {exc}") from exc
    if args.distill_from is not None:
        from companion.vision.training.card import load_card

        card_path = args.distill_from.with_suffix(".json")
        card = load_card(card_path)  # CardError names the file
        try:
            teacher = [(int(o["stride"]), len(o["anchors_px"])) for o in card["outputs"]]
        except (KeyError, TypeError, ValueError) as exc:
            raise ValueError(f"{card_path}: not a model card (its outputs: {exc!r})") from exc
        heads = [(h.stride, len(h.anchors)) for h in student.heads]
        if teacher != heads:
            raise ValueError(
                f"--distill-from {args.distill_from}: its heads (stride, anchors) {teacher} are "
                f"not those of --cfg {config.cfg or DEFAULT_CFG}, {heads}"
            )
    return config


def check_val_labels(args: argparse.Namespace) -> None:
    """Refuses a training run whose only validation frames, its `--val` folders, label no
    pad (no mAP to choose the best epoch by): as training refuses it, but before the frames
    are rendered and loaded."""
    from companion.vision.training.data import dataset_pairs

    if args.synthetic_val or not args.no_real:
        return
    for folder in args.val:
        for _, label in dataset_pairs(folder):
            if label.is_file() and label.read_text().split():
                return
    raise ValueError(
        "the --val frames have no labelled pad: give a labelled --val folder (pad-free "
        "frames are welcome beside it), --synthetic-val N or the real data"
    )


def check_train_labels(args: argparse.Namespace, train_boxes: int) -> None:
    """Refuses a training run with no labelled pad to learn from (its `--train` folders
    label none, `train_boxes` as `check_data` counted them, and it renders none and reads no
    real data), before any frame is rendered: a `labels/` folder misnamed left every image
    pad-free, and the run trained to find nothing. A distillation learns its teacher's outputs
    and needs none."""
    from companion.vision.training.splits import synthetic_is_pad_free

    renders_a_pad = args.close_pads or any(
        not synthetic_is_pad_free(i) for i in range(args.synthetic)
    )
    real = not args.no_real and args.real_repeat > 0
    if not (train_boxes or renders_a_pad or real or args.distill_from is not None):
        raise ValueError(
            "the --train frames have no labelled pad (is each folder's labels/ folder there, "
            "named so?): give labelled --train folders, --synthetic N or the real data"
        )


def _input_size(model: Path) -> tuple[int, int]:
    """The input size of an exported model (its card's) or of a checkpoint."""
    if model.suffix.lower() == ".onnx":
        from companion.vision.training.card import load_card

        card = load_card(model.with_suffix(".json"))  # CardError names the file
        try:
            return int(card["input"]["width"]), int(card["input"]["height"])
        except (KeyError, TypeError, ValueError) as exc:
            raise ValueError(f"{model.with_suffix('.json')}: not a model card ({exc})") from exc
    import pickle

    import torch

    try:
        saved = torch.load(str(model), map_location="cpu", weights_only=False)
        return int(saved["width"]), int(saved["height"])
    except (pickle.UnpicklingError, EOFError, RuntimeError, KeyError, TypeError) as exc:
        raise ValueError(f"{model}: not a training checkpoint ({exc})") from exc


def _set_search(
    model: Path,
    size: tuple[int, int] | Literal["off"],
    trigger: float | None,
    score_scale: float | None = None,
) -> None:
    """Writes (or, with "off", removes) the search pass in the card beside `model`; the
    trigger defaults to the card's search trigger, else its operating threshold (the one
    chosen for the first pass), the score scale to the card's, else 1."""
    from companion.vision.detector import ModelCard
    from companion.vision.training.card import load_card, write_card

    path = model.with_suffix(".json")
    card = load_card(path)
    if size == "off":
        card.pop("search", None)
    else:
        previous = card.get("search") or {}
        if trigger is None:
            trigger = previous.get("trigger_threshold", card.get("operating_threshold"))
        if score_scale is None:
            score_scale = previous.get("score_scale", 1.0)
        card["search"] = {
            "width": size[0],
            "height": size[1],
            "trigger_threshold": trigger,
            "score_scale": score_scale,
        }
    ModelCard.from_dict(card, path)  # a bad trigger is refused before the card is written
    write_card(card, path)


def _check_size(model: Path, size: tuple[int, int], flag: str = "--size") -> None:
    """Refuses, before any frame is rendered, a size the model's coarsest head cannot take."""
    from companion.vision.training.card import load_card

    card = load_card(model.with_suffix(".json"))  # CardError names the file
    try:
        stride = max(int(o["stride"]) for o in card["outputs"])
    except (KeyError, TypeError, ValueError) as exc:
        raise ValueError(f"{model.with_suffix('.json')}: not a model card ({exc})") from exc
    if min(size) <= 0 or size[0] % stride or size[1] % stride:
        raise ValueError(
            f"{flag} {size[0]}x{size[1]}: must be a multiple of the model's largest stride {stride}"
        )


def _export(model: Path, onnx_path: Path) -> None:
    """Copies a model and its card (the .json beside it) to `onnx_path`, and the box
    refiner the card names, beside it."""
    from companion.vision.box_refiner import copy_named_refiner

    if model.resolve() == onnx_path.resolve():
        return  # in place (--rethreshold RUN --export RUN/model.onnx): nothing to copy
    onnx_path.parent.mkdir(parents=True, exist_ok=True)
    copy_atomically(model, onnx_path)
    copy_atomically(model.with_suffix(".json"), onnx_path.with_suffix(".json"))
    copy_named_refiner(model.with_suffix(".json"), onnx_path.with_suffix(".json"))


def held_out(args: argparse.Namespace, onnx_path: Path) -> dict[str, Any]:
    """Renders the synthetic test sets if missing, scores the model, writes the figures into
    its card (`metrics.held_out`); returns the card."""
    from companion.vision.training.card import load_card, write_card
    from companion.vision.training.evaluate import evaluate_held_out
    from companion.vision.training.splits import PAD_FREE_FROM
    from companion.vision.training.synth import render_split, rendered_frames

    dirs: dict[str, list[Path]] = {}
    for name, indices in (
        ("test", range(args.synthetic_test)),
        ("test_free", range(PAD_FREE_FROM, PAD_FREE_FROM + args.pad_free_test)),
    ):
        folder = args.synth_dir / name
        for _ in render_split("test", indices, folder, workers=args.workers):
            pass
        # none asked for, none scored (the whole folder was, whatever an earlier run left)
        dirs[name] = [rendered_frames("test", indices, folder)] if len(indices) else []
    card_path = onnx_path.with_suffix(".json")
    card = load_card(card_path)
    card.setdefault("metrics", {})["held_out"] = evaluate_held_out(
        onnx_path,
        card,
        data_root=None if args.no_real else args.data_root,
        synthetic_dirs=dirs["test"],
        pad_free_dirs=dirs["test_free"],
        workers=args.threads,
    )
    write_card(card, card_path)
    return card
