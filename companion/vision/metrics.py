"""Detection metrics: box IoU, matching detections to labels, average precision.

Pure numpy, no I/O, shared by the detector benchmark and anyone validating a model. Boxes are
`(x1, y1, x2, y2)` in one pixel frame (any, as long as labels and detections agree); a box of
zero or negative width or height has zero area.

Conventions, PASCAL VOC 2010+ / COCO style for one class:

- Detections of one image are matched to its labels greedily, highest score first: each takes
  the unmatched label it overlaps most, if that IoU is at least the threshold (a true
  positive); otherwise it is a false positive. A label matches at most one detection.
- Average precision is the area under the precision-recall curve with precision made
  monotonic (the "all points" interpolation, not the 11-point one), over every detection of
  every image ranked by score together; detections of equal score are one point of the
  curve, so that the AP does not depend on the order of the images or of their detections.
- `median_top_iou`: per labelled image, the IoU between its label and the image's
  highest-scoring detection (the one the landing pipeline uses), 0 where there is none.
- `ap_interval`: a percentile bootstrap over whole images of that AP, for how far another
  draw of as many images could move it.
- Ignored labels (`ignore`), as PASCAL VOC's "difficult" objects: a detection is first
  matched to the other labels as above; one that matches none of them but overlaps an
  ignored label by at least the threshold is neither a true nor a false positive and is left
  out (any number of them, as in VOC; COCO lets an ignored object absorb only one, and VOC
  matches the best overlap first, counted or not), and ignored labels are not counted. So a
  figure over the labels kept is what it would be if the ignored objects were absent, with no
  detection of them counted against it.

Exceptions::

    MetricsError (ValueError)   boxes or scores of the wrong shape, or NaN
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
import numpy.typing as npt

FloatArray = npt.NDArray[np.float64]
BoolArray = npt.NDArray[np.bool_]
IntArray = npt.NDArray[np.int64]


class MetricsError(ValueError):
    """Boxes or scores of the wrong shape, or not finite."""


def _numbers(values: npt.ArrayLike, what: str) -> FloatArray:
    """`values` as a float array; `MetricsError` (naming `what`) where numpy cannot make
    one (ragged rows, text)."""
    try:
        return np.asarray(values, dtype=np.float64)
    except (TypeError, ValueError) as exc:
        raise MetricsError(f"{what} must be numbers of one shape: {exc}") from exc


def as_boxes(boxes: npt.ArrayLike) -> FloatArray:
    """Boxes as a float array of shape (N, 4); raises `MetricsError` otherwise."""
    arr = _numbers(boxes, "boxes")
    if arr.size == 0:
        return np.zeros((0, 4), dtype=np.float64)
    if arr.ndim == 1 and arr.shape[0] == 4:
        arr = arr[None]
    if arr.ndim != 2 or arr.shape[1] != 4:
        raise MetricsError(f"boxes must have shape (N, 4), got {arr.shape}")
    if not np.all(np.isfinite(arr)):
        raise MetricsError("boxes contain NaN or infinity")
    return arr


def box_area(boxes: npt.ArrayLike) -> FloatArray:
    """Areas of boxes (N, 4); zero for empty or inverted boxes."""
    b = as_boxes(boxes)
    return np.asarray(
        np.clip(b[:, 2] - b[:, 0], 0.0, None) * np.clip(b[:, 3] - b[:, 1], 0.0, None),
        dtype=np.float64,
    )


def box_iou(a: npt.ArrayLike, b: npt.ArrayLike) -> FloatArray:
    """Intersection over union of every box in `a` (N, 4) with every box in `b` (M, 4): (N, M).

    Two empty boxes have IoU 0.
    """
    ba, bb = as_boxes(a), as_boxes(b)
    x1 = np.maximum(ba[:, None, 0], bb[None, :, 0])
    y1 = np.maximum(ba[:, None, 1], bb[None, :, 1])
    x2 = np.minimum(ba[:, None, 2], bb[None, :, 2])
    y2 = np.minimum(ba[:, None, 3], bb[None, :, 3])
    inter = np.clip(x2 - x1, 0.0, None) * np.clip(y2 - y1, 0.0, None)
    union = box_area(ba)[:, None] + box_area(bb)[None, :] - inter
    with np.errstate(invalid="ignore", divide="ignore"):
        iou = np.where(union > 0, inter / union, 0.0)
    return np.asarray(iou, dtype=np.float64)


@dataclass(frozen=True, slots=True, eq=False)
class ImageMatch:
    """Detections of one image matched to its labels.

    `order` sorts the detections by score, highest first; `true_positive[k]`,
    `matched_label[k]` (-1 when unmatched) and `ignored[k]` (it matched only an ignored label)
    belong to detection `order[k]`, and `iou[k]` is its IoU with the matched label (0 when
    unmatched). `n_labels` counts the labels not ignored.
    """

    order: IntArray
    scores: FloatArray
    true_positive: BoolArray
    matched_label: IntArray
    iou: FloatArray
    ignored: BoolArray
    n_labels: int


def match_detections(
    boxes: npt.ArrayLike,
    scores: npt.ArrayLike,
    labels: npt.ArrayLike,
    iou_threshold: float = 0.5,
    ignore: npt.ArrayLike | None = None,
) -> ImageMatch:
    """Greedy matching of one image's detections to its labels (see the module docstring);
    `ignore`, one flag per label, marks the labels to ignore."""
    det = as_boxes(boxes)
    sc = _numbers(scores, "scores").reshape(-1)
    gt = as_boxes(labels)
    skip = np.zeros(len(gt), dtype=bool) if ignore is None else np.asarray(ignore).reshape(-1)
    if len(skip) != len(gt) or (len(skip) and skip.dtype != np.bool_):
        raise MetricsError(f"ignore must be {len(gt)} booleans, one per label")
    skip = skip.astype(bool)
    if len(sc) != len(det):
        raise MetricsError(f"{len(det)} boxes but {len(sc)} scores")
    if not np.all(np.isfinite(sc)):
        raise MetricsError("scores contain NaN or infinity")
    if not 0.0 < iou_threshold <= 1.0:
        raise MetricsError(f"IoU threshold must be in (0, 1], got {iou_threshold}")
    order = np.argsort(-sc, kind="stable").astype(np.int64)
    ious = box_iou(det[order], gt)
    taken = np.zeros(len(gt), dtype=bool)
    tp = np.zeros(len(det), dtype=bool)
    matched = np.full(len(det), -1, dtype=np.int64)
    matched_iou = np.zeros(len(det), dtype=np.float64)
    dropped = np.zeros(len(det), dtype=bool)
    # Without ignored labels only a detection overlapping some label by the threshold can
    # match (and none is dropped): the others are false whatever came before, so the loop
    # visits those alone, not a frame's ~100 low-scored boxes at validation's score floor at
    # each of mAP@0.5:0.95's ten IoUs (a third of a validation pass's time otherwise).
    # (With no label there is no such detection, and no ignored label: nothing is visited.)
    rows = range(len(det)) if skip.any() else np.flatnonzero((ious >= iou_threshold).any(axis=1))
    for k in rows:
        candidates = np.where(taken | skip, -1.0, ious[k])
        j = int(np.argmax(candidates))
        if candidates[j] >= iou_threshold:
            taken[j] = True
            tp[k] = True
            matched[k] = j
            matched_iou[k] = candidates[j]
        elif skip.any() and ious[k][skip].max() >= iou_threshold:
            dropped[k] = True
    return ImageMatch(
        order=order,
        scores=sc[order],
        true_positive=tp,
        matched_label=matched,
        iou=matched_iou,
        ignored=dropped,
        n_labels=int(len(gt) - skip.sum()),
    )


def average_precision(scores: npt.ArrayLike, true_positive: npt.ArrayLike, n_labels: int) -> float:
    """Area under the monotonic precision-recall curve ("all points" interpolation).

    `scores` and `true_positive` cover every detection of every image; `n_labels` counts all
    labels (`MetricsError` where fewer than the true positives). Detections of equal score
    are one point of the curve (as a threshold sees them), so the AP does not depend on
    their order. With no labels the AP is undefined and this returns NaN.
    """
    sc = _numbers(scores, "scores").reshape(-1)
    tp = np.asarray(true_positive, dtype=bool).reshape(-1)
    if len(sc) != len(tp):
        raise MetricsError(f"{len(sc)} scores but {len(tp)} true-positive flags")
    if not np.all(np.isfinite(sc)):
        # a NaN-scored false box sorted nowhere and was never counted: AP 1.0
        raise MetricsError("scores contain NaN or infinity")
    if n_labels <= 0:
        return float("nan")
    if tp.sum() > n_labels:
        raise MetricsError(f"{int(tp.sum())} true positives but {n_labels} labels")
    if len(sc) == 0:
        return 0.0
    order = np.argsort(-sc, kind="stable")
    hits = tp[order].astype(np.float64)
    # one point of the curve per distinct score, after the last detection of each run of
    # equal scores: a threshold keeps all of them or none, whatever order they came in
    ranked = sc[order]
    last = np.append(ranked[1:] != ranked[:-1], True)
    cum_tp = np.cumsum(hits)[last]
    cum_fp = np.cumsum(1.0 - hits)[last]
    recall = cum_tp / n_labels
    precision = cum_tp / (cum_tp + cum_fp)
    r = np.concatenate(([0.0], recall, [recall[-1]]))
    p = np.concatenate(([1.0], precision, [0.0]))
    p = np.maximum.accumulate(p[::-1])[::-1]
    return float(np.sum((r[1:] - r[:-1]) * p[1:]))


@dataclass(frozen=True, slots=True)
class DetectionMetrics:
    """Summary over a set of images at one IoU threshold.

    `precision` and `recall` count every detection given (apply the operating threshold
    before evaluating to get them at that threshold); `median_top_iou` is defined in the
    module docstring.
    """

    iou_threshold: float
    ap: float
    precision: float
    recall: float
    n_images: int
    n_labels: int
    n_detections: int
    true_positives: int
    false_positives: int
    median_top_iou: float


def evaluate(
    images: Sequence[tuple[npt.ArrayLike, npt.ArrayLike, npt.ArrayLike]],
    iou_threshold: float = 0.5,
    ignore: Sequence[npt.ArrayLike] | None = None,
) -> DetectionMetrics:
    """Evaluates `(boxes, scores, labels)` per image; `ignore`, one array of flags per image
    (one per label), marks labels to ignore. See the module docstring."""
    if ignore is not None and len(ignore) != len(images):
        raise MetricsError(f"{len(images)} images but {len(ignore)} arrays of ignore flags")
    all_scores: list[FloatArray] = []
    all_tp: list[BoolArray] = []
    top_ious: list[float] = []
    n_labels = 0
    for i, (boxes, scores, labels) in enumerate(images):
        m = match_detections(
            boxes, scores, labels, iou_threshold, None if ignore is None else ignore[i]
        )
        kept = ~m.ignored
        all_scores.append(m.scores[kept])
        all_tp.append(m.true_positive[kept])
        n_labels += m.n_labels
        if m.n_labels:
            counted = m.order[kept]
            gt = as_boxes(labels)
            if ignore is not None:
                gt = gt[~np.asarray(ignore[i], dtype=bool).reshape(-1)]
            if len(counted):
                top = as_boxes(boxes)[counted[0]]
                top_ious.append(float(box_iou(top, gt).max()))
            else:
                top_ious.append(0.0)
    scores_cat = np.concatenate(all_scores) if all_scores else np.zeros(0)
    tp_cat = np.concatenate(all_tp) if all_tp else np.zeros(0, dtype=bool)
    n_tp = int(tp_cat.sum())
    n_det = len(tp_cat)
    return DetectionMetrics(
        iou_threshold=iou_threshold,
        ap=average_precision(scores_cat, tp_cat, n_labels),
        precision=n_tp / n_det if n_det else float("nan"),
        recall=n_tp / n_labels if n_labels else float("nan"),
        n_images=len(images),
        n_labels=n_labels,
        n_detections=n_det,
        true_positives=n_tp,
        false_positives=n_det - n_tp,
        median_top_iou=float(np.median(top_ious)) if top_ious else float("nan"),
    )


@dataclass(frozen=True, slots=True)
class APInterval:
    """A percentile bootstrap interval of the AP over images: the images resampled with
    replacement `resamples` times, each draw's AP computed as `evaluate` does.

    `ap` is the AP of the images as given; `low` and `high` bound the central `confidence`
    share of the draws' APs, `std` is their standard deviation (draws with no label left out).
    """

    ap: float
    low: float
    high: float
    std: float
    confidence: float
    resamples: int


def ap_interval(
    images: Sequence[tuple[npt.ArrayLike, npt.ArrayLike, npt.ArrayLike]],
    iou_threshold: float = 0.5,
    ignore: Sequence[npt.ArrayLike] | None = None,
    *,
    resamples: int = 1000,
    confidence: float = 0.95,
    seed: int = 0,
) -> APInterval:
    """How far the AP of `images` (as `evaluate`'s) could move with another draw of as many
    images from the same source: a seeded percentile bootstrap over whole images (one
    image's detections and labels stay together, since they are matched together)."""
    if resamples < 1:
        raise MetricsError(f"resamples must be at least 1, got {resamples}")
    if not 0.0 < confidence < 1.0:
        raise MetricsError(f"confidence must be in (0, 1), got {confidence}")
    if ignore is not None and len(ignore) != len(images):
        raise MetricsError(f"{len(images)} images but {len(ignore)} arrays of ignore flags")
    # Match once: a resampled image keeps its matches, so each draw only re-ranks.
    scores, hits, labels = [], [], []
    for i, (boxes, sc, gt) in enumerate(images):
        m = match_detections(boxes, sc, gt, iou_threshold, None if ignore is None else ignore[i])
        scores.append(m.scores[~m.ignored])
        hits.append(m.true_positive[~m.ignored])
        labels.append(m.n_labels)

    def ap_of(idx: Sequence[int]) -> float:
        if not len(idx):
            return float("nan")
        return average_precision(
            np.concatenate([scores[k] for k in idx]),
            np.concatenate([hits[k] for k in idx]),
            int(sum(labels[k] for k in idx)),
        )

    rng = np.random.default_rng(seed)
    n = len(images)
    draws = np.array([ap_of(rng.integers(0, n, n).tolist()) for _ in range(resamples if n else 0)])
    draws = draws[np.isfinite(draws)]
    tail = (1.0 - confidence) / 2.0 * 100.0
    low, high = (
        (float(np.percentile(draws, tail)), float(np.percentile(draws, 100.0 - tail)))
        if len(draws)
        else (float("nan"), float("nan"))
    )
    return APInterval(
        ap=ap_of(range(n)),
        low=low,
        high=high,
        std=float(np.std(draws)) if len(draws) else float("nan"),
        confidence=confidence,
        resamples=resamples,
    )


def yolo_labels_to_boxes(
    rows: npt.ArrayLike, width: int, height: int
) -> tuple[FloatArray, IntArray]:
    """YOLO label rows `class cx cy w h` (normalised) to pixel boxes (N, 4) and class ids.

    Pixel boxes use the image's edges as 0 and `width`/`height` (the YOLO convention).
    `rows` is (N, 5), or one row (5,); another shape, or a class that is not a whole number
    from 0, raises `MetricsError`.
    """
    arr = _numbers(rows, "YOLO label rows")
    if arr.size == 0:
        return np.zeros((0, 4)), np.zeros(0, dtype=np.int64)
    if arr.ndim == 1:
        arr = arr[None]
    if arr.ndim != 2 or arr.shape[1] != 5:
        raise MetricsError(f"YOLO label rows must be `class cx cy w h`, (N, 5), got {arr.shape}")
    ids = arr[:, 0]
    if not np.all((ids >= 0) & (ids == np.floor(ids)) & np.isfinite(ids)):  # NaN fails too
        raise MetricsError(f"YOLO label rows: classes must be whole numbers from 0, got {ids}")
    sizes_ok = arr[:, 3:5] > 0
    if not np.all(sizes_ok):
        row = int(np.flatnonzero(~sizes_ok.all(axis=1))[0])
        raise MetricsError(
            f"YOLO label rows: w and h must be positive, row {row} has {arr[row, 3:5].tolist()}"
        )
    cx, cy, w, h = arr[:, 1] * width, arr[:, 2] * height, arr[:, 3] * width, arr[:, 4] * height
    boxes = np.column_stack((cx - w / 2, cy - h / 2, cx + w / 2, cy + h / 2))
    return as_boxes(boxes), arr[:, 0].astype(np.int64)
