"""Choosing an exported model's operating threshold again with the runtime (no torch): on a
model whose heads are constant, so that every frame's detections are known."""

from __future__ import annotations

import json
import logging
import math
import subprocess
import sys
from pathlib import Path
from typing import Any

import cv2
import numpy as np
import pytest

from companion.cli import main
from companion.vision.detector import HelipadDetector
from tests.unit.detector_helpers import (
    empty_heads,
    place,
    write_constant_model,
    write_constant_refiner,
)

# For a 128x96 frame (letterboxed into the 64x64 input at scale 0.5, 8 px of padding above)
# the model finds the same two boxes in every frame: this one, scoring 0.95**2 ...
PAD_BOX = (60.0, 22.0, 100.0, 42.0)
PAD_SCORE = 0.95**2
# ... and a small one scoring 0.3.


@pytest.fixture()
def model(tmp_path: Path) -> Path:
    pytest.importorskip("onnx", reason="building a test model needs the onnx package")
    heads = empty_heads()
    place(heads, "head_s16", 1, 2, 1, (40.0, 24.0, 20.0, 10.0), 0.95)
    place(heads, "head_s8", 0, 1, 1, (12.0, 12.0, 6.0, 5.0), math.sqrt(0.3))
    (tmp_path / "model").mkdir()
    return write_constant_model(tmp_path / "model", heads)


def _folder(root: Path, n: int, *, labelled: bool) -> Path:
    """A YOLO folder of `n` 128x96 frames, labelled with PAD_BOX, or without label files (the
    way footage of a site without the pad is given)."""
    (root / "images").mkdir(parents=True)
    x1, y1, x2, y2 = PAD_BOX
    for i in range(n):
        cv2.imwrite(str(root / "images" / f"f{i}.jpg"), np.full((96, 128, 3), 90, np.uint8))
        if labelled:
            (root / "labels").mkdir(exist_ok=True)
            cx, cy, w, h = (x1 + x2) / 256, (y1 + y2) / 192, (x2 - x1) / 128, (y2 - y1) / 96
            (root / "labels" / f"f{i}.txt").write_text(f"0 {cx} {cy} {w} {h}\n")
    return root


def test_the_threshold_rises_above_the_pad_free_frames_false_positives(
    model: Path, tmp_path: Path
) -> None:
    from companion.vision.training.evaluate import rethreshold_model

    val = _folder(tmp_path / "val", 3, labelled=True)
    site = _folder(tmp_path / "site", 2, labelled=False)
    card = rethreshold_model(model, val_dirs=[val, site], data_root=None)
    assert card == json.loads(model.with_suffix(".json").read_text())
    # 2 pad-free frames: none of their false positives may pass, so above the pad's own
    # score (the site shows it unlabelled), on the card's 0.001 grid
    assert card["operating_threshold"] == math.ceil((PAD_SCORE + 1e-4) * 1000) / 1000
    assert card["metrics"]["rethreshold"]["previous_threshold"] == 0.5
    assert card["metrics"]["rethreshold"]["highest_pad_free_scores"] == [0.9025, 0.9025, 0.3, 0.3]
    assert "0 of the false positives on the 2 pad-free" in card["metrics"]["threshold_rule"]
    assert card["datasets"]["val"]["by_folder"] == {
        "val": {"frames": 3, "pad_free": 0, "rendered": False},
        "site": {"frames": 2, "pad_free": 2, "rendered": False},
    }
    validation = card["metrics"]["validation"]
    assert validation["val/site"]["false_positives_at_threshold"] == 0
    assert validation["val/val"]["recall_at_threshold"] == 0.0
    assert validation["val/val"]["map50"] == pytest.approx(1.0)
    # the runtime takes the new threshold from the card
    det = HelipadDetector(model)
    assert det.score_threshold == card["operating_threshold"]
    assert det.detect(np.full((96, 128, 3), 90, np.uint8)) == []
    # with labelled frames only, the F1-best threshold: the pad passes, the small box not
    card = rethreshold_model(model, val_dirs=[val], data_root=None)
    assert 0.3 < card["operating_threshold"] <= PAD_SCORE
    assert card["metrics"]["validation"]["val/val"]["recall_at_threshold"] == 1.0
    with pytest.raises(ValueError, match="no validation images"):
        rethreshold_model(
            model, val_dirs=[_folder(tmp_path / "empty", 0, labelled=False)], data_root=None
        )


