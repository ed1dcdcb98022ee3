"""Scores an exported model (ONNX + card) on the held-out data with the runtime's own
`HelipadDetector` (no torch): the figures that go into the model card; and chooses an exported
model's operating threshold again on validation frames (`rethreshold_model`), likewise.

Held out (see `splits`): the real test split, the synthetic test split, a synthetic pad-free
series with the test seed, and the frames of `helipad-yolo/flight-2020-09-25` (unlabelled:
reported as the share of frames with a detection at the operating threshold).
"""

from __future__ import annotations

import logging
import time
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

import numpy as np
import numpy.typing as npt

from companion.vision.detector import HelipadDetector, Resize
from companion.vision.training.card import (
    frame_counts,
    git_commit,
    load_card,
    move_tied_trigger,
    write_card,
)
from companion.vision.training.data import (
    DatasetError,
    dataset_names,
    dataset_pairs,
    distinct_roots,
    parse_yolo_labels,
    yolo_boxes,
)
from companion.vision.training.metrics import detection_metrics, recall_and_false_positives
from companion.vision.training.parallel import map_images
from companion.vision.training.splits import HELD_OUT_FLIGHT, real_images
from companion.vision.training.synth import rendered_folders
from companion.vision.training.threshold import (
    FP_CONFIDENCE,
    check_limit,
    choose_threshold,
    confidence_shortfall,
    pad_free_false_positives,
    threshold_rule,
)

log = logging.getLogger(__name__)

FloatArray = npt.NDArray[np.float64]

#: opens a detector with the onnxruntime threads given (one in each worker process)
DetectorFactory = Callable[[int], HelipadDetector]


def _detections(det: HelipadDetector, image_bgr: npt.NDArray[np.uint8]) -> FloatArray:
    """Detections (N, 5) = (x1, y1, x2, y2, score) in the image's pixels, best first."""
    found = det.detect(image_bgr)
    return np.array([[*d.bbox, d.score] for d in found], dtype=np.float64).reshape(-1, 5)


def _detect_all(
    open_detector: DetectorFactory, images: Sequence[Path], workers: int
) -> list[tuple[FloatArray, tuple[int, int]]]:
    """Each image's detections (as `_detections`) and its (height, width), the images shared
    out to `workers` processes (`parallel.map_images`)."""

    def make_job(threads: int) -> Callable[[npt.NDArray[np.uint8]], FloatArray]:
        det = open_detector(threads)
        return lambda image: _detections(det, image)

    return map_images(make_job, images, workers)


Labels = list[list[tuple[float, float, float, float]]]


def _read_labels(pairs: Sequence[tuple[Path, Path]]) -> Labels:
    """Each image's boxes (`data.parse_yolo_labels`; none without a label file): read before
    any pass over the frames, so that a bad file is refused (`DatasetError`, its file and
    line) before the detector has run, not after."""
    return [parse_yolo_labels(label) if label.is_file() else [] for _, label in pairs]


def _run(
    open_detector: DetectorFactory,
    pairs: Sequence[tuple[Path, Path]],
    workers: int,
    labels: Labels,
) -> tuple[list[FloatArray], list[FloatArray]]:
    """The detector's detections and the true boxes, per image, in the image's pixels;
    `labels` the pairs' boxes as `_read_labels` read them."""
    found = _detect_all(open_detector, [image for image, _ in pairs], workers)
    dets, truths = [], []
    for (d, (h, w)), boxes in zip(found, labels, strict=True):
        truths.append(yolo_boxes(boxes, w, h))
        dets.append(d)
    return dets, truths


def _summarise(
    dets: Sequence[FloatArray], truths: Sequence[FloatArray], threshold: float
) -> dict[str, Any]:
    out: dict[str, Any] = {"images": len(dets)}
    if any(len(t) for t in truths):
        out.update(detection_metrics(dets, truths))
    recall, fp, free = recall_and_false_positives(dets, truths, threshold)
    if recall == recall:  # not NaN: there were pads to find
        out["recall_at_threshold"] = recall
    if free:
        out["pad_free_images"] = free
        out["false_positives_at_threshold"] = fp
    return {k: (round(v, 4) if isinstance(v, float) else v) for k, v in out.items()}


