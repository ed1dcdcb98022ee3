"""The time it takes to train the shipped detector pipeline from nothing, stage by stage, with
this code; prints JSON.

    .venv/bin/python benchmarks/training.py --out benchmarks/results/training.json

The issue's target: training the shipped model in 90 minutes on the 2-core machine. The
shipped model is more than its network, so every stage that made it is run, each as the
command line runs it (`python -m companion ...`, in its own process), in the order of the
README's "The shipped model" and "Training the box refiner":

0. `render`: every synthetic frame the later stages read (`synth.render_series`, the counts
   their own parsers give), so that they render none;
1. `network`: `companion train`, the shipped recipe at 384x288 (its `--time-limit-min`, 86 by
   default, ends it where the machine is too slow for its 40 epochs);
2. `resize`: the network written at 288x224 (`train --resize`), its threshold chosen on the
   10,000 pad-free validation frames;
3. `search`: a copy given the search pass at 512x384 (`train --rethreshold --search`), its
   trigger tied to the threshold;
4. `member_1`, `member_2`: `companion train-refiner` with `--pad-free-train 9600` on the
   candidates of the network alone and of the copy with its search pass;
5. `merge`: `train-refiner --merge` of the two, linked to a copy of the network with its
   search pass, which chooses both thresholds: the pipeline the package ships, in
   `WORK/model/helipad.onnx`.

Frames are rendered into `WORK/synth` unless `--synth-dir` names a folder that holds them
already (then their rendering is not timed: `frames_rendered` says how many each stage
drew, all of them in `render`). The JSON is written again after every stage, so that a run
cut short keeps what it measured, and `--resume` goes on from it (the same settings: its
finished stages' commands must be those these settings give); `total_seconds` is the sum
of the stages, `within_limit` compares it with the issue's 90 minutes. The held-out figures
of the result are the detector benchmark's: `benchmarks/detector.py --model
WORK/model/helipad.onnx`.

`--recipe fast` times a smaller pipeline sized to the 90 minutes instead (`FAST`): the
network trained at the size it runs at (288x224) for 50 minutes on 3000 synthetic, 1500
pad-free and 1000 hard-negative frames, its threshold chosen in training on 3000 pad-free
validation frames; `search` as above, on the network itself; then one `member`, trained on
the same frames' candidates of the network with its search pass and linked to it (one
pass), which chooses both thresholds on the shipped pipeline's 10,000 pad-free validation
frames (the others read the first 3000 of them). Its stages are `render`, `network`,
`search` and `member`; its result is in `WORK/model` as the shipped recipe's.

`--smoke` runs every stage on a handful of frames for a few epochs' worth of seconds, to check
the chain end to end (the tests do): its figures mean nothing.
"""

from __future__ import annotations

import argparse
import contextlib
import json
import os
import shutil
import signal
import subprocess
import sys
import time
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from report import check_out, emit, machine, shown_path

from companion.commands.argtypes import (
    DefaultsHelpFormatter,
    positive_float,
    positive_int,
    size_wxh,
    training_device,
)

#: the issue's limit on training the shipped model
LIMIT_S = 90 * 60.0

#: the shipped network's recipe (README, "The shipped model"), less the flags given per run
NETWORK = [
    *("--cfg", "helipad-tiny-3l-m.cfg", "--epochs", "40", "--batch", "16", "--lr", "0.0015"),
    *("--patience", "6", "--seed", "0", "--iou-ratio", "0.3"),
    *("--pad-free-train", "2400", "--hard-negatives", "1600"),
]
#: the shipped refiner members' recipe (README, "Training the box refiner")
MEMBER = ["--pad-free-train", "9600"]
#: the threshold's pad-free validation frames of the shipped pipeline
PAD_FREE_VAL = ["--pad-free-val", "10000"]

