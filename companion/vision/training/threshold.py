"""The operating threshold of a detector, from its detections on validation frames: F1-best,
raised where needed so that the false-positive rate on new pad-free frames is, with a stated
confidence, at most a given one (numpy and scipy, the runtime's own dependencies, so a runtime
install can choose a shipped model's threshold again on its own frames).
"""

from __future__ import annotations

import logging
import math
from collections.abc import Sequence

import numpy as np
import numpy.typing as npt
from scipy.special import betainc

from companion.vision.training.metrics import recall_and_false_positives

FloatArray = npt.NDArray[np.float64]

log = logging.getLogger(__name__)

#: the highest threshold `choose_threshold` gives
THRESHOLD_CAP = 0.995

#: the default confidence that the rate on new pad-free frames is within the limit
FP_CONFIDENCE = 0.95


def check_limit(fp_per_1000: float, confidence: float | None) -> None:
    """Raises ValueError unless `fp_per_1000` is finite and >= 0 and `confidence` is None or
    in (0, 1)."""
    if not (fp_per_1000 >= 0.0 and math.isfinite(fp_per_1000)):
        raise ValueError(f"fp_per_1000 must be finite and >= 0, got {fp_per_1000}")
    if confidence is not None and not 0.0 < confidence < 1.0:
        raise ValueError(f"confidence must be in (0, 1), got {confidence}")


def rate_confidence(fp_per_1000: float, n_pad_free: int, allowed: int) -> float:
    """The probability that a new pad-free frame's chance of a false positive is at most
    `fp_per_1000` / 1000 when the threshold lets `allowed` of the false positives on
    `n_pad_free` validation frames through (see `choose_threshold`)."""
    k = allowed + 1
    if k > n_pad_free:
        return 0.0
    return float(betainc(k, n_pad_free + 1 - k, min(1.0, fp_per_1000 / 1000.0)))


def false_positives_allowed(
    fp_per_1000: float, n_pad_free: int, confidence: float | None = FP_CONFIDENCE
) -> int:
    """How many false positives `choose_threshold` lets through on `n_pad_free` validation
    frames for at most `fp_per_1000` per 1000 new frames with probability `confidence`, or,
    with `confidence=None`, for an expected `fp_per_1000` (see there)."""
    check_limit(fp_per_1000, confidence)
    if confidence is None:
        k = math.floor(fp_per_1000 * (n_pad_free + 1) / 1000.0 + 1e-9)
        return max(1, k) - 1
    allowed = 0
    while rate_confidence(fp_per_1000, n_pad_free, allowed + 1) >= confidence:
        allowed += 1
    return allowed


def choose_threshold(
    detections: Sequence[FloatArray],
    truths: Sequence[FloatArray],
    *,
    fp_per_1000: float = 1.0,
    confidence: float | None = FP_CONFIDENCE,
) -> float:
    """The operating score threshold: the one maximising F1 on the validation frames, raised
    where needed so that, with probability `confidence`, a new pad-free frame gets a false
    positive at a rate of at most `fp_per_1000` per 1000 frames (`confidence=None`: an
    expected rate of at most that, the rule before 2026-12-22).

    The n pad-free validation frames (those with no true box) bound that rate: for frames
    drawn alike, the chance p that a new one's highest false positive scores above the k-th
    highest of the n is distributed as Beta(k, n+1-k) (the order statistics of exchangeable
    scores; every box of those frames is pooled here, a little more conservative than each
    frame's highest; NMS leaves about one box per object), with mean k/(n+1). So the threshold
    goes above the k-th highest false-positive score, for the largest k with P(p <=
    fp_per_1000 / 1000) >= confidence (at 1 per 1000 and 0.95: k = 5 of 10050 frames, 1 of
    3050; no k reaches it under 2995 frames), or, with `confidence=None`, k = floor(fp_per_1000
    * (n+1) / 1000) (k = 10 of 10050). At least 1: above the highest, where no k reaches the
    confidence (`rate_confidence` says what it then is). Why a confidence: at an expected
    1 per 1000, a count of 1000 new frames came to 2 or more about one time in four.
    On the card's 0.001 grid, at least 1e-4 above the score it excludes (the ONNX model's
    scores differ from torch's by less). Capped at `THRESHOLD_CAP` (0.995): a model whose
    found pads score near 1 may need more than 0.95; where more false positives than the rule
    allows score above the cap, a warning says so (and `threshold_rule`, given the count)."""
    check_limit(fp_per_1000, confidence)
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
    allowed = false_positives_allowed(fp_per_1000, len(free), confidence)
    fp_scores = np.sort(np.concatenate([d[:, 4] for d in free] + [np.zeros(0)]))[::-1]
    if len(fp_scores) > allowed:
        # above the (allowed + 1)-th highest false positive
        best_t = max(best_t, math.ceil((float(fp_scores[allowed]) + 1e-4) * 1000.0) / 1000.0)
    threshold = round(min(THRESHOLD_CAP, best_t), 3)
    through = int((fp_scores >= threshold).sum())
    if through > allowed:
        log.warning(
            "the threshold is capped at %g, and %d of the false positives on the %d pad-free "
            "validation frames score above it, where the rule lets %d through: the model "
            "scores something on them as surely as a pad, and the false-positive limit is not "
            "met",
            THRESHOLD_CAP,
            through,
            len(free),
            allowed,
        )
    return threshold