def _score(
    open_detector: DetectorFactory,
    pairs: Sequence[tuple[Path, Path]],
    threshold: float,
    workers: int,
    labels: Labels,
) -> dict[str, Any]:
    return _summarise(*_run(open_detector, pairs, workers, labels), threshold)


def evaluate_held_out(
    onnx_path: Path | str,
    card: dict[str, Any],
    *,
    data_root: Path | str | None,
    synthetic_dirs: Sequence[Path | str] = (),
    pad_free_dirs: Sequence[Path | str] = (),
    workers: int = 1,
) -> dict[str, Any]:
    """Held-out figures of a model at the operating threshold of `card`; the network's
    geometry (heads, anchors, NMS) is read by `HelipadDetector` from the card file beside
    `onnx_path`. Every set's label files are read first (`DatasetError` for a bad one, before
    any frame is run). The frames are shared out to `workers` processes (`parallel`); the
    latency is measured apart, in this one, on one thread."""

    # The runtime itself, down to score 0.001 for the AP; the card's threshold for the rest.
    def model(threads: int) -> HelipadDetector:
        return HelipadDetector(
            onnx_path, score_threshold=0.001, max_detections=100, threads=threads
        )

    thr = float(card["operating_threshold"])
    result: dict[str, Any] = {"operating_threshold": thr}
    # every labelled set's labels are read before the first frame is run (a bad label file
    # of the last set was refused only after the passes over the others)
    real: dict[str, list[tuple[Path, Path]]] = {}
    flight: list[Path] = []
    if data_root is not None and Path(data_root).is_dir():
        test = real_images(data_root, "test")
        real["real_test"] = [(i.image, i.label) for i in test]
        for source in sorted({i.source for i in test}):
            real[f"real_test/{source}"] = [(i.image, i.label) for i in test if i.source == source]
        flight = sorted((Path(data_root) / HELD_OUT_FLIGHT).glob("*.jpg"))
    synthetic: dict[str, list[tuple[Path, Path]]] = {}
    # two folders of one name (a/test and b/test) each by its own name (dataset_names)
    for d, name in zip(synthetic_dirs, dataset_names(synthetic_dirs), strict=True):
        synthetic[f"synthetic_test/{name}"] = dataset_pairs(d)
    for d, name in zip(pad_free_dirs, dataset_names(pad_free_dirs), strict=True):
        synthetic[f"synthetic_pad_free/{name}"] = dataset_pairs(d)
    labels = {key: _read_labels(pairs) for key, pairs in {**real, **synthetic}.items()}
    for key, pairs in real.items():
        result[key] = _score(model, pairs, thr, workers, labels[key])
    if flight:
        hits = sum(
            int(len(d) > 0 and d[0, 4] >= thr) for d, _ in _detect_all(model, flight, workers)
        )
        result["flight-2020-09-25"] = {
            "frames": len(flight),
            "frames_with_detection": hits,
            "note": "all frames, including those where the pad is partly out of view",
        }
    for key, pairs in synthetic.items():
        result[key] = _score(model, pairs, thr, workers, labels[key])
    result["latency_ms_640x480_1thread"] = round(_latency(onnx_path, thr), 2)
    return result


def _latency(onnx_path: Path | str, threshold: float, n: int = 100) -> float:
    img = np.random.default_rng(0).integers(0, 255, (480, 640, 3), dtype=np.uint8)
    model = HelipadDetector(onnx_path, score_threshold=threshold)
    for _ in range(5):
        model.detect(img)
    t = time.perf_counter()
    for _ in range(n):
        model.detect(img)
    return (time.perf_counter() - t) / n * 1000.0


