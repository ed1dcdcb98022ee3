"""`companion detect`: JSON out, annotated images, refinement and errors, on a constant model."""

from __future__ import annotations

import json
from pathlib import Path

import cv2
import numpy as np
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
    lines = [json.loads(line) for line in capsys.readouterr().out.splitlines()]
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
