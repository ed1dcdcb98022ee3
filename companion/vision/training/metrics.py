"""Detection metrics (numpy): decoding the raw heads, NMS, average precision, IoU.

`decode_heads` follows the export contract exactly (see `export`), so validation scores the
same boxes the runtime will see.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np
import numpy.typing as npt

from companion.vision.metrics import box_iou

FloatArray = npt.NDArray[np.float64]


def _sigmoid(x: FloatArray) -> FloatArray:
    return np.asarray(1.0 / (1.0 + np.exp(-np.clip(x, -60, 60))), dtype=np.float64)


def decode_heads(
    heads: Sequence[npt.NDArray[np.floating]],
    strides: Sequence[int],
    anchors: Sequence[Sequence[tuple[float, float]]],
    *,
    conf: float = 0.001,
) -> FloatArray:
    """Boxes (N, 5) = (x1, y1, x2, y2, score) in network-input pixels from raw head tensors
    (A*(5+C), Hs, Ws) of one image, score = sigmoid(obj) * max sigmoid(cls), above `conf`."""
    out = []
    for raw, stride, anc in zip(heads, strides, anchors, strict=True):
        t = np.asarray(raw, dtype=np.float64)
        a = len(anc)
        c, hs, ws = t.shape
        t = t.reshape(a, c // a, hs, ws)
        gy, gx = np.mgrid[0:hs, 0:ws]
        for i, (aw, ah) in enumerate(anc):
            p = t[i]
            score = _sigmoid(p[4]) * _sigmoid(p[5:]).max(axis=0)
            keep = score > conf
            if not keep.any():
                continue
            bx = (_sigmoid(p[0][keep]) + gx[keep]) * stride
            by = (_sigmoid(p[1][keep]) + gy[keep]) * stride
            bw = np.exp(np.clip(p[2][keep], -20, 10)) * aw
            bh = np.exp(np.clip(p[3][keep], -20, 10)) * ah
            out.append(
                np.column_stack((bx - bw / 2, by - bh / 2, bx + bw / 2, by + bh / 2, score[keep]))
            )
    if not out:
        return np.zeros((0, 5))
    return np.vstack(out)


def nms(dets: FloatArray, iou: float = 0.45, max_det: int = 100, top_k: int = 300) -> FloatArray:
    """Greedy non-maximum suppression of (N, 5) detections (the `top_k` best), best first."""
    order = np.argsort(-dets[:, 4])[:top_k]
    d = dets[order]
    keep: list[int] = []
    suppressed = np.zeros(len(d), bool)
    for i in range(len(d)):
        if suppressed[i]:
            continue
        keep.append(i)
        if len(keep) >= max_det:
            break
        suppressed |= box_iou(d[i, :4], d[:, :4])[0] > iou
    return d[keep]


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