def rethreshold_model(
    onnx_path: Path | str,
    *,
    val_dirs: Sequence[Path | str],
    data_root: Path | str | None,
    fp_per_1000: float = 1.0,
    fp_confidence: float | None = FP_CONFIDENCE,
    resize: Resize | None = None,
    tie_search: bool = True,
    workers: int = 1,
) -> dict[str, Any]:
    """Chooses an exported model's operating threshold again with the runtime itself (no
    torch, no checkpoint: a shipped model will do), by `choose_threshold` on its detections in
    the YOLO folders `val_dirs` (an image without a label file is pad-free, so a folder of
    footage of your own site without the pad is enough) and in the real validation split under
    `data_root`. Rewrites the card beside the model: the threshold, the validation figures
    (the runtime's, at the new threshold, one entry per folder, `val/<name>`, and `real_val`,
    where training pools the rendered folders' frames as `synthetic_val` and your own as
    `own_val`), the rule and its data; the held-out figures, taken at the old threshold, are
    dropped. The model runs at the letterbox
    `resize` (unset: the card's), which the card then records as `input.resize`, the
    runtime's default for it. Where the card's box refiner verifies,
    the threshold is for the verified scores, and the same rule on the network's own scores
    (the refiner off) gives `box_refiner.operating_threshold_unrefined`. A search pass
    triggered at the threshold before has its trigger moved with it, unless `tie_search` is
    false (a trigger just given). The frames are shared out to `workers` processes
    (`parallel`: the same detections, in about half the time with 2 on 2 cores, against
    the detector's one onnxruntime thread). Returns the card;
    `DatasetError` when there is nothing to score."""
    check_limit(fp_per_1000, fp_confidence)  # before the long pass over the frames
    card_path = Path(onnx_path).with_suffix(".json")
    card = load_card(card_path)
    model = HelipadDetector(onnx_path, score_threshold=0.001, max_detections=100, resize=resize)

    def at(threads: int, *, refine: bool = True) -> HelipadDetector:
        return HelipadDetector(
            onnx_path,
            score_threshold=0.001,
            max_detections=100,
            resize=model.resize,
            refine_boxes=refine,
            threads=threads,
        )

    val_dirs = distinct_roots(val_dirs, "--val")
    runs = _validation_runs(at, val_dirs, data_root, workers)
    all_dets = [d for dets, _ in runs.values() for d in dets]
    all_truths = [t for _, truths in runs.values() for t in truths]
    if not all_dets:
        raise DatasetError(f"no validation images in {[str(d) for d in val_dirs]} nor real ones")
    threshold = choose_threshold(
        all_dets, all_truths, fp_per_1000=fp_per_1000, confidence=fp_confidence
    )
    n_free = sum(len(t) == 0 for t in all_truths)
    shortfall = confidence_shortfall(fp_per_1000, n_free, fp_confidence)
    if shortfall is not None:
        log.warning(shortfall)
    previous = card.get("operating_threshold")
    card["operating_threshold"] = threshold
    card["input"]["resize"] = model.resize
    metrics = card.setdefault("metrics", {})
    metrics["validation"] = {k: _summarise(*v, threshold) for k, v in runs.items()}
    metrics.pop("held_out", None)
    through = pad_free_false_positives(all_dets, all_truths, threshold)
    metrics["threshold_rule"] = threshold_rule(fp_per_1000, n_free, fp_confidence, through)
    metrics["rethreshold"] = {
        "fp_per_1000": fp_per_1000,
        "fp_confidence": fp_confidence,
        "previous_threshold": previous,
        "val_dirs": [str(d) for d in val_dirs],
        "real_val": "real_val" in runs,
        # the margin the rule had: the highest-scoring boxes on the pad-free frames
        "highest_pad_free_scores": _highest_pad_free(all_dets, all_truths),
        "scored_by": "onnxruntime (HelipadDetector)",
        "code_commit": git_commit(),
    }
    refiner = card.get("box_refiner")
    if isinstance(refiner, dict):
        refiner.pop("operating_threshold_unrefined", None)
        if model.verifies:
            raw_runs = _validation_runs(
                lambda threads: at(threads, refine=False), val_dirs, data_root, workers
            )
            raw_dets = [d for dets, _ in raw_runs.values() for d in dets]
            unrefined = choose_threshold(
                raw_dets, all_truths, fp_per_1000=fp_per_1000, confidence=fp_confidence
            )
            refiner["operating_threshold_unrefined"] = unrefined
            metrics["rethreshold"]["unrefined"] = {
                "operating_threshold": unrefined,
                "threshold_rule": threshold_rule(
                    fp_per_1000,
                    n_free,
                    fp_confidence,
                    pad_free_false_positives(raw_dets, all_truths, unrefined),
                ),
                "validation": {k: _summarise(*v, unrefined) for k, v in raw_runs.items()},
                "highest_pad_free_scores": _highest_pad_free(raw_dets, all_truths),
            }
    trigger = _tie_search_trigger(card, previous if tie_search else None, threshold)
    if trigger is not None:
        metrics["rethreshold"]["search_trigger"] = trigger
    folder_runs = [v for k, v in runs.items() if k != "real_val"]  # in the order of val_dirs
    frames = [
        (name, len(t) == 0)
        for name, (_, truths) in zip(dataset_names(val_dirs), folder_runs, strict=True)
        for t in truths
    ]
    n_real = len(runs["real_val"][1]) if "real_val" in runs else 0
    card.setdefault("datasets", {})["val"] = frame_counts(
        frames, n_real, val_dirs, rendered=rendered_folders(val_dirs)
    )
    write_card(card, card_path)
    return card


