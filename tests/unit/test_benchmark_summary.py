"""The detector benchmark's per-set summary (`benchmarks/detector.py`), on hand-made
detections: the figures at the threshold, at any score, and the mAP's ceiling."""

from __future__ import annotations

from pathlib import Path
from types import ModuleType

import numpy as np
import pytest

from companion.messages import Detection
from tests.unit.benchmark_helpers import load_benchmark

ROOT = Path(__file__).resolve().parents[2]


def _benchmark(name: str = "detector") -> ModuleType:
    return load_benchmark(name)


PAD = np.array([[0.0, 0.0, 10.0, 10.0]])
FRAMES = [
    # found at the threshold
    ([Detection((0.0, 0.0, 10.0, 10.0), 0.9)], PAD),
    # found only under the threshold, behind a false box that scores higher
    ([Detection((50.0, 50.0, 60.0, 60.0), 0.4), Detection((0.0, 0.0, 10.0, 9.0), 0.3)], PAD),
    # a box beside the pad (IoU 1/3): never matched
    ([Detection((5.0, 0.0, 15.0, 10.0), 0.8)], PAD),
    # nothing at all
    ([], PAD),
    # a pad-free frame with a false box
    ([Detection((20.0, 20.0, 30.0, 30.0), 0.2)], np.zeros((0, 4))),
]


def test_the_summary_counts_the_pads_no_detection_matches() -> None:
    out = _benchmark()._summary(FRAMES, 0.5)
    assert out["labels_never_matched"] == 2
    assert out["recall_any_score"] == pytest.approx(0.5)
    assert out["map50"] <= out["recall_any_score"]
    # ranked: 0.9 TP, 0.8 FP, 0.4 FP, 0.3 TP, 0.2 FP -> precision 1 to recall 0.25, 0.5 to 0.5
    assert out["map50"] == pytest.approx(0.25 * 1.0 + 0.25 * 0.5)
    assert out["recall"] == pytest.approx(0.25)  # at the threshold
    # the top box per labelled frame: at the threshold 1, 0 (under it), 1/3, 0; at any score
    # 1, 0 (the false box is the top one), 1/3, 0
    assert out["median_top_iou"] == pytest.approx(1 / 6)
    assert out["median_top_iou_any_score"] == pytest.approx(1 / 6)


def test_the_summary_leaves_out_ignored_pads_and_only_the_boxes_on_them() -> None:
    summary = _benchmark()._summary
    # the second and third frames' pads ignored: the second's box on it (0.3) is left out,
    # its false box (0.4) still counts, and so does the third's box beside its pad (IoU 1/3)
    flags = [np.array([f]) for f in (False, True, True, False)] + [np.zeros(0, bool)]
    out = summary(FRAMES, 0.5, flags)
    assert out["labels"] == 2 and out["labels_never_matched"] == 1
    # ranked: 0.9 TP, 0.8 FP, 0.4 FP, 0.2 FP over 2 pads
    assert out["map50"] == pytest.approx(0.5)
    assert out["detections"] == 2 and out["false_positives"] == 1  # at the threshold
    # the top boxes of the frames whose pad counts: 1 and 0 (none)
    assert out["median_top_iou"] == pytest.approx(0.5)
    assert summary(FRAMES, 0.5)["labels"] == 4


def test_the_overall_summary_gives_the_maps_bootstrap_interval() -> None:
    bench = _benchmark()
    assert "map50_interval" not in bench._summary(FRAMES, 0.5)
    out = bench._summary(FRAMES * 4, 0.5, interval=True)
    ci = out["map50_interval"]
    assert ci["confidence"] == 0.95 and ci["resamples"] == bench.INTERVAL_RESAMPLES
    assert 0.0 <= ci["low"] < out["map50"] < ci["high"] <= 1.0
    assert ci["std"] > 0.0


def test_the_model_commit_covers_every_file_the_pipeline_reads() -> None:
    # The network's card (threshold, search pass) and the refiner change without the
    # network's ONNX: the commit must be the newest of all four files.
    from companion.vision.detector import HelipadDetector

    with HelipadDetector() as det:
        names = sorted(p.name for p in _benchmark()._model_files(det))
    assert names == ["helipad-box.json", "helipad-box.onnx", "helipad.json", "helipad.onnx"]


def test_the_pad_free_rate_bound_is_clopper_pearsons() -> None:
    bench = _benchmark()
    # no false frame in n: 1 - 0.05 ** (1 / n)
    assert bench.upper_95_per_1000(0, 1000) == pytest.approx((1 - 0.05 ** (1 / 1000)) * 1000)
    assert bench.upper_95_per_1000(0, 2995) < 1.0 < bench.upper_95_per_1000(0, 2990)
    # one in 300: the binomial's chance of at most one at the bound is 5 %
    from scipy.stats import binom

    bound = bench.upper_95_per_1000(1, 300) / 1000
    assert binom.cdf(1, 300, bound) == pytest.approx(0.05)
    assert bench.upper_95_per_1000(3, 3) == 1000.0
    assert bench.upper_95_per_1000(0, 0) == 1000.0


def test_the_pad_free_sets_are_the_test_splits_pad_free_frames_and_hard_negatives() -> None:
    from companion.vision.training.splits import (
        synthetic_is_hard_negative,
        synthetic_is_pad_free,
    )

    bench = _benchmark()
    free, hard = bench.pad_free_indices(1000), bench.hard_negative_indices(1000)
    assert len(set(free)) == len(set(hard)) == 1000 and not set(free) & set(hard)
    assert all(synthetic_is_pad_free(i) and not synthetic_is_hard_negative(i) for i in free)
    assert all(synthetic_is_pad_free(i) and synthetic_is_hard_negative(i) for i in hard)


