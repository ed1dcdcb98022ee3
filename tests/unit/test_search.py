"""The detector's search pass: the network at another input size (the same graph, resized),
the card's `search` block, when `detect` runs it, and what it finds; the train command's
`--search`."""

from __future__ import annotations

import json
import shutil
from pathlib import Path
from typing import Any

import cv2
import numpy as np
import pytest

from companion.cli import main
from companion.config import DetectorConfig
from companion.messages import Detection
from companion.vision import detector as det_mod
from companion.vision.detector import (
    HelipadDetector,
    ModelCard,
    ModelCardError,
    ModelLoadError,
    SearchSpec,
)
from companion.vision.metrics import box_iou
from tests.unit.detector_helpers import card, empty_heads, place, write_constant_model

SHIPPED = det_mod.shipped_model_path()
SEARCH = {"width": 512, "height": 384, "trigger_threshold": 0.705}


def _shipped_with_search(tmp_path: Path, **search: Any) -> Path:
    """A copy of the shipped model and refiner whose card names a search pass."""
    tmp_path.mkdir(parents=True, exist_ok=True)
    for name in ("helipad.onnx", "helipad-box.onnx", "helipad-box.json"):
        shutil.copy(SHIPPED.with_name(name), tmp_path / name)
    data = json.loads(SHIPPED.with_suffix(".json").read_text(encoding="utf-8"))
    data["search"] = {**SEARCH, **search}
    (tmp_path / "helipad.json").write_text(json.dumps(data), encoding="utf-8")
    return tmp_path / "helipad.onnx"


def _scene(index: int) -> Any:
    from companion.vision.training.synth import synthetic_scene

    return synthetic_scene("val", index)


# --- the card -------------------------------------------------------------------------------


def test_a_cards_search_block_is_read() -> None:
    data = card()
    assert ModelCard.from_dict(data).search is None
    data["search"] = {"width": 128, "height": 96, "trigger_threshold": 0.6}
    assert ModelCard.from_dict(data).search == SearchSpec(128, 96, 0.6, 1.0)
    data["search"]["score_scale"] = 0.9
    assert ModelCard.from_dict(data).search == SearchSpec(128, 96, 0.6, 0.9)


@pytest.mark.parametrize(
    ("search", "message"),
    [
        (5, "search: must be an object"),
        ({"height": 96, "trigger_threshold": 0.5}, "search.width"),
        ({"width": 128, "height": 96.0, "trigger_threshold": 0.5}, "search.height"),
        ({"width": 100, "height": 96, "trigger_threshold": 0.5}, "largest stride, 32"),
        ({"width": 128, "height": 96}, "search.trigger_threshold"),
        ({"width": 128, "height": 96, "trigger_threshold": 1.0}, "search.trigger_threshold"),
        ({"width": 128, "height": 96, "trigger_threshold": 0.5, "score_scale": 0}, "score_scale"),
        ({"width": 128, "height": 96, "trigger_threshold": 0.5, "score_scale": 1.2}, "score_sc"),
    ],
)
def test_a_bad_search_block_names_its_key(search: Any, message: str) -> None:
    data = card()
    data["search"] = search
    with pytest.raises(ModelCardError, match=message):
        ModelCard.from_dict(data)


# --- the network at another input size ------------------------------------------------------


