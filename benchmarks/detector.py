"""Accuracy and speed of the helipad detector and of outline refinement, on held-out data only;
prints JSON.

    .venv/bin/python benchmarks/detector.py --out benchmarks/results/detector.json

What is measured (splits from `companion.vision.training.splits`, never trained or selected on):

- `synthetic_test`: frames 0..N-1 of the synthetic **test** split (`synthetic_scene("test", i)`,
  its own generator seed; one frame in eight is pad-free, one in about eight shows the pad
  partly out of view): AP at IoU 0.5 over every detection above a floor score of 0.001
  (`map50`; one class, so mAP = AP), and at the operating threshold precision/recall, and the
  median IoU of each labelled frame's top detection with its label (0 where none); also that
  median for the top detection at any score (`median_top_iou_any_score`: box tightness apart
  from the threshold), and the share of pads matched by some detection at any score
  (`recall_any_score`: the ceiling of `map50` for these boxes, which no rescoring can pass;
  `labels_never_matched` counts the rest). `map50_interval` (overall only): a 95 % percentile
  bootstrap interval of `map50` over the frames (1000 draws, seeded;
  `companion.vision.metrics.ap_interval`), and the draws' standard deviation: how far
  another set of as many frames from the same renderer could move it. The same figures over
  the frames with a pad, by the pad's longer box side in network-input pixels (`by_size_px`)
  and by whether the whole outline is in view (`by_view`). `ignoring_pads_under_px`: the
  `overall` figures with the pads under 12 (and under 20) network-input pixels ignored, as
  PASCAL VOC's "difficult" objects (`companion.vision.metrics`): those pads are not counted,
  nor are the detections that match only them; every other frame and box counts as in
  `overall`.
- `real_test`: the real images of the **test** split (`real_images(data, "test")`): the same
  figures, overall and per source.
- `flight_2020_09_25`: the share of frames with at least one detection at the operating
  threshold, over the frames that show the whole pad according to the hand-checked list
  `benchmarks/flight-2020-09-25-pad-in-view.txt` (and, separately, whole + borderline).
  These frames have no labels and are in no split; the model never saw them.
- `pad_free`: detections at the operating threshold on pad-free synthetic test frames
  (indices 0, 8, 16, ...: the split's own pad-free frames), per 1000 frames, and the one-sided
  95 % Clopper-Pearson upper bound of the share of frames with a false positive, per 1000
  (`frames_with_false_positive_per_1000_upper_95`: 0 false frames in 1000 bound it only under
  3 per 1000; 2995 frames are needed to bound it under 1). `pad_free_hard`: the same on the
  test split's hard negatives (indices from 2,000,000: pad-free frames whose only decals are
  pad-like, H sheets, rings, H's on squares, ArUco tags, discs and square outlines, at the
  pad's sizes and the first where the pad would have been), harder than the issue's
  pad-free frames; the threshold is chosen on plain pad-free validation frames.
- Search pass (where the card names one, `search` in the JSON): each section counts the
  frames where `detect()` ran it (`frames_searched`), and `latency.search` gives the share
  of the timed frames where it ran and the times of those frames and of the others apart.
- `latency`: per 640x480 frame (the flight frames, real), `detect()` end to end (letterbox,
  network, decode, NMS, the box refiner) on one thread (onnxruntime and OpenCV both set to
  one thread), and OpenCV ArUco marker detection (`cv2.aruco.ArucoDetector`, DICT_6X6_250,
  default parameters, on the same BGR frames) in the same run; medians and 90th percentiles,
  and their ratio. With `--latency-baseline OTHER.onnx`, that model too, in the same loop
  (`latency.baseline`, with the number of passes over a frame where its detections differ
  from the detector's); without it, where the model's card names a box refiner, the same
  model without it. Every figure is at the letterbox resize `--resize` (default: the card's
  `input.resize`, the one its thresholds were chosen at; `resize` in the JSON); the latency
  of the same pipeline at each other resize is `latency_resize_<name>`.
- Box refiner (`companion.vision.box_refiner`, where the card names one): every figure above
  is of the boxes and scores as `detect()` returns them, refined (and verified, where the
  refiner verifies: the scores are then the geometric mean of the network's and the
  verifier's, at the card's threshold for them); the `without_box_refiner` entries of
  `real_test`, `synthetic_test`, `flight_2020_09_25`, `pad_free` and `pad_free_hard` give the
  network's own boxes and scores on the same frames, at its own threshold
  (`box_refiner.operating_threshold_unrefined`). `--no-box-refiner` measures the network alone
  throughout.
- `refinement`: on the synthetic test frames whose pad is wholly in view and whose top
  detection matches the label (IoU >= 0.5): the error of the camera -> pad vector in % of the
  true range, `localize(method="tangent")` on the detector's box against
  `localize_outline` on `refine_outline(image, box)`; medians over the frames where each
  succeeded, over the frames where both did, and for the pipeline "outline where refinement
  succeeds, else tangent". The tangent solve on the exact label box is given as a reference.
  `refinement.known_shape`: the same with the pad's shape known (`pad.shape`: "octagon" for
  the paper's pad, "circle" for the other two designs; `refine.pad_shape_options`), where
  the rest recognise an octagon by its outline ("auto", the default).
"""

