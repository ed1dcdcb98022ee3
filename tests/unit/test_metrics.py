"""Detection metrics: IoU, greedy matching and average precision on hand-made cases."""

from __future__ import annotations

from typing import Any

import numpy as np
import pytest

from companion.vision.metrics import (
    MetricsError,
    ap_interval,
    average_precision,
    box_iou,
    evaluate,
    match_detections,
    yolo_labels_to_boxes,
)


def test_iou_known_values() -> None:
    a = [[0, 0, 10, 10]]
    b = [[0, 0, 10, 10], [5, 0, 15, 10], [20, 20, 30, 30], [0, 0, 5, 5], [3, 3, 3, 9]]
    np.testing.assert_allclose(box_iou(a, b)[0], [1.0, 1 / 3, 0.0, 0.25, 0.0])
    assert box_iou(np.zeros((0, 4)), b).shape == (0, 5)
    assert box_iou([1, 1, 1, 1], [1, 1, 1, 1])[0, 0] == 0.0


def test_iou_rejects_bad_shapes_and_nan() -> None:
    with pytest.raises(MetricsError):
        box_iou([[0, 0, 1]], [[0, 0, 1, 1]])
    with pytest.raises(MetricsError):
        box_iou([[0, 0, np.nan, 1]], [[0, 0, 1, 1]])


def test_matching_is_greedy_by_score_and_one_to_one() -> None:
    labels = [[0, 0, 10, 10], [100, 100, 110, 110]]
    boxes = [[1, 1, 11, 11], [0, 0, 10, 10], [100, 100, 111, 111], [50, 50, 60, 60]]
    scores = [0.6, 0.9, 0.8, 0.95]
    m = match_detections(boxes, scores, labels, 0.5)
    assert m.order.tolist() == [3, 1, 2, 0]
    assert m.true_positive.tolist() == [False, True, True, False]  # the 0.6 box is a duplicate
    assert m.matched_label.tolist() == [-1, 0, 1, -1]
    assert m.iou[1] == 1.0


@pytest.mark.parametrize("iou_threshold", [0.5, 0.75])
def test_matching_is_the_greedy_definition(iou_threshold: float) -> None:
    rng = np.random.default_rng(4)
    for n_det, n_gt in [(0, 2), (5, 0), (40, 1), (40, 3), (100, 6)]:
        centres = rng.uniform(0, 100, (n_gt, 2))
        labels = np.column_stack((centres - 10, centres + 10))
        near = labels[rng.integers(0, max(n_gt, 1), n_det)] if n_gt else np.zeros((n_det, 4))
        boxes = near + rng.normal(0, 4, (n_det, 4))
        scores = np.round(rng.random(n_det), 1)  # ties too
        m = match_detections(boxes, scores, labels, iou_threshold)
        # the definition: each detection in score order takes the free label it overlaps most
        ious = box_iou(boxes, labels) if n_gt else np.zeros((n_det, 0))
        taken: set[int] = set()
        want = []
        for k in np.argsort(-scores, kind="stable"):
            free = [(ious[k, j], j) for j in range(n_gt) if j not in taken]
            best = max(free, default=(0.0, -1), key=lambda t: (t[0], -t[1]))
            hit = best[0] >= iou_threshold
            want.append(best[1] if hit else -1)
            if hit:
                taken.add(best[1])
        assert m.matched_label.tolist() == want
        assert m.true_positive.tolist() == [j >= 0 for j in want]


def test_ap_of_a_perfect_detector_is_one_and_of_none_is_zero() -> None:
    assert average_precision([0.9, 0.8], [True, True], 2) == pytest.approx(1.0)
    assert average_precision([], [], 3) == 0.0
    assert np.isnan(average_precision([0.5], [False], 0))


def test_ap_all_points_interpolation() -> None:
    # Ranked: TP, FP, TP, FP with 3 labels. Precision 1, 1/2, 2/3, 1/2; recall 1/3, 1/3, 2/3,
    # 2/3. Monotonic precision: 1 up to recall 1/3, 2/3 up to recall 2/3, 0 beyond.
    ap = average_precision([0.9, 0.8, 0.7, 0.6], [True, False, True, False], 3)
    assert ap == pytest.approx(1 / 3 * 1 + 1 / 3 * 2 / 3)
    # A false positive ranked below every true positive costs nothing.
    assert average_precision([0.9, 0.8, 0.1], [True, True, False], 2) == pytest.approx(1.0)
    # One ranked above costs.
    assert average_precision([0.9, 0.8, 0.7], [False, True, True], 2) < 1.0