#: `--recipe fast`: a pipeline sized to the issue's 90 minutes on the 2-core machine: fewer
#: training frames (the network's and the refiner's the same series), the network trained
#: at the size it runs at, one refiner member and no merge
FAST_PAD_FREE_VAL = ["--pad-free-val", "3000"]
FAST_TRAIN = ["--synthetic", "3000", "--pad-free-train", "1500", "--hard-negatives", "1000"]
FAST = {
    "network": [*FAST_TRAIN, *FAST_PAD_FREE_VAL, "--epoch-pad-free-val", "1000"],
    "threshold": FAST_PAD_FREE_VAL,
    # the thresholds that ship are chosen where the member is linked: on the shipped
    # pipeline's pad-free frames, since on 3000 the 95 % bound let none through (recall
    # 0.546 at 0.951, against 0.774 at 0.808 on 10,000: session 45)
    "member": [*FAST_TRAIN, *PAD_FREE_VAL, "--max-passes", "1"],
}
#: each recipe's network time limit, minutes, where the settings give none
TIME_LIMIT_MIN = {"shipped": 86.0, "fast": 50.0}

#: counts and sizes of a seconds-long run of every stage (`--smoke`), which replace the
#: recipe's where both give a flag
SMOKE = {
    "network": [
        *("--synthetic", "6", "--synthetic-val", "3", "--pad-free-train", "2"),
        *("--hard-negatives", "1", "--pad-free-val", "3", "--epochs", "1", "--batch", "2"),
    ],
    "threshold": ["--synthetic-val", "3", "--pad-free-val", "3"],
    "member": [
        *("--synthetic", "2", "--synthetic-val", "3", "--pad-free-train", "2"),
        *("--hard-negatives", "1", "--pad-free-val", "3", "--epochs", "1", "--batch", "4"),
        *("--crops-per-box", "1", "--mine-score", "0.01"),
    ],
}


#: the render stage's program: `synth.render_series` of the frames every later stage reads
RENDER = (
    "import json, sys; from companion.vision.training.synth import render_series; "
    "render_series(sys.argv[1], json.loads(sys.argv[2]), workers=int(sys.argv[3]))"
)

#: each rendered series (`synth.SERIES`) by the option of `train` and `train-refiner` that
#: asks for its frames
SERIES_OPTIONS = {
    "train": "synthetic",
    "train_free": "pad_free_train",
    "train_hard": "hard_negatives",
    "train_close": "close_pads",
    "val": "synthetic_val",
    "val_free": "pad_free_val",
}


@dataclass(frozen=True)
class Stage:
    """One command of the pipeline: its name in the JSON and its command line, `companion`
    or `python` first (this interpreter runs either); the folders of WORK it writes (cleared
    before it runs, so that a stage cut short runs again over nothing); and the folder whose
    detector it links its refiner to, copied into `WORK/model` before it runs."""

    name: str
    command: list[str]
    writes: tuple[str, ...] = ()
    links: str | None = None

    def executable(self) -> list[str]:
        """The command as run: `companion` as `python -m companion`."""
        program, *rest = self.command
        return [sys.executable, *(["-m", "companion"] if program == "companion" else []), *rest]


def render_counts(commands: Sequence[Sequence[str]]) -> dict[str, int]:
    """The frames of each series that the `companion` commands `commands` render: for each,
    the most any of them asks for, by their own parser (defaults where not given). A command
    that trains nothing (`train --resize` or `--rethreshold`, `train-refiner --merge`)
    renders only the validation series, as the commands themselves decide."""
    from companion.cli import build_parser

    parser = build_parser()
    counts = dict.fromkeys(SERIES_OPTIONS, 0)
    for argv in commands:
        given = parser.parse_args(argv[1:])
        trains = not any(getattr(given, k, None) for k in ("resize", "rethreshold", "merge"))
        for series, option in SERIES_OPTIONS.items():
            if trains or series.startswith("val"):
                counts[series] = max(counts[series], int(getattr(given, option, 0) or 0))
    return {series: n for series, n in counts.items() if n > 0}


