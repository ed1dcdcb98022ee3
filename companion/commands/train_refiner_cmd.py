"""`companion train-refiner`: train the box refiner, export it with its card.

The box refiner (`companion.vision.box_refiner`) tightens the detector's boxes from a crop
around each. It trains on jittered crops of every labelled pad in `--train` (YOLO folders or
list files), in the synthetic training frames (`--synthetic N`, rendered into `--synth-dir`
as `companion train` renders them) and in the real labelled images' train split under
`--data-root`, and is validated on the detector's boxes of `--val`, the synthetic validation
frames and the real val split, which set its `max_box_side_px`.

Unless `--no-verify`, it also learns to verify: the detector's candidates on every training
frame, the pad-free ones (`--pad-free-train`, `--hard-negatives`) too, are crops of pads and of
non-pads for a pad probability, which the detector folds into its scores (where the detector's
card names a search pass, the candidates of its network at that input size too). Then `--link` also
chooses the detector's threshold again, on `--val` and the pad-free validation frames
(`--pad-free-val`), as `companion train --rethreshold` does. Training needs the `[train]`
extra (torch); a run of the shipped recipe takes some 37 minutes on 2 Skylake-SP cores (22 on
2 AMD EPYC ones), then about 1 to 4 of validation and, with `--link`, 5 to 15 of choosing the
thresholds.

`--merge A.onnx --merge B.onnx` trains nothing: it merges trained refiners into one that
averages their offsets and pad probabilities (`companion.vision.training.ensemble`; the
shipped refiner is such an ensemble), validates it and exports and links it as above.
`--max-passes` caps the passes validation gives the card (a pass of an ensemble runs every
member). The flags that shape training alone (`--epochs`, `--precision`, `--synthetic` and the
like) are refused with `--merge`, not ignored.

Example (the training recipe of the shipped ensemble's members; on the shipped detector,
whose card names a search pass, it mines both passes' candidates as the second member did: the
README's "Training the box refiner" gives the exact commands of both members and of the
merge)::

    companion train-refiner --out runs/box-refiner --pad-free-train 9600 \\
        --export companion/vision/models/helipad-box.onnx \\
        --link companion/vision/models/helipad.onnx
"""

from __future__ import annotations

import argparse
import dataclasses
import filecmp
import json
import logging
import sys
from pathlib import Path
from typing import TYPE_CHECKING, Any

from companion.commands.argtypes import DefaultsHelpFormatter, non_negative_int, training_device
from companion.commands.errors import report
from companion.commands.train_cmd import (
    PathError,
    add_fp_limit_arguments,
    add_render_arguments,
    check_data,
    check_detector,
    check_folder,
    check_output_file,
)
from companion.files import copy_atomically
from companion.vision.training.precision import PRECISIONS

if TYPE_CHECKING:  # torch, from the [train] extra, is imported only when a command runs
    from companion.vision.training.box_refiner import RefinerConfig