def test_a_verifying_refiner_gets_both_thresholds(model: Path, tmp_path: Path) -> None:
    """With a refiner that verifies every box at 0.64, the verified scores are 0.76 (the pad)
    and 0.438 (the small box): the card's threshold goes above the pad-free frames' 0.76,
    the one for the network alone above their 0.9025; a plain refiner drops the latter."""
    from companion.vision.training.evaluate import rethreshold_model

    write_constant_refiner(model.parent, (0, 0, 0, 0), probability=(0.0, 0.64))
    card_path = model.with_suffix(".json")
    data = json.loads(card_path.read_text())
    data["box_refiner"] = {"model": "box.onnx"}
    card_path.write_text(json.dumps(data), encoding="utf-8")
    val = _folder(tmp_path / "val", 3, labelled=True)
    site = _folder(tmp_path / "site", 2, labelled=False)
    card = rethreshold_model(model, val_dirs=[val, site], data_root=None)
    verified = math.sqrt(PAD_SCORE * 0.64)
    assert card["operating_threshold"] == math.ceil((verified + 1e-4) * 1000) / 1000
    unrefined = math.ceil((PAD_SCORE + 1e-4) * 1000) / 1000
    assert card["box_refiner"] == {"model": "box.onnx", "operating_threshold_unrefined": unrefined}
    raw = card["metrics"]["rethreshold"]["unrefined"]
    assert raw["operating_threshold"] == unrefined
    assert raw["highest_pad_free_scores"] == [0.9025, 0.9025, 0.3, 0.3]
    assert card["metrics"]["rethreshold"]["highest_pad_free_scores"][0] == round(verified, 4)
    assert HelipadDetector(model).score_threshold == card["operating_threshold"]
    assert HelipadDetector(model, refine_boxes=False).score_threshold == unrefined
    write_constant_refiner(model.parent, (0, 0, 0, 0))  # no longer verifies
    card = rethreshold_model(model, val_dirs=[val, site], data_root=None)
    assert card["box_refiner"] == {"model": "box.onnx"} and card["operating_threshold"] == unrefined