from __future__ import annotations

import argparse
import dataclasses
import pickle
import statistics
import time
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import cv2
import numpy as np
import numpy.typing as npt
from report import check_out, emit, machine, shown_path

from companion.commands.argtypes import (
    DefaultsHelpFormatter,
    non_negative_int,
    positive_int,
)
from companion.estimation.localize import LocalizationError, localize, localize_outline
from companion.messages import Detection
from companion.sim.scene import RENDERER_VERSION
from companion.vision.detector import RESIZES, DetectorError, HelipadDetector, card_path_for
from companion.vision.metrics import (
    DetectionMetrics,
    ap_interval,
    box_iou,
    evaluate,
    yolo_labels_to_boxes,
)
from companion.vision.refine import PadShape, RefineError, pad_shape_options, refine_outline

REPO = Path(__file__).resolve().parent.parent
DATA = REPO.parent / "shared" / "data"
FLIGHT = "helipad-yolo/flight-2020-09-25"
IN_VIEW = Path(__file__).resolve().parent / "flight-2020-09-25-pad-in-view.txt"
# Detections down to this score enter the AP (the precision-recall curve needs them).
AP_FLOOR = 0.001
# Draws of the bootstrap interval of the overall mAPs (`map50_interval`).
INTERVAL_RESAMPLES = 1000

Boxes = npt.NDArray[np.float64]


def _metrics_dict(m: DetectionMetrics) -> dict[str, Any]:
    return {
        "ap50": m.ap,
        "precision": m.precision,
        "recall": m.recall,
        "images": m.n_images,
        "labels": m.n_labels,
        "detections": m.n_detections,
        "false_positives": m.false_positives,
        "median_top_iou": m.median_top_iou,
    }


def _arrays(dets: Sequence[Detection], min_score: float = 0.0) -> tuple[Boxes, Boxes]:
    kept = [d for d in dets if d.score >= min_score]
    boxes = np.array([d.bbox for d in kept], dtype=np.float64).reshape(-1, 4)
    scores = np.array([d.score for d in kept], dtype=np.float64)
    return boxes, scores


def _summary(
    per_image: list[tuple[Sequence[Detection], Boxes]],
    threshold: float,
    ignore: list[npt.NDArray[np.bool_]] | None = None,
    *,
    interval: bool = False,
) -> dict[str, Any]:
    """AP from every detection (floor score), the rest at the operating threshold; `ignore`
    (a flag per label of each image) leaves labels out by `evaluate`'s rule. With
    `interval`, the AP's bootstrap interval over the frames too (`map50_interval`)."""
    every = [(*_arrays(d), labels) for d, labels in per_image]
    full = evaluate(every, 0.5, ignore)
    at_op = evaluate([(*_arrays(d, threshold), labels) for d, labels in per_image], 0.5, ignore)
    out = _metrics_dict(at_op)
    out["map50"] = full.ap
    del out["ap50"]
    if interval:
        ci = ap_interval(every, 0.5, ignore, resamples=INTERVAL_RESAMPLES)
        out["map50_interval"] = {
            "confidence": ci.confidence,
            "low": ci.low,
            "high": ci.high,
            "std": ci.std,
            "resamples": ci.resamples,
        }
    ious, any_score = [], []
    for k, (dets, labels) in enumerate(per_image):
        if ignore is not None:
            # (a frame holds one pad: where it is ignored, the frame has no top box to judge)
            labels = labels[~ignore[k]]
        if len(labels):
            best = [d for d in dets if d.score >= threshold]
            ious.append(float(box_iou(best[0].bbox, labels).max()) if best else 0.0)
            any_score.append(float(box_iou(dets[0].bbox, labels).max()) if dets else 0.0)
    out["median_top_iou"] = float(np.median(ious)) if ious else float("nan")
    out["p10_top_iou"] = float(np.percentile(ious, 10)) if ious else float("nan")
    # The box quality apart from the threshold: the best-scoring box at any score.
    out["median_top_iou_any_score"] = float(np.median(any_score)) if any_score else float("nan")
    # The mAP's ceiling: pads no detection matches at any score cannot be ranked in.
    out["recall_any_score"] = full.recall
    out["labels_never_matched"] = full.n_labels - full.true_positives
    return out