def register(sub: Any, common: argparse.ArgumentParser) -> None:
    """Adds the `train-refiner` command."""
    parser = sub.add_parser(
        "train-refiner",
        parents=[common],
        help="train the box refiner that tightens the detector's boxes ([train] extra)",
        description=__doc__,
        formatter_class=DefaultsHelpFormatter,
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
        "--synthetic", type=non_negative_int, default=5000, help="synthetic training frames"
    )
    parser.add_argument(
        "--synthetic-val", type=non_negative_int, default=400, help="synthetic val frames"
    )
    parser.add_argument(
        "--pad-free-train",
        type=non_negative_int,
        default=1200,
        help="pad-free synthetic training frames",
    )
    parser.add_argument(
        "--hard-negatives",
        type=non_negative_int,
        default=1600,
        help="hard-negative training frames",
    )
    parser.add_argument(
        "--pad-free-val",
        type=non_negative_int,
        default=10000,
        help="pad-free synthetic validation frames",
    )
    parser.add_argument(
        "--no-verify", action="store_true", help="train the offsets only, no pad probability"
    )
    parser.add_argument(
        "--mine-score", type=float, default=0.05, help="lowest network score of a mined candidate"
    )
    parser.add_argument("--negative-crops", type=int, default=4, help="per false candidate")
    parser.add_argument(
        "--jitter-sigmas",
        type=_sigmas,
        default=None,
        metavar="S,S,...",
        help="jitter of the box edges, in box sides (one drawn per crop; default "
        "0.03,0.06,0.1,0.2)",
    )
    add_fp_limit_arguments(parser, "the threshold chosen by --link")
    add_render_arguments(parser)
    parser.add_argument("--epochs", type=int, default=10, help="epochs (one-cycle schedule)")
    parser.add_argument("--batch", type=int, default=128, help="crops a step")
    parser.add_argument("--lr", type=float, default=2e-3, help="AdamW's peak learning rate")
    parser.add_argument("--seed", type=non_negative_int, default=0)
    parser.add_argument(
        "--threads",
        type=int,
        default=2,
        help="torch threads; and the processes that mining, validation and the threshold "
        "share their frames out to (one onnxruntime thread each)",
    )
    parser.add_argument(
        "--precision",
        choices=PRECISIONS,
        default="fp32",
        help="bf16: the training steps' forward passes in bfloat16 autocast (about 2x faster "
        "a step with AVX512-BF16, slower without bfloat16 units); validation in fp32",
    )
    parser.add_argument(
        "--device",
        type=training_device,
        default="cpu",
        help="where the training steps run: cpu, cuda or cuda:N (a GPU, torch built with "
        "CUDA); mining, augmentation and validation run on the CPU",
    )
    parser.add_argument("--width", type=int, default=16, help="filters of the first layer")
    parser.add_argument("--size", type=int, default=64, help="crop side, pixels (x16)")
    parser.add_argument("--context", type=float, default=2.0, help="crop side / box side")
    parser.add_argument("--crops-per-box", type=int, default=6, help="per synthetic pad")
    parser.add_argument("--real-crops-per-box", type=int, default=40, help="per real pad")
    parser.add_argument(
        "--crop-norm",
        action="store_true",
        help="scale each crop to zero mean and unit deviation inside the network, so that "
        "faint pads reach it with the contrast of clear ones",
    )
    parser.add_argument(
        "--max-passes",
        type=int,
        default=3,
        help="the most passes validation may give the card (each a refiner run per frame)",
    )
    parser.add_argument(
        "--detector",
        type=Path,
        default=None,
        help="the detector whose candidates are mined and validated (default: the --link one, "
        "else the shipped one)",
    )
    parser.add_argument(
        "--merge",
        action="append",
        type=Path,
        default=[],
        metavar="REFINER_ONNX",
        help="train nothing: merge these trained refiners (two or more) into one that "
        "averages them, validated and exported as a trained one",
    )
    parser.add_argument("--out", type=Path, default=Path("runs/box-refiner"), help="run folder")
    parser.add_argument("--export", type=Path, default=None, help="copy the model (and card) here")
    parser.add_argument(
        "--link",
        type=Path,
        default=None,
        metavar="DETECTOR_ONNX",
        help="name the exported refiner in this detector's card (same folder as --export)",
    )
    # what a merge would ignore, with its default: given, it is refused (see run)
    parser.set_defaults(
        run=run, training_defaults={d: parser.get_default(d) for d in _TRAINING_ONLY}
    )


#: the flags that shape training alone, by destination: `--merge` trains nothing, so a
#: value other than the default is refused rather than ignored without a word
_TRAINING_ONLY = (
    "train",
    "synthetic",
    "pad_free_train",
    "hard_negatives",
    "mine_score",
    "negative_crops",
    "jitter_sigmas",
    "epochs",
    "batch",
    "lr",
    "seed",
    "precision",
    "device",
    "width",
    "size",
    "context",
    "crops_per_box",
    "real_crops_per_box",
    "crop_norm",
)