def _with(recipe: Sequence[str], override: Sequence[str]) -> list[str]:
    """`recipe`'s flags (each with one value) with those of `override` put in their place."""
    given = dict(zip(override[::2], override[1::2], strict=True))
    out: list[str] = []
    for flag, value in zip(recipe[::2], recipe[1::2], strict=True):
        out += [flag, given.pop(flag, value)]
    for flag, value in given.items():
        out += [flag, value]
    return out


def stages(args: argparse.Namespace) -> list[Stage]:
    """The pipeline's commands for the settings `args` (see the module docstring)."""
    work: Path = args.work
    smoke = args.smoke
    fast = args.recipe == "fast"
    common = ["--synth-dir", str(args.synth_dir), "--workers", str(args.workers)]
    common += ["--threads", str(args.threads)]
    common += ["--no-real"] if args.no_real else ["--data-root", str(args.data_root)]
    steps = ["--precision", args.precision, "--device", args.device]

    def sized(recipe: Sequence[str], part: str) -> list[str]:
        recipe = _with(recipe, FAST[part]) if fast else list(recipe)
        return _with(recipe, SMOKE[part]) if smoke else recipe

    size = "x".join(map(str, args.train_size))
    network = sized(NETWORK, "network")
    network += ["--size", size, "--loader-workers", str(args.loader_workers), "--no-progress"]
    network += ["--time-limit-min", f"{args.time_limit_min:g}"]
    threshold = sized(PAD_FREE_VAL, "threshold")
    member = sized(MEMBER, "member")
    run_size = "x".join(map(str, args.run_size))
    search = ["--search", "x".join(map(str, args.search_size)), "--search-score-scale", "0.8"]
    final = work / "model" / "helipad.onnx"
    train_network = Stage(
        "network",
        ["companion", "train", *network, *common, *steps, "--out", str(work / "network")],
        writes=("network",),
    )
    if fast:
        # trained at the size it runs at, its threshold chosen in training; one member, on
        # the candidates of both passes, linked as it is exported
        searched = work / "search" / "helipad.onnx"
        later = [
            train_network,
            Stage(
                "search",
                [
                    *("companion", "train", "--rethreshold", str(work / "network" / "model.onnx")),
                    *("--export", str(searched), *search, *threshold, *common),
                ],
                writes=("search",),
            ),
            Stage(
                "member",
                [
                    *("companion", "train-refiner", "--link", str(final), *member, *common),
                    *(*steps, "--out", str(work / "refiner")),
                    *("--export", str(final.with_name("helipad-box.onnx"))),
                ],
                writes=("refiner", "model"),
                links="search",
            ),
        ]
    else:
        m1, m2 = (work / d / "helipad.onnx" for d in ("member_1", "member_2"))
        resize = ["companion", "train", "--resize", str(work / "network" / "model.onnx")]
        later = [
            train_network,
            Stage(
                "resize",
                [*resize, "--size", run_size, "--export", str(m1), *threshold, *common],
                writes=("member_1",),
            ),
            Stage(
                "search",
                [
                    *("companion", "train", "--rethreshold", str(m1), "--export", str(m2)),
                    *(*search, *threshold, *common),
                ],
                writes=("member_2",),
            ),
            *(
                Stage(
                    f"member_{n}",
                    [
                        *("companion", "train-refiner", "--detector", str(detector), *member),
                        *(*common, *steps, "--out", str(work / f"refiner_{n}")),
                    ],
                    writes=(f"refiner_{n}",),
                )
                for n, detector in ((1, m1), (2, m2))
            ),
            Stage(
                "merge",
                [
                    *("companion", "train-refiner"),
                    *("--merge", str(work / "refiner_1" / "box-refiner.onnx")),
                    *("--merge", str(work / "refiner_2" / "box-refiner.onnx")),
                    *("--max-passes", "1", *threshold, *common, "--out", str(work / "merge")),
                    *("--export", str(final.with_name("helipad-box.onnx")), "--link", str(final)),
                ],
                writes=("merge", "model"),
                links="member_2",  # the ensemble verifies the network with its search pass
            ),
        ]
    # every frame first, in a stage of its own: the others then render none (on a device
    # machine, whose commands run 10 minutes at most, the network's stage is then the steps)
    counts = json.dumps(render_counts([stage.command for stage in later]), sort_keys=True)
    render = ["python", "-c", RENDER, str(args.synth_dir), counts, str(args.workers)]
    return [Stage("render", render), *later]  # the frames are a cache, kept


