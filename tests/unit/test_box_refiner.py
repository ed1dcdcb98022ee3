"""The box refiner: crop geometry, offsets, its card, the runtime with a hand-made ONNX
model, the detector's use of it, the shipped one, and a seconds-long training run."""

from __future__ import annotations

import dataclasses
import hashlib
import json
import logging
import math
import shutil
from pathlib import Path
from typing import Any

import cv2
import numpy as np
import pytest

from companion.vision import detector as det_mod
from companion.vision.box_refiner import (
    BoxRefiner,
    BoxRefinerCard,
    apply_offsets,
    crop_batch,
    crop_box,
    edge_offsets,
    frame_scale,
    verified_score,
)
from companion.vision.detector import (
    HelipadDetector,
    InferenceError,
    ModelCardError,
    ModelLoadError,
    ModelNotFoundError,
)
from companion.vision.metrics import box_iou
from tests.unit.detector_helpers import (
    SIZE,
    empty_heads,
    place,
    refiner_card,
    write_constant_model,
    write_constant_refiner,
)


def _square_image(box: tuple[float, float, float, float], shape: tuple[int, int]) -> np.ndarray:
    """A white square on black with exactly `box` as its extent (integer pixel edges)."""
    img = np.zeros((*shape, 3), np.uint8)
    x1, y1, x2, y2 = (round(v) for v in box)
    img[y1:y2, x1:x2] = 255
    return img


def _centroid_and_extent(crop: np.ndarray) -> tuple[float, float, float]:
    g = crop[..., 0].astype(np.float64)
    ys, xs = np.mgrid[: g.shape[0], : g.shape[1]]
    total = g.sum()
    return float((g * xs).sum() / total), float((g * ys).sum() / total), float(total / 255.0)


@pytest.mark.parametrize(
    ("box", "context"),
    [
        ((40, 30, 52, 42), 2.0),  # enlarged 32 / 24
        ((100, 80, 300, 280), 2.0),  # shrunk 8 / 400 < 0.5: through INTER_AREA first
        ((10, 10, 26, 18), 1.5),  # a flat box: the longer side sets the scale
    ],
)
def test_crop_centres_the_box_and_scales_it_by_the_longer_side(
    box: tuple[int, int, int, int], context: float
) -> None:
    img = _square_image(box, (480, 640))
    crop = crop_box(img, box, SIZE, context, pad=0)  # black outside, as the image
    assert crop.shape == (SIZE, SIZE, 3) and crop.dtype == np.uint8
    # pixel centres: the square of pixels x1 .. x2 - 1 is centred at (x1 + x2 - 1) / 2
    x1, y1, x2, y2 = box
    cx, cy, area = _centroid_and_extent(crop)
    s = SIZE / (max(x2 - x1, y2 - y1) * context)
    # the crop is centred on the box's centre, (x1 + x2) / 2: half a pixel right of the
    # square's pixel centres, so the square sits s / 2 left of the crop's centre
    assert cx == pytest.approx((SIZE - 1) / 2 - s / 2, abs=0.05)
    assert cy == pytest.approx((SIZE - 1) / 2 - s / 2, abs=0.05)
    assert area == pytest.approx((x2 - x1) * (y2 - y1) * s * s, rel=0.03)


def test_crop_pads_outside_the_image() -> None:
    img = np.full((100, 100, 3), 7, np.uint8)
    crop = crop_box(img, (0, 0, 20, 20), SIZE, 3.0, pad=114)
    assert crop[0, 0, 0] == 114 and crop[-1, -1, 0] == 7
    far = crop_box(img, (1000, 1000, 1200, 1200), SIZE, 2.0)
    assert (far == 114).all()


@pytest.mark.parametrize("shift", [0, 1, 2, 3, 5])
def test_a_shrunk_crop_at_the_right_and_bottom_edges_keeps_the_image_last_pixels(
    shift: int,
) -> None:
    # a 200 px box in the bottom-right corner shrinks 400 -> 32 (through 8x8 means first):
    # the crop must be that of the image with `pad` beyond its edges; cutting the region to
    # whole blocks inside the image put `pad` over up to 7 of its last columns and rows
    img = np.random.default_rng(shift).integers(0, 256, (481, 643, 3), dtype=np.uint8)
    box = (443 - shift, 281 - shift, 643 - shift, 481 - shift)
    padded = np.full((600, 800, 3), 114, np.uint8)
    padded[:481, :643] = img
    np.testing.assert_array_equal(crop_box(img, box, SIZE, 2.0), crop_box(padded, box, SIZE, 2.0))