def _pct(values: Sequence[float], q: float) -> float:
    return float(np.percentile(values, q)) if values else float("nan")


_CACHE: Path | None = None


def held_out_scene(index: int) -> Any:
    """Synthetic test frame `index` (rendered, or read from the --cache folder, where a
    previous run of this script stored it: rendering is most of this benchmark's time)."""
    from companion.vision.training.synth import synthetic_scene

    if _CACHE is None:
        return synthetic_scene("test", index)
    # the renderer's version in the name: a cache of an older renderer's frames is not read
    path = _CACHE / f"test_r{RENDERER_VERSION}_{index:06d}.pickle"
    if path.is_file():
        with path.open("rb") as f:
            return pickle.load(f)
    scene = synthetic_scene("test", index)
    _CACHE.mkdir(parents=True, exist_ok=True)
    tmp = path.with_suffix(".tmp")
    with tmp.open("wb") as f:
        pickle.dump(scene, f, protocol=pickle.HIGHEST_PROTOCOL)
    tmp.replace(path)
    return scene


def synthetic(
    det: HelipadDetector,
    floor: HelipadDetector,
    n: int,
    raw: HelipadDetector | None = None,
    raw_threshold: float = 0.5,
) -> dict[str, Any]:
    """The synthetic test figures of `floor`'s detections (`det` gives the threshold); with
    `raw` (the same network without its box refiner, at the floor score), its overall and
    by-size figures too, at `raw_threshold` (its own operating threshold)."""
    per_image: list[tuple[Sequence[Detection], Boxes]] = []
    sides: list[float] = []  # each frame's pad's longer side in input pixels (inf: no pad)
    raw_images: list[tuple[Sequence[Detection], Boxes]] = []
    raw_by_size: dict[str, list[tuple[Sequence[Detection], Boxes]]] = {}
    by_design: dict[str, list[tuple[Sequence[Detection], Boxes]]] = {}
    by_size: dict[str, list[tuple[Sequence[Detection], Boxes]]] = {}
    by_view: dict[str, list[tuple[Sequence[Detection], Boxes]]] = {}
    refine_rows: list[dict[str, Any]] = []
    in_w, in_h = det.input_size_px
    searches = floor.searches
    for i in range(n):
        scene = held_out_scene(i)
        dets = floor.detect(scene.image_bgr)
        labels = np.array([scene.bbox], dtype=np.float64) if scene.bbox else np.zeros((0, 4))
        per_image.append((dets, labels))
        raw_dets = None if raw is None else raw.detect(scene.image_bgr)
        if raw_dets is not None:
            raw_images.append((raw_dets, labels))
        by_design.setdefault(scene.pad_design, []).append((dets, labels))
        h, w = scene.image_bgr.shape[:2]
        x1, y1, x2, y2 = scene.bbox or (0.0, 0.0, np.inf, np.inf)
        side = max(x2 - x1, y2 - y1) * min(in_w / w, in_h / h)
        sides.append(side)
        if scene.bbox is None or scene.outline_px is None or scene.p_ned is None:
            continue
        cam = scene.camera
        by_size.setdefault(_size_bin(side), []).append((dets, labels))
        if raw_dets is not None:
            raw_by_size.setdefault(_size_bin(side), []).append((raw_dets, labels))
        whole = bool(np.all(cam.contains(scene.outline_px, 2.0)))
        by_view.setdefault("whole" if whole else "partly_out_of_view", []).append((dets, labels))
        if not whole:
            continue
        top = [d for d in dets if d.score >= det.score_threshold]
        if not top or box_iou(top[0].bbox, labels).max() < 0.5:
            continue
        refine_rows.append(_refine_case(scene, top[0]))
    threshold = det.score_threshold
    out = {
        "frames": n,
        "frames_searched": floor.searches - searches,
        "overall": _summary(per_image, threshold, interval=True),
        "by_design": {k: _summary(v, threshold) for k, v in sorted(by_design.items())},
        "by_size_px": {k: _summary(by_size[k], threshold) for k in _SIZE_KEYS if k in by_size},
        "by_view": {k: _summary(v, threshold) for k, v in sorted(by_view.items())},
        "ignoring_pads_under_px": {
            str(px): _summary(
                per_image,
                threshold,
                [
                    np.full(len(labels), side < px)
                    for (_d, labels), side in zip(per_image, sides, strict=True)
                ],
            )
            for px in _IGNORE_UNDER_PX
        },
        "refinement": _refine_summary(refine_rows),
    }
    if raw is not None:
        out["without_box_refiner"] = {
            "operating_threshold": raw_threshold,
            "overall": _summary(raw_images, raw_threshold),
            "by_size_px": {
                k: _summary(raw_by_size[k], raw_threshold) for k in _SIZE_KEYS if k in raw_by_size
            },
        }
    return out


