"""Image files as the detector's commands and training read them (OpenCV), with a JPEG cut
short refused: OpenCV decodes what there is of one and fills the rest grey, with only
libjpeg's "Premature end of JPEG file" on stderr, naming no file, so that a frame half lost in
a copy was scored as a frame without the pad, or trained on as one."""

from __future__ import annotations

import re
from pathlib import Path

import cv2
import numpy as np
import numpy.typing as npt

_SOI = b"\xff\xd8"
#: in a scan's coded data, the next marker: 0xFF not followed by 0x00 (a stuffed byte), a
#: restart marker (0xD0-0xD7) or another 0xFF (fill)
_NEXT_MARKER = re.compile(rb"\xff[^\x00\xd0-\xd7\xff]")


class ImageReadError(ValueError):
    """An image file that cannot be read whole; `reason` is "unreadable" or "truncated", the
    message says more."""

    def __init__(self, path: Path, reason: str, detail: str = "") -> None:
        self.path = path
        self.reason = reason
        super().__init__(f"{path}: {reason}" + (f" ({detail})" if detail else ""))


def jpeg_cut_short(data: bytes) -> bool:
    """Whether `data`, a JPEG file's bytes, ends before its first image's end-of-image marker:
    its segments are walked by their lengths (an EXIF thumbnail inside one is skipped whole)
    and each scan's coded data searched for the marker after it, so that whatever a camera
    appends after the image (a preview, a video, a trailer, which may hold any bytes) is
    never read. False for any other file."""
    if not data.startswith(_SOI):
        return False
    i, n = 2, len(data)
    while True:
        while i < n and data[i] == 0xFF:  # a marker's 0xFF, and any fill before it
            i += 1
        if i >= n:
            return True
        marker = data[i]
        i += 1
        if marker == 0xD9:  # end of image
            return False
        if 0xD0 <= marker <= 0xD7 or marker == 0x01:  # no length follows
            continue
        if i + 2 > n:
            return True
        i += int.from_bytes(data[i : i + 2], "big")  # the segment, its length included
        if marker == 0xDA:  # start of scan: its coded data runs to the next marker
            found = _NEXT_MARKER.search(data, i)
            if found is None:
                return True
            i = found.start()


def read_image(path: Path | str) -> npt.NDArray[np.uint8]:
    """The image (BGR uint8, EXIF orientation applied, as `cv2.imread` reads it); an
    `ImageReadError` where OpenCV cannot read it (`reason` "unreadable") or it is a JPEG cut
    short ("truncated")."""
    p = Path(path)
    img = cv2.imread(str(p), cv2.IMREAD_COLOR)
    if img is None:
        raise ImageReadError(p, "unreadable")
    try:
        with p.open("rb") as f:
            head = f.read(2)
            cut = head == _SOI and jpeg_cut_short(head + f.read())
    except OSError as exc:  # removed or made unreadable between the two reads
        raise ImageReadError(p, "unreadable", exc.strerror or str(exc)) from exc
    if cut:
        raise ImageReadError(p, "truncated", "a JPEG file cut short")
    return np.asarray(img, np.uint8)