def test_companion_train_rethresholds_a_model_without_training(
    model: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    val = _folder(tmp_path / "val", 3, labelled=True)
    site = _folder(tmp_path / "site", 2, labelled=False)
    out = tmp_path / "out" / "tuned.onnx"
    args = ["train", "--rethreshold", str(model), "--val", str(val), "--val", str(site)]
    args += ["--no-real", "--synthetic-val", "0", "--pad-free-val", "0", "--export", str(out)]
    args += ["--synth-dir", str(tmp_path / "synth")]
    assert main(args) == 0
    threshold = json.loads(capsys.readouterr().out)["operating_threshold"]
    assert threshold > PAD_SCORE
    # the copy is tuned, the original untouched; nothing rendered
    assert json.loads(out.with_suffix(".json").read_text())["operating_threshold"] == threshold
    assert json.loads(model.with_suffix(".json").read_text())["operating_threshold"] == 0.5
    assert out.read_bytes() == model.read_bytes()
    assert not (tmp_path / "synth").exists()
    missing = ["train", "--rethreshold", str(tmp_path / "nothing.onnx"), "--no-real"]
    assert main([*missing, "--synth-dir", str(tmp_path / "synth")]) == 2
    assert "nothing.onnx: no such run or model" in capsys.readouterr().err
    # the resize the threshold is chosen at goes into the card, the runtime's default then
    assert json.loads(out.with_suffix(".json").read_text())["input"]["resize"] == "linear"
    assert main([*args, "--letterbox-resize", "area_fast"]) == 0
    capsys.readouterr()
    assert json.loads(out.with_suffix(".json").read_text())["input"]["resize"] == "area_fast"
    assert HelipadDetector(out).resize == "area_fast"
    run_dir = ["train", "--rethreshold", str(tmp_path), "--letterbox-resize", "area", "--no-real"]
    assert main([*run_dir, "--synth-dir", str(tmp_path / "synth")]) == 2
    assert "--letterbox-resize needs" in capsys.readouterr().err


def test_the_false_positive_confidence_reaches_the_card(
    model: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    val = _folder(tmp_path / "val", 3, labelled=True)
    site = _folder(tmp_path / "site", 2, labelled=False)
    args = ["train", "--rethreshold", str(model), "--val", str(val), "--val", str(site)]
    args += ["--no-real", "--synthetic-val", "0", "--pad-free-val", "0"]
    args += ["--synth-dir", str(tmp_path / "synth")]
    card_path = model.with_suffix(".json")
    assert main(args) == 0
    card = json.loads(card_path.read_text())
    assert card["metrics"]["rethreshold"]["fp_confidence"] == 0.95
    assert (
        "with confidence 0.95: 0 of the false positives on the 2"
        in (card["metrics"]["threshold_rule"])
    )
    assert main([*args, "--fp-confidence", "0.9", "--fp-per-1000", "2"]) == 0
    card = json.loads(card_path.read_text())
    assert (
        "at most 2 false positive(s) per 1000 new pad-free frames with confidence 0.9:"
        in (card["metrics"]["threshold_rule"])
    )
    assert (
        card["metrics"]["rethreshold"]["fp_confidence"],
        card["metrics"]["rethreshold"]["fp_per_1000"],
    ) == (0.9, 2.0)
    assert main([*args, "--fp-confidence", "0"]) == 0  # the expected-rate rule
    card = json.loads(card_path.read_text())
    assert card["metrics"]["rethreshold"]["fp_confidence"] is None
    assert "at most 1 expected false positive(s)" in card["metrics"]["threshold_rule"]
    capsys.readouterr()
    for bad in ("1", "-0.5", "x", "1e-400", "-0"):
        with pytest.raises(SystemExit):
            main([*args, "--fp-confidence", bad])
        assert "--fp-confidence: must be a number in (0, 1), or 0" in capsys.readouterr().err


def test_a_rendered_folder_is_synthetic_and_a_folder_given_twice_counts_once(
    model: Path, tmp_path: Path, caplog: pytest.LogCaptureFixture
) -> None:
    """A folder given twice (a --val folder that is also the rendered one) failed after the
    whole pass (zip() argument 2 is shorter than argument 1), and wrote no card."""
    from companion.vision.training.evaluate import rethreshold_model
    from companion.vision.training.synth import STAMP_NAME

    own = _folder(tmp_path / "mine", 3, labelled=True)
    stored = _folder(tmp_path / "synth" / "val", 2, labelled=False)
    for i, image in enumerate(sorted((stored / "images").iterdir())):
        image.rename(image.with_name(f"val_{i:06d}.jpg"))  # as render_split names its frames
    (stored / STAMP_NAME).write_text("3\n")
    card = rethreshold_model(model, val_dirs=[own, stored, own], data_root=None)
    assert "given twice" in caplog.text
    assert card["datasets"]["val"]["by_folder"] == {
        "mine": {"frames": 3, "pad_free": 0, "rendered": False},
        "val": {"frames": 2, "pad_free": 2, "rendered": True, "renderer": 3},
    }
    assert card["datasets"]["val"]["synthetic_pad_free"] == 2
    assert card["datasets"]["val"]["own"] == 3
    assert set(card["metrics"]["validation"]) == {"val/mine", "val/val"}
    assert card["metrics"]["rethreshold"]["val_dirs"] == [str(own), str(stored)]


def test_folders_of_one_name_both_count(model: Path, tmp_path: Path) -> None:
    from companion.vision.training.evaluate import rethreshold_model

    a = _folder(tmp_path / "a" / "val", 3, labelled=True)
    b = _folder(tmp_path / "b" / "val", 2, labelled=False)
    card = rethreshold_model(model, val_dirs=[a, b], data_root=None)
    assert "on the 2 pad-free validation frames" in card["metrics"]["threshold_rule"]
    assert card["operating_threshold"] > PAD_SCORE
    # each by the tail of its path that tells them apart (it was "val/" and the whole path)
    assert set(card["metrics"]["validation"]) == {"val/a/val", "val/b/val"}
    assert card["datasets"]["val"]["own"] == 5 and card["datasets"]["val"]["synthetic"] == 0


def test_bad_models_are_refused_before_anything_is_rendered(
    model: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    val = _folder(tmp_path / "val", 2, labelled=True)
    common = ["--val", str(val), "--no-real", "--synth-dir", str(tmp_path / "synth")]
    bare = tmp_path / "bare.onnx"
    bare.write_bytes(model.read_bytes())  # no card beside it
    out = tmp_path / "out" / "m.onnx"
    assert main(["train", "--rethreshold", str(bare), *common, "--export", str(out)]) == 2
    assert "no model card" in capsys.readouterr().err
    assert not (tmp_path / "synth").exists() and not out.exists()
    # --export naming the model itself tunes it in place
    same = ["--synthetic-val", "0", "--pad-free-val", "0", "--export", str(model)]
    assert main(["train", "--rethreshold", str(model), *common, *same]) == 0
    assert json.loads(model.with_suffix(".json").read_text())["metrics"]["rethreshold"]


def test_rethresholding_a_model_does_not_import_torch(model: Path, tmp_path: Path) -> None:
    val = _folder(tmp_path / "val", 2, labelled=True)
    site = _folder(tmp_path / "site", 1, labelled=False)
    code = (
        "import sys\n"
        "from companion.cli import main\n"
        f"rc = main(['train', '--rethreshold', {str(model)!r}, '--val', {str(val)!r},"
        f" '--val', {str(site)!r}, '--no-real', '--synthetic-val', '0', '--pad-free-val', '0'])\n"
        "assert rc == 0, rc\n"
        "loaded = sorted(m for m in ('torch', 'onnx') if m in sys.modules)\n"
        "assert not loaded, loaded\n"
    )
    done = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True)
    assert done.returncode == 0, done.stderr
    assert json.loads(model.with_suffix(".json").read_text())["operating_threshold"] > PAD_SCORE


def test_the_confidence_reaches_the_threshold_choice(
    model: Path, tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    """`rethreshold_model` hands its confidence to `choose_threshold` for both thresholds, and
    refuses a bad one before it scores a frame."""
    from companion.vision.training import evaluate

    val = _folder(tmp_path / "val", 2, labelled=True)
    seen: list[float | None] = []
    choose = evaluate.choose_threshold

    def spy(*args: Any, **kwargs: Any) -> float:
        seen.append(kwargs["confidence"])
        return choose(*args, **kwargs)

    monkeypatch.setattr(evaluate, "choose_threshold", spy)
    evaluate.rethreshold_model(model, val_dirs=[val], data_root=None, fp_confidence=0.8)
    assert seen == [0.8]  # this model's card names no refiner: one threshold
    write_constant_refiner(model.parent, (0, 0, 0, 0), probability=(0.0, 0.64))
    card_path = model.with_suffix(".json")
    data = json.loads(card_path.read_text())
    data["box_refiner"] = {"model": "box.onnx"}
    card_path.write_text(json.dumps(data), encoding="utf-8")
    evaluate.rethreshold_model(model, val_dirs=[val], data_root=None, fp_confidence=None)
    assert seen == [0.8, None, None]  # the verified threshold and the network's own
    monkeypatch.setattr(evaluate, "_validation_runs", lambda *a: pytest.fail("frames scored"))
    with pytest.raises(ValueError, match="confidence"):
        evaluate.rethreshold_model(model, val_dirs=[val], data_root=None, fp_confidence=1.5)


def test_too_few_pad_free_frames_for_the_confidence_are_warned_of(
    model: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    """`--pad-free-val 0` on 2 pad-free frames: the card's rule states a confidence of 0.001
    against the 0.95 asked; a line on stderr says so (nothing did)."""
    val = _folder(tmp_path / "val", 3, labelled=True)
    site = _folder(tmp_path / "site", 2, labelled=False)
    args = ["train", "--rethreshold", str(model), "--val", str(val), "--val", str(site)]
    args += ["--no-real", "--synthetic-val", "0", "--pad-free-val", "0"]
    assert main(args) == 0
    err = capsys.readouterr().err
    # the site's folder, images/ alone, is told of as what it is
    assert f"{site}: no labels/ folder, so its images (2) are taken as pad-free" in err
    warned = [line for line in err.splitlines() if "pad-free validation frames" in line]
    assert len(warned) == 1, warned
    assert "only 2 pad-free validation frames" in warned[0]
    assert "confidence 0.001, not the 0.95 asked (2995 frames or more reach it)" in warned[0]
    assert main([*args, "--fp-confidence", "0"]) == 0  # the expected-rate rule: nothing to say
    assert "pad-free validation frames" not in capsys.readouterr().err


def test_the_confidence_shortfall_is_where_the_frames_are_too_few() -> None:
    from companion.vision.training.threshold import confidence_shortfall, threshold_rule

    assert confidence_shortfall(1.0, 2995) is None  # the fewest that reach 0.95 at 1 / 1000
    short = confidence_shortfall(1.0, 2994)
    assert short is not None and "confidence 0.949, not the 0.95 asked" in short
    assert "(confidence 0.950)" in threshold_rule(1.0, 2994)  # what the card's rule rounds to
    assert "(1151 frames or more" in (confidence_shortfall(2.0, 100, 0.9) or "")
    assert confidence_shortfall(1.0, 0, None) is None
    assert confidence_shortfall(0.0, 10) is None  # no count of frames bounds a rate of 0


def test_evaluate_only_checks_the_model_and_its_card_before_rendering(
    model: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    """A missing model, or a card that is not JSON: one line naming the file, before the
    held-out frames are rendered (they were rendered, then a traceback, or a JSON error
    naming no file)."""
    common = ["--no-real", "--synthetic-test", "1", "--pad-free-test", "0", "--workers", "1"]
    common += ["--synth-dir", str(tmp_path / "synth")]
    missing = tmp_path / "missing.onnx"
    assert main(["train", "--evaluate-only", str(missing), *common]) == 2
    assert f"--evaluate-only {missing}: no such model" in capsys.readouterr().err
    model.with_suffix(".json").write_text("not json")
    assert main(["train", "--evaluate-only", str(model), *common]) == 2
    assert str(model.with_suffix(".json")) in capsys.readouterr().err
    assert not (tmp_path / "synth").exists()


def test_held_out_scores_only_the_synthetic_test_frames_asked_for(
    model: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    # --pad-free-test 0 scored the whole test_free folder, whatever an earlier run had left
    common = ["--no-real", "--synthetic-test", "1", "--workers", "1"]
    common += ["--synth-dir", str(tmp_path / "synth")]
    assert main(["train", "--evaluate-only", str(model), *common, "--pad-free-test", "1"]) == 0
    first = json.loads(capsys.readouterr().out)
    assert first["synthetic_pad_free/test_free"]["images"] == 1
    assert main(["train", "--evaluate-only", str(model), *common, "--pad-free-test", "0"]) == 0
    again = json.loads(capsys.readouterr().out)
    assert "synthetic_pad_free/test_free" not in again
    assert again["synthetic_test/test"]["images"] == 1
    # with --export: the figures go into the copy's card, the model's own left as it was
    before = model.with_suffix(".json").read_bytes()
    copy = tmp_path / "scored" / "copy.onnx"
    args = ["train", "--evaluate-only", str(model), *common, "--pad-free-test", "0"]
    assert main([*args, "--export", str(copy)]) == 0
    assert model.with_suffix(".json").read_bytes() == before
    scored = json.loads(copy.with_suffix(".json").read_text())
    assert scored["metrics"]["held_out"]["synthetic_test/test"]["images"] == 1
    assert copy.read_bytes() == model.read_bytes()


def test_a_bad_label_file_is_refused_before_any_frame_is_run(
    model: Path, tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    """The held-out scoring and the threshold's choice read every set's labels first: a bad
    file in the last set was refused only after the detector's passes over the others."""
    from companion.vision.training import evaluate
    from companion.vision.training.data import DatasetError

    passes: list[int] = []
    detect_all = evaluate._detect_all

    def counted(*args: Any) -> Any:
        passes.append(1)
        return detect_all(*args)

    monkeypatch.setattr(evaluate, "_detect_all", counted)
    good = _folder(tmp_path / "good", 2, labelled=True)
    bad = _folder(tmp_path / "bad", 2, labelled=True)
    (bad / "labels" / "f1.txt").write_text("0 0.5 0.5 0.2 0.1\n1 0.5 0.5 0.2 0.1\n")
    card = json.loads(model.with_suffix(".json").read_text())
    with pytest.raises(DatasetError, match=r"f1\.txt:2: class 1"):
        evaluate.evaluate_held_out(model, card, data_root=None, synthetic_dirs=[good, bad])
    with pytest.raises(DatasetError, match=r"f1\.txt:2: class 1"):
        evaluate.evaluate_held_out(
            model, card, data_root=None, pad_free_dirs=[bad], synthetic_dirs=[good]
        )
    with pytest.raises(DatasetError, match=r"f1\.txt:2: class 1"):
        evaluate.rethreshold_model(model, val_dirs=[good, bad], data_root=None)
    assert passes == []
    # and with the labels mended, the same calls run a pass for each set
    (bad / "labels" / "f1.txt").write_text("0 0.5 0.5 0.2 0.1\n")
    scores = evaluate.evaluate_held_out(model, card, data_root=None, synthetic_dirs=[good, bad])
    assert len(passes) == 2 and scores["synthetic_test/bad"]["images"] == 2


def test_a_card_that_is_not_a_json_object_is_named() -> None:
    from companion.vision.training.card import CardError, load_card

    with pytest.raises(CardError, match=r"x\.json: no such model card"):
        load_card(Path("/nonexistent/x.json"))


@pytest.mark.parametrize(("text", "message"), [("{", "not a readable JSON"), ("[]", "a JSON list")])
def test_a_card_that_is_not_json_is_named(tmp_path: Path, text: str, message: str) -> None:
    from companion.vision.training.card import CardError, load_card

    (tmp_path / "m.json").write_text(text)
    with pytest.raises(CardError, match=message) as error:
        load_card(tmp_path / "m.json")
    assert str(error.value).startswith(f"{tmp_path / 'm.json'}: ")


def test_rethreshold_export_paths_are_checked_before_rendering(
    model: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    val = _folder(tmp_path / "val", 1, labelled=True)
    (tmp_path / "afile").write_text("")
    args = ["train", "--rethreshold", str(model), "--val", str(val), "--no-real"]
    args += ["--synthetic-val", "1", "--pad-free-val", "0", "--synth-dir", str(tmp_path / "synth")]
    out = tmp_path / "afile" / "m.onnx"
    assert main([*args, "--export", str(out)]) == 2
    assert f"--export {out}: {tmp_path / 'afile'}: not a folder" in capsys.readouterr().err
    assert not (tmp_path / "synth").exists()


def test_the_search_trigger_help_names_the_default_it_takes(
    capsys: pytest.CaptureFixture[str],
) -> None:
    """`_set_search` keeps the card's own search trigger before its operating threshold."""
    with pytest.raises(SystemExit):
        main(["train", "--help"])
    help_text = " ".join(capsys.readouterr().out.split())
    assert "(default: the card's search trigger where it names a search pass, else" in help_text


@pytest.mark.parametrize(
    ("command", "wanted"),
    [
        (
            "train",
            [
                "--epochs EPOCHS most epochs (early stop: --patience) (default: 40)",
                "synthetic training frames (default: 5000)",
                "(default: runs/train)",
            ],
        ),
        ("train-refiner", ["crops a step (default: 128)", "(default: 10000)"]),
        ("detect", []),
    ],
)
def test_the_commands_help_gives_each_default(
    capsys: pytest.CaptureFixture[str], command: str, wanted: list[str]
) -> None:
    """An option's default follows its help where it says something and the help does not
    already give one (`companion train --help` named few of its defaults)."""
    with pytest.raises(SystemExit):
        main([command, "--help"])
    help_text = " ".join(capsys.readouterr().out.split())
    for text in wanted:
        assert text in help_text
    assert "(default: None)" not in help_text and "(default: False)" not in help_text
    assert "(default: [])" not in help_text


def test_a_tied_search_trigger_follows_the_threshold_and_says_when_it_rises(
    caplog: pytest.LogCaptureFixture,
) -> None:
    from companion.vision.training.evaluate import _tie_search_trigger

    card: dict[str, Any] = {"search": {"trigger_threshold": 0.7}}
    with caplog.at_level(logging.WARNING):
        got = _tie_search_trigger(card, 0.7, 0.75)
    assert card["search"]["trigger_threshold"] == 0.75
    assert got == {"previous": 0.7, "now": 0.75, "rule": "tied to the operating threshold"}
    assert "which the threshold was not chosen with" in caplog.text
    caplog.clear()
    with caplog.at_level(logging.WARNING):
        _tie_search_trigger(card, 0.75, 0.6)  # falling: fewer frames searched, nothing said
    assert card["search"]["trigger_threshold"] == 0.6 and not caplog.text
    assert _tie_search_trigger({"operating_threshold": 0.6}, 0.6, 0.5) is None
    # a trigger just given (no threshold before to be tied to) stays, whatever it equals
    card = {"search": {"trigger_threshold": 0.6}}
    assert _tie_search_trigger(card, None, 0.5)["rule"] == "its own, kept"  # type: ignore[index]
    assert card["search"]["trigger_threshold"] == 0.6
