"""Anchors from k-means on the training boxes with the IoU distance (YOLOv2's d = 1 - IoU,
boxes compared by width and height only, as if they shared a centre)."""

from __future__ import annotations

import numpy as np
import numpy.typing as npt

FloatArray = npt.NDArray[np.float64]


def wh_iou(wh: FloatArray, centroids: FloatArray) -> FloatArray:
    """IoU of boxes (N, 2) against centroids (K, 2), both centred at the origin: (N, K)."""
    inter = np.minimum(wh[:, None, 0], centroids[None, :, 0]) * np.minimum(
        wh[:, None, 1], centroids[None, :, 1]
    )
    union = wh[:, None, 0] * wh[:, None, 1] + centroids[None, :, 0] * centroids[None, :, 1]
    return np.asarray(inter / (union - inter), dtype=np.float64)


def kmeans_anchors(
    wh: npt.ArrayLike, k: int, *, seed: int = 0, iterations: int = 300
) -> FloatArray:
    """`k` anchors (K, 2) sorted by area from box sizes (N, 2), by k-means with 1 - IoU as the
    distance (k-means++ seeding, centroids as medians). Raises ValueError with fewer than k
    distinct boxes."""
    boxes = np.asarray(wh, dtype=np.float64).reshape(-1, 2)
    boxes = boxes[(boxes > 0).all(axis=1)]
    if len(np.unique(boxes, axis=0)) < k:
        distinct = len(np.unique(boxes, axis=0))
        raise ValueError(f"need at least {k} distinct box sizes, got {distinct}")
    rng = np.random.default_rng(seed)
    centroids = boxes[[int(rng.integers(len(boxes)))]]
    while len(centroids) < k:
        d = 1.0 - wh_iou(boxes, centroids).max(axis=1)
        p = d**2 / np.sum(d**2)
        centroids = np.vstack((centroids, boxes[int(rng.choice(len(boxes), p=p))]))
    assign = np.full(len(boxes), -1)
    for _ in range(iterations):
        new = np.argmax(wh_iou(boxes, centroids), axis=1)
        if np.array_equal(new, assign):
            break
        assign = new
        for j in range(k):
            members = boxes[assign == j]
            if len(members):
                centroids[j] = np.median(members, axis=0)
    order = np.argsort(centroids.prod(axis=1))
    return np.asarray(centroids[order], dtype=np.float64)


def mean_best_iou(wh: npt.ArrayLike, anchors: npt.ArrayLike) -> float:
    """The mean over boxes of the IoU with their best anchor (how well anchors fit)."""
    boxes = np.asarray(wh, dtype=np.float64).reshape(-1, 2)
    return float(wh_iou(boxes, np.asarray(anchors, dtype=np.float64)).max(axis=1).mean())
