"""The operating threshold of a detector, from its detections on validation frames: F1-best,
raised where needed for an expected false-positive rate on new pad-free frames (numpy only, so
a runtime install can choose a shipped model's threshold again on its own frames).
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import numpy as np
import numpy.typing as npt

from companion.vision.training.metrics import recall_and_false_positives

FloatArray = npt.NDArray[np.float64]


def false_positives_allowed(fp_per_1000: float, n_pad_free: int) -> int:
    """How many false positives `choose_threshold` lets through on `n_pad_free` validation
    frames for an expected `fp_per_1000` per 1000 new frames (see there)."""
    k = math.floor(fp_per_1000 * (n_pad_free + 1) / 1000.0 + 1e-9)
    return max(1, k) - 1


def choose_threshold(
    detections: Sequence[FloatArray],
    truths: Sequence[FloatArray],
    *,
    fp_per_1000: float = 1.0,
) -> float:
    """The operating score threshold: the one maximising F1 on the validation frames, raised
    where needed so that a new pad-free frame is expected to get at most `fp_per_1000` false
    positives per 1000 frames.

    The n pad-free validation frames (those with no true box) bound that rate: for frames
    drawn alike, a new one's highest false positive scores above the k-th highest of the n
    with probability at most k/(n+1) (every box of those frames is pooled here, a little more
    conservative than each frame's highest; NMS leaves about one box per object). So the
    threshold goes above the k-th highest false-positive score, k = floor(fp_per_1000 *
    (n+1) / 1000), at least 1 (then a bound of 1/(n+1) only: with fewer than 999 frames,
    1 per 1000 cannot be shown). Allowing `fp_per_1000 * n / 1000` false positives on the
    validation frames instead would expect about one more per n on new ones.
    On the card's 0.001 grid, at least 1e-4 above the score it excludes (the ONNX model's
    scores differ from torch's by less). Capped at 0.995: a model whose found pads score near
    1 may need more than 0.95."""
    if not fp_per_1000 >= 0.0:
        raise ValueError(f"fp_per_1000 must be >= 0, got {fp_per_1000}")
    best_t, best_f1 = 0.5, -1.0
    for t in np.linspace(0.05, 0.95, 91):
        recall, _, _ = recall_and_false_positives(detections, truths, float(t))
        tp_fp = sum(int((d[:, 4] >= t).sum()) for d in detections)
        found = recall * sum(len(x) for x in truths)
        precision = found / tp_fp if tp_fp else 1.0
        f1 = 2 * precision * recall / max(precision + recall, 1e-9)
        if f1 > best_f1 + 1e-9:
            best_t, best_f1 = float(t), f1
    free = [d for d, t in zip(detections, truths, strict=True) if len(t) == 0]
    allowed = false_positives_allowed(fp_per_1000, len(free))
    fp_scores = np.sort(np.concatenate([d[:, 4] for d in free] + [np.zeros(0)]))[::-1]
    if len(fp_scores) > allowed:
        # above the (allowed + 1)-th highest false positive
        best_t = max(best_t, math.ceil((float(fp_scores[allowed]) + 1e-4) * 1000.0) / 1000.0)
    return round(min(0.995, best_t), 3)


def threshold_rule(fp_per_1000: float, n_pad_free: int) -> str:
    """The card's words for how `choose_threshold` chose its threshold."""
    allowed = false_positives_allowed(fp_per_1000, n_pad_free)
    return (
        f"F1-best on the validation frames, raised for at most {fp_per_1000:g} expected false "
        f"positive(s) per 1000 new pad-free frames: {allowed} of the false positives on the "
        f"{n_pad_free} pad-free validation frames let through"
    )