def test_a_huge_box_pads_no_more_than_one_block_past_the_image(
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    # any finite box reaches the refiner: (-2000, -2000, 2640, 2480) padded a 4.6k x 4.5k
    # region (23 ms), (0, 0, 1e5, 1e5) would have asked for some 69 GB
    built: list[tuple[int, ...]] = []
    make_border = cv2.copyMakeBorder

    def recording(src: Any, *args: Any, **kwargs: Any) -> Any:
        out = make_border(src, *args, **kwargs)
        built.append(out.shape)
        return out

    img = np.random.default_rng(0).integers(0, 256, (481, 643, 3), dtype=np.uint8)
    padded = np.full((5000, 5000, 3), 114, np.uint8)
    padded[:481, :643] = img
    large = (-2000.0, -2000.0, 2640.0, 2480.0)
    want = crop_box(padded, large, SIZE, 2.0)  # from an image that really is that large
    monkeypatch.setattr(cv2, "copyMakeBorder", recording)
    np.testing.assert_array_equal(crop_box(img, large, SIZE, 2.0), want)
    assert crop_box(img, (0.0, 0.0, 1e5, 1e5), SIZE, 2.0).shape == (SIZE, SIZE, 3)
    k_max = 2 ** math.floor(math.log2(2.0 * 1e5 / SIZE))
    assert built and all(h <= 481 + k_max and w <= 643 + k_max for h, w, _ in built)


def test_offsets_round_trip_in_units_of_the_longer_side() -> None:
    boxes = np.array([[10.0, 20.0, 50.0, 40.0], [0.0, 0.0, 1.0, 1.0]])
    targets = np.array([[12.0, 18.0, 49.0, 44.0], [0.5, 0.0, 2.0, 1.5]])
    off = edge_offsets(boxes, targets)
    np.testing.assert_allclose(off[0], [2 / 40, -2 / 40, -1 / 40, 4 / 40])
    np.testing.assert_allclose(off[1], [0.5 / 4, 0, 1 / 4, 0.5 / 4])  # at least 4 px
    np.testing.assert_allclose(apply_offsets(boxes, off), targets)


@pytest.mark.parametrize(
    ("edit", "message"),
    [
        ({"format": "other/1"}, "format"),
        ({"input": {"name": "crops", "size_px": 4, "context": 2.0}}, "size_px"),
        ({"input": {"name": "crops", "size_px": 32, "context": 0.5}}, "context"),
        ({"input": {"name": "", "size_px": 32, "context": 2.0}}, "input.name"),
        ({"output": {}}, "output.name"),
        ({"max_box_side_px": -1}, "max_box_side_px"),
        ({"max_box_side_px": "big"}, "max_box_side_px"),
        ({"verifier": "p"}, "verifier: must be an object"),
        ({"verifier": {"output": ""}}, "verifier.output"),
        ({"verifier": {"output": "offsets"}}, "must differ from output.name"),
        ({"passes": 0}, "passes"),
        ({"passes": 2.0}, "passes"),
        ({"passes": True}, "passes"),
        ({"passes": 9}, "passes"),
    ],
)
def test_refiner_card_errors_name_the_key(edit: dict[str, Any], message: str) -> None:
    with pytest.raises(ModelCardError, match=message):
        BoxRefinerCard.from_dict(refiner_card(**edit))


def test_refiner_applies_offsets_times_the_longer_side_and_clips(tmp_path: Path) -> None:
    path = write_constant_refiner(tmp_path, (0.1, -0.05, 0.0, 0.25))
    ref = BoxRefiner(path)
    img = np.full((100, 200, 3), 50, np.uint8)
    boxes = [(20.0, 10.0, 60.0, 30.0), (150.0, 70.0, 190.0, 90.0)]
    got = ref.refine(img, boxes)
    np.testing.assert_allclose(got[0], (24.0, 8.0, 60.0, 40.0))
    np.testing.assert_allclose(got[1], (154.0, 68.0, 190.0, 99.5))  # y2 clipped at h - 0.5
    assert ref.refine(img, np.zeros((0, 4))).shape == (0, 4)


def test_refiner_leaves_boxes_over_its_limit_as_they_are(tmp_path: Path) -> None:
    path = write_constant_refiner(tmp_path, (0.1, 0.1, 0.1, 0.1), max_box_side_px=30)
    img = np.zeros((100, 100, 3), np.uint8)
    got = BoxRefiner(path).refine(img, [(10, 10, 40, 30), (10, 10, 41, 30)])
    np.testing.assert_allclose(got, [(13, 13, 43, 33), (10, 10, 41, 30)])
    none = write_constant_refiner(tmp_path, (0.1, 0.1, 0.1, 0.1), name="off", max_box_side_px=0)
    np.testing.assert_allclose(BoxRefiner(none).refine(img, [(10, 10, 40, 30)]), [(10, 10, 40, 30)])
    # the limit is for frames of at most 640 px a side (the validation frames): in a frame
    # twice as large, a pad twice as large
    big = np.zeros((960, 1280, 3), np.uint8)
    got = BoxRefiner(path).refine(big, [(10, 10, 70, 50), (10, 10, 71, 50)])
    np.testing.assert_allclose(got, [(16, 16, 76, 56), (10, 10, 71, 50)])
    assert frame_scale(640, 480) == frame_scale(640, 640) == frame_scale(480, 640) == 1.0
    assert frame_scale(4000, 3000) == 6.25 and frame_scale(1920, 200) == 3.0


def test_each_pass_refines_the_box_the_last_one_gave(tmp_path: Path) -> None:
    """Offsets of 0.1 of the longer side: 20 -> 22 -> 24.2 px wide boxes, the card's
    `passes` the default; the probability is the given box's, and a box that outgrows the
    limit stops there."""
    path = write_constant_refiner(
        tmp_path, (-0.05, -0.05, 0.05, 0.05), probability=(1.0, 0.0), passes=2
    )
    ref = BoxRefiner(path)
    assert ref.card.passes == 2
    img = np.zeros((200, 200, 3), np.uint8)
    img[90:110, 90:110] = 255  # the given box white: a quarter of its crop (context 2)
    box = (90.0, 90.0, 110.0, 110.0)
    twice, (prob,) = ref.refine_and_verify(img, [box])
    np.testing.assert_allclose(twice, [(87.9, 87.9, 112.1, 112.1)])
    assert prob == pytest.approx(0.25, abs=0.01)  # the once-refined box's crop: 0.21
    np.testing.assert_allclose(ref.refine(img, [box], passes=1), [(89.0, 89.0, 111.0, 111.0)])
    np.testing.assert_allclose(ref.refine(img, [box], passes=3)[0, 2] - 100, 13.31, atol=1e-6)
    with pytest.raises(ValueError, match="passes"):
        ref.refine(img, [box], passes=0)
    limited = write_constant_refiner(
        tmp_path, (-0.05, -0.05, 0.05, 0.05), "limited", passes=3, max_box_side_px=21
    )
    np.testing.assert_allclose(BoxRefiner(limited).refine(img, [box]), [(89.0, 89.0, 111.0, 111.0)])


def test_refiner_model_errors(tmp_path: Path) -> None:
    with pytest.raises(ModelNotFoundError):
        BoxRefiner(tmp_path / "none.onnx")
    path = write_constant_refiner(tmp_path, (0, 0, 0, 0))
    (tmp_path / "box.json").write_text(
        json.dumps(refiner_card(input={"name": "crops", "size_px": 48, "context": 2.0})),
        encoding="utf-8",
    )
    with pytest.raises(ModelLoadError, match="input shape"):
        BoxRefiner(path)
    (tmp_path / "box.json").write_text(
        json.dumps(refiner_card(output={"name": "boxes"})), encoding="utf-8"
    )
    with pytest.raises(ModelLoadError, match="boxes"):
        BoxRefiner(path)


def test_a_verifying_refiner_gives_each_box_a_probability(tmp_path: Path) -> None:
    path = write_constant_refiner(tmp_path, (0.0, 0.0, 0.0, 0.0), probability=(1.0, 0.0))
    ref = BoxRefiner(path)
    assert ref.verifies and ref.card.verifier_output == "pad_probability"
    img = np.zeros((100, 200, 3), np.uint8)
    img[:, 100:] = 255
    boxes = [(20.0, 30.0, 40.0, 50.0), (150.0, 30.0, 170.0, 50.0), (90.0, 30.0, 110.0, 50.0)]
    _, probs = ref.refine_and_verify(img, boxes)
    np.testing.assert_allclose(probs, [0.0, 1.0, 0.5], atol=0.02)  # the crops' means
    plain = BoxRefiner(write_constant_refiner(tmp_path, (0, 0, 0, 0), name="plain"))
    assert not plain.verifies and np.isnan(plain.refine_and_verify(img, boxes)[1]).all()
    assert ref.refine_and_verify(img, np.zeros((0, 4)))[1].shape == (0,)
    bad = BoxRefiner(write_constant_refiner(tmp_path, (0, 0, 0, 0), "bad", probability=(0, 2)))
    with pytest.raises(InferenceError, match="not a probability"):
        bad.refine_and_verify(img, boxes)
    (tmp_path / "plain.json").write_text(
        json.dumps(refiner_card(verifier={"output": "pad_probability"})), encoding="utf-8"
    )
    with pytest.raises(ModelLoadError, match="pad_probability"):
        BoxRefiner(tmp_path / "plain.onnx")


def test_verified_scores_are_the_geometric_mean() -> None:
    assert verified_score(0.64, 0.9) == pytest.approx(math.sqrt(0.576))
    assert verified_score(1.2, -0.1) == 0.0  # clamped to [0, 1]
    assert verified_score(0.81, 1.0) == pytest.approx(0.9)


# --- the detector with a refiner -------------------------------------------------------------


def _detector_with_refiner(
    tmp_path: Path,
    offsets: tuple[float, ...],
    *,
    second: float | None = None,
    link: dict[str, Any] | None = None,
    **refiner: Any,
) -> Path:
    """The constant detector of `test_rethreshold` (one box, (60, 22, 100, 42) in a 128x96
    frame, scoring 0.95**2; with `second`, another at (28, 52, 52, 76) scoring it) and a
    constant refiner `box.onnx` that its card names (`link`: more keys of that entry)."""
    tmp_path.mkdir(parents=True, exist_ok=True)
    pytest.importorskip("onnx", reason="building a test model needs the onnx package")
    heads = empty_heads()
    place(heads, "head_s16", 1, 2, 1, (40.0, 24.0, 20.0, 10.0), 0.95)
    if second is not None:
        place(heads, "head_s16", 0, 1, 2, (20.0, 40.0, 12.0, 12.0), math.sqrt(second))
    path = write_constant_model(tmp_path, heads)
    write_constant_refiner(tmp_path, offsets, **refiner)  # type: ignore[arg-type]
    data = json.loads(path.with_suffix(".json").read_text())
    data["box_refiner"] = {"model": "box.onnx", **(link or {})}
    path.with_suffix(".json").write_text(json.dumps(data), encoding="utf-8")
    return path


def test_a_close_from_another_thread_waits_for_the_detect_under_way(tmp_path: Path) -> None:
    # close() released the refiner (and the search pass) under a running detect, which then
    # failed part-way: "BoxRefiner is closed" after the network had run; and a call still
    # letterboxing when close() came failed at the network ("HelipadDetector is closed")
    import threading

    det = HelipadDetector(_detector_with_refiner(tmp_path, (0.05, 0.0, -0.05, 0.1)))
    img = np.full((96, 128, 3), 90, np.uint8)
    want = det.detect(img)
    entered, go = threading.Event(), threading.Event()
    letterbox = det.preprocess

    def pausing(image: Any) -> Any:
        entered.set()  # letterboxing: the network and the refiner are still to come
        assert go.wait(10.0)
        return letterbox(image)

    det.preprocess = pausing  # type: ignore[method-assign]
    got: list[Any] = []
    worker = threading.Thread(target=lambda: got.append(det.detect(img)))
    worker.start()
    assert entered.wait(10.0)
    closer = threading.Thread(target=det.close)
    closer.start()
    closer.join(0.3)
    assert closer.is_alive()  # waiting for the call under way
    with pytest.raises(RuntimeError, match="HelipadDetector is closed"):
        det.detect(img)  # a new call is refused at once
    go.set()
    worker.join(10.0)
    closer.join(10.0)
    assert not worker.is_alive() and not closer.is_alive()
    assert got == [want]
    assert det.closed and det.box_refiner is not None
    with pytest.raises(RuntimeError, match="BoxRefiner is closed"):
        det.box_refiner.run(img, [(0.0, 0.0, 10.0, 10.0)])


def test_a_close_inside_a_detect_on_its_own_thread_does_not_wait_for_it(
    tmp_path: Path,
) -> None:
    # a signal handler runs on the main thread, inside whatever call it interrupted: close()
    # waited there for the call it was part of, for ever
    import threading

    det = HelipadDetector(_detector_with_refiner(tmp_path, (0.0, 0.0, 0.0, 0.0)))
    letterbox = det.preprocess

    def closing(image: Any) -> Any:
        det.close()
        return letterbox(image)

    det.preprocess = closing  # type: ignore[method-assign]
    done: list[BaseException] = []

    def call() -> None:
        try:
            det.detect(np.full((96, 128, 3), 90, np.uint8))
        except RuntimeError as exc:  # the call it interrupted ends: the detector is closed
            done.append(exc)

    worker = threading.Thread(target=call, daemon=True)
    worker.start()
    worker.join(10.0)
    assert not worker.is_alive(), "close() inside a detect waited for itself"
    assert det.closed and [str(e) for e in done] == ["HelipadDetector is closed"]


def test_the_detector_refines_its_boxes_where_its_card_names_a_refiner(tmp_path: Path) -> None:
    path = _detector_with_refiner(tmp_path, (0.05, 0.0, -0.05, 0.1))
    img = np.full((96, 128, 3), 90, np.uint8)
    with HelipadDetector(path) as det:
        assert det.box_refiner is not None
        (found,) = det.detect(img)
    raw = HelipadDetector(path, refine_boxes=False)
    assert raw.box_refiner is None
    (plain,) = raw.detect(img)
    np.testing.assert_allclose(plain.bbox, (60.0, 22.0, 100.0, 42.0), atol=1e-3)
    # offsets in units of the box's longer side, 40 px
    np.testing.assert_allclose(found.bbox, (62.0, 22.0, 98.0, 46.0), atol=1e-3)
    assert found.score == plain.score


def test_a_verifying_refiner_rescores_filters_and_reorders(tmp_path: Path) -> None:
    """Scores are the geometric mean of the network's and the verifier's (here the crop's
    mean brightness): a box the network scores under the threshold passes, where the
    verifier is sure, and the order follows the verified scores."""
    path = _detector_with_refiner(
        tmp_path, (0, 0, 0, 0), second=0.5, probability=(1.0, 0.0), link={}
    )
    img = np.full((96, 128, 3), 20, np.uint8)
    img[44:, :64] = 250  # bright around the second box, dark around the first
    raw = HelipadDetector(path, score_threshold=0.3, refine_boxes=False)
    first, second = raw.detect(img)
    assert first.score == pytest.approx(0.9025, abs=1e-4) and second.score < 0.51
    means = crop_batch(
        img, np.array([first.bbox, second.bbox]), BoxRefiner(tmp_path / "box.onnx").card
    )
    p1, p2 = (float(m.mean()) for m in means)
    assert p2 > 0.8 > 0.4 > p1
    want = sorted(
        [
            (verified_score(first.score, p1), first.bbox),
            (verified_score(second.score, p2), second.bbox),
        ],
        reverse=True,
    )
    det = HelipadDetector(path, score_threshold=0.3)
    assert det.verifies
    got = det.detect(img)
    assert [d.bbox for d in got] == [b for _, b in want] == [second.bbox, first.bbox]
    np.testing.assert_allclose([d.score for d in got], [s for s, _ in want], atol=1e-5)
    # at 0.6: the second (network 0.5 < 0.6, verified 0.65) passes, the first does not
    (only,) = HelipadDetector(path, score_threshold=0.6).detect(img)
    assert only.bbox == second.bbox and only.score == pytest.approx(want[0][0], abs=1e-5)
    assert verified_score(first.score, p1) < 0.6


def test_further_passes_refine_only_the_detections_kept(tmp_path: Path) -> None:
    """Two passes: the first box (verified, kept) moves twice; the second, verified under
    the threshold, is dropped after the one pass that verified it; the scores are those
    of the first pass."""
    path = _detector_with_refiner(
        tmp_path,
        (0.0, 0.0, 0.05, 0.0),
        second=0.5,
        probability=(0.0, 0.9),
        link={},
        passes=2,
    )
    img = np.full((96, 128, 3), 90, np.uint8)
    calls: list[int] = []
    # the second: a candidate (0.5 >= 0.7**2), verified sqrt(0.5 * 0.9) = 0.67 < 0.7
    det = HelipadDetector(path, score_threshold=0.7)
    assert det.box_refiner is not None
    run = det.box_refiner.run

    def counting(image: Any, boxes: Any) -> Any:
        calls.append(len(np.asarray(boxes).reshape(-1, 4)))
        return run(image, boxes)

    det.box_refiner.run = counting  # type: ignore[method-assign]
    (found,) = det.detect(img)
    assert calls == [2, 1]  # both verified, the kept one refined again
    # 40 px wide: x2 100 -> 102 -> 104.1
    np.testing.assert_allclose(found.bbox, (60.0, 22.0, 104.1, 42.0), atol=1e-3)
    assert found.score == pytest.approx(math.sqrt(0.9025 * 0.9), abs=1e-4)


@pytest.mark.parametrize("verifies", [False, True])
def test_refined_boxes_of_one_pad_are_one_detection(tmp_path: Path, verifies: bool) -> None:
    """Two candidates the refiner moves onto one pad: the better one is kept; boxes it leaves
    apart both stay."""
    extra: dict[str, Any] = {"probability": (0.0, 0.9), "link": {}} if verifies else {}
    path = _detector_with_refiner(tmp_path, (0, 0, 0, 0), second=0.5, **extra)
    img = np.full((96, 128, 3), 90, np.uint8)
    det = HelipadDetector(path, score_threshold=0.3)
    assert det.box_refiner is not None and det.verifies == verifies
    first, second = det.detect(img)  # the constant refiner leaves them where they were
    assert box_iou(np.array(first.bbox), np.array([second.bbox]))[0] == 0.0
    onto = np.array([[61.0, 22.0, 100.0, 43.0], [60.0, 23.0, 99.0, 42.0]])  # IoU 0.9
    assert box_iou(onto[0], onto[1:])[0] > det_mod.REFINED_NMS_IOU
    if verifies:
        run = det.box_refiner.refine_and_verify

        def onto_one(image: Any, boxes: Any, passes: int = 1) -> Any:
            _, probs = run(image, boxes, passes=passes)
            return onto[: len(probs)], probs

        det.box_refiner.refine_and_verify = onto_one  # type: ignore[method-assign]
    else:
        det.box_refiner.refine = lambda image, boxes, passes=1: onto[: len(boxes)]  # type: ignore[method-assign]
    (only,) = det.detect(img)
    assert only.bbox == tuple(onto[0]) and only.score == pytest.approx(first.score)


def test_candidates_under_the_floor_are_not_verified(tmp_path: Path) -> None:
    """The second box scores 0.0009 and the verifier says 1: verified 0.03, over a threshold
    of 0.01, but under `MIN_VERIFIED_SCORE` the network's candidates are not verified."""
    path = _detector_with_refiner(tmp_path, (0, 0, 0, 0), second=0.0009, probability=(0.0, 1.0))
    img = np.full((96, 128, 3), 90, np.uint8)
    assert det_mod.MIN_VERIFIED_SCORE == 0.001
    assert len(HelipadDetector(path, score_threshold=0.01).detect(img)) == 1
    assert len(HelipadDetector(path, score_threshold=0.0008).detect(img)) == 2


def test_the_threshold_for_the_network_alone_where_the_refiner_verifies(tmp_path: Path) -> None:
    path = _detector_with_refiner(
        tmp_path, (0, 0, 0, 0), probability=(0.0, 0.5), link={"operating_threshold_unrefined": 0.93}
    )
    assert HelipadDetector(path).score_threshold == 0.5  # the card's operating threshold
    raw = HelipadDetector(path, refine_boxes=False)
    assert raw.score_threshold == 0.93 and not raw.verifies
    assert raw.detect(np.full((96, 128, 3), 90, np.uint8)) == []  # 0.9025 < 0.93
    assert HelipadDetector(path, refine_boxes=False, score_threshold=0.2).score_threshold == 0.2
    data = json.loads(path.with_suffix(".json").read_text())
    data["box_refiner"]["operating_threshold_unrefined"] = 1.5
    path.with_suffix(".json").write_text(json.dumps(data), encoding="utf-8")
    with pytest.raises(ModelCardError, match="operating_threshold_unrefined"):
        HelipadDetector(path)


def test_linking_a_refiner_restores_the_networks_own_threshold(tmp_path: Path) -> None:
    pytest.importorskip("torch", reason="the training module needs the [train] extra")
    from companion.vision.training.box_refiner import link_refiner

    path = _detector_with_refiner(
        tmp_path, (0, 0, 0, 0), probability=(0.0, 0.5), link={"operating_threshold_unrefined": 0.93}
    )
    # the card as a choice of both thresholds left it: the verified scores' figures, and the
    # network's own beside them
    data = json.loads(path.with_suffix(".json").read_text())
    data["operating_threshold"] = 0.4
    # a search pass triggered at the threshold: still tied after the link, so that the choice
    # of both thresholds that follows moves it too
    data["search"] = {"width": 128, "height": 96, "trigger_threshold": 0.4, "score_scale": 1.0}
    own = {"operating_threshold": 0.93, "threshold_rule": "own rule", "validation": {"v": 1}}
    data["metrics"] = {
        "validation": {"v": 2},
        "threshold_rule": "verified rule",
        "held_out": {"h": 1},
        "rethreshold": {"previous_threshold": 0.5, "unrefined": own},
    }
    path.with_suffix(".json").write_text(json.dumps(data), encoding="utf-8")
    write_constant_refiner(tmp_path, (0, 0, 0, 0), name="other")
    card = link_refiner(path, tmp_path / "other.onnx")
    assert card["operating_threshold"] == 0.93 and card["box_refiner"] == {"model": "other.onnx"}
    assert HelipadDetector(path).score_threshold == 0.93
    metrics = card["metrics"]
    assert (metrics["validation"], metrics["threshold_rule"]) == ({"v": 1}, "own rule")
    assert "rethreshold" not in metrics and "held_out" not in metrics
    assert metrics["link"]["previous_threshold"] == 0.4
    assert card["search"]["trigger_threshold"] == 0.93
    assert metrics["link"]["previous_refiner"] == "box.onnx"
    other = (tmp_path / "other.onnx").read_bytes()
    assert metrics["link"]["sha256"] == hashlib.sha256(other).hexdigest()
    # linked again, over a refiner whose figures were never chosen: none left that would not hold
    data = json.loads(path.with_suffix(".json").read_text())
    data["box_refiner"]["operating_threshold_unrefined"] = 0.9
    path.with_suffix(".json").write_text(json.dumps(data), encoding="utf-8")
    card = link_refiner(path, tmp_path / "other.onnx")
    assert card["operating_threshold"] == 0.9
    assert "validation" not in card["metrics"] and "threshold_rule" not in card["metrics"]


def test_a_detector_card_naming_a_bad_refiner(tmp_path: Path) -> None:
    path = _detector_with_refiner(tmp_path, (0, 0, 0, 0))
    data = json.loads(path.with_suffix(".json").read_text())
    for bad, error in (
        ({"model": "/abs/box.onnx"}, ModelCardError),
        ("box.onnx", ModelCardError),
        ({"model": "missing.onnx"}, ModelNotFoundError),
    ):
        data["box_refiner"] = bad
        path.with_suffix(".json").write_text(json.dumps(data), encoding="utf-8")
        with pytest.raises(error):
            HelipadDetector(path)
    assert HelipadDetector(path, refine_boxes=False).box_refiner is None  # not even read


# --- the shipped refiner -------------------------------------------------------------------


def test_the_shipped_refiner_tightens_the_shipped_models_boxes() -> None:
    """On synthetic validation frames (rendered here) with small pads, where the detector's
    boxes are loosest, the refined boxes are tighter at the median."""
    shipped = det_mod.shipped_model_path()
    card = json.loads(shipped.with_suffix(".json").read_text())
    if "box_refiner" not in card:
        pytest.skip("the shipped model's card names no box refiner")
    from companion.vision.training.synth import synthetic_scene

    det = HelipadDetector(score_threshold=0.05)
    assert det.box_refiner is not None
    raw = HelipadDetector(score_threshold=0.05, refine_boxes=False)
    before, after = [], []
    index = 0
    while len(before) < 12:
        index += 1
        scene = synthetic_scene("val", index)
        if (
            scene.bbox is None
            or max(scene.bbox[2] - scene.bbox[0], scene.bbox[3] - scene.bbox[1]) > 64
        ):
            continue
        label = np.array([scene.bbox])
        plain, refined = raw.detect(scene.image_bgr), det.detect(scene.image_bgr)
        if not plain or box_iou(plain[0].bbox, label).max() < 0.3:
            continue
        before.append(box_iou(plain[0].bbox, label).max())
        after.append(box_iou(refined[0].bbox, label).max())
    assert np.median(after) > np.median(before) + 0.01, (np.median(before), np.median(after))


# --- training ----------------------------------------------------------------------------


def _tiny_folder(root: Path, n: int = 3) -> Path:
    from companion.vision.training.synth import synthetic_scene, yolo_label

    (root / "images").mkdir(parents=True)
    (root / "labels").mkdir()
    index = 0
    while n:
        index += 1
        scene = synthetic_scene("train", index)
        if scene.bbox is None:
            continue
        cv2.imwrite(str(root / "images" / f"f{index}.jpg"), scene.image_bgr)
        (root / "labels" / f"f{index}.txt").write_text(yolo_label(scene))
        n -= 1
    return root


def _two_epochs_of_24_crops(data: Path, out_dir: Path) -> Any:
    """A seconds-long offsets-only run: 3 pads, 8 crops each, 3 steps of 8 an epoch."""
    from companion.vision.training.box_refiner import RefinerConfig

    return RefinerConfig(
        train=(str(data),), out_dir=str(out_dir), epochs=2, batch=8, crops_per_box=8, verify=False
    )


def test_a_seconds_long_training_run_exports_a_refiner_the_runtime_runs(tmp_path: Path) -> None:
    pytest.importorskip("torch", reason="training needs the [train] extra")
    from companion.vision.training.box_refiner import train_refiner

    data = _tiny_folder(tmp_path / "data")
    cfg = _two_epochs_of_24_crops(data, tmp_path / "a")
    card = train_refiner(cfg)
    assert card["training"]["crops"] == {"data": {"images": 3, "boxes": 3, "crops": 24}}
    assert card["verifier"] is None
    assert len(card["training"]["loss_by_epoch"]) == 2
    ref = BoxRefiner(tmp_path / "a" / "box-refiner.onnx")
    img = cv2.imread(str(next((data / "images").glob("*.jpg"))))
    out = ref.refine(img, [(100.0, 100.0, 160.0, 150.0)])
    assert out.shape == (1, 4) and np.isfinite(out).all()
    # seeded: the same run again gives the same network
    again = train_refiner(dataclasses.replace(cfg, out_dir=str(tmp_path / "b")))
    assert again["training"]["loss_by_epoch"] == card["training"]["loss_by_epoch"]
    ref_b = BoxRefiner(tmp_path / "b" / "box-refiner.onnx")
    np.testing.assert_array_equal(
        ref.offsets(img, [(1, 2, 30, 40)]), ref_b.offsets(img, [(1, 2, 30, 40)])
    )


def test_a_bf16_training_run_steps_in_autocast_and_exports_float32(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    """`precision="bf16"`: the training steps' forward passes in bfloat16 autocast, on
    channels-last crops (as in float32); the exported graph is float32 and the runtime runs it."""
    pytest.importorskip("torch", reason="training needs the [train] extra")
    import torch

    from companion.vision.training.box_refiner import train_refiner

    calls: list[tuple[bool, bool, bool]] = []  # (training mode, autocast, channels-last)
    forward = torch.nn.Sequential.forward

    def recording(self: torch.nn.Sequential, x: torch.Tensor) -> torch.Tensor:
        if self.training and not torch.jit.is_tracing() and x.dim() == 4 and x.shape[1] == 3:
            # a training step's call of the refiner (not the export's trace)
            channels_last = x.is_contiguous(memory_format=torch.channels_last)
            calls.append((self.training, torch.is_autocast_enabled("cpu"), channels_last))
        return forward(self, x)

    monkeypatch.setattr(torch.nn.Sequential, "forward", recording)
    data = _tiny_folder(tmp_path / "data")
    cfg = _two_epochs_of_24_crops(data, tmp_path / "a")
    card = train_refiner(dataclasses.replace(cfg, precision="bf16"))
    # 24 crops, 3 steps an epoch
    assert calls == [(True, True, True)] * 6
    calls.clear()
    train_refiner(dataclasses.replace(cfg, out_dir=str(tmp_path / "b")))
    assert calls == [(True, False, True)] * 6
    monkeypatch.undo()
    assert card["training"]["config"]["precision"] == "bf16"
    assert np.isfinite(card["training"]["loss_by_epoch"]).all()
    import onnxruntime as ort

    graph = ort.InferenceSession(str(tmp_path / "a" / "box-refiner.onnx"))
    assert [t.type for t in graph.get_inputs() + graph.get_outputs()] == ["tensor(float)"] * 2
    ref = BoxRefiner(tmp_path / "a" / "box-refiner.onnx")
    img = cv2.imread(str(next((data / "images").glob("*.jpg"))))
    assert np.isfinite(ref.offsets(img, [(100.0, 100.0, 160.0, 150.0)])).all()


@pytest.mark.parametrize("crop_norm", [True, False])
def test_crop_norm_makes_the_exported_refiner_blind_to_exposure(
    tmp_path: Path, crop_norm: bool
) -> None:
    """A frame and the same frame dimmed (gain 0.5) and lifted, through the runtime: with
    `CropNorm` first, a network linear in its input gives both the same outputs, without
    it not; a flat crop (no deviation at all) stays finite."""
    torch = pytest.importorskip("torch", reason="building the network needs the [train] extra")
    from torch import nn

    from companion.vision.training.box_refiner import CropNorm, build_refiner, export_refiner

    assert isinstance(build_refiner(8, SIZE, crop_norm=crop_norm)[0], CropNorm) == crop_norm
    torch.manual_seed(0)
    linear = nn.Linear(3 * SIZE * SIZE, 5)  # every pixel counts, as no trained net's would
    net = nn.Sequential(*([CropNorm()] if crop_norm else []), nn.Flatten(), linear).eval()
    path = export_refiner(
        net, tmp_path / "r.onnx", refiner_card(verifier={"output": "pad_probability"})
    )
    ref = BoxRefiner(path)
    rng = np.random.default_rng(0)
    coarse = rng.integers(40, 215, (20, 26, 3), dtype=np.uint8)  # kept by the crops' shrinking
    img = cv2.resize(coarse, (260, 200), interpolation=cv2.INTER_NEAREST)
    dim = np.round(img.astype(np.float64) * 0.5 + 30).astype(np.uint8)
    boxes = [(60.0, 50.0, 120.0, 110.0), (140.0, 70.0, 180.0, 100.0)]  # crops inside the frame
    (a_off, a_p), (b_off, b_p) = ref.run(img, boxes), ref.run(dim, boxes)
    gap = max(np.abs(a_off - b_off).max(), np.abs(a_p - b_p).max())
    # what is left with it: the floor (0.02 of the scale) and whole grey levels; 3 % of the
    # outputs here with it, 30 % without
    assert (gap < 0.1 * np.abs(a_off).max()) == crop_norm
    flat_off, flat_p = ref.run(np.full((200, 260, 3), 128, np.uint8), boxes)
    assert np.isfinite(flat_off).all() and np.isfinite(flat_p).all()


def _pad_free_folder(root: Path, n: int) -> Path:
    """`n` hard-negative training frames (pad-like decals, no pad), without label files."""
    from companion.vision.training.splits import HARD_NEGATIVE_FROM
    from companion.vision.training.synth import synthetic_scene

    (root / "images").mkdir(parents=True)
    for i in range(n):
        scene = synthetic_scene("train", HARD_NEGATIVE_FROM + i)
        assert scene.bbox is None
        cv2.imwrite(str(root / "images" / f"h{i}.jpg"), scene.image_bgr)
    return root


def test_a_seconds_long_training_run_of_a_verifying_refiner(tmp_path: Path) -> None:
    """It mines the shipped detector's candidates (true ones on the labelled frames, false
    ones on the pad-free ones too), exports the pad probability the runtime reads, and
    validation counts the candidates it keeps."""
    pytest.importorskip("torch", reason="training needs the [train] extra")
    from companion.vision.training.box_refiner import RefinerConfig, train_refiner

    data = _tiny_folder(tmp_path / "data")
    free = _pad_free_folder(tmp_path / "free", 4)
    cfg = RefinerConfig(
        train=(str(data), str(free)),
        val=(str(data), str(free)),
        out_dir=str(tmp_path / "v"),
        epochs=1,
        batch=16,
        crops_per_box=4,
        mine_score=0.01,
        negative_crops=2,
    )
    card = train_refiner(cfg)
    counts = card["training"]["crops"]
    assert counts["data"]["crops"] == 12 and counts["data"]["true_candidates"] >= 1
    assert counts["free"]["candidate_images"] == 4 and counts["free"]["true_candidates"] == 0
    n_false = counts["free"]["false_candidates"] + counts["data"]["false_candidates"]
    assert n_false >= 1
    assert counts["free"]["candidate_crops"] == 2 * counts["free"]["false_candidates"]
    assert card["verifier"]["output"] == "pad_probability"
    figures = card["validation"]["verifier"]
    assert figures["pads"] == 3 and figures["pad_free_images"] == 4
    by_score = figures["by_score"]
    assert list(by_score) == ["0.5", "0.7", "0.8", "0.85", "0.9", "0.94"]
    assert 3 >= by_score["0.5"]["true_network"] >= by_score["0.94"]["true_network"]
    assert by_score["0.5"]["false_network"] >= by_score["0.94"]["false_network"]
    ref = BoxRefiner(tmp_path / "v" / "box-refiner.onnx")
    assert ref.verifies
    img = cv2.imread(str(next((free / "images").glob("*.jpg"))))
    _, probs = ref.refine_and_verify(img, [(100.0, 100.0, 160.0, 150.0), (0, 0, 30, 30)])
    assert probs.shape == (2,) and ((probs >= 0) & (probs <= 1)).all()
    # without false candidates to learn from, it refuses
    with pytest.raises(ValueError, match="no false candidates"):
        train_refiner(dataclasses.replace(cfg, train=(str(data),), mine_score=0.99))


def test_the_verifier_loss_weighs_pads_and_non_pads_alike() -> None:
    torch = pytest.importorskip("torch", reason="training needs the [train] extra")
    from companion.vision.training.box_refiner import _loss

    out = torch.tensor([[0.1, 0.0, 0.0, 0.0, 2.0], [0.0] * 4 + [-1.0], [0.0] * 4 + [0.5]])
    target = torch.zeros(3, 4)
    is_pad = torch.tensor([True, False, False])
    bce = torch.nn.functional.binary_cross_entropy_with_logits
    want_box = torch.nn.functional.smooth_l1_loss(out[:1, :4], target[:1], beta=0.1)
    want_cls = 0.5 * bce(out[:1, 4], torch.ones(1)) + 0.5 * bce(out[1:, 4], torch.zeros(2))
    assert float(_loss(out, target, is_pad)) == pytest.approx(float(want_box + want_cls))
    # a batch of one kind: that kind alone, and no offsets where there is no pad
    none = torch.tensor([False, False, False])
    assert float(_loss(out, target, none)) == pytest.approx(float(bce(out[:, 4], torch.zeros(3))))
    grad = out.clone().requires_grad_()
    _loss(grad, target, none).backward()
    assert grad.grad is not None and (grad.grad[:, :4] == 0).all()
    # four outputs: the offsets alone
    assert float(_loss(out[:, :4], target, is_pad)) == pytest.approx(float(want_box))


def test_validation_sets_the_limit_where_refining_stops_paying(tmp_path: Path) -> None:
    """A refiner that moves every box by 0.3 of its side, right and down, is worse at every
    size: the limit is 0, and the card says so; on bins of fewer boxes than the rule asks,
    no limit is set."""
    pytest.importorskip("torch", reason="validation lives in the [train] extra")
    from companion.vision.training.box_refiner import labelled_sources, validate_refiner

    data = _tiny_folder(tmp_path / "data", n=4)
    path = write_constant_refiner(tmp_path, (0.3, 0.3, 0.3, 0.3))
    val = labelled_sources([str(data)], None, "val")
    few = validate_refiner(path, val)  # 4 boxes: under the 10 a bin needs to decide
    assert few["max_box_side_px"] is None
    assert "at least 10 boxes" in few["validation"]["rule"]
    card = validate_refiner(path, val, min_bin_boxes=1)
    assert "at least 1 boxes" in card["validation"]["rule"]
    assert card["max_box_side_px"] == 0.0
    assert card["validation"]["by_source"]["data"]["boxes"] >= 1
    stats = card["validation"]["by_source"]["data"]
    assert stats["median_iou_refined"] < stats["median_iou_detector"]
    assert json.loads(path.with_suffix(".json").read_text())["max_box_side_px"] == 0.0
    # with no box refined, every count of passes gives the same median: no pass gains, so 1
    by_passes = card["validation"]["median_iou_by_passes"]
    assert set(by_passes) == {"1", "2", "3"} and len(set(by_passes.values())) == 1
    assert card["passes"] == 1
    assert card["validation"]["passes_rule"].startswith("from 1 pass, one more while it raises")


def test_passes_are_scored_as_the_runtime_makes_them() -> None:
    """A chain of boxes, each pass's; a pass moves the box only while its side is within
    the limit, and once stopped, it stays."""
    pytest.importorskip("torch", reason="the training module needs the [train] extra")
    from companion.vision.training.box_refiner import _median_after

    label = np.array([[0.0, 0.0, 10.0, 10.0]])
    chain = [np.array(b, dtype=np.float64) for b in ([0, 0, 5, 5], [0, 0, 8, 8], [0, 0, 10, 10])]
    chain.append(np.array([0.0, 0.0, 20.0, 20.0]))
    assert _median_after([(chain, label, 1.0)], 1, None) == pytest.approx(0.64)
    assert _median_after([(chain, label, 1.0)], 2, None) == pytest.approx(1.0)
    assert _median_after([(chain, label, 1.0)], 3, None) == pytest.approx(0.25)
    assert _median_after([(chain, label, 1.0)], 3, 9.0) == pytest.approx(1.0)  # 10 px: stops
    assert _median_after([(chain, label, 1.0)], 3, 6.0) == pytest.approx(0.64)
    # a frame twice 640 px: the limit covers twice the pixels, as the runtime's does
    assert _median_after([(chain, label, 2.0)], 3, 4.5) == pytest.approx(1.0)
    assert _median_after([(chain, label, 2.0)], 3, 3.0) == pytest.approx(0.64)


def test_the_limit_is_the_first_size_where_refining_is_worse() -> None:
    pytest.importorskip("torch", reason="the training module needs the [train] extra")
    from companion.vision.training.box_refiner import box_side_limit

    assert box_side_limit([(0, 0.8, 0.85, 50), (64, 0.9, 0.92, 50), (128, 0.93, 0.92, 50)]) == 128
    assert box_side_limit([(16, 0.8, 0.75, 50), (64, 0.9, 0.95, 50)]) == 0.0
    assert box_side_limit([(0, 0.8, 0.85, 50), (256, 0.9, 0.9, 50)]) is None  # not worse
    assert box_side_limit([]) is None


def test_a_size_bin_of_a_handful_of_boxes_sets_no_limit() -> None:
    """The bins of a fast recipe's refiner (session 46): one 0-16 px box refined 0.05 worse
    made it refine nothing, where the 333 boxes of the four bins above it were refined
    better."""
    pytest.importorskip("torch", reason="the training module needs the [train] extra")
    from companion.vision.training.box_refiner import MIN_BIN_BOXES, box_side_limit

    bins = [
        (0, 0.5877, 0.5374, 1),
        (16, 0.7718, 0.8933, 68),
        (32, 0.8541, 0.9157, 82),
        (64, 0.8824, 0.9178, 96),
        (128, 0.9109, 0.9346, 87),
        (256, 0.9117, 0.9048, 60),
        (512, 0.9398, 0.9373, 2),
    ]
    assert box_side_limit(bins) == 256
    assert box_side_limit(bins, min_boxes=1) == 0.0  # the rule before: one box decided
    # a full bin at the bottom, refined worse, still refines none; a sparse one decides nothing
    assert box_side_limit([(16, 0.8, 0.75, MIN_BIN_BOXES), *bins[1:]]) == 0.0
    assert box_side_limit([(0, 0.5, 0.4, MIN_BIN_BOXES - 1), *bins[1:5]]) is None
    # and none measured better before a full worse bin: it helps nowhere it was measured
    assert box_side_limit([(0, 0.5, 0.9, 3), (16, 0.8, 0.75, 40)]) == 0.0


def test_train_refiner_links_a_verifier_and_chooses_both_thresholds(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    """The command as the shipped refiner was made: train, export beside a copy of the
    shipped detector, link, and choose its thresholds again on the validation folders."""
    pytest.importorskip("torch", reason="training needs the [train] extra")
    import shutil

    from companion.cli import main

    data = _tiny_folder(tmp_path / "data")
    free = _pad_free_folder(tmp_path / "free", 3)
    models = tmp_path / "models"
    models.mkdir()
    shipped = det_mod.shipped_model_path()
    for src in (shipped, shipped.with_suffix(".json")):
        shutil.copyfile(src, models / src.name.replace("helipad", "det"))
    card = json.loads((models / "det.json").read_text())
    # the copy names a refiner not beside it (as the README's recipe copies the shipped model:
    # refused, "box refiner ONNX model not found", though the link replaces it)
    # the network's own threshold, which linking goes back to before choosing both again
    card["box_refiner"] = {"model": "det-box.onnx", "operating_threshold_unrefined": 0.5}
    (models / "det.json").write_text(json.dumps(card), encoding="utf-8")
    args = ["train-refiner", "--train", str(data), "--train", str(free), "--val", str(data)]
    args += ["--val", str(free), "--no-real", "--synthetic", "0", "--synthetic-val", "0"]
    args += ["--pad-free-train", "0", "--hard-negatives", "0", "--pad-free-val", "0"]
    args += ["--epochs", "1", "--batch", "16", "--crops-per-box", "2", "--mine-score", "0.01"]
    args += ["--out", str(tmp_path / "run"), "--export", str(models / "box.onnx")]
    args += ["--link", str(models / "det.onnx"), "--synth-dir", str(tmp_path / "synth")]
    (models / "box.onnx").write_bytes(b"an earlier refiner")  # replaced, and said
    assert main(args) == 0, capsys.readouterr().err
    out, err = capsys.readouterr()
    printed = json.loads(out)
    assert f"{models / 'box.onnx'}: an earlier refiner replaced" in err
    assert printed["verifier"]["output"] == "pad_probability"
    # mined on the candidates of the network it is linked to (it was the shipped one's)
    assert printed["verifier"]["detector"] == str(models / "det.onnx")
    linked = json.loads((models / "det.json").read_text())
    refiner = linked["box_refiner"]
    assert refiner["model"] == "box.onnx"
    rule = linked["metrics"]["rethreshold"]
    assert rule["previous_threshold"] == 0.5
    assert refiner["operating_threshold_unrefined"] == rule["unrefined"]["operating_threshold"]
    assert set(linked["metrics"]["validation"]) == {"val/data", "val/free"}
    det = HelipadDetector(models / "det.onnx")
    assert det.verifies and det.score_threshold == linked["operating_threshold"]
    raw = HelipadDetector(models / "det.onnx", refine_boxes=False)
    assert raw.score_threshold == refiner["operating_threshold_unrefined"]
    assert not (tmp_path / "synth").exists()  # nothing rendered


def test_train_refiner_command_refuses_link_without_export(
    capsys: pytest.CaptureFixture[str],
) -> None:
    pytest.importorskip("torch", reason="training needs the [train] extra")
    from companion.cli import main

    assert main(["train-refiner", "--link", "x.onnx", "--synthetic", "0"]) == 2
    assert "--link needs --export" in capsys.readouterr().err
    # a missing --link model is named as given, though it is the --detector too by default
    args = ["train-refiner", "--link", "x.onnx", "--export", "x-box.onnx", "--synthetic", "0"]
    assert main([*args, "--no-real"]) == 2
    assert "--link x.onnx: no such model" in capsys.readouterr().err


def _tiny_refiner_args(tmp_path: Path) -> list[str]:
    """`companion train-refiner` options of a seconds-long run that renders one synthetic
    training and one validation frame into `tmp_path/synth` first: a refusal that comes after
    the rendering leaves that folder behind."""
    args = ["train-refiner", "--no-real", "--synthetic", "1", "--pad-free-train", "0"]
    args += ["--hard-negatives", "0", "--synthetic-val", "1", "--pad-free-val", "0"]
    args += ["--epochs", "1", "--batch", "4", "--crops-per-box", "1", "--workers", "1"]
    args += ["--synth-dir", str(tmp_path / "synth"), "--out", str(tmp_path / "run")]
    return args


@pytest.mark.parametrize(
    ("option", "value", "message"),
    [
        ("--batch", "0", "batch must be at least 1, got 0"),
        ("--size", "0", "size_px must be a multiple of 16 (16 or more), got 0"),
        ("--size", "40", "size_px must be a multiple of 16 (16 or more), got 40"),
        ("--context", "0", "context must be a finite number > 0, got 0.0"),
        ("--context", "nan", "context must be a finite number > 0, got nan"),
        ("--width", "0", "width must be at least 1, got 0"),
        ("--threads", "0", "threads must be at least 1, got 0"),
        ("--epochs", "0", "epochs must be at least 1, got 0"),
        ("--crops-per-box", "0", "crops_per_box must be at least 1, got 0"),
        ("--real-crops-per-box", "0", "real_crops_per_box must be at least 1, got 0"),
        ("--negative-crops", "-1", "negative_crops must be at least 1, got -1"),
        ("--mine-score", "0", "mine_score must be in (0, 1), got 0.0"),
        ("--lr", "nan", "lr must be a finite number > 0, got nan"),
    ],
)
def test_train_refiner_refuses_bad_numbers_before_rendering(
    tmp_path: Path, capsys: pytest.CaptureFixture[str], option: str, value: str, message: str
) -> None:
    """Each was a ZeroDivisionError, torch's RuntimeError or a misleading message, after the
    frames were rendered and mined."""
    pytest.importorskip("torch", reason="training needs the [train] extra")
    from companion.cli import main

    assert main([*_tiny_refiner_args(tmp_path), option, value]) == 2
    err = capsys.readouterr().err
    assert f"companion train-refiner: {message}" in err and len(err.strip().splitlines()) == 1
    assert not (tmp_path / "synth").exists() and not (tmp_path / "run").exists()


def test_train_refiner_seed_names_its_option(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    pytest.importorskip("torch", reason="training needs the [train] extra")
    from companion.cli import main

    with pytest.raises(SystemExit):
        main([*_tiny_refiner_args(tmp_path), "--seed", "-1"])
    assert "argument --seed: must be an integer >= 0, got '-1'" in capsys.readouterr().err
    for flag, value, low in (("--pad-free-val", "-5", 0), ("--workers", "0", 1)):
        with pytest.raises(SystemExit):
            main([*_tiny_refiner_args(tmp_path), flag, value])
        err = capsys.readouterr().err
        assert f"argument {flag}: must be an integer >= {low}, got '{value}'" in err


@pytest.mark.parametrize(
    ("options", "message"),
    [
        (["--out", "{tmp}/afile"], "--out {tmp}/afile: not a folder"),
        (["--export", "{tmp}/afile/b.onnx"], "--export {tmp}/afile/b.onnx: {tmp}/afile: not a"),
        (["--export", "{tmp}/run/box-refiner.onnx"], "would overwrite {tmp}/run/box-refiner.onnx"),
        (["--detector", "{tmp}/none.onnx"], "--detector {tmp}/none.onnx: no such model"),
        (["--train", "{tmp}/none"], "--train {tmp}/none: no such folder or list file"),
        (["--data-root", "{tmp}/none"], "--data-root {tmp}/none: no such folder (or --no-real)"),
        (
            ["--export", "{tmp}/a/b.onnx", "--link", "{tmp}/models/det.onnx"],
            "--export {tmp}/a/b.onnx: must lie in the folder of --link {tmp}/models/det.onnx",
        ),
        (
            ["--export", "{tmp}/models/det.onnx", "--link", "{tmp}/models/det.onnx"],
            "would overwrite {tmp}/models/det.onnx, the --link detector",
        ),
    ],
)
def test_train_refiner_refuses_unusable_paths_before_rendering(
    tmp_path: Path, capsys: pytest.CaptureFixture[str], options: list[str], message: str
) -> None:
    pytest.importorskip("torch", reason="training needs the [train] extra")
    import shutil

    from companion.cli import main

    (tmp_path / "afile").write_text("")
    (tmp_path / "models").mkdir()
    shipped = det_mod.shipped_model_path()
    shutil.copyfile(shipped, tmp_path / "models" / "det.onnx")
    card = json.loads(shipped.with_suffix(".json").read_text())
    card.pop("box_refiner", None)
    (tmp_path / "models" / "det.json").write_text(json.dumps(card))
    tmp = str(tmp_path)
    args = [*_tiny_refiner_args(tmp_path), *(o.format(tmp=tmp) for o in options)]
    if "--data-root" in options:
        args.remove("--no-real")
    assert main(args) == 2
    err = capsys.readouterr().err
    assert message.format(tmp=tmp) in err and len(err.strip().splitlines()) == 1, err
    assert not (tmp_path / "synth").exists() and not (tmp_path / "run").exists()
    assert not (tmp_path / "a").exists()


@pytest.mark.parametrize(
    "bad",
    [
        {"batch": 0},
        {"size_px": 0},
        {"context": float("nan")},
        {"width": 0},
        {"threads": 0},
        {"epochs": 0},
        {"crops_per_box": 0},
        {"negative_crops": 0},
        {"seed": -1},
        {"jitter_sigmas": ()},
        {"precision": "fp16"},
    ],
)
def test_bad_refiner_settings_are_refused_by_the_config(bad: dict[str, Any]) -> None:
    pytest.importorskip("torch", reason="the training module needs the [train] extra")
    from companion.vision.training.box_refiner import RefinerConfig

    with pytest.raises(ValueError, match="must be"):
        RefinerConfig(train=(), **bad)


def test_train_refiner_command_defaults_are_the_configs(
    capsys: pytest.CaptureFixture[str],
) -> None:
    # the command cannot read RefinerConfig before it knows torch is there, so it repeats
    # the recipe's defaults: they must not drift apart
    pytest.importorskip("torch", reason="training needs the [train] extra")
    from companion.cli import build_parser
    from companion.vision.training.box_refiner import JITTER_SIGMAS, RefinerConfig

    args = build_parser().parse_args(["train-refiner"])
    config = RefinerConfig(train=())
    renamed = {"size": "size_px"}
    for flag in (
        "size", "context", "width", "epochs", "batch", "lr", "seed", "threads",
        "crops_per_box", "real_crops_per_box", "mine_score", "negative_crops", "max_passes",
        "crop_norm", "precision",
    ):  # fmt: skip
        assert getattr(args, flag) == getattr(config, renamed.get(flag, flag)), flag
    assert args.out == Path(config.out_dir)
    assert config.jitter_sigmas == JITTER_SIGMAS
    with pytest.raises(SystemExit):
        build_parser().parse_args(["train-refiner", "--help"])
    help_text = " ".join(capsys.readouterr().out.split())
    assert "default " + ",".join(f"{s:g}" for s in JITTER_SIGMAS) in help_text


def test_shipped_refiner_sits_beside_the_shipped_model() -> None:
    shipped = det_mod.shipped_model_path()
    card = json.loads(shipped.with_suffix(".json").read_text())
    if "box_refiner" not in card:
        pytest.skip("the shipped model's card names no box refiner")
    ref = shipped.parent / card["box_refiner"]["model"]
    assert ref.is_file() and ref.with_suffix(".json").is_file()
    total = sum(p.stat().st_size for p in shipped.parent.glob("*.onnx"))
    assert total <= 4_000_000, total  # the 4 MB for what HelipadDetector() loads
    assert math.isfinite(BoxRefinerCard.load(ref.with_suffix(".json")).context)


def test_a_copied_detector_takes_its_refiner_along(
    tmp_path: Path, caplog: pytest.LogCaptureFixture
) -> None:
    from companion.commands.train_cmd import _export
    from companion.vision.box_refiner import copy_named_refiner

    path = _detector_with_refiner(tmp_path / "a", (0.05, 0.0, -0.05, 0.1))
    _export(path, tmp_path / "b" / "copy.onnx")
    assert (tmp_path / "b" / "box.onnx").is_file() and (tmp_path / "b" / "box.json").is_file()
    img = np.full((96, 128, 3), 90, np.uint8)
    assert HelipadDetector(tmp_path / "b" / "copy.onnx").detect(img) == HelipadDetector(
        path
    ).detect(img)
    # exported again, the same refiner: nothing said; over another of its name: said
    with caplog.at_level(logging.WARNING, logger="companion.vision.box_refiner"):
        _export(path, tmp_path / "b" / "copy.onnx")
        assert not caplog.text
        other = _detector_with_refiner(tmp_path / "e", (0.0, 0.0, 0.0, 0.0))
        _export(other, tmp_path / "b" / "copy2.onnx")
    assert (
        f"{tmp_path / 'b' / 'box.onnx'}: replaced by {tmp_path / 'e' / 'box.onnx'}" in caplog.text
    )
    # a card naming none copies nothing; one naming a missing refiner is refused
    plain = write_constant_model(tmp_path, empty_heads(), name="plain")
    assert copy_named_refiner(plain.with_suffix(".json"), tmp_path / "c" / "x.json") is None
    (tmp_path / "a" / "box.onnx").unlink()
    with pytest.raises(ModelNotFoundError):
        copy_named_refiner(path.with_suffix(".json"), tmp_path / "d" / "x.json")


@pytest.mark.parametrize("flips", [(1, 0, 0), (0, 1, 0), (0, 0, 1), (1, 1, 1)])
def test_flipped_crops_carry_the_offsets_of_the_flipped_image(flips: tuple[int, ...]) -> None:
    """Training's dihedral transforms of a crop and its offsets are what cropping the
    transformed image around the transformed box gives."""
    pytest.importorskip("torch", reason="the training module needs the [train] extra")
    from companion.vision.training.box_refiner import dihedral

    rng = np.random.default_rng(3)
    img = rng.integers(0, 255, (120, 120, 3), dtype=np.uint8)
    box = np.array([40.0, 50.0, 70.0, 74.0])
    label = np.array([42.5, 47.0, 69.0, 78.5])
    lr, ud, tr = (bool(f) for f in flips)
    crop = crop_box(img, box, SIZE, 2.0)[None].astype(np.float32)
    got_x, got_y = dihedral(
        crop, edge_offsets(box, label).astype(np.float32), left_right=lr, up_down=ud, transpose=tr
    )
    # the same transforms of the image, and of the boxes (pixel centres: x -> 119 - x)
    t_img, t_box, t_label = img, box.copy(), label.copy()
    if lr:
        t_img = t_img[:, ::-1]
        t_box, t_label = (np.array([119 - b[2], b[1], 119 - b[0], b[3]]) for b in (t_box, t_label))
    if ud:
        t_img = t_img[::-1]
        t_box, t_label = (np.array([b[0], 119 - b[3], b[2], 119 - b[1]]) for b in (t_box, t_label))
    if tr:
        t_img = t_img.transpose(1, 0, 2)
        t_box, t_label = (b[[1, 0, 3, 2]] for b in (t_box, t_label))
    want_x = crop_box(np.ascontiguousarray(t_img), t_box, SIZE, 2.0).astype(np.float32)
    np.testing.assert_allclose(got_y[0], edge_offsets(t_box, t_label)[0], atol=1e-6)
    np.testing.assert_allclose(got_x[0], want_x, atol=1.0)


def test_a_collapsed_refined_box_keeps_the_old_one_and_a_closed_refiner_refuses(
    tmp_path: Path,
) -> None:
    path = write_constant_refiner(tmp_path, (0.6, 0.0, -0.6, 0.0))
    ref = BoxRefiner(path)
    img = np.zeros((100, 100, 3), np.uint8)
    np.testing.assert_allclose(ref.refine(img, [(10, 10, 40, 30)]), [(10, 10, 40, 30)])
    ref.close()
    with pytest.raises(RuntimeError, match="closed"):
        ref.refine(img, [(10, 10, 40, 30)])


def test_a_close_from_another_thread_lets_a_running_refine_finish(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    # `close()` while a frame was being cropped (the detector's worker thread) dropped the
    # session under the call: "onnxruntime failed on the box refiner: 'NoneType' object
    # has no attribute 'run'", an InferenceError as if the model were broken
    import companion.vision.box_refiner as box_refiner_mod

    ref = BoxRefiner(write_constant_refiner(tmp_path, (0.0, 0.0, 0.0, 0.0)))
    cut = box_refiner_mod.crop_batch

    def closing_crop_batch(*args: Any, **kwargs: Any) -> Any:
        ref.close()  # as the other thread does, between the check and the run
        return cut(*args, **kwargs)

    monkeypatch.setattr(box_refiner_mod, "crop_batch", closing_crop_batch)
    img = np.zeros((100, 100, 3), np.uint8)
    np.testing.assert_allclose(ref.refine(img, [(10, 10, 40, 30)]), [(10, 10, 40, 30)])
    with pytest.raises(RuntimeError, match="BoxRefiner is closed"):
        ref.refine(img, [(10, 10, 40, 30)])


def test_the_shipped_verifier_keeps_pads_and_drops_pad_like_decals() -> None:
    """On synthetic validation frames (rendered here): pads the network finds keep a high
    verified score, and the hard negatives' candidates (rings, H's, tags at the pad's size)
    that the network scores high lose most of it."""
    card = json.loads(det_mod.shipped_model_path().with_suffix(".json").read_text())
    if "operating_threshold_unrefined" not in (card.get("box_refiner") or {}):
        pytest.skip("the shipped model's refiner does not verify")
    from companion.vision.training.splits import HARD_NEGATIVE_FROM
    from companion.vision.training.synth import synthetic_scene

    raw = HelipadDetector(score_threshold=0.5, refine_boxes=False)
    det = HelipadDetector(score_threshold=0.25)
    assert det.verifies and not raw.verifies
    pads, decals = [], []
    index = 0
    while len(pads) < 10:
        index += 1
        scene = synthetic_scene("val", index)
        found = raw.detect(scene.image_bgr)
        if scene.bbox is None or not found or box_iou(found[0].bbox, [scene.bbox]).max() < 0.5:
            continue
        best = det.detect(scene.image_bgr)
        pads.append(best[0].score if best else 0.0)
    index = HARD_NEGATIVE_FROM  # of the validation split: frames no training saw
    while len(decals) < 10:
        index += 1
        scene = synthetic_scene("val", index)
        found = raw.detect(scene.image_bgr)
        if found:
            best = det.detect(scene.image_bgr)
            decals.append((found[0].score, best[0].score if best else 0.0))
    assert np.median(pads) > 0.8, pads
    assert np.median([v for _, v in decals]) < np.median([n for n, _ in decals]) - 0.2, decals


def test_a_further_pass_must_gain_enough() -> None:
    """One more pass only where it raises the median IoU by at least the minimum gain; a
    pass that gains less ends the count, even where a later one would gain more."""
    pytest.importorskip("torch", reason="the training module needs the [train] extra")
    from companion.vision.training.box_refiner import MIN_PASS_GAIN, choose_passes

    assert MIN_PASS_GAIN == 0.001
    # the shipped refiner's validation (4d9db0a): the third pass gained 0.0001
    assert choose_passes({"1": 0.9211, "2": 0.9226, "3": 0.9227}) == 2
    assert choose_passes({"1": 0.9211, "2": 0.9226, "3": 0.9236}) == 3
    assert choose_passes({"1": 0.9211, "2": 0.9215, "3": 0.9300}) == 1
    assert choose_passes({"1": 0.90, "2": 0.89, "3": 0.88}) == 1
    assert choose_passes({"1": 0.90, "2": 0.90, "3": 0.90}) == 1
    assert choose_passes({"1": 0.90, "2": 0.91}, min_gain=0.02) == 1
    # exactly the gain, which floating point puts a hair under it (0.00099999999999989)
    assert choose_passes({"1": 0.812, "2": 0.813}) == 2
    with pytest.raises(ValueError, match="1 pass"):
        choose_passes({"2": 0.9})
    with pytest.raises(ValueError, match="min_gain"):
        choose_passes({"1": 0.9}, min_gain=-0.1)


def test_mining_takes_the_candidates_of_every_detector_given(tmp_path: Path) -> None:
    """The verifier's candidates where the detector has a search pass: those of the model at
    its own size and at the search pass's, each detector's counted."""
    pytest.importorskip("onnx", reason="building a test model needs the onnx package")
    from companion.vision.training.box_refiner import mined_candidates

    path = _detector_with_refiner(tmp_path / "m", (0, 0, 0, 0), second=0.5)
    folder = tmp_path / "data"
    (folder / "images").mkdir(parents=True)
    (folder / "labels").mkdir()
    cv2.imwrite(str(folder / "images" / "a.png"), np.full((96, 128, 3), 90, np.uint8))
    # the first box, (60, 22, 100, 42), is the pad; the second, (28, 52, 52, 76), is not
    (folder / "labels" / "a.txt").write_text("0 0.625 0.33333 0.3125 0.20833\n")
    sources = [("data", [(folder / "images" / "a.png", folder / "labels" / "a.txt")], False)]
    det = HelipadDetector(path, score_threshold=0.1, refine_boxes=False)

    def mine(detectors: Any) -> Any:
        kw = {"size_px": SIZE, "context": 2.0, "negative_crops": 3}
        return mined_candidates(sources, detectors, rng=np.random.default_rng(0), **kw)

    one, two = mine(lambda threads: [det]), mine(lambda threads: [det, det])
    assert one.counts["data"] == {
        "candidate_images": 1,
        "true_candidates": 1,
        "false_candidates": 1,
        "candidate_crops": 4,
    }
    assert two.counts["data"] == {
        **one.counts["data"],
        "true_candidates": 2,
        "false_candidates": 2,
        "candidate_crops": 8,
    }
    assert len(two.crops) == 8 and int(two.is_pad.sum()) == 2


@pytest.mark.parametrize(
    "box", [(math.nan, 10.0, 40.0, 30.0), (10.0, 10.0, math.inf, 30.0), (-math.inf, 0, 5, 5)]
)
def test_the_refiner_refuses_boxes_that_are_not_finite(tmp_path: Path, box: Any) -> None:
    """A NaN box came back NaN with a pad probability (0.07 from the shipped refiner), an
    infinite one raised ZeroDivisionError from the crop."""
    ref = BoxRefiner(write_constant_refiner(tmp_path, (0, 0, 0, 0), probability=(0.0, 0.5)))
    img = np.zeros((100, 100, 3), np.uint8)
    for call in (ref.refine, ref.refine_and_verify, ref.offsets, ref.run):
        with pytest.raises(ValueError, match="finite"):
            call(img, [(10.0, 10.0, 40.0, 30.0), box])
    np.testing.assert_allclose(ref.refine(img, [(10.0, 10.0, 40.0, 30.0)]), [(10, 10, 40, 30)])


def test_the_verifier_sees_the_same_candidates_whatever_max_detections(tmp_path: Path) -> None:
    """`max_detections` bounds the detections returned, not the network's candidates the
    verifier sees: at 1 only the network's best was verified, so a frame whose best verified
    detection was the network's second gave the worse one (0.43 against 0.67) or, at a
    threshold between the two, none at all."""
    path = _detector_with_refiner(
        tmp_path, (0, 0, 0, 0), second=0.5, probability=(1.0, 0.0), link={}
    )
    img = np.full((96, 128, 3), 20, np.uint8)
    img[44:, :64] = 250  # bright around the second box, dark around the first
    best, other = HelipadDetector(path, score_threshold=0.3).detect(img)
    assert best.score > 0.65 > 0.45 > other.score
    assert HelipadDetector(path, score_threshold=0.3, max_detections=1).detect(img) == [best]
    assert HelipadDetector(path, score_threshold=0.65, max_detections=1).detect(img) == [best]


def test_copies_of_one_pad_do_not_take_the_places_of_other_detections(tmp_path: Path) -> None:
    """`max_detections` counts the detections left once the copies of one pad are dropped:
    the list was cut first, so at 2 two copies of one pad took both places and one detection
    came back where another, apart from it, passed the threshold too (3 of 130 real frames
    at the AP floor with the shipped model). What it kept then comes first now too."""
    path = _detector_with_refiner(
        tmp_path, (0, 0, 0, 0), second=0.5, probability=(0.0, 0.9), link={}
    )
    heads = empty_heads()
    place(heads, "head_s16", 1, 2, 1, (40.0, 24.0, 20.0, 10.0), 0.95)
    place(heads, "head_s16", 0, 1, 2, (20.0, 40.0, 12.0, 12.0), math.sqrt(0.5))
    place(heads, "head_s16", 0, 3, 2, (56.0, 40.0, 10.0, 10.0), math.sqrt(0.4))
    card_data = json.loads(path.with_suffix(".json").read_text())
    path = write_constant_model(tmp_path, heads, name="three")
    path.with_suffix(".json").write_text(json.dumps(card_data), encoding="utf-8")
    # the refiner moves the first two onto one pad (IoU 0.9), the third stays apart
    onto = np.array([[61.0, 22.0, 100.0, 43.0], [60.0, 23.0, 99.0, 42.0], [102, 54, 122, 74]])
    img = np.full((96, 128, 3), 90, np.uint8)
    got = {}
    for limit in (2, 10):
        det = HelipadDetector(path, score_threshold=0.3, max_detections=limit)
        assert det.box_refiner is not None
        run = det.box_refiner.refine_and_verify

        def onto_pads(image: Any, boxes: Any, passes: int = 1, run: Any = run) -> Any:
            _, probs = run(image, boxes, passes=passes)
            return onto[: len(probs)], probs

        det.box_refiner.refine_and_verify = onto_pads  # type: ignore[method-assign,assignment]
        got[limit] = det.detect(img)
    assert [d.bbox for d in got[10]] == [tuple(onto[0]), tuple(onto[2])]
    assert got[2] == got[10]


def test_validation_bins_boxes_as_the_runtime_limits_them_on_larger_frames(
    tmp_path: Path,
) -> None:
    """The runtime scales `max_box_side_px` by the frame's `frame_scale`, so validation bins a
    box by its side over that scale: the same frames at twice the size fall in the same bins
    (binned by their raw pixels, each box would move a bin up, and the limit chosen would be
    half what the runtime applies)."""
    pytest.importorskip("torch", reason="validation lives in the [train] extra")
    from companion.vision.training.box_refiner import labelled_sources, validate_refiner

    small = _tiny_folder(tmp_path / "small", n=4)
    large = tmp_path / "large"
    shutil.copytree(small, large)
    for f in (large / "images").iterdir():
        image = cv2.imread(str(f))
        cv2.imwrite(str(f), cv2.resize(image, None, fx=2, fy=2, interpolation=cv2.INTER_LINEAR))
    figures = []
    for name, data in (("a", small), ("b", large)):
        path = write_constant_refiner(tmp_path, (0.0, 0.0, 0.0, 0.0), name=name)
        card = validate_refiner(path, labelled_sources([str(data)], None, "val"))
        figures.append({k: v["boxes"] for k, v in card["validation"]["by_size_px"].items()})
    assert sum(figures[0].values()) == 4
    assert figures[0] == figures[1]


def test_a_crop_of_a_huge_box_is_small_work_and_bad_crop_sizes_are_refused() -> None:
    # a box side of 1e7 px padded the region to 206 GB; size 0 or context 0 divided by zero
    image = np.full((480, 640, 3), 100, np.uint8)
    for side in (1e6, 1e7, 1e12):
        crop = crop_box(image, (0.0, 0.0, side, side), 64, 1.5)
        assert crop.shape == (64, 64, 3)
    for size, context in ((0, 1.5), (64, 0.0), (64, float("nan"))):
        with pytest.raises(ValueError, match="must be"):
            crop_box(image, (0.0, 0.0, 10.0, 10.0), size, context)


def _frames_of_many_sizes(root: Path, n: int) -> Path:
    """`n` frames of 4:3 sizes and grey levels of their own (the constant detector's boxes
    then fall on other pixels in each, and the verifier's probability, from the crop's mean,
    differs), a label near the detector's box in most and none in every fifth (pad-free)."""
    (root / "images").mkdir(parents=True)
    (root / "labels").mkdir()
    rng = np.random.default_rng(5)
    for i in range(n):
        w = int(rng.integers(16, 48)) * 8
        image = np.full((w * 3 // 4, w, 3), int(rng.integers(30, 220)), np.uint8)
        cv2.imwrite(str(root / "images" / f"f{i:03d}.png"), image)
        if i % 5:
            cx, cy = 0.625 + rng.normal(0, 0.03), 0.333 + rng.normal(0, 0.03)
            (root / "labels" / f"f{i:03d}.txt").write_text(f"0 {cx:.5f} {cy:.5f} 0.3125 0.2083\n")
    return root


def test_the_passes_over_frames_find_in_worker_processes_what_one_process_finds(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch, process_pools: list[int]
) -> None:
    """Mining, the refiner's validation and the choice of the threshold, with their frames
    shared out to forked processes: the same crops, figures and thresholds as in one."""
    pytest.importorskip("torch", reason="the training module needs the [train] extra")
    from companion.vision.training import parallel
    from companion.vision.training.box_refiner import (
        labelled_sources,
        mined_candidates,
        validate_refiner,
    )
    from companion.vision.training.evaluate import evaluate_held_out, rethreshold_model

    pools = process_pools
    monkeypatch.setattr(parallel, "MIN_ITEMS_PER_WORKER", 4)  # a pool for these few frames
    path = _detector_with_refiner(
        tmp_path / "m", (0.02, -0.01, 0.0, 0.03), second=0.5, probability=(0.8, 0.1)
    )
    a, b = _frames_of_many_sizes(tmp_path / "a", 21), _frames_of_many_sizes(tmp_path / "b", 14)
    sources = labelled_sources([str(a), str(b)], None, "val")

    def mine(workers: int) -> Any:
        return mined_candidates(
            sources,
            lambda threads: [HelipadDetector(path, score_threshold=0.1, refine_boxes=False)] * 2,
            size_px=SIZE,
            context=2.0,
            negative_crops=3,
            rng=np.random.default_rng(0),
            workers=workers,
        )

    alone, shared = mine(1), mine(3)
    assert pools == [3]
    assert alone.counts == shared.counts and alone.counts["a"]["false_candidates"] > 0
    for field in ("crops", "offsets", "is_pad"):
        np.testing.assert_array_equal(getattr(alone, field), getattr(shared, field))

    def fresh(k: int) -> Path:  # each pass below rewrites a card: each on its own copy
        shutil.copytree(path.parent, tmp_path / f"m{k}")
        return tmp_path / f"m{k}" / path.name

    validated = [
        validate_refiner(m.parent / "box.onnx", sources, detector=str(m), workers=w)["validation"]
        for m, w in ((fresh(1), 1), (fresh(2), 3))
    ]
    assert validated[0].pop("detector") != validated[1].pop("detector")  # (each its copy)
    assert validated[0] == validated[1]
    assert validated[0]["by_source"]["a"]["boxes"] > 0 and validated[0]["verifier"]
    assert pools == [3, 3]

    once = rethreshold_model(fresh(3), val_dirs=[a, b], data_root=None, workers=1)
    again = rethreshold_model(fresh(4), val_dirs=[a, b], data_root=None, workers=3)
    assert pools == [3] * 6  # two folders, each with the refiner and without
    assert again["operating_threshold"] == once["operating_threshold"]
    assert again["metrics"]["validation"] == once["metrics"]["validation"]
    assert again["box_refiner"] == once["box_refiner"]

    held_out = [
        evaluate_held_out(
            path, once, data_root=None, synthetic_dirs=[a], pad_free_dirs=[b], workers=w
        )
        for w in (1, 3)
    ]
    assert pools == [3] * 8
    for scores in held_out:
        scores.pop("latency_ms_640x480_1thread")
    assert held_out[0] == held_out[1] and held_out[0]["synthetic_test/a"]["images"] == 21
