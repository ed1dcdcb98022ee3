"""Scores an exported model (ONNX + card) on the held-out data, with onnxruntime and the
card's own decoding contract (no torch): the figures that go into the model card.

Held out (see `splits`): the real test split, the synthetic test split, a synthetic pad-free
series with the test seed, and the frames of `helipad-yolo/flight-2020-09-25` (unlabelled:
reported as the share of frames with a detection at the operating threshold).
"""

from __future__ import annotations

import json
import time
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import cv2
import numpy as np
import numpy.typing as npt

from companion.vision.training.data import dataset_pairs, letterbox, read_yolo_labels, to_chw_rgb
from companion.vision.training.metrics import (
    decode_heads,
    detection_metrics,
    nms,
    recall_and_false_positives,
)
from companion.vision.training.splits import real_images

FloatArray = npt.NDArray[np.float64]


class OnnxYolo:
    """An exported model run as its card says (letterbox, decode, NMS), one image at a time."""

    def __init__(self, onnx_path: Path | str, card: dict[str, Any], *, threads: int = 1) -> None:
        import onnxruntime as ort

        so = ort.SessionOptions()
        so.intra_op_num_threads = threads
        so.inter_op_num_threads = 1
        self.session = ort.InferenceSession(str(onnx_path), so, providers=["CPUExecutionProvider"])
        self.size = (int(card["input"]["width"]), int(card["input"]["height"]))
        self.names = [o["name"] for o in card["outputs"]]
        self.strides = [int(o["stride"]) for o in card["outputs"]]
        self.anchors = [[(float(w), float(h)) for w, h in o["anchors_px"]] for o in card["outputs"]]
        self.xy_scales = [float(o.get("xy_scale", 1.0)) for o in card["outputs"]]
        self.nms_iou = float(card.get("nms_iou", 0.45))

    def detect(self, image_bgr: npt.NDArray[np.uint8], conf: float = 0.001) -> FloatArray:
        """Detections (N, 5) = (x1, y1, x2, y2, score) in the image's pixels, best first."""
        canvas, scale, (px, py) = letterbox(image_bgr, self.size)
        heads = self.session.run(self.names, {"images": to_chw_rgb(canvas)[None]})
        dets = decode_heads(
            [h[0] for h in heads], self.strides, self.anchors, conf=conf, xy_scales=self.xy_scales
        )
        if len(dets) == 0:
            return dets
        dets = nms(dets, self.nms_iou)
        dets[:, [0, 2]] = ((dets[:, [0, 2]] - px) / scale).clip(0, image_bgr.shape[1])
        dets[:, [1, 3]] = ((dets[:, [1, 3]] - py) / scale).clip(0, image_bgr.shape[0])
        return dets


def _imread(path: Path) -> npt.NDArray[np.uint8]:
    img = cv2.imread(str(path), cv2.IMREAD_COLOR)
    if img is None:
        raise OSError(f"{path}: cannot read image")
    return np.asarray(img, np.uint8)


def _score(model: OnnxYolo, pairs: Sequence[tuple[Path, Path]], threshold: float) -> dict[str, Any]:
    dets, truths = [], []
    for image, label in pairs:
        img = _imread(image)
        h, w = img.shape[:2]
        truths.append(read_yolo_labels(label, w, h) if label.is_file() else np.zeros((0, 4)))
        dets.append(model.detect(img))
    out: dict[str, Any] = {"images": len(pairs)}
    if any(len(t) for t in truths):
        out.update(detection_metrics(dets, truths))
    recall, fp, free = recall_and_false_positives(dets, truths, threshold)
    if recall == recall:  # not NaN: there were pads to find
        out["recall_at_threshold"] = recall
    if free:
        out["pad_free_images"] = free
        out["false_positives_at_threshold"] = fp
    return {k: (round(v, 4) if isinstance(v, float) else v) for k, v in out.items()}


def evaluate_held_out(
    onnx_path: Path | str,
    card: dict[str, Any],
    *,
    data_root: Path | str | None,
    synthetic_dirs: Sequence[Path | str] = (),
    pad_free_dirs: Sequence[Path | str] = (),
) -> dict[str, Any]:
    """Held-out figures of a model at its card's operating threshold."""
    model = OnnxYolo(onnx_path, card)
    thr = float(card["operating_threshold"])
    result: dict[str, Any] = {"operating_threshold": thr}
    if data_root is not None and Path(data_root).is_dir():
        test = real_images(data_root, "test")
        result["real_test"] = _score(model, [(i.image, i.label) for i in test], thr)
        for source in sorted({i.source for i in test}):
            pairs = [(i.image, i.label) for i in test if i.source == source]
            result[f"real_test/{source}"] = _score(model, pairs, thr)
        flight = sorted((Path(data_root) / "helipad-yolo" / "flight-2020-09-25").glob("*.jpg"))
        if flight:
            hits = sum(
                int(len(d) > 0 and d[0, 4] >= thr)
                for d in (model.detect(_imread(f)) for f in flight)
            )
            result["flight-2020-09-25"] = {
                "frames": len(flight),
                "frames_with_detection": hits,
                "note": "all frames, including those where the pad is partly out of view",
            }
    for d in synthetic_dirs:
        result[f"synthetic_test/{Path(d).name}"] = _score(model, dataset_pairs(d), thr)
    for d in pad_free_dirs:
        result[f"synthetic_pad_free/{Path(d).name}"] = _score(model, dataset_pairs(d), thr)
    result["latency_ms_640x480_1thread"] = round(_latency(model), 2)
    return result


def _latency(model: OnnxYolo, n: int = 100) -> float:
    img = np.random.default_rng(0).integers(0, 255, (480, 640, 3), dtype=np.uint8)
    for _ in range(5):
        model.detect(img, conf=0.25)
    t = time.perf_counter()
    for _ in range(n):
        model.detect(img, conf=0.25)
    return (time.perf_counter() - t) / n * 1000.0


def load_card(path: Path | str) -> dict[str, Any]:
    """Reads a model card."""
    card: dict[str, Any] = json.loads(Path(path).read_text())
    return card
