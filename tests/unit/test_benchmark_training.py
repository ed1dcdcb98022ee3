"""The training benchmark (`benchmarks/training.py`): the shipped pipeline's stages, run as
the command line runs them, on a handful of frames (`--smoke`), timed and resumable."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from companion.vision.detector import HelipadDetector, shipped_model_path
from tests.unit.benchmark_helpers import load_benchmark

pytest.importorskip("torch", reason="training needs the [train] extra")
pytest.importorskip("onnxslim", reason="export needs the [train] extra")

training = load_benchmark("training")

STAGES = ["render", "network", "resize", "search", "member_1", "member_2", "merge"]


def test_a_flag_of_the_recipe_is_replaced_in_place_and_new_ones_follow() -> None:
    recipe = ["--epochs", "40", "--batch", "16"]
    assert training._with(recipe, ["--batch", "2", "--synthetic", "6"]) == [
        *("--epochs", "40", "--batch", "2", "--synthetic", "6")
    ]
    assert training._with(recipe, []) == recipe


def test_the_network_stage_trains_what_the_shipped_card_says_was_trained() -> None:
    """The benchmark times the shipped recipe, not one of its own: the flags it gives are the
    shipped network's settings as its card records them."""
    card = json.loads(shipped_model_path().with_suffix(".json").read_text())
    config = card["training"]["config"]
    given = dict(zip(training.NETWORK[::2], training.NETWORK[1::2], strict=True))
    assert given["--cfg"] == config["cfg"]
    for flag, key in (("--epochs", "epochs"), ("--batch", "batch"), ("--patience", "patience")):
        assert int(given[flag]) == config[key]
    assert int(given["--seed"]) == config["seed"]
    assert float(given["--lr"]) == config["lr"]
    assert float(given["--iou-ratio"]) == config["loss"]["iou_ratio"]
    defaults = _defaults()
    assert defaults["train_size"] == (config["width"], config["height"])
    assert defaults["time_limit_min"] * 60 == config["time_limit_s"]
    assert defaults["run_size"] == (card["input"]["width"], card["input"]["height"])
    assert defaults["search_size"] == (card["search"]["width"], card["search"]["height"])
    assert card["search"]["score_scale"] == 0.8  # as the search stage gives it


def _defaults(*argv: str) -> dict[str, object]:
    """The benchmark's settings when given only `argv` (its parser's defaults, seen where
    `main` hands them to `run`)."""
    seen: dict[str, object] = {}

    def capture(args: object, previous: object = None) -> dict[str, object]:
        seen.update(vars(args))
        raise SystemExit(0)

    monkeypatch = pytest.MonkeyPatch()
    monkeypatch.setattr(training, "run", capture)
    try:
        with pytest.raises(SystemExit):
            training.main(["--work", "/nonexistent/bench", *argv])
    finally:
        monkeypatch.undo()
    return seen


def test_the_fast_recipe_trains_at_the_run_size_for_50_minutes_on_one_series_of_frames() -> None:
    """`--recipe fast` is sized to the 90 minutes: the network trained where it runs, and
    every stage reading the frames the network's own stage reads (none rendered for the
    threshold or the refiner alone), but the member, whose thresholds ship, choosing them
    on the shipped pipeline's 10,000 pad-free frames."""
    import argparse

    defaults = _defaults("--recipe", "fast")
    assert defaults["time_limit_min"] == 50.0
    assert defaults["train_size"] == defaults["run_size"] == (288, 224)
    assert _defaults("--recipe", "fast", "--time-limit-min", "40")["time_limit_min"] == 40.0
    args = argparse.Namespace(**defaults)
    args.synth_dir, args.cwd = Path("/nonexistent/synth"), Path.cwd()
    fast = training.stages(args)
    assert [s.name for s in fast] == ["render", "network", "search", "member"]
    counts = {"train": 3000, "train_free": 1500, "train_hard": 1000, "val": 400}
    # the thresholds that ship, the member's, on the shipped pipeline's pad-free frames
    assert training.render_counts([s.command for s in fast[1:]]) == {**counts, "val_free": 10000}
    network = fast[1].command
    assert network[network.index("--size") + 1] == "288x224"
    assert network[network.index("--time-limit-min") + 1] == "50"
    # what the network, its threshold and the member read, each by its own parser
    for stage, series, free in zip(
        fast[1:], (counts, {"val": 400}, counts), (3000, 3000, 10000), strict=True
    ):
        assert training.render_counts([stage.command]) == {**series, "val_free": free}