def _tie_search_trigger(
    card: dict[str, Any], previous: float | None, threshold: float
) -> dict[str, Any] | None:
    """Where the card's search pass was triggered at its operating threshold `previous` (a
    frame with no detection reported is searched), moves the trigger with the threshold, and
    says so; a trigger of its own (or any, where `previous` is None: one just given) is kept,
    with a warning where it is now under the threshold. Returns what was done, for the card
    (None: no search pass)."""
    search = card.get("search")
    if not isinstance(search, dict) or "trigger_threshold" not in search:
        return None
    before = search["trigger_threshold"]
    if move_tied_trigger(card, previous, threshold):
        if threshold > before:
            # fewer frames were searched while the threshold was chosen than will be now: the
            # search pass's boxes on those frames were not among the pad-free ones it saw
            log.warning(
                "the search pass's trigger follows the threshold, from %.3f up to %.3f: frames "
                "whose best box verifies between the two are now searched, which the threshold "
                "was not chosen with; choose it again (the same command, without "
                "--search-trigger) to take them in",
                before,
                threshold,
            )
        return {"previous": before, "now": threshold, "rule": "tied to the operating threshold"}
    if before < threshold:
        # a frame whose best box verifies between the two is neither reported nor searched
        log.warning(
            "the search pass's own trigger %.3f is under the new threshold %.3f: a frame whose "
            "best box verifies between the two is neither reported nor searched; give "
            "--search WIDTHxHEIGHT --search-trigger %.3f to search it",
            before,
            threshold,
            threshold,
        )
    return {"previous": before, "now": before, "rule": "its own, kept"}


def _highest_pad_free(dets: Sequence[FloatArray], truths: Sequence[FloatArray]) -> list[float]:
    """The ten highest scores on the pad-free frames."""
    free = [d[:, 4] for d, t in zip(dets, truths, strict=True) if len(t) == 0]
    highest = np.sort(np.concatenate([*free, np.zeros(0)]))[::-1][:10]
    return [round(float(x), 4) for x in highest]


def _validation_runs(
    open_detector: DetectorFactory,
    val_dirs: Sequence[Path | str],
    data_root: Path | str | None,
    workers: int = 1,
) -> dict[str, tuple[list[FloatArray], list[FloatArray]]]:
    """The detector's detections and the true boxes on each folder of `val_dirs`
    (`val/<name>`) and on the real validation split (`real_val`); every label file is read
    before the first frame is run."""
    sets: dict[str, list[tuple[Path, Path]]] = {}
    # two folders of one name (mypad/val and runs/synth/val): both count (dataset_names)
    for d, name in zip(val_dirs, dataset_names(val_dirs), strict=True):
        sets[f"val/{name}"] = dataset_pairs(d)
    real = real_images(data_root, "val") if data_root is not None else []
    if real:
        sets["real_val"] = [(i.image, i.label) for i in real]
    labels = {key: _read_labels(pairs) for key, pairs in sets.items()}  # all before any pass
    runs = {key: _run(open_detector, pairs, workers, labels[key]) for key, pairs in sets.items()}
    return runs