# Bins of the pad's longer box side in network-input pixels (after the letterbox's scale).
_SIZE_EDGES_PX = (12, 20, 40, 80, 160)
_SIZE_KEYS = [
    f"{lo}-{hi}" for lo, hi in zip((0, *_SIZE_EDGES_PX[:-1]), _SIZE_EDGES_PX, strict=True)
] + [f"{_SIZE_EDGES_PX[-1]}+"]


#: `synthetic_test.ignoring_pads_under_px`: the smallest bins' upper edges
_IGNORE_UNDER_PX = _SIZE_EDGES_PX[:2]


def _size_bin(side_px: float) -> str:
    k = sum(side_px >= e for e in _SIZE_EDGES_PX)
    return _SIZE_KEYS[k]


def _refine_case(scene: Any, top: Detection) -> dict[str, Any]:
    true_range = float(np.linalg.norm(scene.p_ned))
    row: dict[str, Any] = {"design": scene.pad_design}

    def err(p_ned: npt.NDArray[np.float64]) -> float:
        return float(np.linalg.norm(p_ned - scene.p_ned) / true_range * 100.0)

    common = {
        "camera": scene.camera,
        "cam_to_ned": scene.cam_to_ned,
        "pad_diameter_m": scene.pad_diameter_m,
    }
    for name, box in (("tangent", top.bbox), ("tangent_label_box", scene.bbox)):
        try:
            row[name] = err(localize(box, method="tangent", **common).p_ned)
        except LocalizationError:
            row[name] = None
    t0 = time.perf_counter()
    try:
        outline = refine_outline(scene.image_bgr, top.bbox)
        row["refine_ms"] = (time.perf_counter() - t0) * 1000.0
        row["quality"] = outline.quality
        row["outline"] = err(localize_outline(outline.points_px, **common).p_ned)
    except (RefineError, LocalizationError):
        row["refine_ms"] = (time.perf_counter() - t0) * 1000.0
        row["outline"] = None
    # the same with the pad's shape known, as `pad.shape` in the settings gives it
    shape: PadShape = "octagon" if scene.pad_design == "octagon" else "circle"
    try:
        known = refine_outline(scene.image_bgr, top.bbox, **pad_shape_options(shape))
        row["outline_known_shape"] = err(localize_outline(known.points_px, **common).p_ned)
    except (RefineError, LocalizationError):
        row["outline_known_shape"] = None
    return row


def _refine_summary(rows: list[dict[str, Any]]) -> dict[str, Any]:
    def block(rs: list[dict[str, Any]]) -> dict[str, Any]:
        tan = [r["tangent"] for r in rs if r["tangent"] is not None]
        out = [r["outline"] for r in rs if r["outline"] is not None]
        both = [r for r in rs if r["tangent"] is not None and r["outline"] is not None]
        ref = [r["tangent_label_box"] for r in rs if r["tangent_label_box"] is not None]
        either = [r["outline"] if r["outline"] is not None else r["tangent"] for r in rs]
        pipeline = [e for e in either if e is not None]
        return {
            "frames": len(rs),
            "tangent_ok": len(tan),
            "outline_ok": len(out),
            "median_error_pct_tangent_detector_box": _pct(tan, 50),
            "median_error_pct_outline_refined": _pct(out, 50),
            "p90_error_pct_tangent_detector_box": _pct(tan, 90),
            "p90_error_pct_outline_refined": _pct(out, 90),
            "both_ok": len(both),
            "both_median_error_pct_tangent": _pct([r["tangent"] for r in both], 50),
            "both_median_error_pct_outline": _pct([r["outline"] for r in both], 50),
            "outline_better_share": (
                float(np.mean([r["outline"] < r["tangent"] for r in both])) if both else None
            ),
            "pipeline_ok": len(pipeline),
            "pipeline_median_error_pct_outline_else_tangent": _pct(pipeline, 50),
            "reference_median_error_pct_tangent_label_box": _pct(ref, 50),
        }

    designs = sorted({r["design"] for r in rows})
    times = [r["refine_ms"] for r in rows]
    known = [{**r, "outline": r["outline_known_shape"]} for r in rows]
    return {
        **block(rows),
        "median_refine_ms": _pct(times, 50),
        "by_design": {d: block([r for r in rows if r["design"] == d]) for d in designs},
        "known_shape": {
            **block(known),
            "by_design": {d: block([r for r in known if r["design"] == d]) for d in designs},
        },
    }