def test_the_network_at_another_size_is_the_export_at_that_size(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    """The graph resized in memory gives the outputs of the same weights exported at that
    size by the training code (a different path: torch's import and export)."""
    pytest.importorskip("torch", reason="exporting a model needs the [train] extra")
    from companion.vision.training.export import resize_onnx

    resize_onnx(SHIPPED, tmp_path / "r.onnx", 512, 384)
    resized = HelipadDetector(SHIPPED, input_size_px=(512, 384), refine_boxes=False)
    exported = HelipadDetector(tmp_path / "r.onnx", refine_boxes=False)
    assert resized.input_size_px == exported.input_size_px == (512, 384)
    image = _scene(3).image_bgr
    blob, _ = resized.preprocess(image)
    assert blob.shape == (1, 3, 384, 512)
    got, want = resized.run_raw(blob), exported.run_raw(exported.preprocess(image)[0])
    assert [v.shape for v in got.values()] == [(1, 12, 12, 16), (1, 12, 24, 32), (1, 12, 48, 64)]
    for name in want:
        np.testing.assert_allclose(got[name], want[name], atol=2e-4)
    assert resized.detect(image) == exported.detect(image)
    # and at the card's own size it is the model as shipped: its graph is not rewritten

    def no_resize(*args: Any) -> bytes:
        raise AssertionError("the graph was resized to its own size")

    monkeypatch.setattr(det_mod, "resized_graph", no_resize)
    HelipadDetector(SHIPPED, input_size_px=(288, 224), refine_boxes=False).close()
    with pytest.raises(AssertionError, match="resized"):
        HelipadDetector(SHIPPED, input_size_px=(256, 192), refine_boxes=False)


def test_a_graph_that_fixes_its_size_is_refused(tmp_path: Path) -> None:
    pytest.importorskip("onnx", reason="building a test model needs the onnx package")
    heads = empty_heads()
    place(heads, "head_s16", 1, 2, 1, (40.0, 24.0, 20.0, 10.0), 0.95)
    path = write_constant_model(tmp_path, heads)  # constant outputs of the 64x64 grids
    with pytest.raises(ModelLoadError, match="fixes its size"):
        HelipadDetector(path, input_size_px=(128, 96))
    with pytest.raises(ValueError, match="multiples of the stride 32"):
        HelipadDetector(path, input_size_px=(100, 64))
    with pytest.raises(ModelLoadError, match="not a readable ONNX model"):
        det_mod.resized_graph(path.with_suffix(".json"), "images", 128, 96)
    with pytest.raises(ModelLoadError, match="no 4-d input 'pixels'"):
        det_mod.resized_graph(path, "pixels", 128, 96)


# --- when the search pass runs, and what it finds -------------------------------------------


def test_the_search_pass_finds_small_pads_the_first_pass_misses(tmp_path: Path) -> None:
    """Validation frames with a pad of 25 to 37 px across in the 640x480 frame (11 to 17 px
    in the first pass's 288x224 input): the first pass scores no box over the trigger; the
    search pass boxes the pad over the threshold."""
    path = _shipped_with_search(tmp_path)
    det = HelipadDetector(path)
    plain = HelipadDetector(path, search=False)
    assert det.search == SearchSpec(512, 384, 0.705) and plain.search is None
    assert det.score_threshold == plain.score_threshold
    for k, index in enumerate((17, 173, 330)):
        scene = _scene(index)
        truth = np.array([scene.bbox])
        assert 20 < max(truth[0, 2] - truth[0, 0], truth[0, 3] - truth[0, 1]) < 40
        before = plain.detect(scene.image_bgr)
        assert not [d for d in before if box_iou(np.array(d.bbox), truth)[0] >= 0.5]
        found = det.detect(scene.image_bgr)
        assert det.searches == k + 1 and plain.searches == 0
        assert found and box_iou(np.array(found[0].bbox), truth)[0] >= 0.5, index
        assert found[0].score >= det.score_threshold


def test_the_search_pass_runs_only_where_the_first_pass_finds_no_pad(tmp_path: Path) -> None:
    path = _shipped_with_search(tmp_path)
    det = HelipadDetector(path)
    plain = HelipadDetector(path, search=False)
    big = _scene(2)  # a pad the first pass finds
    assert big.bbox is not None
    assert plain.detect(big.image_bgr)[0].score >= SEARCH["trigger_threshold"]
    assert det.detect(big.image_bgr) == plain.detect(big.image_bgr)
    assert det.searches == 0
    blank = np.full((480, 640, 3), 128, np.uint8)
    assert det.detect(blank) == [] and det.searches == 1
    # a trigger over every score the first pass can give: the search always runs
    always = HelipadDetector(_shipped_with_search(tmp_path, trigger_threshold=0.9999))
    always.detect(big.image_bgr)
    assert always.searches == 1


@pytest.mark.parametrize("scale", [1.0, 0.9])
def test_an_ap_floor_and_the_operating_threshold_search_the_same_frames(
    tmp_path: Path, scale: float
) -> None:
    """The detector at a floor (for an AP) searches where the operating one does, and its
    detections from the operating threshold up are the operating detector's: the AP is of
    the detector that runs (with the search pass's scores scaled too)."""
    path = _shipped_with_search(tmp_path, score_scale=scale)
    det = HelipadDetector(path)
    floor = HelipadDetector(path, score_threshold=0.001, max_detections=100)
    high = HelipadDetector(path, score_threshold=0.9)  # over the trigger
    for index in (0, 1, 2, 5, 17, 56, 173):
        image = _scene(index).image_bgr
        want = det.detect(image)
        got = [d for d in floor.detect(image) if d.score >= det.score_threshold]
        high.detect(image)
        assert floor.searches == det.searches == high.searches
        assert len(got) == len(want), index
        for a, b in zip(got, want, strict=True):
            np.testing.assert_allclose(a.bbox, b.bbox, atol=1e-3)
            assert a.score == pytest.approx(b.score, abs=1e-5)
    assert 0 < det.searches < 7


def test_the_search_setting(tmp_path: Path) -> None:
    path = _shipped_with_search(tmp_path)
    assert HelipadDetector.from_config(DetectorConfig(model_path=path)).search is not None
    off = HelipadDetector.from_config(DetectorConfig(model_path=path, search=False))
    assert off.search is None
    # the network's own scores (no verifier): the trigger is for verified scores, no search
    assert HelipadDetector(path, refine_boxes=False).search is None


def test_the_search_pass_scores_are_scaled(tmp_path: Path) -> None:
    image = _scene(173).image_bgr
    # a floor no halved score falls under (at 0.001 a search box at 0.0015 was lost)
    floor = {"score_threshold": 1e-9, "max_detections": 100}
    full = HelipadDetector(_shipped_with_search(tmp_path / "a"), **floor).detect(image)
    half = HelipadDetector(_shipped_with_search(tmp_path / "b", score_scale=0.5), **floor)
    got = half.detect(image)
    assert half.searches == 1 and len(got) > 1
    first_pass = HelipadDetector(_shipped_with_search(tmp_path / "c"), search=False, **floor)
    plain = first_pass.detect(image)

    def among(d: Detection, dets: list[Detection], scale: float | None = None) -> bool:
        return any(
            p.bbox == d.bbox
            and (scale is None or d.score == pytest.approx(p.score * scale, rel=1e-3))
            for p in dets
        )

    # each box is one of the first pass's as it was or a search box halved (which of them
    # the NMS of the two passes' boxes keeps may change: a box a halved search box no longer
    # beats can keep another out)
    assert all(among(g, full, 1.0) or among(g, plain, 1.0) or among(g, full, 0.5) for g in got)
    assert all(among(g, plain, 1.0) for g in got if among(g, plain))  # first-pass ones kept
    assert among(got[0], full, 0.5) and not among(got[0], plain)  # the pad, searched
    assert sum(among(g, full, 0.5) for g in got) > 1


# --- companion train --search ---------------------------------------------------------------


def test_companion_train_gives_a_model_a_search_pass(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    pytest.importorskip("onnx", reason="building a test model needs the onnx package")
    heads = empty_heads()
    place(heads, "head_s16", 1, 2, 1, (40.0, 24.0, 20.0, 10.0), 0.95)
    model = write_constant_model(tmp_path, heads)
    val = tmp_path / "val"
    (val / "images").mkdir(parents=True)
    (val / "labels").mkdir()
    cv2.imwrite(str(val / "images" / "a.jpg"), np.full((96, 128, 3), 90, np.uint8))
    (val / "labels" / "a.txt").write_text("0 0.625 0.333 0.3125 0.208\n")
    common = ["--val", str(val), "--no-real", "--synthetic-val", "0", "--pad-free-val", "0"]
    common += ["--synth-dir", str(tmp_path / "synth")]
    args = ["train", "--rethreshold", str(model), *common]

    def read() -> dict[str, Any]:
        return dict(json.loads(model.with_suffix(".json").read_text()))

    before = read()["operating_threshold"]
    assert main([*args, "--search", "128x96"]) == 0
    # the trigger is the first pass's threshold, and follows it as it is chosen again: a frame
    # with no detection reported is searched (one between the two would be neither)
    after = read()["operating_threshold"]
    assert after != before
    block = {"width": 128, "height": 96, "trigger_threshold": after, "score_scale": 1.0}
    assert read()["search"] == block
    assert read()["metrics"]["rethreshold"]["search_trigger"] == {
        "previous": before,
        "now": after,
        "rule": "tied to the operating threshold",
    }
    assert main([*args, "--search", "160x128", "--search-score-scale", "0.9"]) == 0
    block.update(width=160, height=128, score_scale=0.9)  # the trigger stays
    assert read()["search"] == block
    assert main([*args, "--search", "160x128", "--search-trigger", "0.8"]) == 0
    assert read()["search"] == {**block, "trigger_threshold": 0.8}  # the scale stays
    assert read()["metrics"]["rethreshold"]["search_trigger"]["rule"] == "its own, kept"
    capsys.readouterr()
    # a trigger of its own under the threshold: kept, and the dead band between them said
    assert main([*args, "--search", "160x128", "--search-trigger", "0.01"]) == 0
    assert read()["search"]["trigger_threshold"] == 0.01
    assert "is neither reported nor searched" in capsys.readouterr().err
    assert main([*args, "--search", "160x128", "--search-trigger", "0.8"]) == 0
    assert main([*args, "--search", "100x96"]) == 2  # not a multiple of 32
    assert main([*args, "--search", "160x128", "--search-trigger", "1.5"]) == 2
    assert read()["search"]["trigger_threshold"] == 0.8  # nothing written
    # refused before any validation frame is rendered (the card refused them, after)
    assert "--search-trigger 1.5: must be in (0, 1)" in capsys.readouterr().err
    assert main([*args, "--search", "160x128", "--search-score-scale", "0"]) == 2
    assert "--search-score-scale 0: must be in (0, 1]" in capsys.readouterr().err
    assert main([*args, "--search-trigger", "0.8"]) == 2
    assert main([*args, "--search-score-scale", "0.8"]) == 2
    assert main([*args, "--search", "160x128", "--search-score-scale", "1.5"]) == 2
    assert main(["train", "--search", "128x96", *common]) == 2  # no --rethreshold MODEL.onnx
    assert main([*args, "--search", "off"]) == 0
    assert "search" not in read()
