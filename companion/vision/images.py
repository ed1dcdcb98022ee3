"""Image files as the detector's commands and training read them (OpenCV), with a JPEG cut
short refused: OpenCV decodes what there is of one and fills the rest grey, with only
libjpeg's "Premature end of JPEG file" on stderr, naming no file, so that a frame half lost in
a copy was scored as a frame without the pad, or trained on as one."""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np
import numpy.typing as npt

_SOI, _SOS, _EOI = b"\xff\xd8", b"\xff\xda", b"\xff\xd9"


class ImageReadError(ValueError):
    """An image file that cannot be read whole; `reason` says why."""

    def __init__(self, path: Path, reason: str) -> None:
        self.path = path
        self.reason = reason
        super().__init__(f"{path}: {reason}")


def jpeg_cut_short(data: bytes) -> bool:
    """Whether `data`, a JPEG file's bytes, ends before the end of its last scan: no
    end-of-image marker after the last start-of-scan one. (Neither can occur inside a scan's
    coded data, where every 0xFF byte is followed by 0x00 or a restart marker; a second image
    after the first, as cameras append previews, ends with its own.) False for any other file."""
    if not data.startswith(_SOI):
        return False
    return data.rfind(_EOI) < data.rfind(_SOS)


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
        raise ImageReadError(p, f"unreadable ({exc.strerror or exc})") from exc
    if cut:
        raise ImageReadError(p, "truncated (a JPEG file cut short)")
    return np.asarray(img, np.uint8)
