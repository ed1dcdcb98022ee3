"""The command line: config check, localize, demo."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from companion.cli import main
from companion.estimation.frames import CameraMounting, rotation_from_euler_zyx
from companion.estimation.localize import localize
from companion.sim.pad_geometry import random_view
from companion.vision.camera import CameraModel
from tests.conftest import REPO


def _lines(text: str) -> list[dict[str, object]]:
    return [json.loads(line) for line in text.splitlines() if line.strip()]


def test_version_through_python_m() -> None:
    out = subprocess.run(
        [sys.executable, "-m", "companion", "--version"], capture_output=True, text=True, check=True
    )
    assert out.stdout.startswith("companion ")


def test_config_check_prints_the_effective_config(capsys: pytest.CaptureFixture[str]) -> None:
    path = REPO / "config" / "paper-prototype.toml"
    assert main(["config", "check", str(path), "--set", "logging.level=DEBUG"]) == 0
    cfg = json.loads(capsys.readouterr().out)
    assert cfg["pad"]["diameter_m"] == 0.362
    assert cfg["logging"]["level"] == "DEBUG"


def test_config_check_takes_one_file(capsys: pytest.CaptureFixture[str]) -> None:
    # FILE and --config naming two files: --config was silently not checked
    paper = REPO / "config" / "paper-prototype.toml"
    default = REPO / "config" / "default.toml"
    assert main(["config", "check", str(paper), "--config", str(default)]) == 2
    assert "two files" in capsys.readouterr().err
    assert main(["config", "check", str(paper), "--config", str(paper)]) == 0
    assert json.loads(capsys.readouterr().out)["pad"]["diameter_m"] == 0.362
    # one file spelled two ways is one file
    roundabout = paper.parent / ".." / "config" / paper.name
    assert main(["config", "check", str(roundabout), "--config", str(paper)]) == 0
    assert json.loads(capsys.readouterr().out)["pad"]["diameter_m"] == 0.362


def test_config_check_reports_bad_settings(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    path = tmp_path / "bad.toml"
    path.write_text("[pad]\ndiameter_m = 'big'\n")
    assert main(["config", "check", str(path)]) == 2
    err = capsys.readouterr().err
    assert f"{path}: pad.diameter_m: Input should be a number, not text" in err


def test_localize_one_box_matches_the_library(
    paper_camera: CameraModel, capsys: pytest.CaptureFixture[str]
) -> None:
    args = ["localize", "--box", "280", "200", "340", "260", "--euler-deg", "2", "-3", "45"]
    assert main([*args, "--set", "pad.diameter_m=0.362"]) == 0
    (out,) = _lines(capsys.readouterr().out)
    body_to_ned = rotation_from_euler_zyx(*np.radians([45.0, -3.0, 2.0]))
    fix = localize(
        (280, 200, 340, 260),
        camera=paper_camera,
        cam_to_ned=CameraMounting().cam_to_ned(body_to_ned),
        pad_diameter_m=0.362,
    )
    assert out["ok"] is True
    np.testing.assert_allclose(out["p_ned_m"], fix.p_ned, atol=1e-5)
    np.testing.assert_allclose(out["p_body_frd_m"], body_to_ned.inv().apply(fix.p_ned), atol=1e-5)


def test_localize_jsonl_keeps_one_line_per_record(
    paper_camera: CameraModel, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    view = random_view(np.random.default_rng(0), paper_camera, 0.362)
    body_q = view.body_to_ned.as_quat(scalar_first=True).tolist()
    records = [
        {"id": "box", "bbox": list(view.bbox), "q_body_to_ned": body_q},
        {"id": "paper", "bbox": list(view.bbox), "q_body_to_ned": body_q, "method": "paper"},
        {"id": "outline", "outline": view.outline_px[::64].tolist(), "q_body_to_ned": body_q},
        {"id": "no attitude", "bbox": [1, 2, 3, 4]},
        {"id": "inverted", "bbox": [10, 10, 5, 5], "roll_deg": 0},
    ]
    path = tmp_path / "boxes.jsonl"
    # then lines that are no JSON, or that JSON refuses otherwise (a 5000-digit number, lists
    # nested 100000 deep: a traceback that lost every record after them), and a good one
    huge, deep = '{"bbox": [' + "9" * 5000 + "]}", "[" * 100_000 + "]" * 100_000
    extra = ["not json", huge, deep, json.dumps(records[0])]
    path.write_text("\n".join([*(json.dumps(r) for r in records), *extra]) + "\n")
    assert main(["localize", "--input", str(path), "--set", "pad.diameter_m=0.362"]) == 1
    out = _lines(capsys.readouterr().out)
    assert [o.get("id") for o in out] == [r["id"] for r in records] + [None] * 3 + ["box"]
    assert [o.get("line") for o in out[6:8]] == [7, 8] and not any(o["ok"] for o in out[5:8])
    assert out[8]["ok"] is True
    for o in out[:3]:
        assert o["ok"] is True
    tangent, paper, outline = (np.array(o["p_ned_m"]) for o in out[:3])
    assert np.linalg.norm(tangent - view.p_ned) / view.range_m < 0.002
    assert np.linalg.norm(outline - view.p_ned) / view.range_m < 0.002
    assert np.linalg.norm(paper - view.p_ned) / view.range_m > 0.1  # the paper's scale error
    assert out[3]["error"] == "RecordError" and "q_body_to_ned" in str(out[3]["reason"])
    assert out[4]["error"] == "InvalidInputError"
    assert out[5]["line"] == 6 and "not JSON" in str(out[5]["reason"])


def test_localize_jsonl_survives_records_no_solver_can_take(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    # One bad record is one {"ok": false} line; the records after it are still solved.
    good = {"id": "good", "bbox": [280.0, 200.0, 340.0, 260.0], "roll_deg": 0}
    records = [
        {"id": "nan roll", "bbox": [280, 200, 340, 260], "roll_deg": float("nan")},
        {"id": "huge pitch", "bbox": [280, 200, 340, 260], "pitch_deg": 1e400},
        {"id": "inf box", "bbox": [280, 200, float("inf"), 260], "roll_deg": 0},
        {"id": "one point", "outline": [[300.0, 200.0]] * 6, "roll_deg": 0},
        {"id": "a line", "outline": [[300.0 + k, 200.0] for k in range(8)], "roll_deg": 0},
        good,
    ]
    path = tmp_path / "bad.jsonl"
    path.write_text("\n".join(json.dumps(r) for r in records) + "\n")
    assert main(["localize", "--input", str(path)]) == 1
    out = _lines(capsys.readouterr().out)
    assert [o["id"] for o in out] == [r["id"] for r in records]
    assert [o["ok"] for o in out] == [False] * 5 + [True]
    assert {o["error"] for o in out[:5]} <= {"RecordError", "InvalidInputError"}


def test_localize_jsonl_line_that_is_not_utf8_is_one_bad_record(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    good = json.dumps({"bbox": [280, 200, 340, 260], "roll_deg": 0, "pitch_deg": 0, "yaw_deg": 0})
    path = tmp_path / "boxes.jsonl"
    path.write_bytes(b"\xff\xfe\x00bad\n" + good.encode() + b"\n")
    assert main(["localize", "--input", str(path)]) == 1
    out = _lines(capsys.readouterr().out)
    assert [(o["line"], o["ok"]) for o in out] == [(1, False), (2, True)]


def test_localize_missing_input(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["localize", "--input", str(tmp_path / "none.jsonl")]) == 2
    assert "cannot read" in capsys.readouterr().err


def test_localize_refuses_an_attitude_flag_that_input_records_would_override(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    path = tmp_path / "boxes.jsonl"
    path.write_text(json.dumps({"bbox": [280, 200, 340, 260], "yaw_deg": 0}) + "\n")
    for flag in (["--euler-deg", "0", "30", "0"], ["--quaternion", "1", "0", "0", "0"]):
        assert main(["localize", "--input", str(path), *flag]) == 2
        assert "go with --box" in capsys.readouterr().err
    assert main(["localize", "--input", str(path)]) == 0


def test_demo_shows_the_papers_scale_error_and_our_fix(capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["demo", "--frames", "30", "--json"]) == 0
    summary = json.loads(capsys.readouterr().out)
    methods = summary["methods"]
    assert summary["frames_with_pad_in_view"] == 30
    # the descent as run (the JSON left the heights and the seed out)
    assert (summary["start_height_m"], summary["end_height_m"], summary["seed"]) == (12, 1.5, 7)
    assert all(m["solved"] == 30 for m in methods.values())
    assert methods["tangent"]["median_error_pct_of_range"] < 2.0
    assert methods["outline"]["median_error_pct_of_range"] < 1.0
    assert methods["paper"]["median_error_pct_of_range"] > 20.0
    assert methods["paper"]["median_error_pct_of_range"] == pytest.approx(
        methods["corners"]["median_error_pct_of_range"], abs=1e-3
    )


def test_demo_is_a_descent(capsys: pytest.CaptureFixture[str]) -> None:
    # 1 m -> 5 m ran, and printed itself as a "simulated descent 1 m -> 5 m"
    args = ["demo", "--start-height-m", "1", "--end-height-m", "5"]
    assert main(args) == 2
    assert "--end-height-m 5 is above --start-height-m 1" in capsys.readouterr().err
    assert main(["demo", "--frames", "3", "--start-height-m", "3", "--end-height-m", "3"]) == 0
    capsys.readouterr()
    # a start under the default end: a hover there, not a refusal of a default not typed
    assert main(["demo", "--frames", "3", "--start-height-m", "1", "--json"]) == 0
    assert json.loads(capsys.readouterr().out)["end_height_m"] == 1


def test_demo_follows_the_localization_settings(capsys: pytest.CaptureFixture[str]) -> None:
    # the descent ends 1.5 m over the pad: a 1 m plausibility limit refuses every fix
    args = ["demo", "--frames", "10", "--json", "--set", "localization.max_range_m=1"]
    assert main(args) == 0
    methods = json.loads(capsys.readouterr().out)["methods"]
    assert all(m["solved"] == 0 and m["failed"] == 10 for m in methods.values())
    # the paper's corner distance set to the box's diagonal: its scale error goes
    args = [
        "demo",
        "--frames",
        "10",
        "--json",
        "--set",
        "localization.paper_corner_distance_m=1.41421356",
    ]
    assert main(args) == 0
    paper = json.loads(capsys.readouterr().out)["methods"]["paper"]
    assert paper["median_error_pct_of_range"] < 20.0
    assert main([a for a in args if a != "--json"]) == 0
    assert "corners lie 1.41421 m apart (the setting)" in capsys.readouterr().out


@pytest.mark.parametrize(
    "option",
    [
        ["demo", "--noise-px", "-1"],
        ["demo", "--noise-px", "nan"],
        ["demo", "--frames", "-3"],
        ["demo", "--seed", "-1"],
        ["demo", "--start-height-m", "inf"],
        ["imu", "stream", "--emulate", "--print-hz", "0"],
        ["imu", "stream", "--emulate", "--seconds", "nan"],
        ["imu", "calibrate", "--emulate", "--still-s", "inf"],
        ["imu", "stream", "--emulate", "--seed", "-1"],
    ],
)
def test_bad_numbers_are_refused_by_name(
    option: list[str], capsys: pytest.CaptureFixture[str]
) -> None:
    with pytest.raises(SystemExit) as info:
        main(option)
    assert info.value.code == 2
    assert f"argument {option[-2]}" in capsys.readouterr().err


def test_demo_json_stays_json_when_no_method_solves(capsys: pytest.CaptureFixture[str]) -> None:
    # 10 cm over a 1 m pad: never in view, so no error figures (null, not NaN: JSON has none)
    args = ["demo", "--frames", "3", "--start-height-m", "0.1", "--end-height-m", "0.1"]
    assert main([*args, "--json"]) == 0
    summary = json.loads(capsys.readouterr().out, parse_constant=pytest.fail)
    assert summary["frames_with_pad_in_view"] == 0
    assert all(m["median_error_pct_of_range"] is None for m in summary["methods"].values())
    assert main(args) == 0
    assert "tangent        0         -" in capsys.readouterr().out


def test_logging_settings_are_applied(capsys: pytest.CaptureFixture[str]) -> None:
    import logging

    try:
        args = ["config", "check", "--set", "logging.format=json", "--set", "logging.level=DEBUG"]
        assert main(args) == 0
        logging.getLogger("companion.test").debug("hello %s", "there")
        err = capsys.readouterr().err.strip().splitlines()
        entry = json.loads(err[-1])
        assert entry["level"] == "DEBUG" and entry["message"] == "hello there"
    finally:
        main(["config", "check"])
        capsys.readouterr()


@pytest.mark.parametrize("command", ["train", "train-refiner"])
def test_a_missing_train_extra_is_said_and_a_broken_import_of_ours_is_not_called_that(
    command: str, monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture[str]
) -> None:
    # every ImportError was "needs the [train] extra", a bug in our own imports too
    import builtins
    import sys

    real_import = builtins.__import__
    missing = {"name": "torch"}

    def importing(name: str, *args: Any, **kwargs: Any) -> Any:
        if name.startswith("companion.vision.training"):
            raise ModuleNotFoundError(f"No module named {missing['name']!r}", name=missing["name"])
        return real_import(name, *args, **kwargs)

    for mod in [m for m in sys.modules if m.startswith("companion.vision.training")]:
        monkeypatch.delitem(sys.modules, mod)
    monkeypatch.setattr(builtins, "__import__", importing)
    assert main([command]) == 2
    assert f"companion {command} needs the [train] extra" in capsys.readouterr().err
    missing["name"] = "companion.vision.training.loss"
    with pytest.raises(ModuleNotFoundError, match=r"companion\.vision\.training\.loss"):
        main([command])


def test_a_broken_pipe_that_is_not_the_output_is_no_quiet_141(
    monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture[str]
) -> None:
    # any BrokenPipeError (a socket's, a subprocess's) was taken for `| head` going away
    from companion.commands import demo_cmd

    def broken(args: Any) -> int:
        raise BrokenPipeError(32, "Broken pipe (a helper process)")

    monkeypatch.setattr(demo_cmd, "run", broken)
    with pytest.raises(BrokenPipeError, match="a helper process"):
        main(["demo"])


def test_a_long_commands_error_from_inside_a_library_keeps_its_traceback(
    capsys: pytest.CaptureFixture[str],
) -> None:
    # a numpy broadcast error hours into training was one line, as bad input is
    from companion.commands.errors import raised_by_us, report
    from companion.config import load_config

    try:
        np.ones(2) + np.ones(3)
    except ValueError as exc:
        from_numpy = exc
    try:
        load_config(None, ["no_such_section.key=1"])
    except ValueError as exc:
        from_us = exc
    assert not raised_by_us(from_numpy) and raised_by_us(from_us)
    try:
        Path("/nonexistent/folder/x").write_text("")
    except OSError as exc:  # the environment's, raised inside pathlib: one line, no traceback
        assert raised_by_us(exc)
    report("train", from_numpy)
    err = capsys.readouterr().err
    assert "Traceback" in err and err.endswith(f"companion train: {from_numpy}\n")
    report("train", from_us)
    assert capsys.readouterr().err == f"companion train: {from_us}\n"