def real(
    det: HelipadDetector,
    floor: HelipadDetector,
    raw: HelipadDetector | None = None,
    raw_threshold: float = 0.5,
) -> dict[str, Any]:
    """As `synthetic`, on the real test split, overall and by source."""
    from companion.vision.training.splits import beside_training, real_images

    items = real_images(DATA, "test")
    near = beside_training(DATA)
    runs = {"with": floor} if raw is None else {"with": floor, "raw": raw}
    per_source: dict[str, dict[str, list[tuple[Sequence[Detection], Boxes]]]] = {}
    apart: dict[str, list[tuple[Sequence[Detection], Boxes]]] = {}
    for item in items:
        img = _read(item.image)
        h, w = img.shape[:2]
        rows = np.loadtxt(item.label, ndmin=2)
        labels, _ = yolo_labels_to_boxes(rows, w, h)
        for name, d in runs.items():
            scored = (d.detect(img), labels)
            per_source.setdefault(name, {}).setdefault(item.source, []).append(scored)
            if item.image not in near:
                apart.setdefault(name, []).append(scored)

    def figures(
        by: dict[str, list[tuple[Sequence[Detection], Boxes]]], threshold: float, name: str
    ) -> dict[str, Any]:
        every = [x for v in by.values() for x in v]
        return {
            "overall": _summary(every, threshold, interval=True),
            "by_source": {k: _summary(v, threshold) for k, v in sorted(by.items())},
            # the test frames with no training frame next to them (splits.beside_training)
            "apart_from_training": _summary(apart.get(name, []), threshold),
        }

    out = figures(per_source.get("with", {}), det.score_threshold, "with")
    if raw is not None:
        out["without_box_refiner"] = {
            "operating_threshold": raw_threshold,
            **figures(per_source.get("raw", {}), raw_threshold, "raw"),
        }
    return out


def _read(path: Path) -> npt.NDArray[np.uint8]:
    img = cv2.imread(str(path))
    if img is None:
        raise SystemExit(f"cannot read {path}")
    return np.asarray(img, np.uint8)


def _in_view() -> dict[int, str]:
    classes: dict[int, str] = {}
    for line in IN_VIEW.read_text(encoding="utf-8").splitlines():
        line = line.split("#", 1)[0].strip()
        if not line:
            continue
        cls, span = line.split()
        lo, _, hi = span.partition("-")
        for k in range(int(lo), int(hi or lo) + 1):
            classes[k] = cls
    return classes


def _flight_frames() -> list[Path]:
    return sorted((DATA / FLIGHT).glob("image*.jpg"))


def flight(det: HelipadDetector) -> dict[str, Any]:
    searches = det.searches
    classes = _in_view()
    hits: dict[str, list[bool]] = {"whole": [], "borderline": [], "out": []}
    missed: list[str] = []
    for path in _flight_frames():
        idx = int(path.name[5:9])
        dets = det.detect(_read(path))
        cls = classes[idx]
        hits[cls].append(bool(dets))
        if cls == "whole" and not dets:
            missed.append(path.name)
    whole_or_border = hits["whole"] + hits["borderline"]
    return {
        "rule": f"hand-checked list {IN_VIEW.name}",
        "frames_whole_pad": len(hits["whole"]),
        "detection_rate_whole_pad": float(np.mean(hits["whole"])),
        "missed_whole_pad": missed,
        "frames_whole_or_borderline": len(whole_or_border),
        "detection_rate_whole_or_borderline": float(np.mean(whole_or_border)),
        "frames_pad_cut_or_absent": len(hits["out"]),
        "frames_with_detection_pad_cut_or_absent": int(np.sum(hits["out"])),
        "frames_searched": det.searches - searches,
    }