def _flag(dest: str) -> str:
    return "--" + dest.replace("_", "-")


def _sigmas(text: str) -> tuple[float, ...]:
    try:
        values = tuple(float(v) for v in text.split(","))
    except ValueError:
        raise argparse.ArgumentTypeError(
            f"not a comma-separated list of numbers: {text!r}"
        ) from None
    if not all(0.0 < v < 1.0 for v in values):
        raise argparse.ArgumentTypeError(f"each sigma must be in (0, 1), got {text!r}")
    return values


def run(args: argparse.Namespace) -> int:
    """Renders what is missing, trains, exports; prints the card as JSON."""
    try:
        from companion.vision.training import box_refiner as br
        from companion.vision.training.device import torch_device
    except ModuleNotFoundError as exc:
        if (exc.name or "").partition(".")[0] == "companion":
            raise  # our own import broken: not a missing extra
        print(f"companion train-refiner needs the [train] extra: {exc}", file=sys.stderr)
        return 2
    from companion.cli import config_from_args
    from companion.vision.detector import DetectorError
    from companion.vision.training.evaluate import rethreshold_model
    from companion.vision.training.synth import render_series

    # no setting shapes training (its flags say everything), but a --config or --set given
    # is checked, so that a mistyped one is not silently ignored, and [logging] applies
    config_from_args(args)
    logging.getLogger("companion.vision.training").setLevel(logging.INFO)
    try:
        if args.link is not None and args.export is None:
            raise ValueError("--link needs --export (the refiner beside the detector)")
        if args.detector is None and args.link is not None:
            # the network the refiner goes beside: its candidates, not the shipped one's, are
            # the ones it will verify (mined and validated on the shipped network's, a
            # verifier then linked to another knew none of its false ones)
            args.detector = args.link
        train, val = [str(d) for d in args.train], [str(d) for d in args.val]
        merging = bool(args.merge)
        if merging and args.no_verify:
            raise ValueError("--merge takes verifying refiners: drop --no-verify")
        if merging and len(args.merge) < 2:  # before any frame is rendered
            raise ValueError(f"--merge needs two refiners or more, got {len(args.merge)}")
        if merging:
            given = [_flag(d) for d, v in args.training_defaults.items() if getattr(args, d) != v]
            if given:
                raise ValueError(
                    f"--merge trains nothing, so {', '.join(given)} would be ignored: drop "
                    f"{'it' if len(given) == 1 else 'them'} (each member keeps the "
                    "training it had)"
                )
        counts = {
            "train": 0 if merging else args.synthetic,
            "train_free": 0 if args.no_verify or merging else args.pad_free_train,
            "train_hard": 0 if args.no_verify or merging else args.hard_negatives,
            "val": args.synthetic_val,
            "val_free": args.pad_free_val,
        }
        # the settings, then everything the run reads and writes: before any frame is
        # rendered, any candidate mined, any epoch trained
        config = br.RefinerConfig(
            train=(),
            data_root=None if args.no_real else str(args.data_root),
            out_dir=str(args.out),
            size_px=args.size,
            context=args.context,
            width=args.width,
            epochs=args.epochs,
            batch=args.batch,
            lr=args.lr,
            seed=args.seed,
            threads=args.threads,
            crops_per_box=args.crops_per_box,
            real_crops_per_box=args.real_crops_per_box,
            detector=None if args.detector is None else str(args.detector),
            verify=not args.no_verify,
            mine_score=args.mine_score,
            negative_crops=args.negative_crops,
            max_passes=args.max_passes,
            crop_norm=args.crop_norm,
            precision=args.precision,
            device=args.device,
            **({} if args.jitter_sigmas is None else {"jitter_sigmas": args.jitter_sigmas}),
        )
        torch_device(config.device)  # a GPU this machine lacks: said before any rendering
        _check_paths(args, renders=any(n > 0 for n in counts.values()))
        for name, where in render_series(args.synth_dir, counts, workers=args.workers).items():
            (val if name.startswith("val") else train).append(str(where))
        config = dataclasses.replace(config, train=tuple(train), val=tuple(val))
        # training logs each epoch's loss
        card = _merge(args.merge, config) if merging else br.train_refiner(config)
        if args.export is not None:
            src = args.out / "box-refiner.onnx"
            if args.export.is_file() and not filecmp.cmp(args.export, src, shallow=False):
                # a detector whose card names it (the --link one too) runs the new one now
                print(
                    f"companion train-refiner: {args.export}: an earlier refiner replaced",
                    file=sys.stderr,
                )
            args.export.parent.mkdir(parents=True, exist_ok=True)
            copy_atomically(src, args.export)
            copy_atomically(src.with_suffix(".json"), args.export.with_suffix(".json"))
            if args.link is not None:
                br.link_refiner(args.link, args.export)
                if config.verify:  # its scores are new: the threshold is chosen again
                    data_root = None if args.no_real else args.data_root
                    try:
                        rethreshold_model(
                            args.link,
                            val_dirs=val,
                            data_root=data_root,
                            fp_per_1000=args.fp_per_1000,
                            fp_confidence=args.fp_confidence,
                            workers=args.threads,
                        )
                    except BaseException:
                        # linked, not thresholded: said, so that the card is not trusted
                        print(
                            f"companion train-refiner: {args.link} is linked to "
                            f"{args.export}, but its thresholds were not chosen again: run "
                            f"`companion train --rethreshold {args.link}`",
                            file=sys.stderr,
                        )
                        raise
    except (ValueError, DetectorError, OSError) as exc:
        # OSError: what the checks before any work could not foresee (a full disk, a file
        # removed meanwhile); raised inside a library, with its traceback
        report("train-refiner", exc)
        return 2
    print(json.dumps(card, indent=2))
    return 0