def test_evaluate_over_images() -> None:
    images = [
        ([[0, 0, 10, 10]], [0.9], [[0, 0, 10, 10]]),
        ([[0, 0, 10, 8], [30, 30, 40, 40]], [0.3, 0.8], [[0, 0, 10, 10]]),  # top one is wrong
        (np.zeros((0, 4)), [], [[5, 5, 15, 15]]),  # a miss
        ([[1, 1, 2, 2]], [0.2], np.zeros((0, 4))),  # a false positive on a pad-free image
    ]
    r = evaluate(images, 0.5)
    assert (r.n_images, r.n_labels, r.n_detections) == (4, 3, 4)
    assert (r.true_positives, r.false_positives) == (2, 2)
    assert r.recall == pytest.approx(2 / 3)
    assert r.precision == pytest.approx(0.5)
    # Top-1 IoUs per labelled image: 1.0, 0.0 (the 0.8 box), 0.0 (nothing).
    assert r.median_top_iou == 0.0
    # Ranked: 0.9 TP, 0.8 FP, 0.3 TP, 0.2 FP -> precision 1 to recall 1/3, 2/3 to recall 2/3.
    assert r.ap == pytest.approx(1 / 3 + 1 / 3 * 2 / 3)


def test_yolo_labels_to_boxes() -> None:
    boxes, ids = yolo_labels_to_boxes([[0, 0.5, 0.5, 0.25, 0.5]], 640, 480)
    np.testing.assert_allclose(boxes, [[240, 120, 400, 360]])
    assert ids.tolist() == [0]
    assert yolo_labels_to_boxes([], 10, 10)[0].shape == (0, 4)


def test_an_ignored_label_absorbs_its_detections_and_is_not_counted() -> None:
    kept, faint = [0, 0, 10, 10], [100, 100, 108, 108]
    boxes = [[100, 100, 108, 109], [101, 100, 109, 108], [0, 0, 10, 11], [50, 50, 60, 60]]
    scores = [0.9, 0.85, 0.8, 0.7]
    m = match_detections(boxes, scores, [kept, faint], 0.5, ignore=[False, True])
    assert m.n_labels == 1
    assert m.ignored.tolist() == [True, True, False, False]
    assert m.true_positive.tolist() == [False, False, True, False]
    full = evaluate([(boxes, scores, [kept, faint])])
    assert full.ap < 1.0 and full.n_labels == 2
    part = evaluate([(boxes, scores, [kept, faint])], ignore=[[False, True]])
    # the two boxes on the faint pad neither help nor hurt: the kept pad ranks first
    assert part.ap == 1.0 and part.n_labels == 1
    assert part.n_detections == 2 and part.false_positives == 1
    assert part.median_top_iou == pytest.approx(1 / 1.1)


def test_a_kept_label_is_matched_before_an_ignored_one() -> None:
    kept, ignored = [0, 0, 10, 10], [0, 0, 10, 12]
    m = match_detections([[0, 0, 10, 11]], [0.5], [kept, ignored], 0.5, ignore=[False, True])
    assert m.true_positive.tolist() == [True] and not m.ignored.any()
    # with the kept label taken, a second box on both is ignored, not a duplicate
    m = match_detections(
        [[0, 0, 10, 11], [0, 0, 10, 11.5]], [0.5, 0.4], [kept, ignored], 0.5, [False, True]
    )
    assert m.true_positive.tolist() == [True, False] and m.ignored.tolist() == [False, True]


def test_ignoring_is_removing_the_object_and_what_only_it_explains() -> None:
    # labels far apart (no box overlaps two): ignoring one is then deleting it and every
    # box that overlaps it by the threshold
    rng = np.random.default_rng(7)
    for _ in range(30):
        images, flags, removed = [], [], []
        for _img in range(6):
            n_gt = int(rng.integers(0, 3))
            c = np.column_stack((100.0 * rng.permutation(3)[:n_gt] + 50, np.full(n_gt, 50.0)))
            labels = np.column_stack((c - 10, c + 10))
            near = labels[rng.integers(0, n_gt, 4)] if n_gt else np.zeros((0, 4))
            stray = rng.uniform(0, 280, (2, 2))
            boxes = np.vstack((near + rng.normal(0, 3, near.shape), np.hstack((stray, stray + 20))))
            scores = rng.random(len(boxes))
            skip = rng.random(n_gt) < 0.5
            images.append((boxes, scores, labels))
            flags.append(skip)
            hits = (box_iou(boxes, labels[skip]) >= 0.5).any(axis=1)
            removed.append((boxes[~hits], scores[~hits], labels[~skip]))
        want = evaluate(removed)
        got = evaluate(images, ignore=flags)
        assert (got.n_labels, got.n_detections, got.true_positives) == (
            want.n_labels,
            want.n_detections,
            want.true_positives,
        )
        if want.n_labels:
            assert got.ap == pytest.approx(want.ap)
            assert got.median_top_iou == pytest.approx(want.median_top_iou)


