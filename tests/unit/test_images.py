"""Image files read whole or refused: a JPEG cut short is no frame without a pad."""

from __future__ import annotations

import json
from pathlib import Path

import cv2
import numpy as np
import pytest

from companion.vision.images import ImageReadError, jpeg_cut_short, read_image


def _jpeg(seed: int = 0, progressive: bool = False) -> bytes:
    rng = np.random.default_rng(seed)
    img = cv2.GaussianBlur(rng.integers(0, 255, (96, 128, 3), dtype=np.uint8), (0, 0), 2)
    params = [cv2.IMWRITE_JPEG_QUALITY, 90, cv2.IMWRITE_JPEG_PROGRESSIVE, int(progressive)]
    ok, buf = cv2.imencode(".jpg", img, params)
    assert ok
    return buf.tobytes()


@pytest.mark.parametrize("progressive", [False, True])
def test_a_jpeg_cut_anywhere_in_its_scans_is_known(progressive: bool) -> None:
    data = _jpeg(progressive=progressive)
    assert not jpeg_cut_short(data)
    first_scan = data.find(b"\xff\xda")
    for end in np.linspace(first_scan + 2, len(data) - 1, 25).astype(int):
        assert jpeg_cut_short(data[:end]), end
    assert jpeg_cut_short(data[:-1])
    # a preview appended after the image, or other bytes, as some cameras write: never read
    # (a first version looked for the markers anywhere, and random bytes after a whole
    # image made it "truncated" about half the time)
    assert not jpeg_cut_short(data + _jpeg(seed=1))
    assert not jpeg_cut_short(data + b"\x00" * 64 + b"trailer")
    rng = np.random.default_rng(0)
    for _ in range(50):
        trailer = rng.integers(0, 256, 4096, dtype=np.uint8).tobytes() + b"\xff\xda\x00\x08"
        assert not jpeg_cut_short(data + trailer)
    assert not jpeg_cut_short(b"\x89PNG\r\n\x1a\n" + data[2:100])  # not a JPEG


def test_read_image_refuses_what_opencv_passes_over(tmp_path: Path) -> None:
    data = _jpeg()
    whole, cut = tmp_path / "whole.jpg", tmp_path / "cut.jpg"
    whole.write_bytes(data)
    cut.write_bytes(data[: len(data) * 3 // 4])
    assert read_image(whole).shape == (96, 128, 3)
    assert cv2.imread(str(cut)) is not None  # OpenCV fills the rest grey
    with pytest.raises(ImageReadError, match=r"cut\.jpg: truncated") as info:
        read_image(cut)
    assert info.value.reason == "truncated"  # the message says more
    assert str(info.value).endswith("cut.jpg: truncated (a JPEG file cut short)")
    garbage = tmp_path / "garbage.png"
    garbage.write_bytes(b"not an image")
    with pytest.raises(ImageReadError, match="unreadable"):
        read_image(garbage)
    np.testing.assert_array_equal(read_image(whole), cv2.imread(str(whole)))


def test_detect_and_training_refuse_a_truncated_frame(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    from companion.cli import main
    from companion.vision.training.data import DatasetError, load_sample

    data = _jpeg()
    (tmp_path / "frames").mkdir()
    (tmp_path / "frames" / "a.jpg").write_bytes(data)
    (tmp_path / "frames" / "b.jpg").write_bytes(data[: len(data) // 2])
    assert main(["detect", str(tmp_path / "frames")]) == 1
    captured = capsys.readouterr()
    assert "of 1 frames (" in captured.err and "; 1 could not be read" in captured.err
    lines = [json.loads(line) for line in captured.out.splitlines()]
    assert lines[0]["ok"] and lines[1] == {
        "image": str(tmp_path / "frames" / "b.jpg"),
        "ok": False,
        "reason": "truncated",
    }
    with pytest.raises(DatasetError, match=r"b\.jpg: cannot read image \(truncated"):
        load_sample(tmp_path / "frames" / "b.jpg", tmp_path / "none.txt", (64, 48), "mine")