def _check_paths(args: argparse.Namespace, *, renders: bool) -> None:
    """What a run reads (its data, the detector, the refiners merged, the detector linked)
    and writes (the run folder, the export beside the linked detector, never over the run's
    own refiner nor over the detector), checked before any frame is rendered."""
    from companion.vision.box_refiner import BoxRefiner

    check_data(args, renders=renders, train=not args.merge)
    if args.detector is not None:
        # the --link model where --detector was not given: named as the user gave it
        flag = "--link" if args.detector is args.link else "--detector"
        # its candidates are mined and validated with its refiner off
        check_detector(args.detector, flag, refiner=False)
    for member in args.merge:
        if not member.is_file():
            raise PathError("--merge", member, "no such refiner")
        BoxRefiner(member).close()  # a missing or bad card, or graph, named
    if args.merge:
        from companion.vision.training.ensemble import check_members

        check_members(args.merge)  # one given twice, or of another crop, named
    check_folder(args.out, "--out")
    if args.export is None:
        return
    not_over = {args.out / "box-refiner.onnx": "the refiner the --out run writes"}
    not_over[args.out / "box-refiner.json"] = "the card the --out run writes"
    if args.link is not None:
        # the refiner its card names is the one being replaced: a copy of the shipped model
        # without it (the README's recipe) was refused, "box refiner ONNX model not found"
        check_detector(args.link, "--link", refiner=False)
        if args.link.resolve().parent != args.export.resolve().parent:
            raise PathError(
                "--export", args.export, f"must lie in the folder of --link {args.link}"
            )
        not_over[args.link] = "the --link detector"
        not_over[args.link.with_suffix(".json")] = "the --link detector's card"
    check_output_file(args.export, "--export", not_over=not_over)


def _merge(members: list[Path], config: RefinerConfig) -> dict[str, Any]:
    """`ensemble.merge_refiners` of `members` into the run folder, validated there as
    `train_refiner` validates what it trains (its `passes` and `max_box_side_px`)."""
    from companion.vision.training import box_refiner as br
    from companion.vision.training.ensemble import merge_refiners

    path = Path(config.out_dir) / "box-refiner.onnx"
    return br.validate_run(path, config, merge_refiners(members, path))