def test_ignore_flags_must_fit_the_labels() -> None:
    with pytest.raises(MetricsError):
        match_detections([[0, 0, 1, 1]], [0.5], [[0, 0, 1, 1]], 0.5, ignore=[True, False])
    with pytest.raises(MetricsError):
        match_detections([[0, 0, 1, 1]], [0.5], [[0, 0, 1, 1]], 0.5, ignore=[1])
    with pytest.raises(MetricsError):
        evaluate([([[0, 0, 1, 1]], [0.5], [[0, 0, 1, 1]])], ignore=[])
    assert match_detections([[0, 0, 1, 1]], [0.5], np.zeros((0, 4)), 0.5, []).n_labels == 0


def _random_frames(
    rng: np.random.Generator, n: int
) -> list[tuple[np.ndarray, np.ndarray, np.ndarray]]:
    """`n` frames of one pad (one in five pad-free), each with 0 to 3 detections: near the pad
    (matched or a duplicate), beside it, or far away, at random scores."""
    frames = []
    for k in range(n):
        labels = np.zeros((0, 4)) if k % 5 == 0 else np.array([[10.0, 10.0, 30.0, 30.0]])
        boxes = []
        for _ in range(int(rng.integers(0, 4))):
            dx = rng.choice([0.0, 1.0, 12.0, 80.0])
            boxes.append([10.0 + dx, 10.0, 30.0 + dx, 30.0])
        frames.append((np.array(boxes).reshape(-1, 4), rng.uniform(0.0, 1.0, len(boxes)), labels))
    return frames


def test_the_ap_interval_is_the_bootstrap_of_evaluate() -> None:
    # Matching each frame once and re-ranking must give what evaluating every resampled set
    # of frames from scratch gives, draw by draw (the same seeded draws).
    frames = _random_frames(np.random.default_rng(1), 60)
    ci = ap_interval(frames, resamples=200, confidence=0.9, seed=7)
    assert ci.ap == evaluate(frames).ap
    rng = np.random.default_rng(7)
    draws = [evaluate([frames[i] for i in rng.integers(0, 60, 60)]).ap for _ in range(200)]
    assert ci.low == pytest.approx(np.percentile(draws, 5.0), abs=1e-12)
    assert ci.high == pytest.approx(np.percentile(draws, 95.0), abs=1e-12)
    assert ci.std == pytest.approx(np.std(draws), abs=1e-12)
    assert (ci.confidence, ci.resamples) == (0.9, 200)
    assert ci.low < ci.ap < ci.high  # a mixed set: draws on both sides


def test_the_ap_interval_keeps_evaluates_ignored_labels() -> None:
    frames = _random_frames(np.random.default_rng(2), 40)
    ignore = [np.full(len(labels), k % 3 == 0) for k, (_b, _s, labels) in enumerate(frames)]
    ci = ap_interval(frames, ignore=ignore, resamples=50)
    assert ci.ap == evaluate(frames, ignore=ignore).ap
    assert ci.ap != evaluate(frames).ap


def test_the_ap_interval_of_a_perfect_detector_is_one_and_narrows_with_more_frames() -> None:
    perfect = [
        (labels, np.ones(len(labels)), labels)
        for _b, _s, labels in _random_frames(np.random.default_rng(3), 30)
    ]
    ci = ap_interval(perfect, resamples=100)
    assert (ci.ap, ci.low, ci.high, ci.std) == pytest.approx((1.0, 1.0, 1.0, 0.0), abs=1e-12)
    few = _random_frames(np.random.default_rng(4), 40)
    many = few * 25
    assert ap_interval(many, resamples=200).std < 0.5 * ap_interval(few, resamples=200).std


def test_the_ap_interval_rejects_bad_arguments() -> None:
    frames = _random_frames(np.random.default_rng(5), 5)
    with pytest.raises(MetricsError):
        ap_interval(frames, resamples=0)
    with pytest.raises(MetricsError):
        ap_interval(frames, confidence=1.0)
    with pytest.raises(MetricsError):
        ap_interval(frames, ignore=[np.zeros(1, bool)])
    empty = ap_interval([], resamples=10)
    assert np.isnan(empty.ap) and np.isnan(empty.low) and np.isnan(empty.std)