def _frames(synth_dir: Path) -> int:
    """The rendered frames stored under `synth_dir`."""
    return sum(1 for _ in synth_dir.glob("*/images/*.jpg")) if synth_dir.is_dir() else 0


def _card(path: Path) -> dict[str, Any]:
    loaded = json.loads(path.read_text(encoding="utf-8"))
    return loaded if isinstance(loaded, dict) else {}


def _inner_seconds(stage: Stage, work: Path) -> dict[str, Any]:
    """What a stage's own card, in the first folder it writes, says it spent training (the
    rest of the stage is rendering, loading, validation, export and thresholds)."""
    if stage.name == "network":
        training = _card(work / stage.writes[0] / "model.json").get("training", {})
        return {"training_seconds": training.get("seconds"), "epochs": training.get("epochs")}
    if stage.name.startswith("member"):
        card = _card(work / stage.writes[0] / "box-refiner.json")
        return {"training_seconds": card.get("training", {}).get("train_seconds")}
    return {}


def _result(work: Path) -> dict[str, Any]:
    """The finished pipeline's thresholds and validation figures (its card's)."""
    card = _card(work / "model" / "helipad.json")
    return {
        "model": shown_path(work / "model" / "helipad.onnx"),
        "operating_threshold": card.get("operating_threshold"),
        "search": card.get("search"),
        "box_refiner": card.get("box_refiner"),
        "validation": card.get("metrics", {}).get("validation"),
    }


def run(args: argparse.Namespace, previous: dict[str, Any] | None = None) -> dict[str, Any]:
    """Runs the stages one after the other, each timed, the report written after each; a
    stage that fails ends the run (`failed` names it, with its exit status). With the report
    of a run cut short (`previous`), its finished stages are kept and the rest run."""
    report: dict[str, Any] = previous or {
        "machine": {**machine(), "device": args.device, "precision": args.precision},
        "code_commit": _git("rev-parse", "--short", "HEAD"),
        "code_dirty": bool(_git("status", "--porcelain", "--untracked-files=no")),
        "smoke": args.smoke,
        "recipe": args.recipe,
        "work": shown_path(args.work),
        "synth_dir": shown_path(args.synth_dir),
        "frames_stored_before": _frames(args.synth_dir),
        "limit_seconds": LIMIT_S,
        "stages": [],
        "complete": False,
    }
    if report.pop("failed", None) is not None:
        report["stages"].pop()  # the stage that failed runs again
    done_names = {s["name"] for s in report["stages"]}
    if previous is not None:
        # a run resumed elsewhere times its stages on two machines: each is named
        report.setdefault("resumed", []).append(
            {
                "code_commit": _git("rev-parse", "--short", "HEAD"),
                "machine": {**machine(), "device": args.device, "precision": args.precision},
                "after": sorted(done_names),
            }
        )
    final = args.work / "model"
    for stage in stages(args):
        if stage.name in done_names:
            continue
        for folder in stage.writes:
            if (args.work / folder).exists():
                shutil.rmtree(args.work / folder)
        if stage.links is not None:
            # the refiner is linked to a copy of the detector, which keeps the one it mined
            final.mkdir(parents=True)
            for suffix in (".onnx", ".json"):
                src = (args.work / stage.links / "helipad").with_suffix(suffix)
                shutil.copyfile(src, (final / "helipad").with_suffix(suffix))
        before = _frames(args.synth_dir)
        started = time.perf_counter()
        status = _run_stage(stage.executable(), args.cwd)
        seconds = time.perf_counter() - started
        entry: dict[str, Any] = {
            "name": stage.name,
            "seconds": round(seconds, 1),
            "frames_rendered": _frames(args.synth_dir) - before,
            "command": stage.command,
        }
        report["stages"].append(entry)
        if status != 0:
            report["failed"] = {"stage": stage.name, "exit_status": status}
            break
        entry.update(_inner_seconds(stage, args.work))
        _tally(report)
        emit_quietly(report, args.out)
    else:
        report["complete"] = True
        report["result"] = _result(args.work)
    _tally(report)
    return report