def pad_free_indices(n: int) -> list[int]:
    """The first `n` of the test split's own pad-free frames (0, 8, 16, ...)."""
    from companion.vision.training.splits import PAD_FREE_EVERY

    return [k * PAD_FREE_EVERY for k in range(n)]


def hard_negative_indices(n: int) -> list[int]:
    """The first `n` of the test split's hard negatives."""
    from companion.vision.training.splits import HARD_NEGATIVE_FROM

    return list(range(HARD_NEGATIVE_FROM, HARD_NEGATIVE_FROM + n))


def upper_95_per_1000(k: int, n: int) -> float:
    """The one-sided 95 % Clopper-Pearson upper bound of a rate seen `k` times in `n` trials,
    per 1000 (1000 where there are no trials)."""
    from scipy.stats import beta

    if n == 0:
        return 1000.0
    return 1000.0 if k >= n else float(beta.ppf(0.95, k + 1, n - k)) * 1000.0


def pad_free(det: HelipadDetector, indices: Sequence[int]) -> dict[str, Any]:
    """Detections at the operating threshold on the pad-free test frames `indices`; the frames
    where any came, with their scores."""
    fps = 0
    with_fp: dict[int, list[float]] = {}
    searches = det.searches
    for index in indices:
        scene = held_out_scene(index)
        assert scene.bbox is None
        found = det.detect(scene.image_bgr)
        fps += len(found)
        if found:
            with_fp[index] = [round(d.score, 4) for d in found]
    n = len(indices)
    return {
        "frames": n,
        "false_positives": fps,
        "frames_with_false_positive": len(with_fp),
        "false_positives_per_1000_frames": fps / n * 1000.0 if n else float("nan"),
        "frames_with_false_positive_per_1000_upper_95": upper_95_per_1000(len(with_fp), n),
        "false_positive_scores_by_frame": {str(k): v for k, v in with_fp.items()},
        "frames_searched": det.searches - searches,
    }


def latency(
    det: HelipadDetector, repeats: int, baseline: HelipadDetector | None = None
) -> dict[str, Any]:
    """`det` and ArUco, interleaved frame by frame; with `baseline`, another model as well,
    on the same frames in the same loop (a shared machine's speed drifts by a quarter from
    minute to minute, so two models timed in separate runs do not compare)."""
    read = [cv2.imread(str(p)) for p in _flight_frames()]
    frames: list[npt.NDArray[np.uint8]] = [
        np.asarray(f, np.uint8) for f in read if f is not None and f.shape[:2] == (480, 640)
    ]
    aruco = cv2.aruco.ArucoDetector(
        cv2.aruco.getPredefinedDictionary(cv2.aruco.DICT_6X6_250),
        cv2.aruco.DetectorParameters(),
    )
    for f in frames[:10]:  # warm-up
        det.detect(f)
        aruco.detectMarkers(f)
        if baseline is not None:
            baseline.detect(f)
    times: dict[str, list[float]] = {"det": [], "aruco": [], "base": []}
    searched: list[bool] = []  # per timed frame: whether `det` ran its search pass
    tags = 0
    differ = 0  # frames where the baseline's detections are not the detector's, to the bit
    detectors = {"det": det} if baseline is None else {"det": det, "base": baseline}
    order = ["det", "aruco"] + ([] if baseline is None else ["base"])
    # Interleaved, in an order turned by one each frame, so that all see the same machine load
    # and none always runs after the same other.
    for r in range(repeats):
        for k, f in enumerate(frames):
            shift = (r * len(frames) + k) % len(order)
            found: dict[str, Any] = {}
            for name in order[shift:] + order[:shift]:
                t0 = time.perf_counter()
                searches = det.searches
                if name == "aruco":
                    _corners, ids, _ = aruco.detectMarkers(f)
                else:
                    found[name] = detectors[name].detect(f)
                times[name].append((time.perf_counter() - t0) * 1000.0)
                if name == "det":
                    searched.append(det.searches > searches)
            tags += 0 if ids is None else len(ids)
            differ += baseline is not None and found["det"] != found["base"]
    t_det, t_aruco, t_base = times["det"], times["aruco"], times["base"]
    med_det, med_aruco = statistics.median(t_det), statistics.median(t_aruco)
    out: dict[str, Any] = {
        "frames": len(frames),
        "repeats": repeats,
        "frame_size": "640x480",
        "threads": 1,
        "detector_median_ms": med_det,
        "detector_p90_ms": _pct(t_det, 90),
        "aruco_median_ms": med_aruco,
        "aruco_p90_ms": _pct(t_aruco, 90),
        "ratio_detector_to_aruco_median": med_det / med_aruco,
        "aruco_tags_found_per_frame": tags / len(t_aruco),
    }
    if det.search is not None:
        # the two costs apart: a frame where the first pass finds the pad, and one where the
        # search pass runs too
        first = [t for t, s in zip(t_det, searched, strict=True) if not s]
        more = [t for t, s in zip(t_det, searched, strict=True) if s]
        out["search"] = {
            "share_of_frames_searched": len(more) / len(t_det),
            "first_pass_only_median_ms": statistics.median(first) if first else None,
            "first_pass_only_p90_ms": _pct(first, 90) if first else None,
            "searched_median_ms": statistics.median(more) if more else None,
            "searched_p90_ms": _pct(more, 90) if more else None,
        }
    if baseline is not None:
        out["baseline"] = {
            "model": shown_path(baseline.model_path),
            "box_refiner": baseline.box_refiner is not None,
            "median_ms": statistics.median(t_base),
            "p90_ms": _pct(t_base, 90),
            "ratio_detector_to_baseline_median": med_det / statistics.median(t_base),
            "frames_with_other_detections": differ,
        }
    return out