def test_tied_scores_are_one_point_of_the_curve() -> None:
    """Detections of one score enter the precision-recall curve together, so the AP does not
    hang on the order they come in (a hit and a false box tied at 0.9 gave 1.0 in one order
    and 0.5 in the other; `evaluate` so gave another mAP for the same frames listed in
    another order)."""
    assert average_precision([0.9, 0.9], [True, False], 1) == pytest.approx(0.5)
    assert average_precision([0.9, 0.9], [False, True], 1) == pytest.approx(0.5)
    # 4 labels; 0.9 TP, (TP, FP) tied at 0.8, 0.7 FP, 0.6 TP: the points (R, P) are
    # (1/4, 1), (1/2, 2/3), (1/2, 1/2), (3/4, 3/5), whatever the order of the tied pair
    # (the pair's own order gave 0.65 as TP, FP and 0.567 as FP, TP)
    want = 0.25 * 1.0 + 0.25 * 2 / 3 + 0.25 * 0.6
    for tied in ([True, False], [False, True]):
        tp = [True, *tied, False, True]
        assert average_precision([0.9, 0.8, 0.8, 0.7, 0.6], tp, 4) == pytest.approx(want)
    hit = ([(0, 0, 10, 10)], [0.8], [(0, 0, 10, 10)])
    false = ([(50, 50, 60, 60)], [0.8], np.zeros((0, 4)))
    assert evaluate([hit, false]).ap == pytest.approx(0.5)
    assert evaluate([false, hit]).ap == pytest.approx(0.5)
    assert ap_interval([hit, false], resamples=20).ap == pytest.approx(0.5)
    assert ap_interval([false, hit], resamples=20).ap == pytest.approx(0.5)
    # scores without ties: the curve as before, one point per detection
    assert average_precision([0.9, 0.8, 0.7, 0.6], [True, False, True, False], 3) == (
        pytest.approx(1 / 3 + 1 / 3 * 2 / 3)
    )


@pytest.mark.parametrize(
    "rows",
    [
        [[0, 0.5, 0.5, 0.2, 0.2, 0.9]] * 5,  # a sixth column (a score): 30 values, 6 "boxes"
        [[0, 0.5, 0.5, 0.2, 0.2, 0.9]] * 2,
        [[0, 0.5, 0.5, 0.2]],
        [[0.9, 0.5, 0.5, 0.2, 0.2]],  # not a class id
        [[-1, 0.5, 0.5, 0.2, 0.2]],
        [[0, 0.5, 0.5, 0.2, 0.2], [0, 0.5, 0.5]],  # ragged
        "0 0.5 0.5 0.2 0.2",
    ],
)
def test_yolo_rows_of_another_shape_are_refused(rows: Any) -> None:
    """Rows must be `class cx cy w h`: 5 rows of 6 values were read as 6 boxes of 5 (silently
    wrong boxes), and other shapes raised numpy's ValueError, not `MetricsError`."""
    with pytest.raises(MetricsError, match="YOLO label rows"):
        yolo_labels_to_boxes(rows, 640, 480)


def test_boxes_that_are_not_numbers_raise_metrics_error() -> None:
    bad: Any
    for bad in ([[0, 0, 1, 1], [0, 0, 1]], "abc", [["a", 0, 1, 1]]):
        with pytest.raises(MetricsError, match="boxes"):
            box_iou(bad, [[0, 0, 1, 1]])


def test_more_hits_than_labels_is_refused() -> None:
    """Two true positives of one label gave an AP of 2.0."""
    with pytest.raises(MetricsError, match="true positives"):
        average_precision([0.9, 0.8], [True, True], 1)
    assert average_precision([0.9, 0.8], [True, False], 1) == pytest.approx(1.0)


def test_scores_and_labels_metrics_cannot_use_are_metrics_errors() -> None:
    # a NaN-scored false box was never counted (AP 1.0); text scores were a bare ValueError;
    # a class of inf became -9223372036854775808
    with pytest.raises(MetricsError, match="NaN"):
        average_precision([0.9, float("nan")], [True, False], 1)
    with pytest.raises(MetricsError, match="scores must be numbers"):
        match_detections([[0, 0, 10, 10]], ["x"], [[0, 0, 10, 10]])
    with pytest.raises(MetricsError, match="classes must be whole numbers"):
        yolo_labels_to_boxes([[float("inf"), 0.5, 0.5, 0.1, 0.1]], 100, 100)
    with pytest.raises(MetricsError, match="w and h must be positive"):
        yolo_labels_to_boxes([[0, 0.5, 0.5, -0.1, 0.1]], 100, 100)
