"""HelipadDetector: decode, NMS and letterbox on hand-made data, the onnxruntime session end to
end on a tiny constant model, and the shipped model on real images (where both exist)."""

from __future__ import annotations

import asyncio
import json
import math
from pathlib import Path
from typing import Any

import cv2
import numpy as np
import pytest

from companion.config import DetectorConfig
from companion.messages import Detection
from companion.vision import detector as det_mod
from companion.vision.detector import (
    HelipadDetector,
    InvalidImageError,
    Letterbox,
    ModelCard,
    ModelCardError,
    ModelLoadError,
    ModelNotFoundError,
    decode_head,
    letterbox,
    nms,
    postprocess,
    resize_image,
)
from companion.vision.metrics import box_iou
from tests.conftest import SHARED_DATA
from tests.unit.detector_helpers import HEADS, card, empty_heads, place, write_constant_model

DATA = SHARED_DATA


def _card() -> ModelCard:
    return ModelCard.from_dict(card())


# --- decode ---------------------------------------------------------------------------------


def test_decode_recovers_a_hand_made_box() -> None:
    heads = empty_heads()
    place(
        heads, "head_s16", anchor=1, gx=2, gy=1, box_xywh=(40.0, 24.0, 20.0, 10.0), score_sqrt=0.95
    )
    name, stride, anchors = HEADS[1]
    boxes, scores, ids = decode_head(heads[name], stride, anchors, 1, score_threshold=0.5)
    assert boxes.shape == (1, 4)
    np.testing.assert_allclose(boxes[0], [30.0, 19.0, 50.0, 29.0], atol=1e-4)
    assert scores[0] == pytest.approx(0.95**2, abs=1e-5)
    assert ids.tolist() == [0]


