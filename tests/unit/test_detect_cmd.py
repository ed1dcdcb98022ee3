"""`companion detect`: JSON out, annotated images and videos, refinement and errors, on a
constant model."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import cv2
import numpy as np
import numpy.typing as npt
import pytest

from companion.cli import main
from tests.unit.detector_helpers import empty_heads, place, write_constant_model


@pytest.fixture
def model(tmp_path: Path) -> Path:
    pytest.importorskip("onnx", reason="building a test model needs the onnx package")
    heads = empty_heads()
    # 128x96 images into 64x64: a box (60, 22, 100, 62) in image pixels.
    place(heads, "head_s16", 1, 2, 1, (40.0, 29.0, 20.0, 20.0), 0.95)
    return write_constant_model(tmp_path, heads)


@pytest.fixture
def images(tmp_path: Path) -> Path:
    folder = tmp_path / "frames"
    folder.mkdir()
    img = np.full((96, 128, 3), 200, np.uint8)
    cv2.circle(img, (80, 42), 20, (40, 40, 40), -1, cv2.LINE_AA)
    cv2.imwrite(str(folder / "a.png"), img)
    cv2.imwrite(str(folder / "b.jpg"), img)
    (folder / "notes.txt").write_text("not an image", encoding="utf-8")
    return folder


def test_detect_folder_json_and_annotated_images(
    model: Path, images: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    out_dir = tmp_path / "annotated"
    status = main(["detect", str(images), "--model", str(model), "--out", str(out_dir), "--refine"])
    assert status == 0
    captured = capsys.readouterr()
    assert f"{images}: a detection in 2 of 2 frames (100.0 %)" in captured.err
    lines = [json.loads(line) for line in captured.out.splitlines()]
    assert [Path(r["image"]).name for r in lines] == ["a.png", "b.jpg"]
    first = lines[0]
    assert first["ok"] and (first["width"], first["height"]) == (128, 96)
    det = first["detections"][0]
    np.testing.assert_allclose(det["bbox"], [60, 22, 100, 62], atol=0.01)
    assert det["score"] == pytest.approx(0.9025, abs=1e-3)
    assert det["outline"]["quality"] > 0.5
    np.testing.assert_allclose(det["outline"]["centre_px"], [80, 42], atol=0.3)
    assert sorted(p.name for p in out_dir.iterdir()) == ["a.jpg", "b.jpg"]
    assert cv2.imread(str(out_dir / "a.jpg")).shape == (96, 128, 3)


def test_detect_reads_the_pad_shape_from_the_settings(
    model: Path, images: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    def outline(*settings: str) -> dict[str, object]:
        args = ["detect", str(images / "a.png"), "--model", str(model), "--refine"]
        assert main([*args, *(a for kv in settings for a in ("--set", kv))]) == 0
        found: dict[str, object] = json.loads(capsys.readouterr().out)["detections"][0]["outline"]
        return found

    round_pad = outline()
    assert round_pad["polygon_sides"] is None
    np.testing.assert_allclose(round_pad["semi_axes_px"], [20.5, 20.5], atol=0.3)
    # told it is an octagon, the drawn disc is taken for its sides, whose mean radius is
    # 0.9485 of the corners'
    octagon = outline("pad.shape=octagon")
    assert octagon["polygon_sides"] == 8 and octagon["polygon_recognised"] is False
    np.testing.assert_allclose(
        octagon["semi_axes_px"], np.array(round_pad["semi_axes_px"]) / 0.9485, rtol=0.005
    )
    assert outline("pad.shape=circle")["polygon_sides"] is None


def test_detect_threshold_and_unreadable_image(
    model: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    bad = tmp_path / "bad.jpg"
    bad.write_bytes(b"not a jpeg")
    assert main(["detect", str(bad), "--model", str(model)]) == 1
    rec = json.loads(capsys.readouterr().out)
    assert rec == {"image": str(bad), "ok": False, "reason": "unreadable"}
    img = tmp_path / "c.png"
    cv2.imwrite(str(img), np.zeros((96, 128, 3), np.uint8))
    assert main(["detect", str(img), "--model", str(model), "--threshold", "0.95"]) == 0
    assert json.loads(capsys.readouterr().out)["detections"] == []


def test_detect_missing_model_or_input(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["detect", str(tmp_path), "--model", str(tmp_path / "none.onnx")]) == 2
    assert "not found" in capsys.readouterr().err


def test_detect_missing_input(
    model: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    assert main(["detect", str(tmp_path / "nothing"), "--model", str(model)]) == 2
    assert "no such file" in capsys.readouterr().err


def test_detect_refuses_an_empty_folder_and_an_out_it_cannot_make(
    model: Path, images: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    empty = tmp_path / "empty"
    empty.mkdir()
    (empty / "notes.txt").write_text("no image here")
    assert main(["detect", str(empty), "--model", str(model)]) == 2
    assert "no images" in capsys.readouterr().err
    a_file = tmp_path / "a-file"
    a_file.write_text("")
    for out in (a_file, a_file / "sub"):
        assert main(["detect", str(images), "--model", str(model), "--out", str(out)]) == 2
        err = capsys.readouterr().err
        assert "cannot make the folder" in err and "Traceback" not in err


def test_detect_never_writes_over_the_images(
    model: Path, images: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    before = {p.name: p.read_bytes() for p in images.iterdir()}
    status = main(["detect", str(images), "--model", str(model), "--out", str(images)])
    assert status == 2
    assert "own folder" in capsys.readouterr().err
    assert {p.name: p.read_bytes() for p in images.iterdir()} == before
    # a single image, --out its folder: the same
    status = main(["detect", str(images / "b.jpg"), "--model", str(model), "--out", str(images)])
    assert status == 2
    assert {p.name: p.read_bytes() for p in images.iterdir()} == before


def test_detect_gives_images_that_share_a_stem_their_own_copies(
    model: Path, images: Path, tmp_path: Path
) -> None:
    cv2.imwrite(str(images / "b.png"), np.zeros((96, 128, 3), np.uint8))
    out_dir = tmp_path / "annotated"
    assert main(["detect", str(images), "--model", str(model), "--out", str(out_dir)]) == 0
    assert sorted(p.name for p in out_dir.iterdir()) == ["a.jpg", "b_jpg.jpg", "b_png.jpg"]


def test_detect_reads_only_files_of_a_folder(
    model: Path, images: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    """A sub-folder named like an image is no image: it was listed, read as an unreadable
    image ("ok": false, status 1), and a folder holding only such a sub-folder was not
    refused as a folder with no images."""
    (images / "more.jpg").mkdir()
    assert main(["detect", str(images), "--model", str(model)]) == 0
    lines = [json.loads(line) for line in capsys.readouterr().out.splitlines()]
    assert [Path(r["image"]).name for r in lines] == ["a.png", "b.jpg"]
    assert all(r["ok"] for r in lines)
    only = tmp_path / "only"
    (only / "x.png").mkdir(parents=True)
    assert main(["detect", str(only), "--model", str(model)]) == 2
    captured = capsys.readouterr()
    assert "no images" in captured.err and captured.out == ""


def _write_video(path: Path, frames: int, fps: float = 5.0) -> None:
    writer = cv2.VideoWriter(str(path), cv2.VideoWriter.fourcc(*"MJPG"), fps, (128, 96))
    assert writer.isOpened()
    for k in range(frames):
        img = np.full((96, 128, 3), 200, np.uint8)
        cv2.circle(img, (80, 42), 20, (40, 40, 40), -1, cv2.LINE_AA)
        cv2.putText(img, str(k), (4, 90), cv2.FONT_HERSHEY_SIMPLEX, 0.4, (0, 0, 0), 1)
        writer.write(img)
    writer.release()


@pytest.fixture
def video(tmp_path: Path) -> Path:
    folder = tmp_path / "clips"
    folder.mkdir()
    path = folder / "flight.avi"
    _write_video(path, 6)
    return path


def _read_video(path: Path) -> tuple[list[npt.NDArray[np.uint8]], float]:
    capture = cv2.VideoCapture(str(path))
    assert capture.isOpened()
    frames = []
    while True:
        ok, frame = capture.read()
        if not ok:
            break
        frames.append(frame)
    fps = float(capture.get(cv2.CAP_PROP_FPS))
    capture.release()
    return frames, fps


def test_detect_video_a_line_per_frame_and_an_annotated_video(
    model: Path, video: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    out_dir = tmp_path / "annotated"
    args = ["detect", str(video), "--model", str(model), "--out", str(out_dir), "--refine"]
    assert main(args) == 0
    captured = capsys.readouterr()
    assert f"{video}: a detection in 6 of 6 frames (100.0 %)" in captured.err
    lines = [json.loads(line) for line in captured.out.splitlines()]
    assert [r["frame"] for r in lines] == [0, 1, 2, 3, 4, 5]
    np.testing.assert_allclose([r["time_s"] for r in lines], np.arange(6) / 5.0, atol=1e-6)
    for r in lines:
        assert r["video"] == str(video) and r["ok"] and (r["width"], r["height"]) == (128, 96)
        det = r["detections"][0]
        np.testing.assert_allclose(det["bbox"], [60, 22, 100, 62], atol=0.01)
        np.testing.assert_allclose(det["outline"]["centre_px"], [80, 42], atol=0.5)
    assert [p.name for p in out_dir.iterdir()] == ["flight.avi"]
    frames, fps = _read_video(out_dir / "flight.avi")
    assert len(frames) == 6 and fps == pytest.approx(5.0)
    # the best box drawn in green on the frame (Motion JPEG: not to the bit)
    b, g, r_ = (int(v) for v in frames[3][40, 60])
    assert g > 150 and b < 100 and r_ < 100
    assert int(frames[3][40, 30, 1]) == pytest.approx(200, abs=20)


def test_detect_video_every_nth_frame(
    model: Path, video: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    out_dir = tmp_path / "annotated"
    args = ["detect", str(video), "--model", str(model), "--every", "4", "--out", str(out_dir)]
    assert main(args) == 0
    captured = capsys.readouterr()
    assert "a detection in 2 of 2 frames (100.0 %), one in 4 of the video's" in captured.err
    lines = [json.loads(line) for line in captured.out.splitlines()]
    assert [r["frame"] for r in lines] == [0, 4]
    np.testing.assert_allclose([r["time_s"] for r in lines], [0.0, 0.8], atol=1e-6)
    frames, fps = _read_video(out_dir / "flight.avi")
    assert len(frames) == 2 and fps == pytest.approx(1.25)


def test_detect_video_cut_short_or_unreadable(
    model: Path, video: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    whole = tmp_path / "whole.avi"
    _write_video(whole, 20)
    data = whole.read_bytes()
    cut = tmp_path / "cut.avi"
    cut.write_bytes(data[: len(data) // 2])  # the last frames and the index gone
    assert main(["detect", str(cut), "--model", str(model)]) == 1
    captured = capsys.readouterr()
    read = [json.loads(line)["frame"] for line in captured.out.splitlines()]
    assert 0 < len(read) < 17 and read == list(range(len(read)))
    assert f"declares 20 frames, {len(read)} could be read (truncated or damaged?)" in captured.err
    # a frame or two short: a count can be an estimate, so it is said, not failed
    cut.write_bytes(data[: len(data) * 95 // 100])
    assert main(["detect", str(cut), "--model", str(model)]) == 0
    captured = capsys.readouterr()
    read = [json.loads(line)["frame"] for line in captured.out.splitlines()]
    assert 18 <= len(read) < 20
    assert "could be read (its count may be an estimate)" in captured.err
    garbage = tmp_path / "garbage.mp4"
    garbage.write_bytes(b"not a video" * 100)
    assert main(["detect", str(garbage), "--model", str(model)]) == 2
    captured = capsys.readouterr()
    assert "cannot open the video" in captured.err and captured.out == ""


def test_detect_video_refusals(
    model: Path, video: Path, images: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    before = video.read_bytes()
    # the annotated copy, flight.avi, would replace the video itself
    assert main(["detect", str(video), "--model", str(model), "--out", str(video.parent)]) == 2
    assert "video's own folder" in capsys.readouterr().err
    assert video.read_bytes() == before and [p.name for p in video.parent.iterdir()] == [
        "flight.avi"
    ]
    assert main(["detect", str(video), "--model", str(model), "--every", "0"]) == 2
    assert "--every must be 1 or more" in capsys.readouterr().err
    assert main(["detect", str(images), "--model", str(model), "--every", "2"]) == 2
    captured = capsys.readouterr()
    assert "--every is for a video" in captured.err and captured.out == ""


def test_detect_video_with_no_frame(
    model: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    empty = tmp_path / "empty.avi"
    _write_video(empty, 0)  # a header and no frame: it opens
    assert main(["detect", str(empty), "--model", str(model)]) == 2
    captured = capsys.readouterr()
    assert "not one frame of the video could be read" in captured.err and captured.out == ""


def test_detect_reads_webp_and_tiff_and_points_into_a_yolo_folder(
    model: Path, images: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    img = cv2.imread(str(images / "a.png"))
    cv2.imwrite(str(images / "c.webp"), img)
    cv2.imwrite(str(images / "d.tif"), img)
    assert main(["detect", str(images), "--model", str(model)]) == 0
    lines = [json.loads(line) for line in capsys.readouterr().out.splitlines()]
    assert [Path(r["image"]).name for r in lines] == ["a.png", "b.jpg", "c.webp", "d.tif"]
    # a YOLO dataset's folder: its images are one down
    dataset = tmp_path / "mypad"
    (dataset / "labels").mkdir(parents=True)
    images.rename(dataset / "images")
    assert main(["detect", str(dataset), "--model", str(model)]) == 2
    assert f"its images are in {dataset / 'images'}: give that" in capsys.readouterr().err
    # a training run's folder for the model
    assert main(["detect", str(dataset / "images"), "--model", str(tmp_path)]) == 2
    assert f"{tmp_path} (a folder: name the .onnx file in it)" in capsys.readouterr().err


def test_detect_video_whose_copy_cannot_be_written(
    model: Path, video: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    out_dir = tmp_path / "annotated"
    (out_dir / "flight.avi").mkdir(parents=True)  # the copy's name taken by a folder
    assert main(["detect", str(video), "--model", str(model), "--out", str(out_dir)]) == 1
    captured = capsys.readouterr()
    # every frame's detections still come, as for an image whose copy cannot be written
    assert [json.loads(line)["frame"] for line in captured.out.splitlines()] == list(range(6))
    assert captured.err.count(f"could not write {out_dir / 'flight.avi'}") == 1


@pytest.mark.skipif(not Path("/dev/full").exists(), reason="no /dev/full to fill")
def test_detect_video_whose_copy_fills_the_disk_says_so(
    model: Path, video: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    # VideoWriter says nothing of a write that fails: an empty copy, and status 0
    out_dir = tmp_path / "annotated"
    out_dir.mkdir()
    (out_dir / "flight.avi").symlink_to("/dev/full")
    assert main(["detect", str(video), "--model", str(model), "--out", str(out_dir)]) == 1
    captured = capsys.readouterr()
    assert [json.loads(line)["frame"] for line in captured.out.splitlines()] == list(range(6))
    assert f"{out_dir / 'flight.avi'}: holds 0 of the 6 frames written" in captured.err


def test_detect_interrupted_says_what_its_copies_hold(
    model: Path,
    video: Path,
    tmp_path: Path,
    capsys: pytest.CaptureFixture[str],
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    # Ctrl-C: status 130 and not a word of the copy, which held part of the frames
    from companion.commands import detect_cmd

    real = detect_cmd._records
    calls = 0

    def records(*args: Any, **kwargs: Any) -> Any:
        nonlocal calls
        calls += 1
        if calls == 4:
            raise KeyboardInterrupt
        return real(*args, **kwargs)

    monkeypatch.setattr(detect_cmd, "_records", records)
    out_dir = tmp_path / "annotated"
    assert main(["detect", str(video), "--model", str(model), "--out", str(out_dir)]) == 130
    copy = out_dir / "flight.avi"
    assert f"interrupted: {copy} holds the first 3 frames" in capsys.readouterr().err
    assert len(_read_video(copy)[0]) == 3  # and it plays
    calls = 0
    folder = video.parent / "stills"
    folder.mkdir()
    for name in ("a.png", "b.png", "c.png", "d.png", "e.png"):
        cv2.imwrite(str(folder / name), np.full((96, 128, 3), 200, np.uint8))
    assert main(["detect", str(folder), "--model", str(model), "--out", str(out_dir)]) == 130
    assert f"interrupted after 3 of 5 images; their annotated copies are in {out_dir}" in (
        capsys.readouterr().err
    )


def test_detect_closes_the_detector_on_a_refusal(
    model: Path, tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    from companion.vision.detector import HelipadDetector

    closed: list[bool] = []
    real_close = HelipadDetector.close

    def close(self: HelipadDetector) -> None:
        closed.append(True)
        real_close(self)

    monkeypatch.setattr(HelipadDetector, "close", close)
    assert main(["detect", str(tmp_path / "nothing"), "--model", str(model)]) == 2
    assert closed  # its sessions were left open on six of the refusals


def test_detect_outline_points_feed_localize(
    model: Path, images: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    args = ["detect", str(images / "a.png"), "--model", str(model), "--refine"]
    assert main([*args, "--outline-points"]) == 0
    outline = json.loads(capsys.readouterr().out)["detections"][0]["outline"]
    points = outline["points_px"]
    assert len(points) == outline["points"] and all(len(p) == 2 for p in points)
    np.testing.assert_allclose(np.mean(points, axis=0), outline["centre_px"], atol=0.5)
    record = tmp_path / "fix.jsonl"
    record.write_text(json.dumps({"outline": points, "q_body_to_ned": [1, 0, 0, 0]}) + "\n")
    assert main(["localize", "--input", str(record), "--set", "pad.diameter_m=0.5"]) == 0
    fix = json.loads(capsys.readouterr().out)
    assert fix["ok"] and fix["method"] == "outline" and fix["range_m"] > 0
    assert main(args) == 0  # without the flag, the count alone
    assert "points_px" not in json.loads(capsys.readouterr().out)["detections"][0]["outline"]
    assert main(["detect", str(images), "--model", str(model), "--outline-points"]) == 2
    assert "--outline-points needs --refine" in capsys.readouterr().err


def test_detect_warns_once_of_frames_another_size_than_the_configured_camera(
    model: Path, images: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    args = ["detect", str(images), "--model", str(model)]
    assert main(args) == 0  # the built-in camera: nothing to compare with
    assert "configured camera" not in capsys.readouterr().err
    mine = ["--set", "camera.width=1280", "--set", "camera.height=960"]
    assert main([*args, *mine]) == 0
    err = capsys.readouterr().err
    assert err.count("configured camera's calibration is for 1280x960") == 1  # once
    assert f"{images / 'a.png'}: frames of 128x96" in err
    # the mounting turns the built-in camera, it does not calibrate one
    assert main([*args, "--set", "camera.mounting.yaw_deg=-90"]) == 0
    assert "configured camera" not in capsys.readouterr().err
    fits = ["--set", "camera.width=128", "--set", "camera.height=96"]
    fits += ["--set", "camera.cx=64", "--set", "camera.cy=48"]
    assert main([*args, *fits]) == 0
    assert "configured camera" not in capsys.readouterr().err
    # a camera given with the built-in one's values is given all the same
    # (config/paper-prototype.toml: not warned of, and localize gave wrong metres)
    paper = Path(__file__).resolve().parents[2] / "config" / "paper-prototype.toml"
    assert main([*args, "--config", str(paper)]) == 0
    assert "configured camera's calibration is for 640x480" in capsys.readouterr().err


def test_detect_sums_up_a_folder_of_one_image(
    model: Path, images: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    (images / "b.jpg").unlink()
    assert main(["detect", str(images), "--model", str(model)]) == 0
    assert f"{images}: a detection in 1 of 1 frames (100.0 %)" in capsys.readouterr().err
    assert main(["detect", str(images / "a.png"), "--model", str(model)]) == 0
    assert "a detection in" not in capsys.readouterr().err  # an image alone: its line says it


def test_detect_refuses_a_file_neither_image_nor_video_by_its_suffix(
    model: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    # a raw Motion-JPEG stream under an unknown suffix was read as its first frame alone
    stream = tmp_path / "flight.mjp"
    _, jpeg = cv2.imencode(".jpg", np.zeros((96, 128, 3), np.uint8))
    stream.write_bytes(jpeg.tobytes() * 3)
    assert main(["detect", str(stream), "--model", str(model)]) == 2
    err = capsys.readouterr().err
    assert f"{stream}: neither an image" in err and ".h264" in err
    # an image OpenCV reads, given alone, is read whatever the folder listing takes
    netpbm = tmp_path / "frame.ppm"
    cv2.imwrite(str(netpbm), np.zeros((96, 128, 3), np.uint8))
    assert main(["detect", str(netpbm), "--model", str(model)]) == 0
    assert json.loads(capsys.readouterr().out)["width"] == 128
    # and in a folder (it was "no images")
    assert main(["detect", str(tmp_path), "--model", str(model)]) == 0
    assert [json.loads(line)["image"] for line in capsys.readouterr().out.splitlines()] == [
        str(netpbm)
    ]
    # a folder holding only a video says how a video is read
    folder = tmp_path / "clips"
    folder.mkdir()
    (folder / "flight.mp4").write_bytes(b"")
    assert main(["detect", str(folder), "--model", str(model)]) == 2
    assert f"a video is read on its own: companion detect {folder / 'flight.mp4'}" in (
        capsys.readouterr().err
    )


def test_detect_draws_marks_to_the_images_scale(tmp_path: Path) -> None:
    from companion.commands.detect_cmd import _annotate

    rec = {"bbox": [100.0, 100.0, 300.0, 300.0], "score": 0.9, "label": "helipad"}
    for side, thick in ((640, 2), (3200, 10)):
        image = np.zeros((side, side, 3), np.uint8)
        out = _annotate(image, [rec], [None])
        column = out[150:250, 95:110, 1]  # across the box's left edge
        assert int((column.max(axis=0) > 0).sum()) == thick + 1  # drawn 2 px per 640 px