def _run_stage(command: list[str], cwd: Path) -> int:
    """Runs one stage's command and returns its exit status. It runs in a process group of
    its own, which is ended whole (the command, its batch loader's and its renderers'
    processes) when this process is interrupted or terminated (`timeout`, as on a device
    machine): a stage left running would go on writing into the folders that `--resume`
    runs it again in."""
    with subprocess.Popen(command, cwd=cwd, start_new_session=True) as child:
        try:
            return child.wait()
        except BaseException:
            with contextlib.suppress(ProcessLookupError):  # the group may have ended
                os.killpg(child.pid, signal.SIGTERM)
                try:
                    child.wait(timeout=30)
                except subprocess.TimeoutExpired:
                    os.killpg(child.pid, signal.SIGKILL)
            raise


def _terminated(signum: int, frame: object) -> None:
    """SIGTERM as an exception, so that the stage running is ended with this process."""
    raise SystemExit(128 + signum)


def _tally(report: dict[str, Any]) -> None:
    total = sum(s["seconds"] for s in report["stages"])
    report["total_seconds"] = round(total, 1)
    # a smoke run's time says nothing of the recipe's, nor a run cut short of the whole
    whole = report["complete"] and not report["smoke"]
    report["within_limit"] = total <= LIMIT_S if whole else None


def emit_quietly(report: dict[str, Any], out: Path | None) -> None:
    """The report so far into `out` (nothing printed: the last one is)."""
    if out is not None:
        tmp = out.with_name(out.name + ".part")
        tmp.write_text(json.dumps(report, indent=2) + "\n", encoding="utf-8")
        os.replace(tmp, out)


def _git(*args: str) -> str | None:
    try:
        out = subprocess.run(
            ["git", *args],
            cwd=Path(__file__).resolve().parents[1],
            capture_output=True,
            text=True,
            check=True,
            timeout=10,
        )
    except (OSError, subprocess.SubprocessError):
        return None
    return out.stdout.strip() or None


def _previous(parser: argparse.ArgumentParser, args: argparse.Namespace) -> dict[str, Any]:
    """The report of the run `--resume` goes on from: the one in `--out`, of the same
    `--work` and kind (smoke or not), not complete."""
    if args.out is None or not args.out.is_file():
        parser.error("--resume goes on from the report in --out: give the run's --out")
    try:
        previous = json.loads(args.out.read_text(encoding="utf-8"))
    except (OSError, ValueError) as exc:
        parser.error(f"--out {args.out}: not a readable report ({exc})")
    if not isinstance(previous, dict) or not isinstance(previous.get("stages"), list):
        parser.error(f"--out {args.out}: not a report of this benchmark")
    if previous.get("complete"):
        parser.error(f"--out {args.out}: that run is complete; nothing to resume")
    if previous.get("recipe", "shipped") != args.recipe:  # reports before --recipe: shipped
        parser.error(
            f"--out {args.out} is a run of the {previous.get('recipe', 'shipped')} recipe: "
            "give its --recipe to resume it"
        )
    if previous.get("work") != shown_path(args.work) or previous.get("smoke") != args.smoke:
        parser.error(
            f"--out {args.out} is a run in {previous.get('work')} (smoke: "
            f"{previous.get('smoke')}): give its --work (and --smoke) to resume it"
        )
    commands = {s.name: s.command for s in stages(args)}
    finished = previous["stages"][:-1] if "failed" in previous else previous["stages"]
    for done in finished:  # the failed stage may be given other settings: it runs again
        if done.get("command") != commands.get(done.get("name")):
            parser.error(
                f"--out {args.out}: its {done.get('name')} stage ran other settings than these "
                f"({' '.join(map(str, done.get('command') or []))}): give the same to resume it"
            )
    return previous