def pad_free_false_positives(
    detections: Sequence[FloatArray], truths: Sequence[FloatArray], threshold: float
) -> int:
    """How many boxes on the pad-free frames (those with no true box) score `threshold` or
    more: the false positives a threshold lets through, as `choose_threshold` counts them."""
    return sum(
        int((d[:, 4] >= threshold).sum())
        for d, t in zip(detections, truths, strict=True)
        if len(t) == 0
    )


def confidence_shortfall(
    fp_per_1000: float, n_pad_free: int, confidence: float | None = FP_CONFIDENCE
) -> str | None:
    """A one-line warning where `n_pad_free` validation frames are too few for
    `choose_threshold` to reach `confidence` (the card's rule then states a lower one, which
    is easily missed); None where they are enough, for the expected-rate rule
    (`confidence=None`) and at 0 per 1000 (a rate no count of frames can bound)."""
    if confidence is None or fp_per_1000 <= 0.0:
        return None
    allowed = false_positives_allowed(fp_per_1000, n_pad_free, confidence)
    reached = rate_confidence(fp_per_1000, n_pad_free, allowed)
    if reached >= confidence:
        return None
    p = min(1.0, fp_per_1000 / 1000.0)
    # the fewest frames that reach it, with no false positive let through: 1 - (1-p)^n >= c
    needed = 1 if p >= 1.0 else math.ceil(math.log1p(-confidence) / math.log1p(-p) - 1e-9)
    return (
        f"only {n_pad_free} pad-free validation frames: the threshold keeps at most "
        f"{fp_per_1000:g} false positive(s) per 1000 new pad-free frames with confidence "
        # rounded down: a shortfall never reads as the confidence asked
        f"{math.floor(reached * 1000.0) / 1000.0:.3f}, not the {confidence:g} asked "
        f"({needed} frames or more reach it)"
    )


def threshold_rule(
    fp_per_1000: float,
    n_pad_free: int,
    confidence: float | None = FP_CONFIDENCE,
    let_through: int | None = None,
) -> str:
    """The card's words for how `choose_threshold` chose its threshold; `let_through`, the
    false positives its threshold lets through on the pad-free frames
    (`pad_free_false_positives`), where known: more than the rule allows (the threshold at
    its cap) is said, with the confidence they leave."""
    allowed = false_positives_allowed(fp_per_1000, n_pad_free, confidence)
    through = allowed if let_through is None else let_through
    let_through_words = (
        f"{through} of the false positives on the {n_pad_free} pad-free validation frames let "
        "through"
    )
    if through > allowed:
        let_through_words += (
            f", where the rule allows {allowed}: NOT MET, the threshold at its cap of "
            f"{THRESHOLD_CAP:g}"
        )
    if confidence is None:
        return (
            f"F1-best on the validation frames, raised for at most {fp_per_1000:g} expected "
            f"false positive(s) per 1000 new pad-free frames: {let_through_words}"
        )
    reached = rate_confidence(fp_per_1000, n_pad_free, through)
    return (
        f"F1-best on the validation frames, raised for at most {fp_per_1000:g} false "
        f"positive(s) per 1000 new pad-free frames with confidence {confidence:g}: "
        f"{let_through_words} (confidence {reached:.3f})"
    )
