"""Files written whole or not at all: a calibration, a model card, a model.

Each is written to a temporary file beside its destination, flushed to the disk, and renamed
over it (`os.replace`, atomic on POSIX), and the folder flushed too: a full disk, a size
limit, a Ctrl-C or a power cut midway leaves the previous file as it was, never half of the
new one. A destination that is a symbolic link is written where the link points (the link
stays); the file replaced keeps its permissions. Where the folder cannot take a new file (a
file writable in a folder that is not), the file is written in place, as before."""

from __future__ import annotations

import contextlib
import os
import shutil
import tempfile
from collections.abc import Iterator
from pathlib import Path


def _umask() -> int:
    """The process's umask, read where Linux shows it (setting it to read it back races
    with the other threads' new files)."""
    with contextlib.suppress(OSError, ValueError):
        for line in Path("/proc/self/status").read_text().splitlines():
            if line.startswith("Umask:"):
                return int(line.split()[1], 8)
    mask = os.umask(0o022)
    os.umask(mask)
    return mask


@contextlib.contextmanager
def replacing(path: Path | str) -> Iterator[Path]:
    """A temporary path beside `path` to write the new file to; on leaving the block it
    replaces `path`, or, where the block raised, is removed and `path` left as it was."""
    out = Path(os.path.realpath(path))
    try:
        fd, name = tempfile.mkstemp(dir=out.parent, prefix=f".{out.name}.", suffix=".tmp")
    except PermissionError:
        if not out.is_file():
            raise
        fd, name = -1, ""
    if fd < 0:
        yield out  # a folder that takes no new file: in place, not whole
        return
    os.close(fd)
    tmp = Path(name)
    try:
        yield tmp
        with tmp.open("rb+") as fh:
            os.fsync(fh.fileno())
        try:
            shutil.copymode(out, tmp)  # the file replaced keeps its permissions
        except FileNotFoundError:
            os.chmod(tmp, 0o666 & ~_umask())  # a new file: as open() would make it
        os.replace(tmp, out)
    except BaseException:
        with contextlib.suppress(OSError):
            tmp.unlink()
        raise
    folder = os.open(out.parent, os.O_RDONLY)
    try:
        os.fsync(folder)  # the rename itself, on the disk
    finally:
        os.close(folder)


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
