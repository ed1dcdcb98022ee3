"""Detection metrics (numpy): decoding the raw heads, NMS, average precision, IoU.

Decoding and NMS are the runtime's (`companion.vision.detector`), so validation scores the
same boxes the detector will see.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np
import numpy.typing as npt

from companion.vision.detector import decode_head
from companion.vision.detector import nms as detector_nms
from companion.vision.metrics import box_iou

FloatArray = npt.NDArray[np.float64]


def decode_heads(
    heads: Sequence[npt.NDArray[np.floating]],
    strides: Sequence[int],
    anchors: Sequence[Sequence[tuple[float, float]]],
    *,
    conf: float = 0.001,
    xy_scales: Sequence[float] | None = None,
) -> FloatArray:
    """Boxes (N, 5) = (x1, y1, x2, y2, score) in network-input pixels from raw head tensors
    (A*(5+C), Hs, Ws) of one image, score = sigmoid(obj) * max sigmoid(cls), at least `conf`.

    The runtime's own `decode_head` does the work, so validation scores the boxes the
    detector will see."""
    scales = [1.0] * len(strides) if xy_scales is None else list(xy_scales)
    out = []
    for raw, stride, anc, xy in zip(heads, strides, anchors, scales, strict=True):
        t = np.asarray(raw)
        n_classes = t.shape[0] // len(anc) - 5
        boxes, scores, _ = decode_head(t[None], stride, anc, n_classes, conf, xy)
        out.append(np.column_stack((boxes, scores)))
    return np.vstack(out) if out else np.zeros((0, 5))


def nms(dets: FloatArray, iou: float = 0.45, max_det: int = 100, top_k: int = 300) -> FloatArray:
    """Greedy non-maximum suppression of (N, 5) detections (the `top_k` best), best first:
    the runtime's `nms` on (x1, y1, x2, y2, score) rows."""
    d = dets[np.argsort(-dets[:, 4], kind="stable")[:top_k]]
    return d[detector_nms(d[:, :4], d[:, 4], iou, max_det)]


def average_precision(
    detections: Sequence[FloatArray], truths: Sequence[FloatArray], iou_threshold: float
) -> float:
    """COCO-style (101-point interpolated) AP over images: detections (N, 5) and true boxes
    (M, 4) per image; a detection matches the best unmatched truth above the threshold."""
    scores, hits = [], []
    n_true = sum(len(t) for t in truths)
    for det, tru in zip(detections, truths, strict=True):
        order = np.argsort(-det[:, 4]) if len(det) else np.zeros(0, int)
        used = np.zeros(len(tru), bool)
        ious = box_iou(det[:, :4], tru) if len(tru) and len(det) else np.zeros((len(det), 0))
        for i in order:
            scores.append(det[i, 4])
            hit = False
            if ious.shape[1]:
                cand = np.where(~used, ious[i], -1.0)
                j = int(np.argmax(cand))
                if cand[j] >= iou_threshold:
                    used[j] = True
                    hit = True
            hits.append(hit)
    if n_true == 0:
        return float("nan")
    if not scores:
        return 0.0
    order = np.argsort(-np.asarray(scores), kind="stable")
    tp = np.cumsum(np.asarray(hits)[order])
    fp = np.cumsum(~np.asarray(hits)[order])
    recall = tp / n_true
    precision = tp / np.maximum(tp + fp, 1e-12)
    envelope = np.maximum.accumulate(precision[::-1])[::-1]
    points = np.linspace(0, 1, 101)
    idx = np.searchsorted(recall, points, side="left")
    return float(np.mean([envelope[i] if i < len(envelope) else 0.0 for i in idx]))


def detection_metrics(
    detections: Sequence[FloatArray], truths: Sequence[FloatArray]
) -> dict[str, float]:
    """mAP@0.5, mAP@0.5:0.95 and the median IoU of each true box with its best detection
    (0 where none overlaps)."""
    map50 = average_precision(detections, truths, 0.5)
    maps = [average_precision(detections, truths, t) for t in np.arange(0.5, 0.96, 0.05)]
    best = []
    for det, tru in zip(detections, truths, strict=True):
        if len(tru) == 0:
            continue
        if len(det) == 0:
            best.extend([0.0] * len(tru))
            continue
        best.extend(box_iou(tru, det[:, :4]).max(axis=1).tolist())
    return {
        "map50": map50,
        "map50_95": float(np.mean(maps)),
        "median_iou": float(np.median(best)) if best else float("nan"),
    }


def recall_and_false_positives(
    detections: Sequence[FloatArray],
    truths: Sequence[FloatArray],
    threshold: float,
    iou_threshold: float = 0.5,
) -> tuple[float, int, int]:
    """At a score threshold: (recall, false positives on pad-free images, pad-free images)."""
    found = total = fp = free = 0
    for det, tru in zip(detections, truths, strict=True):
        d = det[det[:, 4] >= threshold]
        if len(tru) == 0:
            free += 1
            fp += len(d)
            continue
        total += len(tru)
        if len(d):
            found += int((box_iou(tru, d[:, :4]).max(axis=1) >= iou_threshold).sum())
    return (found / total if total else float("nan")), fp, free
