"""YOLO folders as a user brings them: what is read, what is refused, what is told of."""

from __future__ import annotations

import logging
import re
from pathlib import Path

import cv2
import numpy as np
import pytest

from companion.vision.training.data import (
    DatasetError,
    dataset_pairs,
    load_samples,
    parse_yolo_labels,
    read_yolo_labels,
)


def _label(tmp_path: Path, text: str | bytes) -> Path:
    path = tmp_path / "a.txt"
    if isinstance(text, bytes):
        path.write_bytes(text)
    else:
        path.write_text(text)
    return path


@pytest.mark.parametrize(
    ("line", "message"),
    [
        # another class trained as a helipad, unsaid: a person, a car of the same dataset
        ("1 0.5 0.5 0.2 0.2", "a.txt:1: class 1: the detector has one class, the helipad"),
        ("-3 0.5 0.5 0.2 0.2", "class -3"),
        ("0.7 0.5 0.5 0.2 0.2", "class 0.7"),
        # pixels were clipped to the border: a box of no width, trained as one
        ("0 150.0 100.0 40.0 40.0", "fractions of the image's width and height, 0 to 1"),
        ("0 1.5 0.5 0.2 0.2", "0 to 1 (pixels?)"),
        ("0 0.5 -0.2 0.2 0.2", "0 to 1"),
        ("0 0.5 0.5 1.2 0.2", "0 to 1"),
    ],
)
def test_a_label_of_another_class_or_in_pixels_is_refused(
    tmp_path: Path, line: str, message: str
) -> None:
    path = _label(tmp_path, f"{line}\n")
    with pytest.raises(DatasetError, match=re.escape(message)):
        parse_yolo_labels(path)
    with pytest.raises(DatasetError, match=re.escape(message)):
        read_yolo_labels(path, 64, 48)


def test_labels_a_tool_wrote_are_read(tmp_path: Path) -> None:
    # a byte-order mark (Windows' Notepad), CRLF, a class written 0.0, a fraction a rounding
    # past 1, an edge past the image's border (clipped to it)
    text = "0.0 0.5 0.5 0.2 0.2\r\n0 1.0004 0.5 0.2 0.2\r\n0 0.95 0.5 0.2 0.2\r\n"
    path = _label(tmp_path, b"\xef\xbb\xbf" + text.encode())
    assert parse_yolo_labels(path) == [
        (0.5, 0.5, 0.2, 0.2),
        (1.0004, 0.5, 0.2, 0.2),
        (0.95, 0.5, 0.2, 0.2),
    ]
    boxes = read_yolo_labels(path, 100, 50)
    np.testing.assert_allclose(boxes[0], [40, 20, 60, 30])
    np.testing.assert_allclose(boxes[2], [85, 20, 99.5, 30])  # clipped: pixels span to w - 0.5
    utf16 = "0 0.5 0.5 0.2 0.2\n".encode("utf-16")
    with pytest.raises(DatasetError, match=re.escape("not UTF-8 text (saved as UTF-16?)")):
        parse_yolo_labels(_label(tmp_path, utf16))


def _image(path: Path) -> None:
    img = np.full((48, 64, 3), 120, np.uint8)
    cv2.rectangle(img, (20, 10), (40, 30), (30, 30, 30), -1)
    assert cv2.imwrite(str(path), img)


def test_a_yolo_folder_as_users_bring_it(tmp_path: Path, caplog: pytest.LogCaptureFixture) -> None:
    root = tmp_path / "mypad"
    (root / "images" / "more").mkdir(parents=True)
    (root / "labels").mkdir()
    for name in ("a.jpg", "b.PNG", "c.webp", "d.tif", "more/e.jpg"):
        _image(root / "images" / name)
    (root / "images" / "notes.md").write_text("taken on the roof")
    (root / "labels" / "a.txt").write_text("0 0.47 0.42 0.33 0.44\n")
    (root / "labels" / "b.TXT").write_text("0 0.47 0.42 0.33 0.44\n")  # found, in any case
    (root / "labels" / "c.txt").write_text("0 0.47 0.42 0.33 0.44\n")
    (root / "labels" / "gone.txt").write_text("0 0.5 0.5 0.2 0.2\n")
    with caplog.at_level(logging.WARNING):
        pairs = dataset_pairs(root, tell=True)
    assert [(i.name, lab.name) for i, lab in pairs] == [
        ("a.jpg", "a.txt"),
        ("b.PNG", "b.TXT"),
        ("c.webp", "c.txt"),
        ("d.tif", "d.txt"),  # none: pad-free
    ]
    samples = load_samples(pairs, (64, 48), "mypad")
    assert [len(s.boxes) for s in samples] == [1, 1, 1, 0]
    told = caplog.text
    assert "1 sub-folders are not read (more)" in told
    assert "1 files are not images (notes.md)" in told
    assert "1 label files have no image of their name in images/ (gone.txt)" in told
    assert "no labels/ folder" not in told
    caplog.clear()
    with caplog.at_level(logging.WARNING):
        assert dataset_pairs(root) == pairs  # quiet unless asked: the commands tell once
    assert not caplog.text


def test_a_folder_without_labels_is_told_of(
    tmp_path: Path, caplog: pytest.LogCaptureFixture
) -> None:
    site = tmp_path / "site"
    (site / "images").mkdir(parents=True)
    _image(site / "images" / "0.jpg")
    _image(site / "images" / "1.jpg")
    (site / "Labels").mkdir()  # misnamed: every image was taken as pad-free, unsaid
    (site / "Labels" / "0.txt").write_text("0 0.5 0.5 0.2 0.2\n")
    with caplog.at_level(logging.WARNING):
        pairs = dataset_pairs(site, tell=True)
    assert len(pairs) == 2 and not any(label.is_file() for _, label in pairs)
    told = (
        f"{site}: no labels/ folder, so its images (2) are taken as pad-free "
        "(there is Labels/: the name is labels/)"
    )
    assert told in caplog.text
    # a list file naming its images: the same
    listing = tmp_path / "some.txt"
    listing.write_text(f"{site / 'images' / '1.jpg'}\n")
    caplog.clear()
    with caplog.at_level(logging.WARNING):
        assert len(dataset_pairs(listing, tell=True)) == 1
    assert told.replace("images (2)", "images (1)") in caplog.text


def test_two_images_of_one_stem_share_a_label_and_are_told_of(
    tmp_path: Path, caplog: pytest.LogCaptureFixture
) -> None:
    root = tmp_path / "mypad"
    (root / "images").mkdir(parents=True)
    (root / "labels").mkdir()
    _image(root / "images" / "a.jpg")
    _image(root / "images" / "a.png")  # the same photo saved twice, say
    (root / "labels" / "a.txt").write_text("0 0.47 0.42 0.33 0.44\n")
    with caplog.at_level(logging.WARNING):
        pairs = dataset_pairs(root, tell=True)
    assert [lab.name for _, lab in pairs] == ["a.txt", "a.txt"]
    assert (
        "1 label files are each read for several images of one name: a.jpg and a.png (a.txt)"
        in (caplog.text)
    )