def main(argv: Sequence[str] | None = None) -> int:
    """Runs the pipeline; prints the JSON (and writes it with --out); 1 where a stage failed."""
    parser = argparse.ArgumentParser(
        description=__doc__.split("\n\n")[0], formatter_class=DefaultsHelpFormatter
    )
    parser.add_argument(
        "--work", type=Path, default=Path("runs/bench-training"), help="the runs' folder"
    )
    parser.add_argument(
        "--synth-dir", type=Path, default=None, help="rendered frames (default: WORK/synth)"
    )
    parser.add_argument(
        "--data-root", type=Path, default=Path("../shared/data"), help="the real data"
    )
    parser.add_argument("--no-real", action="store_true", help="no real data (as --smoke may)")
    parser.add_argument("--threads", type=positive_int, default=2, help="as `companion train`'s")
    parser.add_argument(
        "--workers", type=positive_int, default=2, help="processes rendering frames"
    )
    parser.add_argument(
        "--loader-workers", type=int, default=1, help="the network's batch loader's processes"
    )
    parser.add_argument("--precision", choices=("fp32", "bf16"), default="fp32")
    parser.add_argument("--device", type=training_device, default="cpu", help="cpu, cuda, cuda:N")
    parser.add_argument(
        "--recipe",
        choices=tuple(TIME_LIMIT_MIN),
        default="shipped",
        help="shipped: the pipeline the package ships; fast: one sized to the issue's 90 "
        "minutes (`FAST`)",
    )
    parser.add_argument(
        "--time-limit-min",
        type=positive_float,
        default=None,
        help="the network's own limit (default: the shipped run's 86, or 50 for fast)",
    )
    parser.add_argument(
        "--train-size",
        type=size_wxh,
        default=None,
        help="the network's training size (default: 384x288, or the run size for fast)",
    )
    parser.add_argument("--run-size", type=size_wxh, default=(288, 224))
    parser.add_argument("--search-size", type=size_wxh, default=(512, 384))
    parser.add_argument("--smoke", action="store_true", help="a handful of frames: the chain only")
    parser.add_argument("--overwrite", action="store_true", help="run into a WORK that has runs")
    parser.add_argument(
        "--resume",
        action="store_true",
        help="go on from the report in --out of a run cut short (or failed), given the same "
        "settings",
    )
    parser.add_argument("--out", type=Path, default=None, help="also write the JSON here")
    args = parser.parse_args(argv)
    if args.out is not None:
        args.out.parent.mkdir(parents=True, exist_ok=True)
    check_out(parser, args.out)
    if args.synth_dir is None:
        args.synth_dir = args.work / "synth"
    if args.time_limit_min is None:
        args.time_limit_min = TIME_LIMIT_MIN[args.recipe]
    if args.train_size is None:  # the shipped network was trained larger than it runs
        args.train_size = args.run_size if args.recipe == "fast" else (384, 288)
    args.cwd = Path.cwd()
    previous = _previous(parser, args) if args.resume else None
    earlier = [args.work / d for stage in stages(args) for d in stage.writes]
    if previous is None and any(d.exists() for d in earlier) and not args.overwrite:
        parser.error(f"--work {args.work} holds runs of an earlier benchmark: --overwrite")
    handler = signal.signal(signal.SIGTERM, _terminated)
    try:
        report = run(args, previous)
    finally:
        signal.signal(signal.SIGTERM, handler)
    emit(report, args.out)
    return 0 if report["complete"] else 1


if __name__ == "__main__":
    sys.exit(main())