def _members(card: dict[str, Any]) -> list[dict[str, Any]] | None:
    """An ensemble refiner's members (`ensemble.merge_refiners`): each one's file, passes,
    box limit and training crops; None for a single refiner."""
    ensemble = card.get("ensemble")
    if not ensemble:
        return None
    return [
        {
            **{k: m.get(k) for k in ("model", "sha256", "passes", "max_box_side_px")},
            "training_crops": (m.get("training") or {}).get("crops"),
        }
        for m in ensemble["members"]
    ]


def _model_files(det: HelipadDetector) -> list[Path]:
    """The files `det` was loaded from: its ONNX model and card, and its refiner's."""
    models = [det.model_path]
    if det.box_refiner is not None:
        models.append(det.box_refiner.model_path)
    return [f for m in models for f in (m, card_path_for(m))]


def _git(*args: str) -> str | None:
    import subprocess

    try:
        out = subprocess.run(
            ["git", *args], cwd=REPO, capture_output=True, text=True, check=True, timeout=10
        )
    except (OSError, subprocess.SubprocessError):
        return None
    return out.stdout.strip() or None


def main(argv: Sequence[str] | None = None) -> int:
    """Runs every measurement; prints the JSON (and writes it with --out)."""
    parser = argparse.ArgumentParser(
        description=__doc__.split("\n\n")[0], formatter_class=DefaultsHelpFormatter
    )
    parser.add_argument("--model", type=Path, default=None, help="ONNX model (default: shipped)")
    parser.add_argument(
        "--synthetic", type=non_negative_int, default=600, help="synthetic test frames"
    )
    parser.add_argument(
        "--pad-free", type=non_negative_int, default=1000, help="pad-free test frames"
    )
    parser.add_argument(
        "--pad-free-hard",
        type=non_negative_int,
        default=1000,
        help="hard-negative pad-free test frames",
    )
    parser.add_argument(
        "--repeats", type=positive_int, default=3, help="latency passes over the frames"
    )
    parser.add_argument(
        "--resize",
        choices=RESIZES,
        default=None,
        help="letterbox resize (default: the model card's, which its thresholds were chosen at)",
    )
    parser.add_argument(
        "--latency-baseline",
        type=Path,
        default=None,
        help="another ONNX model (card beside it) timed in the same latency loop",
    )
    parser.add_argument(
        "--no-box-refiner",
        action="store_true",
        help="the network's boxes only, without the box refiner its card names",
    )
    parser.add_argument("--out", type=Path, default=None, help="also write the JSON here")
    parser.add_argument(
        "--cache", type=Path, default=None, help="folder of rendered test frames (read/write)"
    )
    parser.add_argument(
        "--render-only", action="store_true", help="fill --cache with the frames and stop"
    )
    args = parser.parse_args(argv)
    # refused now, not after minutes of measuring (or of rendering frames kept nowhere)
    if args.render_only and args.cache is None:
        parser.error("--render-only fills --cache: give one")
    if args.cache is not None and args.cache.exists() and not args.cache.is_dir():
        parser.error(f"--cache {args.cache} is a file; give a folder")
    if args.out is not None:
        args.out.parent.mkdir(parents=True, exist_ok=True)
    check_out(parser, args.out)
    for flag, path in (("--model", args.model), ("--latency-baseline", args.latency_baseline)):
        if path is not None:
            try:
                HelipadDetector(path, threads=1).close()
            except DetectorError as exc:
                parser.error(f"{flag}: {exc}")
    global _CACHE
    _CACHE = args.cache
    if args.render_only:
        wanted = sorted(
            {
                *range(args.synthetic),
                *pad_free_indices(args.pad_free),
                *hard_negative_indices(args.pad_free_hard),
            }
        )
        for i in wanted:
            held_out_scene(i)
        return 0

    cv2.setNumThreads(1)
    refine = not args.no_box_refiner
    det = HelipadDetector(args.model, threads=1, resize=args.resize, refine_boxes=refine)
    floor_kw: dict[str, Any] = {"score_threshold": AP_FLOOR, "max_detections": 100}
    floor = HelipadDetector(
        args.model, threads=1, resize=args.resize, refine_boxes=refine, **floor_kw
    )
    others = [
        HelipadDetector(args.model, threads=1, resize=r, refine_boxes=refine)
        for r in RESIZES
        if r != det.resize
    ]
    # the same network without its box refiner, for the figures it changes
    raw, raw_floor = (
        (None, None)
        if det.box_refiner is None
        else (
            HelipadDetector(args.model, threads=1, resize=args.resize, refine_boxes=False),
            HelipadDetector(
                args.model, threads=1, resize=args.resize, refine_boxes=False, **floor_kw
            ),
        )
    )
    started = time.perf_counter()
    result: dict[str, Any] = {
        "model": shown_path(det.model_path),
        # the newest commit of any file the pipeline reads: the network, its card (threshold,
        # search pass) and the box refiner's model and card
        "model_commit": _git("log", "-1", "--format=%h", "--", *map(str, _model_files(det))),
        "code_commit": _git("rev-parse", "--short", "HEAD"),
        # uncommitted changes to tracked files: then the commit is not the code that ran
        "code_dirty": bool(_git("status", "--porcelain", "--untracked-files=no")),
        "model_card": {
            k: det.card.raw.get(k)
            for k in ("code_commit", "datasets", "metrics")
            if k in det.card.raw
        },
        "input_size": list(det.input_size_px),
        "operating_threshold": det.score_threshold,
        "nms_iou": det.nms_iou,
        "box_map": det.card.box_map,
        "box_refiner": None
        if det.box_refiner is None
        else {
            "model": shown_path(det.box_refiner.model_path),
            **{
                k: det.box_refiner.card.raw.get(k)
                for k in ("max_box_side_px", "passes", "code_commit", "validation")
            },
            "training_crops": (det.box_refiner.card.raw.get("training") or {}).get("crops"),
            "ensemble": _members(det.box_refiner.card.raw),
        },
        "machine": machine(),
    }
    result["resize"] = det.resize
    spec = det.search
    result["search"] = None if spec is None else dataclasses.asdict(spec)
    # timed in the same loop: another model where asked for, else the network without its
    # box refiner, for what the refiner costs
    baseline = (
        raw
        if args.latency_baseline is None
        else HelipadDetector(args.latency_baseline, threads=1, resize=args.resize)
    )
    result["latency"] = latency(det, args.repeats, baseline)
    for other in others:
        result[f"latency_resize_{other.resize}"] = latency(other, args.repeats)
    result["flight_2020_09_25"] = flight(det)
    raw_thr = det.score_threshold if raw is None else raw.score_threshold
    result["real_test"] = real(det, floor, raw_floor, raw_thr)
    result["synthetic_test"] = synthetic(det, floor, args.synthetic, raw_floor, raw_thr)
    # the frames, and so every synthetic figure, are those of this renderer
    result["synthetic_test"]["renderer"] = RENDERER_VERSION
    free, hard = pad_free_indices(args.pad_free), hard_negative_indices(args.pad_free_hard)
    result["pad_free"] = pad_free(det, free)
    result["pad_free_hard"] = pad_free(det, hard)
    if raw is not None:
        result["flight_2020_09_25"]["without_box_refiner"] = flight(raw)
        result["pad_free"]["without_box_refiner"] = pad_free(raw, free)
        result["pad_free_hard"]["without_box_refiner"] = pad_free(raw, hard)
    result["wall_time_s"] = time.perf_counter() - started
    emit(result, args.out)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