def test_decode_threshold_zero_returns_every_cell_and_anchor() -> None:
    heads = empty_heads()
    for name, stride, anchors in HEADS:
        boxes, scores, _ = decode_head(heads[name], stride, anchors, 1)
        assert len(boxes) == len(anchors) * (64 // stride) ** 2
        assert np.all(scores < 1e-9)


def test_decode_uses_anchor_major_channel_layout() -> None:
    # Anchor 0 of head_s32 at cell (1, 0): its channels are 0..5, anchor 1's are 6..11.
    heads = empty_heads()
    place(
        heads, "head_s32", anchor=0, gx=1, gy=0, box_xywh=(48.0, 16.0, 40.0, 30.0), score_sqrt=0.9
    )
    name, stride, anchors = HEADS[0]
    boxes, _, _ = decode_head(heads[name], stride, anchors, 1, score_threshold=0.5)
    np.testing.assert_allclose(boxes[0], [28.0, 1.0, 68.0, 31.0], atol=1e-4)


def test_decode_with_darknet_xy_scale() -> None:
    # scale_x_y = 2: bx = (2 * sigmoid(tx) - 0.5 + gx) * stride, so the cell at gx=2 reaches
    # from 1.5 to 3.5 cells; sigmoid(tx) = 0.9 puts the centre 1.3 cells right of the cell's
    # corner, past its edge, which xy_scale = 1 could never do.
    head = np.full((1, 12, 3, 4), -30.0)
    logit = math.log(0.9 / 0.1)
    head[0, 0:6, 1, 2] = [logit, 0.0, 0.0, 0.0, 30.0, 30.0]
    boxes, _, _ = decode_head(head, 16, ((10.0, 8.0), (5.0, 5.0)), 1, 0.5, xy_scale=2.0)
    cx, cy = (2 * 0.9 - 0.5 + 2) * 16, (2 * 0.5 - 0.5 + 1) * 16
    np.testing.assert_allclose(boxes[0], [cx - 5, cy - 4, cx + 5, cy + 4], atol=1e-6)
    plain, _, _ = decode_head(head, 16, ((10.0, 8.0), (5.0, 5.0)), 1, 0.5)
    assert plain[0, 0] + 5 == pytest.approx((0.9 + 2) * 16)


def test_card_xy_scale_defaults_to_one_and_is_checked() -> None:
    assert all(h.xy_scale == 1.0 for h in _card().heads)
    data = card()
    data["outputs"][2]["xy_scale"] = 2.0
    assert ModelCard.from_dict(data).heads[2].xy_scale == 2.0
    for bad in (0.5, "2", True):
        data["outputs"][2]["xy_scale"] = bad
        with pytest.raises(ModelCardError, match=r"outputs\[2\]\.xy_scale"):
            ModelCard.from_dict(data)


def test_decode_rejects_a_head_of_the_wrong_shape() -> None:
    with pytest.raises(ModelLoadError):
        decode_head(np.zeros((1, 10, 2, 2)), 32, ((1.0, 1.0), (2.0, 2.0)), 1)


def test_decode_survives_wild_size_logits() -> None:
    heads = empty_heads()
    place(heads, "head_s8", anchor=0, gx=3, gy=3, box_xywh=(28.0, 28.0, 6.0, 5.0), score_sqrt=0.99)
    heads["head_s8"][0, 2, 3, 3] = 1e4
    boxes, _, _ = decode_head(heads["head_s8"], 8, HEADS[2][2], 1, score_threshold=0.5)
    assert np.all(np.isfinite(boxes))


# --- NMS ------------------------------------------------------------------------------------


def test_nms_keeps_the_best_of_overlapping_boxes_and_separate_ones() -> None:
    boxes = np.array(
        [[0, 0, 10, 10], [1, 1, 11, 11], [50, 50, 60, 60], [0.5, 0, 10.5, 10], [100, 0, 110, 5]],
        dtype=float,
    )
    scores = np.array([0.8, 0.9, 0.7, 0.95, 0.1])
    kept = nms(boxes, scores, 0.45)
    assert kept.tolist() == [3, 2, 4]


def _greedy_nms(boxes: np.ndarray, scores: np.ndarray, thr: float, max_keep: int | None) -> list:
    # the definition, one box at a time: the best left is kept, what overlaps it dropped
    order = list(np.argsort(-scores, kind="stable"))
    keep: list[int] = []
    while order and (max_keep is None or len(keep) < max_keep):
        i = int(order.pop(0))
        keep.append(i)
        a = boxes[i]
        left = []
        for j in order:
            c = boxes[j]
            iw = max(min(a[2], c[2]) - max(a[0], c[0]), 0.0)
            ih = max(min(a[3], c[3]) - max(a[1], c[1]), 0.0)
            inter = iw * ih
            area_a = max(a[2] - a[0], 0.0) * max(a[3] - a[1], 0.0)
            area_c = max(c[2] - c[0], 0.0) * max(c[3] - c[1], 0.0)
            union = area_a + area_c - inter
            if (inter / union if union > 0 else 0.0) <= thr:
                left.append(j)
        order = left
    return keep


# up to 256 boxes the all-pairs path, past it the loop
@pytest.mark.parametrize("n", [1, 7, 60, 256, 257, 600])
def test_nms_is_the_greedy_definition(n: int) -> None:
    rng = np.random.default_rng(n)
    for trial in range(12 if n < 256 else 2):
        centres = rng.uniform(0, 200, (n, 2))
        sizes = rng.uniform(0, 60, (n, 2))
        if trial % 3 == 0:  # whole pixels: exact ties in IoU and boxes repeated
            centres, sizes = np.round(centres / 8) * 8, np.round(sizes / 8) * 8
        boxes = np.column_stack((centres - sizes / 2, centres + sizes / 2))
        scores = rng.random(n)
        if trial % 2:
            scores = np.round(scores, 1)  # ties in score
        for thr, max_keep in ((0.45, None), (0.45, 100), (0.0, None), (0.8, 5)):
            assert nms(boxes, scores, thr, max_keep).tolist() == _greedy_nms(
                boxes, scores, thr, max_keep
            )


def test_nms_threshold_is_strict_and_respects_max_keep() -> None:
    boxes = np.array([[0, 0, 10, 10], [5, 0, 15, 10]], dtype=float)  # IoU = 1/3
    assert nms(boxes, [0.9, 0.8], 1 / 3 + 1e-9).tolist() == [0, 1]
    assert nms(boxes, [0.9, 0.8], 0.3).tolist() == [0]
    assert nms(boxes, [0.9, 0.8], 0.9, max_keep=1).tolist() == [0]
    assert nms(np.zeros((0, 4)), np.zeros(0), 0.5).tolist() == []


# --- letterbox ------------------------------------------------------------------------------


@pytest.mark.parametrize("size", [(640, 480), (480, 640), (64, 64), (641, 359), (10, 300)])
def test_letterbox_round_trip(size: tuple[int, int]) -> None:
    w, h = size
    lb = Letterbox.fit(w, h, 416, 416, "pixel_centres")
    old = Letterbox.fit(w, h, 416, 416)  # "scaled", the default
    rng = np.random.default_rng(1)
    x1 = rng.uniform(0, w / 2, 20)
    y1 = rng.uniform(0, h / 2, 20)
    boxes = np.column_stack(
        (x1, y1, x1 + rng.uniform(1, w / 2, 20), y1 + rng.uniform(1, h / 2, 20))
    )
    np.testing.assert_allclose(lb.to_source(lb.to_input(boxes)), boxes, atol=1e-9)
    np.testing.assert_allclose(old.to_source(old.to_input(boxes)), boxes, atol=1e-9)
    scale = min(416 / w, 416 / h)
    np.testing.assert_allclose(old.to_input(boxes), boxes * scale + [lb.left_px, lb.top_px] * 2)
    # The whole image (its pixels span -0.5 .. w - 0.5: the centre of the first is 0) maps
    # exactly onto the resized area's pixels, centred.
    full = lb.to_input([-0.5, -0.5, w - 0.5, h - 0.5])[0]
    nw, nh = lb.resized_size_px
    assert full.tolist() == pytest.approx(
        [lb.left_px - 0.5, lb.top_px - 0.5, lb.left_px + nw - 0.5, lb.top_px + nh - 0.5],
        abs=1e-9,
    )
    assert abs(lb.left_px - (416 - nw - lb.left_px)) <= 1
    assert abs(lb.top_px - (416 - nh - lb.top_px)) <= 1
    assert max(nw, nh) == 416
    # clipped to the image: its pixels' extent, or 0 .. w as before
    far = [[-9.0, -9.0, w + 9.0, h + 9.0]]
    assert lb.to_source(lb.to_input(far))[0].tolist() == [-0.5, -0.5, w - 0.5, h - 0.5]
    assert old.to_source(old.to_input(far))[0].tolist() == [0, 0, w, h]


def test_letterbox_tensor_layout_and_padding() -> None:
    img = np.zeros((48, 64, 3), dtype=np.uint8)
    img[..., 0] = 10  # blue
    img[..., 2] = 200  # red
    blob, lb = letterbox(img, 64, 64)
    assert blob.shape == (1, 3, 64, 64) and blob.dtype == np.float32
    assert (lb.left_px, lb.top_px) == (0, 8)
    np.testing.assert_allclose(blob[0, :, 0, 0], [114 / 255] * 3, rtol=1e-6)
    np.testing.assert_allclose(blob[0, :, 32, 32], [200 / 255, 0.0, 10 / 255], rtol=1e-6)


@pytest.mark.parametrize("size", [(64, 48), (40, 48)])
def test_letterbox_values_are_the_scaled_rgb_pixels_and_the_rest_padding(
    size: tuple[int, int],
) -> None:
    # (64, 48) fills the input exactly (no padding written); (40, 48) resizes the image to
    # 40x30 and pads rows above and below. 1/255 is inexact in float32: the values must be
    # float32(pixel) * float32(scale), rounded once.
    img = np.random.default_rng(4).integers(0, 256, (48, 64, 3), dtype=np.uint8)
    blob, lb = letterbox(img, *size, pad_value=7)
    assert (lb.top_px > 0) == (size == (40, 48))
    nw, nh = lb.resized_size_px
    resized = cv2.resize(img, (nw, nh), interpolation=cv2.INTER_LINEAR) if nw != 64 else img
    scale = np.float32(1.0 / 255.0)
    want = np.full((3, size[1], size[0]), np.float32(7) * scale, dtype=np.float32)
    region = resized[:, :, ::-1].transpose(2, 0, 1).astype(np.float32) * scale
    want[:, lb.top_px : lb.top_px + nh, lb.left_px : lb.left_px + nw] = region
    np.testing.assert_array_equal(blob[0], want)


def test_letterbox_accepts_gray_and_bgra_and_rejects_others() -> None:
    assert letterbox(np.zeros((10, 20), np.uint8), 32, 32)[0].shape == (1, 3, 32, 32)
    assert letterbox(np.zeros((10, 20, 4), np.uint8), 32, 32)[0].shape == (1, 3, 32, 32)
    with pytest.raises(InvalidImageError):
        letterbox(np.zeros((10, 20, 3), np.float32), 32, 32)
    with pytest.raises(InvalidImageError):
        letterbox(np.zeros((10, 20, 2), np.uint8), 32, 32)
    # empty, in every layout (OpenCV's own assertion reached the caller for gray and BGRA)
    for empty in ((0, 20, 3), (0, 20), (10, 0, 1), (10, 0, 4), (0, 0)):
        with pytest.raises(InvalidImageError, match="empty"):
            letterbox(np.zeros(empty, np.uint8), 32, 32)
    with pytest.raises(InvalidImageError, match="None"):
        letterbox(None, 32, 32)  # type: ignore[arg-type]


# --- post-processing ------------------------------------------------------------------------


def test_postprocess_maps_to_source_pixels_suppresses_and_clips() -> None:
    heads = empty_heads()
    # Image 128x96 into 64x64: scale 0.5, 8 px of padding above and below.
    place(heads, "head_s16", 1, 2, 1, (40.0, 24.0, 20.0, 10.0), 0.95)
    place(heads, "head_s8", 1, 5, 3, (41.0, 25.0, 20.0, 10.0), 0.9)  # a duplicate: suppressed
    place(heads, "head_s32", 0, 1, 1, (60.0, 40.0, 30.0, 30.0), 0.8)  # runs off the right edge
    lb = Letterbox.fit(128, 96, 64, 64)
    dets = postprocess(heads, _card(), lb, score_threshold=0.5, nms_iou=0.45, max_detections=10)
    assert len(dets) == 2
    assert isinstance(dets[0], Detection)
    np.testing.assert_allclose(dets[0].bbox, (60.0, 22.0, 100.0, 42.0), atol=1e-3)
    assert dets[0].score == pytest.approx(0.95**2, abs=1e-5)
    assert dets[0].label == "helipad"
    np.testing.assert_allclose(dets[1].bbox, (90.0, 34.0, 128.0, 94.0), atol=1e-3)
    assert dets[0].score > dets[1].score
    only = postprocess(heads, _card(), lb, score_threshold=0.7, nms_iou=0.45, max_detections=1)
    assert len(only) == 1


# --- model card -----------------------------------------------------------------------------


def test_card_reads_heads_from_the_card() -> None:
    c = _card()
    assert [h.name for h in c.heads] == ["head_s32", "head_s16", "head_s8"]
    assert c.heads[1].anchors_px == ((16.0, 12.0), (24.0, 20.0))
    assert c.operating_threshold == 0.5 and c.nms_iou == 0.45 and c.n_classes == 1


@pytest.mark.parametrize(
    ("edit", "message"),
    [
        (lambda d: d.update(format="yolo"), "format"),
        (lambda d: d["input"].pop("width"), "input.width"),
        (lambda d: d["input"].update(color="BGR"), "input.color"),
        (lambda d: d.update(outputs=[]), "outputs"),
        (lambda d: d["outputs"][1].update(anchors_px=[[1, 2, 3]]), "outputs[1].anchors_px[0]"),
        (lambda d: d["outputs"][0].update(stride=0), "outputs[0].stride"),
        (lambda d: d.update(class_names=[]), "class_names"),
        (lambda d: d.update(operating_threshold=1.5), "operating_threshold"),
        (lambda d: d.pop("operating_threshold"), "operating_threshold"),
        (lambda d: d["input"].update(box_map="corners"), "input.box_map"),
        (lambda d: d["input"].update(resize="cubic"), "input.resize"),
    ],
)
def test_card_errors_name_the_key(edit: Any, message: str) -> None:
    data = card()
    edit(data)
    with pytest.raises(ModelCardError, match=message.replace("[", r"\[").replace("]", r"\]")):
        ModelCard.from_dict(data)


def test_missing_and_malformed_files(tmp_path: Path) -> None:
    with pytest.raises(ModelNotFoundError, match="ONNX model"):
        HelipadDetector(tmp_path / "nope.onnx")
    (tmp_path / "m.onnx").write_bytes(b"not a model")
    with pytest.raises(ModelNotFoundError, match="model card"):
        HelipadDetector(tmp_path / "m.onnx")
    (tmp_path / "m.json").write_text("{not json", encoding="utf-8")
    with pytest.raises(ModelCardError, match="JSON"):
        HelipadDetector(tmp_path / "m.onnx")
    (tmp_path / "m.json").write_text(json.dumps(card()), encoding="utf-8")
    with pytest.raises(ModelLoadError, match="onnxruntime"):
        HelipadDetector(tmp_path / "m.onnx")


def test_a_card_nested_too_deep_is_a_card_error(tmp_path: Path) -> None:
    """JSON nested deeper than Python's recursion limit raised RecursionError, not the typed
    `ModelCardError` of every other unreadable card."""
    path = tmp_path / "deep.json"
    path.write_text("[" * 100_000 + "]" * 100_000, encoding="utf-8")
    with pytest.raises(ModelCardError, match="not readable JSON"):
        ModelCard.load(path)
    from companion.vision.box_refiner import BoxRefinerCard

    with pytest.raises(ModelCardError, match="not readable JSON"):
        BoxRefinerCard.load(path)


# --- the session end to end -----------------------------------------------------------------


@pytest.fixture
def constant_model(tmp_path: Path) -> Path:
    pytest.importorskip("onnx", reason="building a test model needs the onnx package")
    heads = empty_heads()
    place(heads, "head_s16", 1, 2, 1, (40.0, 24.0, 20.0, 10.0), 0.95)
    place(heads, "head_s8", 0, 1, 1, (12.0, 12.0, 6.0, 5.0), math.sqrt(0.3))  # below threshold
    return write_constant_model(tmp_path, heads)


def test_session_end_to_end(constant_model: Path) -> None:
    with HelipadDetector(constant_model) as det:
        assert det.score_threshold == 0.5 and det.input_size_px == (64, 64)
        assert det.card.box_map == "scaled"  # a card without input.box_map
        dets = det.detect(np.full((96, 128, 3), 90, np.uint8))
        assert len(dets) == 1
        np.testing.assert_allclose(dets[0].bbox, (60.0, 22.0, 100.0, 42.0), atol=1e-3)
        assert dets[0].score == pytest.approx(0.95**2, abs=1e-4)
        low = HelipadDetector(constant_model, score_threshold=0.2).detect(
            np.zeros((96, 128, 3), np.uint8)
        )
        assert len(low) == 2
        assert asyncio.run(det.detect_async(np.zeros((96, 128, 3), np.uint8)))[0] == dets[0]
    with pytest.raises(RuntimeError, match="closed"):
        det.detect(np.zeros((96, 128, 3), np.uint8))


def test_a_card_with_pixel_centres_maps_boxes_with_their_pixels(tmp_path: Path) -> None:
    pytest.importorskip("onnx", reason="building a test model needs the onnx package")
    heads = empty_heads()
    place(heads, "head_s16", 1, 2, 1, (40.0, 24.0, 20.0, 10.0), 0.95)
    path = write_constant_model(tmp_path, heads, box_map="pixel_centres")
    with HelipadDetector(path) as det:
        assert det.card.box_map == "pixel_centres"
        (found,) = det.detect(np.full((96, 128, 3), 90, np.uint8))
    # input edge x at (x - left + 0.5) / 0.5 - 0.5: the map of cv2.resize's pixel centres
    np.testing.assert_allclose(found.bbox, (60.5, 22.5, 100.5, 42.5), atol=1e-3)


def test_from_config_threads_and_overrides(constant_model: Path) -> None:
    with pytest.raises(ValueError, match="resize"):
        HelipadDetector(constant_model, resize="cubic")  # type: ignore[arg-type]
    assert (
        HelipadDetector.from_config(
            DetectorConfig(model_path=constant_model, resize="linear")
        ).resize
        == "linear"
    )
    cfg = DetectorConfig(
        model_path=constant_model, score_threshold=0.25, threads=2, max_detections=1
    )
    det = HelipadDetector.from_config(cfg)
    assert (det.score_threshold, det.nms_iou, det.threads, det.max_detections) == (0.25, 0.45, 2, 1)
    assert len(det.detect(np.zeros((64, 64, 3), np.uint8))) == 1


def test_a_model_that_does_not_match_its_card(constant_model: Path) -> None:
    data = card()
    data["outputs"][2]["name"] = "head_p3"
    card_file = constant_model.with_name("other.json")
    card_file.write_text(json.dumps(data), encoding="utf-8")
    with pytest.raises(ModelLoadError, match="head_p3"):
        HelipadDetector(constant_model, card_path=card_file)
    data = card()
    data["input"]["width"] = 96
    card_file.write_text(json.dumps(data), encoding="utf-8")
    with pytest.raises(ModelLoadError, match="input shape"):
        HelipadDetector(constant_model, card_path=card_file)
    # heads that exist but not as the card has them: it loaded, and gave wrong boxes
    for edit in ("stride", "anchors", "classes", "swap"):
        data = card()
        heads = data["outputs"]
        if edit == "stride":
            heads[0]["stride"] //= 2
        elif edit == "anchors":
            heads[1]["anchors_px"] = heads[1]["anchors_px"][:1]
        elif edit == "classes":
            data["class_names"] = ["helipad", "other"]
        else:
            heads[0]["name"], heads[2]["name"] = heads[2]["name"], heads[0]["name"]
        card_file.write_text(json.dumps(data), encoding="utf-8")
        with pytest.raises(ModelLoadError, match=f"the card {card_file}"):
            HelipadDetector(constant_model, card_path=card_file, refine_boxes=False, search=False)


# --- the shipped model on real images -------------------------------------------------------


def _held_out_samples() -> list[tuple[Path, Path]]:
    """A few real images of the held-out test split, from each source."""
    from companion.vision.training.splits import real_images

    items = real_images(DATA, "test")
    out = []
    for source in sorted({i.source for i in items}):
        mine = [i for i in items if i.source == source]
        out += [(i.image, i.label) for i in mine[:: max(1, len(mine) // 3)][:3]]
    return out


# Frames of the poor-light flight that show the whole pad (benchmarks/ lists them all).
FLIGHT_FRAMES = ("image0010_", "image0060_", "image0100_", "image0140_")


# The runtime check: the shipped model, through this runtime, as the snippet makes
# it (`HelipadDetector()`, its operating threshold), ranks the pad first in real frames. How
# often it clears the threshold over all of them (recall) is the benchmark's business.


def test_the_shipped_model_finds_the_pad_in_real_images() -> None:
    if not det_mod.shipped_model_path().is_file():
        pytest.skip("the shipped model (companion/vision/models/helipad.onnx) is not built yet")
    samples = _held_out_samples()
    if not samples:
        pytest.skip(f"the paper's real images are not under {DATA}")
    import cv2

    from companion.vision.metrics import yolo_labels_to_boxes

    det = HelipadDetector()
    for img_path, lab_path in samples:
        img = cv2.imread(str(img_path))
        h, w = img.shape[:2]
        labels, _ = yolo_labels_to_boxes(np.loadtxt(lab_path, ndmin=2), w, h)
        dets = det.detect(img)
        assert dets, f"no detection in {img_path.name}"
        assert box_iou(dets[0].bbox, labels).max() >= 0.5, img_path.name
    flight = DATA / "helipad-yolo" / "flight-2020-09-25"
    frames = [path for prefix in FLIGHT_FRAMES for path in flight.glob(f"{prefix}*.jpg")]
    assert len(frames) == len(FLIGHT_FRAMES), f"the flight's frames are not all in {flight}"
    for path in frames:
        assert det.detect(cv2.imread(str(path))), f"no detection in {path.name}"


def test_the_shipped_model_is_the_format_the_runtime_promises() -> None:
    # opset >= 17 and a static 1x3xHxW input (the export rules), checked on the
    # shipped files, not only on models exported in the tests
    onnx = pytest.importorskip("onnx", reason="reading the graph needs the [train] extra")
    path = det_mod.shipped_model_path()
    if not path.is_file():
        pytest.skip("the shipped model (companion/vision/models/helipad.onnx) is not built yet")
    model = onnx.load(str(path))
    opsets = {o.domain or "ai.onnx": o.version for o in model.opset_import}
    assert opsets["ai.onnx"] >= 17
    (graph_input,) = model.graph.input
    dims = [
        d.dim_value if d.HasField("dim_value") else d.dim_param
        for d in graph_input.type.tensor_type.shape.dim
    ]
    assert dims[:2] == [1, 3] and all(isinstance(d, int) and d > 0 for d in dims) and len(dims) == 4
    card = HelipadDetector().card
    assert (dims[3], dims[2]) == (card.input_width_px, card.input_height_px)
    assert path.stat().st_size + path.with_name("helipad-box.onnx").stat().st_size <= 4_000_000


def test_a_model_exported_by_the_training_code_runs(tmp_path: Path) -> None:
    pytest.importorskip("torch", reason="exporting a model needs the [train] extra")
    from companion.vision.training.export import tiny_test_model

    model_path, card_path = tiny_test_model(tmp_path)
    det = HelipadDetector(model_path, card_path=card_path, score_threshold=0.01)
    dets = det.detect(np.full((480, 640, 3), 100, np.uint8))
    assert len(dets) <= det.max_detections
    assert det.card.box_map == "pixel_centres"  # export writes it: clipped to -0.5 .. w - 0.5
    for d in dets:
        x1, y1, x2, y2 = d.bbox
        assert -0.5 <= x1 < x2 <= 639.5 and -0.5 <= y1 < y2 <= 479.5 and 0.01 <= d.score <= 1
    assert [d.score for d in dets] == sorted((d.score for d in dets), reverse=True)


def test_area_fast_samples_where_one_resize_would() -> None:
    # A plane survives k x k means and bilinear interpolation unchanged, so each output pixel's
    # value says where it sampled: ((i + 0.5) / s - 0.5), as one cv2.resize by s would.
    ys, xs = np.mgrid[0:480, 0:640].astype(np.float32)
    plane = 0.3 * xs + 0.2 * ys
    out = resize_image(plane, (288, 216), "area_fast")
    oy, ox = np.mgrid[0:216, 0:288].astype(np.float64)
    s = 288 / 640
    np.testing.assert_allclose(
        out, 0.3 * ((ox + 0.5) / s - 0.5) + 0.2 * ((oy + 0.5) / s - 0.5), atol=1e-3
    )
    # a whole ratio is the means alone, to the bit
    img = np.random.default_rng(1).integers(0, 255, (480, 640, 3), dtype=np.uint8)
    np.testing.assert_array_equal(
        resize_image(img, (320, 240), "area_fast"),
        cv2.resize(img, (320, 240), interpolation=cv2.INTER_AREA),
    )
    # no whole factor divides 641: bilinear alone
    odd = np.pad(img, ((0, 0), (0, 1), (0, 0)))
    np.testing.assert_array_equal(
        resize_image(odd, (288, 216), "area_fast"),
        cv2.resize(odd, (288, 216), interpolation=cv2.INTER_LINEAR),
    )


def test_area_fast_averages_the_noise_away_as_area_does() -> None:
    # why it exists: bilinear at 0.45 mixes the 4 nearest pixels, unevenly, so most of a faint
    # pad's sensor noise reaches the network; training resizes by area (means), as this does
    noise = np.random.default_rng(2).normal(128, 30, (480, 640)).clip(0, 255).astype(np.uint8)
    std = {
        r: float(resize_image(noise, (288, 216), r).std()) for r in ("area", "area_fast", "linear")
    }
    assert std["area_fast"] < 0.65 * std["linear"]
    assert std["area_fast"] == pytest.approx(std["area"], rel=0.2)


def test_the_cards_resize_is_the_default(tmp_path: Path) -> None:
    heads = empty_heads()
    path = write_constant_model(tmp_path, heads)
    assert HelipadDetector(path).resize == "linear"  # cards without the key
    data = json.loads(path.with_suffix(".json").read_text())
    data["input"]["resize"] = "area_fast"
    path.with_suffix(".json").write_text(json.dumps(data))
    assert HelipadDetector(path).resize == "area_fast"
    assert HelipadDetector.from_config(DetectorConfig(model_path=path)).resize == "area_fast"
    assert HelipadDetector(path, resize="linear").resize == "linear"
    cfg = DetectorConfig(model_path=path, resize="area")
    assert HelipadDetector.from_config(cfg).resize == "area"


def test_the_resizes_are_named_alike_everywhere(capsys: pytest.CaptureFixture[str]) -> None:
    # the config and the train command repeat the detector's list (see train_cmd)
    import typing

    from companion.cli import build_parser
    from companion.vision.detector import RESIZES

    field = DetectorConfig.model_fields["resize"].annotation
    literal, _ = typing.get_args(field)
    assert typing.get_args(literal) == RESIZES
    with pytest.raises(SystemExit):
        build_parser().parse_args(["train", "--help"])
    assert "--letterbox-resize {" + ",".join(RESIZES) + "}" in capsys.readouterr().out


def test_linear_resize_is_an_option() -> None:
    img = np.random.default_rng(0).integers(0, 255, (480, 640, 3), dtype=np.uint8)
    area, lb = letterbox(img, 416, 416, resize="area")
    linear, lb2 = letterbox(img, 416, 416)
    assert lb == lb2 and area.shape == linear.shape
    assert not np.array_equal(area, linear)
    assert DetectorConfig(resize="linear").resize == "linear"


@pytest.mark.parametrize("kwargs", [{"box_map": "Scaled"}, {"box_map": "pixel-centres"}])
def test_the_letterbox_refuses_a_box_map_it_does_not_know(kwargs: dict[str, Any]) -> None:
    """An unknown box map was taken as "pixel_centres": boxes 0.6 px off at 640x480, and
    clipped to -0.5 where "scaled" clips to 0."""
    img = np.zeros((480, 640, 3), np.uint8)
    with pytest.raises(ValueError, match="box_map"):
        letterbox(img, 288, 224, **kwargs)
    with pytest.raises(ValueError, match="box_map"):
        Letterbox.fit(640, 480, 288, 224, **kwargs)


def test_the_letterbox_refuses_a_resize_it_does_not_know() -> None:
    """An unknown resize raised a bare KeyError."""
    img = np.zeros((480, 640, 3), np.uint8)
    with pytest.raises(ValueError, match="resize"):
        letterbox(img, 288, 224, resize="cubic")  # type: ignore[arg-type]
    with pytest.raises(ValueError, match="resize"):
        resize_image(img, (288, 216), "nearest")  # type: ignore[arg-type]


def test_nms_refuses_an_overlap_that_is_no_number_in_0_1() -> None:
    # NaN compared false everywhere, and only the best box was kept
    boxes, scores = [[0, 0, 10, 10], [50, 50, 60, 60]], [0.9, 0.8]
    for bad in (float("nan"), -0.1, 1.5):
        with pytest.raises(ValueError, match="iou_threshold must be in"):
            nms(boxes, scores, bad)
    assert nms(boxes, scores, 0.5).tolist() == [0, 1]