def test_the_pipeline_runs_every_stage_into_a_linked_ensemble_and_resumes(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    work, out = tmp_path / "work", tmp_path / "training.json"
    args = ["--smoke", "--no-real", "--workers", "1", "--work", str(work), "--out", str(out)]
    assert training.main(args) == 0
    report = json.loads(out.read_text())
    assert report == json.loads(capsys.readouterr().out)
    assert report["complete"] and report["smoke"] and "failed" not in report
    assert [s["name"] for s in report["stages"]] == STAGES
    assert all(s["seconds"] > 0 for s in report["stages"])
    assert report["total_seconds"] == pytest.approx(sum(s["seconds"] for s in report["stages"]))
    assert report["within_limit"] is None  # a smoke run's time says nothing of the recipe's
    # every frame in the render stage, what the stages read, and none after it
    render, network = report["stages"][:2]
    assert report["frames_stored_before"] == 0
    assert render["frames_rendered"] == 6 + 2 + 1 + 3 + 3  # --smoke's train, free, hard, val
    assert all(s["frames_rendered"] == 0 for s in report["stages"][1:])
    assert network["epochs"] == 1 and network["training_seconds"] > 0
    assert all(s["training_seconds"] > 0 for s in report["stages"] if "member" in s["name"])
    # the result is the pipeline the package ships: the network, its search pass, and the
    # two members' ensemble verifying its boxes, both thresholds chosen
    model = work / "model" / "helipad.onnx"
    det = HelipadDetector(model)
    assert det.verifies and det.score_threshold == report["result"]["operating_threshold"]
    assert det.input_size_px == (288, 224)
    card = json.loads(model.with_suffix(".json").read_text())
    assert (card["search"]["width"], card["search"]["height"]) == (512, 384)
    assert card["search"]["trigger_threshold"] == card["operating_threshold"]  # tied
    refiner = json.loads((work / "model" / "helipad-box.json").read_text())
    detectors = [m["verifier"]["detector"] for m in refiner["ensemble"]["members"]]
    assert detectors == [
        str(work / "member_1" / "helipad.onnx"),
        str(work / "member_2" / "helipad.onnx"),
    ]
    det.detect(np.full((480, 640, 3), 128, np.uint8))
    # a run cut short after its network goes on from its report, the network kept: the
    # later stages run again over what they had written (as one cut short in them would)
    short = {**report, "complete": False, "stages": report["stages"][:2]}
    del short["result"]
    out.write_text(json.dumps(short))
    network = (work / "network" / "model.onnx").read_bytes()
    assert training.main([*args, "--resume"]) == 0
    resumed = json.loads(out.read_text())
    assert resumed["complete"] and [s["name"] for s in resumed["stages"]] == STAGES
    assert resumed["stages"][:2] == report["stages"][:2]
    assert (work / "network" / "model.onnx").read_bytes() == network
    assert resumed["resumed"][0]["after"] == ["network", "render"]
    assert resumed["resumed"][0]["machine"]["cpus_usable"] >= 1
    assert HelipadDetector(model).verifies
    capsys.readouterr()
    # a complete run has nothing to resume; other settings than its stages ran are refused
    with pytest.raises(SystemExit):
        training.main([*args, "--resume"])
    assert "that run is complete" in capsys.readouterr().err
    out.write_text(json.dumps(short))
    with pytest.raises(SystemExit):
        training.main([*args, "--resume", "--threads", "1"])
    assert "its network stage ran other settings" in capsys.readouterr().err
    # without --resume, the runs of an earlier benchmark are not overwritten unasked
    with pytest.raises(SystemExit):
        training.main(args)
    assert "holds runs of an earlier benchmark: --overwrite" in capsys.readouterr().err


def test_a_failed_stage_ends_the_run_with_its_status(
    tmp_path: Path, capfd: pytest.CaptureFixture[str]
) -> None:
    """A stage the command refuses (no real data where the run needs it) stops the run, and
    the report says which, with what was measured before it."""
    work, out = tmp_path / "work", tmp_path / "training.json"
    args = ["--smoke", "--data-root", str(tmp_path / "none"), "--work", str(work)]
    assert training.main([*args, "--out", str(out)]) == 1
    report = json.loads(out.read_text())
    assert report["failed"] == {"stage": "network", "exit_status": 2}
    assert [s["name"] for s in report["stages"]] == ["render", "network"]
    assert not report["complete"]
    assert report["within_limit"] is None
    assert f"--data-root {tmp_path / 'none'}: no such folder" in capfd.readouterr().err


def _processes_naming(text: str) -> list[int]:
    """The live processes whose command line holds `text`."""
    found = []
    for proc in Path("/proc").iterdir():
        try:
            if proc.name.isdigit() and text in (proc / "cmdline").read_bytes().decode(
                errors="replace"
            ):
                found.append(int(proc.name))
        except OSError:  # ended while read
            continue
    return found


@pytest.mark.skipif(not Path("/proc").is_dir(), reason="reads the processes from /proc")
def test_a_terminated_run_ends_the_stage_it_was_running(tmp_path: Path) -> None:
    """`timeout` (SIGTERM) ends the benchmark and its stage's whole process group: a stage
    left running would go on writing where `--resume` runs it again."""
    import signal
    import subprocess
    import sys
    import time

    work = tmp_path / "work"
    script = Path(training.__file__)
    args = ["--smoke", "--no-real", "--workers", "1", "--work", str(work)]
    bench = subprocess.Popen([sys.executable, str(script), *args], stdout=subprocess.DEVNULL)
    deadline = time.monotonic() + 60
    while not [p for p in _processes_naming(str(work)) if p != bench.pid]:
        assert bench.poll() is None and time.monotonic() < deadline, "no stage started"
        time.sleep(0.05)
    bench.send_signal(signal.SIGTERM)
    assert bench.wait(timeout=60) == 128 + signal.SIGTERM
    deadline = time.monotonic() + 10
    while _processes_naming(str(work)):  # the group's processes are reaped by now
        assert time.monotonic() < deadline, _processes_naming(str(work))
        time.sleep(0.1)


def test_the_fast_recipe_runs_into_one_member_linked_to_the_network_with_its_search_pass(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    work, out = tmp_path / "work", tmp_path / "training.json"
    args = ["--recipe", "fast", "--smoke", "--no-real", "--workers", "1"]
    assert training.main([*args, "--work", str(work), "--out", str(out)]) == 0
    report = json.loads(out.read_text())
    assert report["complete"] and report["recipe"] == "fast"
    assert [s["name"] for s in report["stages"]] == ["render", "network", "search", "member"]
    assert all(s["frames_rendered"] == 0 for s in report["stages"][1:])
    assert report["stages"][3]["training_seconds"] > 0
    model = work / "model" / "helipad.onnx"
    det = HelipadDetector(model)
    assert det.verifies and det.score_threshold == report["result"]["operating_threshold"]
    assert det.input_size_px == (288, 224)
    network = json.loads((work / "network" / "model.json").read_text())
    assert (network["input"]["width"], network["input"]["height"]) == (288, 224)
    card = json.loads(model.with_suffix(".json").read_text())
    assert (card["search"]["width"], card["search"]["height"]) == (512, 384)
    # one member, mined on the candidates of both passes of the detector it verifies
    refiner = json.loads((work / "model" / "helipad-box.json").read_text())
    assert "ensemble" not in refiner
    assert refiner["verifier"]["detector"] == str(model)
    assert refiner["verifier"]["search_size_px"] == [512, 384]
    assert refiner["passes"] == 1
    det.detect(np.full((480, 640, 3), 128, np.uint8))
    capsys.readouterr()
    # a fast run is not resumed as a shipped one (nor the other way round)
    short = {**report, "complete": False, "stages": report["stages"][:2]}
    out.write_text(json.dumps(short))
    with pytest.raises(SystemExit):  # the same settings but the recipe
        training.main([*args[2:], "--work", str(work), "--out", str(out), "--resume"])
    assert "is a run of the fast recipe: give its --recipe" in capsys.readouterr().err
