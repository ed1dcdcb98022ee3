"""Box refiners merged into one (`companion.vision.training.ensemble`), and
`companion train-refiner --merge`."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import numpy as np
import onnx
import pytest

from companion.vision import detector as det_mod
from companion.vision.box_refiner import BoxRefiner
from companion.vision.detector import HelipadDetector
from companion.vision.training.ensemble import ENSEMBLE_RULE, EnsembleError, merge_refiners
from tests.unit.detector_helpers import SIZE, refiner_card, write_constant_refiner

VERIFIER = {"output": "pad_probability"}
BOXES = [(20.0, 30.0, 40.0, 50.0), (150.0, 30.0, 170.0, 50.0), (90.0, 30.0, 110.0, 50.0)]


def _image() -> np.ndarray:
    img = np.zeros((100, 200, 3), np.uint8)
    img[:, 100:] = 255
    return img


@pytest.mark.parametrize("half", [True, False])
def test_the_ensemble_gives_the_mean_of_its_members(tmp_path: Path, half: bool) -> None:
    a = write_constant_refiner(tmp_path, (0.02, -0.04, 0.06, 0.0), "a", probability=(1.0, 0.0))
    b = write_constant_refiner(tmp_path, (0.0, 0.04, -0.02, 0.1), "b", probability=(-0.5, 0.6))
    card = merge_refiners([a, b], tmp_path / "ab.onnx", half=half)
    img = _image()
    offsets = {}
    probs = {}
    for name in ("a", "b", "ab"):
        offsets[name], probs[name] = BoxRefiner(tmp_path / f"{name}.onnx").run(img, BOXES)
    # crop means 0, 1 and 0.5: a gives 0, 1, 0.5 and b 0.6, 0.1, 0.35
    np.testing.assert_allclose(probs["ab"], [0.3, 0.55, 0.425], atol=0.02)
    tol = 1e-3 if half else 1e-6  # float16 weights: three significant digits
    np.testing.assert_allclose(probs["ab"], (probs["a"] + probs["b"]) / 2, atol=tol)
    np.testing.assert_allclose(offsets["ab"], (offsets["a"] + offsets["b"]) / 2, atol=tol)
    np.testing.assert_allclose(offsets["ab"][0], [0.01, 0.0, 0.02, 0.05], atol=tol)
    ensemble = card["ensemble"]
    assert ensemble["rule"] == ENSEMBLE_RULE
    assert ensemble["weights"] == ("float16" if half else "float32")
    assert [m["model"] for m in ensemble["members"]] == ["a.onnx", "b.onnx"]
    assert all(len(m["sha256"]) == 64 for m in ensemble["members"])
    assert json.loads((tmp_path / "ab.json").read_text()) == card
    assert BoxRefiner(tmp_path / "ab.onnx").verifies


def test_float16_weights_take_half_the_bytes(tmp_path: Path) -> None:
    """Two refiners of the trained shape (random weights) merged: the file of one member,
    the mean of their outputs."""
    torch = pytest.importorskip("torch", reason="building the network needs the [train] extra")
    from companion.vision.training.box_refiner import build_refiner, export_refiner

    members = []
    for seed in (0, 1):
        torch.manual_seed(seed)
        net = build_refiner(width=8, size_px=SIZE, verify=True).eval()
        card = refiner_card(verifier=VERIFIER)
        members.append(export_refiner(net, tmp_path / f"m{seed}.onnx", card))
    one = members[0]
    merge_refiners(members, tmp_path / "twice.onnx")
    size, merged_size = one.stat().st_size, (tmp_path / "twice.onnx").stat().st_size
    assert 0.9 * size < merged_size < 1.1 * size
    rng = np.random.default_rng(0)
    img = rng.integers(0, 255, (240, 320, 3), dtype=np.uint8)
    boxes = [(40.0, 50.0, 120.0, 130.0), (200.0, 100.0, 230.0, 125.0)]
    runs = [BoxRefiner(m).run(img, boxes) for m in members]
    want = [(a + b) / 2 for a, b in zip(*runs, strict=True)]
    got = BoxRefiner(tmp_path / "twice.onnx").run(img, boxes)
    for g, w in zip(got, want, strict=True):
        np.testing.assert_allclose(g, w, atol=2e-3)


def test_merging_refuses_what_cannot_be_averaged(tmp_path: Path) -> None:
    a = write_constant_refiner(tmp_path, (0, 0, 0, 0), "a", probability=(1.0, 0.0))
    with pytest.raises(EnsembleError, match="two refiners or more"):
        merge_refiners([a], tmp_path / "x.onnx")
    plain = write_constant_refiner(tmp_path, (0, 0, 0, 0), "plain")
    with pytest.raises(EnsembleError, match=r"plain\.onnx: does not verify"):
        merge_refiners([a, plain], tmp_path / "x.onnx")
    wide = write_constant_refiner(tmp_path, (0, 0, 0, 0), "wide", probability=(1.0, 0.0))
    card = refiner_card(verifier=VERIFIER)
    card["input"]["context"] = 3.0
    (tmp_path / "wide.json").write_text(json.dumps(card), encoding="utf-8")
    with pytest.raises(EnsembleError, match="`input` differs"):
        merge_refiners([a, wide], tmp_path / "x.onnx")
    shipped = det_mod.shipped_model_path().parent / "helipad-box.onnx"  # opset 17, a's 18
    for src in (shipped, shipped.with_suffix(".json")):
        shutil.copyfile(src, tmp_path / f"s{src.suffix}")
    card = json.loads((tmp_path / "s.json").read_text())
    for key in ("input", "output"):  # as a's, so that only the opsets differ
        card[key] = json.loads((tmp_path / "a.json").read_text())[key]
    (tmp_path / "s.json").write_text(json.dumps(card), encoding="utf-8")
    with pytest.raises(EnsembleError, match="opsets differ"):
        merge_refiners([a, tmp_path / "s.onnx"], tmp_path / "x.onnx")
    shutil.copyfile(a, tmp_path / "copy.onnx")
    shutil.copyfile(a.with_suffix(".json"), tmp_path / "copy.json")
    with pytest.raises(EnsembleError, match=r"copy\.onnx: the same refiner as .*a\.onnx"):
        merge_refiners([a, tmp_path / "copy.onnx"], tmp_path / "x.onnx")
    assert not (tmp_path / "x.onnx").exists()


def test_train_refiner_merge_validates_links_and_rethresholds(
    tmp_path: Path, capsys: pytest.CaptureFixture[str], monkeypatch: pytest.MonkeyPatch
) -> None:
    """`--merge` trains nothing: the ensemble of the shipped refiner with another of its
    shape (its weights nudged; the refiner itself twice is refused) is validated (its passes
    and box limit), exported beside a detector, linked, and the detector's threshold chosen
    again, as a trained refiner would be."""
    pytest.importorskip("torch", reason="the train-refiner command needs the [train] extra")
    from companion.cli import main
    from companion.vision.training import box_refiner as br
    from tests.unit.test_box_refiner import _pad_free_folder, _tiny_folder

    shipped = det_mod.shipped_model_path()
    card = json.loads(shipped.with_suffix(".json").read_text())
    if "box_refiner" not in card:
        pytest.skip("the shipped model's card names no box refiner")
    data = _tiny_folder(tmp_path / "data")
    free = _pad_free_folder(tmp_path / "free", 3)
    models = tmp_path / "models"
    models.mkdir()
    for src in (shipped, shipped.with_suffix(".json")):
        shutil.copyfile(src, models / src.name.replace("helipad", "det"))
    card.pop("box_refiner")
    card["operating_threshold"] = 0.5
    (models / "det.json").write_text(json.dumps(card), encoding="utf-8")
    ref = shipped.parent / "helipad-box.onnx"
    copy = tmp_path / "copy.onnx"
    graph = onnx.load(str(ref))
    first = graph.graph.initializer[0]
    first.CopyFrom(
        onnx.numpy_helper.from_array(onnx.numpy_helper.to_array(first) * 0.99, first.name)
    )
    onnx.save(graph, str(copy))
    shutil.copyfile(ref.with_suffix(".json"), copy.with_suffix(".json"))
    shutil.copyfile(ref, tmp_path / "same.onnx")  # the graph again, its card other
    ref_card = json.loads(ref.with_suffix(".json").read_text())
    (tmp_path / "same.json").write_text(json.dumps({**ref_card, "passes": 2}), encoding="utf-8")
    assert main(["train-refiner", "--merge", str(ref), "--merge", str(tmp_path / "same.onnx")]) == 2
    assert "the same refiner as" in capsys.readouterr().err
    assert main(["train-refiner", "--merge", str(ref), "--merge", str(ref)]) == 2
    assert "the same refiner as" in capsys.readouterr().err
    args = ["train-refiner", "--merge", str(ref), "--merge", str(copy), "--val", str(data)]
    args += ["--val", str(free), "--no-real", "--synthetic-val", "0", "--pad-free-val", "0"]
    args += ["--out", str(tmp_path / "run"), "--export", str(models / "box.onnx")]
    args += ["--link", str(models / "det.onnx"), "--synth-dir", str(tmp_path / "synth")]
    assert main([*args, "--max-passes", "0"]) == 2
    assert "max_passes must be 1..3" in capsys.readouterr().err
    # validation's rule asks for every pass it scores; the cap keeps one
    monkeypatch.setattr(br, "choose_passes", lambda by_passes: len(by_passes))
    assert main([*args, "--max-passes", "1"]) == 0, capsys.readouterr().err
    printed = json.loads(capsys.readouterr().out)
    assert set(printed["validation"]["median_iou_by_passes"]) == {"1", "2", "3"}
    assert printed["passes"] == 1
    assert printed["validation"]["passes_rule"].endswith(", at most 1")
    assert [m["model"] for m in printed["ensemble"]["members"]] == ["helipad-box.onnx", "copy.onnx"]
    assert "training" not in printed
    assert set(printed["validation"]["by_source"]) == {"data"}
    assert printed["validation"]["verifier"]["pad_free_images"] == 3
    assert json.loads((models / "box.json").read_text()) == printed
    linked = json.loads((models / "det.json").read_text())
    assert linked["box_refiner"]["model"] == "box.onnx"
    assert linked["metrics"]["rethreshold"]["previous_threshold"] == 0.5
    det = HelipadDetector(models / "det.onnx")
    assert det.verifies and det.score_threshold == linked["operating_threshold"]
    assert not (tmp_path / "synth").exists()  # nothing rendered
    # linked, then the thresholds not chosen: said, so that the half-updated card is known

    def no_threshold(*args: object, **kwargs: object) -> None:
        raise ValueError("no pad-free frame to choose it on")

    from companion.vision.training import evaluate

    monkeypatch.setattr(evaluate, "rethreshold_model", no_threshold)
    again = [a if a != str(tmp_path / "run") else str(tmp_path / "run2") for a in args]
    again = [a if a != str(models / "box.onnx") else str(models / "box2.onnx") for a in again]
    assert main([*again, "--max-passes", "1"]) == 2
    err = capsys.readouterr().err
    assert f"{models / 'det.onnx'} is linked to {models / 'box2.onnx'}, but its thresholds" in err
    assert "companion train-refiner: no pad-free frame to choose it on" in err
    assert main(["train-refiner", "--merge", str(ref), "--no-verify"]) == 2
    assert "--merge takes verifying refiners" in capsys.readouterr().err
    assert main(["train-refiner", "--merge", str(ref), "--synthetic-val", "0"]) == 2
    assert "two refiners or more" in capsys.readouterr().err
    # a training flag is refused with --merge, not ignored: before anything is rendered
    two = ["train-refiner", "--merge", str(ref), "--merge", str(ref), "--no-real"]
    two += ["--synth-dir", str(tmp_path / "synth3"), "--out", str(tmp_path / "run3")]
    assert main([*two, "--precision", "bf16"]) == 2
    err = capsys.readouterr().err
    assert "--merge trains nothing, so --precision would be ignored: drop it" in err, err
    assert main([*two, "--device", "cuda"]) == 2  # a GPU named or not, it would train nothing
    err = capsys.readouterr().err
    assert "--merge trains nothing, so --device would be ignored: drop it" in err, err
    assert main([*two, "--epochs", "3", "--crop-norm", "--train", str(tmp_path)]) == 2
    err = capsys.readouterr().err
    assert "so --train, --epochs, --crop-norm would be ignored: drop them" in err, err
    assert not (tmp_path / "synth3").exists() and not (tmp_path / "run3").exists()


def test_train_refiner_merge_refuses_unusable_paths_before_any_work(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    """An --export over the run's own refiner (a SameFileError after the merge), a missing
    member (noticed after the frames were rendered) and a --link in another folder than
    --export (refused after the export files were written): one line, status 2, before any
    frame is rendered and before anything is written."""
    pytest.importorskip("torch", reason="the train-refiner command needs the [train] extra")
    from companion.cli import main

    a = write_constant_refiner(tmp_path, (0, 0, 0, 0), "a", probability=(0.0, 0.6))
    b = write_constant_refiner(tmp_path, (0, 0, 0, 0), "b", probability=(0.0, 0.7))
    models = tmp_path / "models"
    models.mkdir()
    shipped = det_mod.shipped_model_path()
    shutil.copyfile(shipped, models / "det.onnx")
    card = json.loads(shipped.with_suffix(".json").read_text())
    card.pop("box_refiner", None)
    (models / "det.json").write_text(json.dumps(card), encoding="utf-8")
    run = tmp_path / "run"
    args = ["train-refiner", "--merge", str(a), "--merge", str(b), "--no-real"]
    args += ["--synthetic-val", "1", "--pad-free-val", "0", "--workers", "1"]
    args += ["--synth-dir", str(tmp_path / "synth"), "--out", str(run)]
    for extra, message in (
        (["--export", str(run / "box-refiner.onnx")], "would overwrite"),
        (["--merge", str(tmp_path / "none.onnx")], f"--merge {tmp_path / 'none.onnx'}: no such"),
        (
            [
                "--export",
                str(tmp_path / "elsewhere" / "box.onnx"),
                "--link",
                str(models / "det.onnx"),
            ],
            "must lie in the folder of --link",
        ),
    ):
        assert main([*args, *extra]) == 2
        err = capsys.readouterr().err
        assert message in err and len(err.strip().splitlines()) == 1, err
    assert not (tmp_path / "synth").exists() and not run.exists()
    assert not (tmp_path / "elsewhere").exists()
    assert "box_refiner" not in json.loads((models / "det.json").read_text())
