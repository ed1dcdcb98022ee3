"""Files written whole or not at all: a calibration, a model card, a model.

Each is written to a temporary file beside its destination, flushed to the disk, and renamed
over it (`os.replace`, atomic on POSIX): a full disk, a size limit or a Ctrl-C midway leaves
the previous file as it was, never half of the new one."""

from __future__ import annotations

import contextlib
import os
import shutil
from collections.abc import Iterator
from pathlib import Path


@contextlib.contextmanager
def replacing(path: Path | str) -> Iterator[Path]:
    """A temporary path beside `path` to write the new file to; on leaving the block it
    replaces `path`, or, where the block raised, is removed and `path` left as it was."""
    out = Path(path)
    tmp = out.with_name(f".{out.name}.{os.getpid()}.tmp")
    try:
        yield tmp
        with tmp.open("rb+") as fh:
            os.fsync(fh.fileno())
        with contextlib.suppress(OSError):  # the file replaced keeps its permissions
            shutil.copymode(out, tmp)
        os.replace(tmp, out)
    except BaseException:
        with contextlib.suppress(OSError):
            tmp.unlink()
        raise


def write_text_atomically(path: Path | str, text: str) -> None:
    """Writes `text` (UTF-8) to `path` whole or not at all (see `replacing`)."""
    with replacing(path) as tmp:
        tmp.write_text(text, encoding="utf-8")


def write_bytes_atomically(path: Path | str, data: bytes) -> None:
    """Writes `data` to `path` whole or not at all (see `replacing`)."""
    with replacing(path) as tmp:
        tmp.write_bytes(data)


def copy_atomically(src: Path | str, dst: Path | str) -> None:
    """Copies the file `src` to `dst` whole or not at all (see `replacing`)."""
    with replacing(dst) as tmp:
        shutil.copyfile(src, tmp)