@pytest.mark.parametrize(
    ("which", "args", "says"),
    [
        # tracebacks (IndexError, ZeroDivisionError, StatisticsError) or a false JSON before
        ("localize", ["--cases", "0"], "--cases: must be an integer >= 1"),
        ("localize", ["--noise-px", "nan"], "--noise-px: must be a finite number >= 0"),
        ("localize", ["--outline-points", "0"], "--outline-points: must be an integer >= 6"),
        ("localize", ["--out", "/nonexistent/l.json"], "does not exist"),
        ("detector", ["--repeats", "0"], "--repeats: must be an integer >= 1"),
        ("detector", ["--synthetic", "-5"], "--synthetic: must be an integer >= 0"),
        ("detector", ["--render-only"], "--render-only fills --cache"),
        ("detector", ["--model", "/nonexistent/m.onnx"], "--model: ONNX model not found"),
        ("imu", ["--seeds", "0"], "--seeds: must be an integer >= 1"),
        ("imu", ["--seconds", "inf"], "--seconds: must be a finite number > 0"),
        ("imu", ["--seconds", "10"], "--settle-s 15 leaves nothing of --seconds 10"),
        ("imu", ["--out", "/nonexistent/i.json"], "does not exist"),
    ],
)
def test_a_benchmark_refuses_bad_arguments_before_it_runs(
    which: str, args: list[str], says: str, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    module = _benchmark(which)
    with pytest.raises(SystemExit) as stop:
        module.main(args)
    assert stop.value.code == 2
    assert says in capsys.readouterr().err
    # a folder as --out, and a file as --cache, refused as well
    if which == "detector":
        with pytest.raises(SystemExit):
            module.main(["--out", str(tmp_path)])
        assert "is a folder; give a file" in capsys.readouterr().err
        (tmp_path / "c").write_text("")
        with pytest.raises(SystemExit):
            module.main(["--cache", str(tmp_path / "c")])
        assert "is a file; give a folder" in capsys.readouterr().err


def test_the_localize_benchmark_says_how_many_outline_points_it_used(tmp_path: Path) -> None:
    # --outline-points 100000 was written into the JSON while the 4096 projected were used
    import json

    out = tmp_path / "l.json"
    assert (
        _benchmark("localize").main(
            ["--cases", "3", "--outline-points", "100000", "--out", str(out)]
        )
        == 0
    )
    report = json.loads(out.read_text())
    assert report["outline_points"] == 4096 and "outline_points_used" not in report["methods"]


def test_the_imu_benchmark_scores_the_calibrated_flight_against_the_raw_one(
    tmp_path: Path,
) -> None:
    import json

    out = tmp_path / "i.json"
    assert _benchmark("imu").main(["--seeds", "1", "--seconds", "20", "--out", str(out)]) == 0
    report = json.loads(out.read_text())
    flight = report["varied_flight"]
    (seed,) = flight["per_seed"]
    # 5 s scored at 100 Hz, and the overall figures are the one seed's
    assert abs(seed["calibrated"]["samples"] - 500) <= 1
    assert flight["overall"]["calibrated"]["max_deg"] == seed["calibrated"]["max_deg"]
    calibrated, raw = seed["calibrated"]["max_deg"], seed["raw"]["max_deg"]
    # the emulated hard iron throws the raw heading off; calibrated, within the limits
    assert raw["yaw"] > 10.0 and calibrated["yaw"] < 3.0
    assert calibrated["roll"] < 1.0 and calibrated["pitch"] < 1.0
    for dlpf in ("dlpf_41_hz", "dlpf_10_hz"):
        assert report["turning"][dlpf]["max_deg"]["roll"] < 0.2


def test_the_machine_record_names_the_cpu_model(tmp_path: Path) -> None:
    # platform.processor() says only x86_64 on Linux: timings of two machines looked alike
    report = _benchmark("report")
    x86 = tmp_path / "x86"
    x86.write_text("processor\t: 0\nvendor_id\t: AuthenticAMD\nmodel name\t: AMD EPYC 7B13\n")
    pi = tmp_path / "pi"
    pi.write_text("processor\t: 0\nBogoMIPS\t: 108.00\n\nModel\t\t: Raspberry Pi 4 Model B\n")
    bare = tmp_path / "bare"
    bare.write_text("processor\t: 0\n")
    assert report._cpu_model(x86) == "AMD EPYC 7B13"
    assert report._cpu_model(pi) == "Raspberry Pi 4 Model B"
    assert report._cpu_model(bare) is None
    assert report._cpu_model(tmp_path / "missing") is None
    record = report.machine()
    assert isinstance(record["cpus_usable"], int) and record["cpus_usable"] >= 1


def test_a_result_names_the_repositorys_files_relative_to_it(tmp_path: Path) -> None:
    # the shipped model was named by the clone's absolute path: a result of another clone
    # (another machine, a CI folder) differed for nothing
    report = _benchmark("report")
    shipped = ROOT / "companion" / "vision" / "models" / "helipad.onnx"
    assert report.shown_path(shipped) == "companion/vision/models/helipad.onnx"
    assert report.shown_path(shipped, root=tmp_path) == str(shipped.resolve())
    other = tmp_path / "elsewhere" / "model.onnx"
    assert report.shown_path(other) == str(other.resolve())
    assert report.shown_path(tmp_path / "a" / ".." / "m.onnx", root=tmp_path) == "m.onnx"
