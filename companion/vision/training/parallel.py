"""Passes over many frames shared out to forked worker processes, for the training tools'
validation, thresholds and mining: the detector runs on one onnxruntime thread, and its
Python (decoding, NMS, the refiner's crops) on one core, so processes are what spread a pass
over the machine's cores.

Workers are forked on Linux (their job is built in each, never pickled; the frames a pass
reads from memory are inherited, copy-on-write); elsewhere, or for a pass too short to pay
for the fork (about 0.1 s), one process does it all. Results come back in order, the same as
one process would give: each frame's work depends on that frame alone. An error in a worker
is raised here as it was raised there: the frame it failed on is run again here, which
raises it with its own type and message whether or not it pickles.

The parent may hold onnxruntime sessions when it forks, but only of one thread (no thread
pool for the child to inherit without its threads), and OpenCV's pool is set to one thread
around the fork (`forking`).
"""

from __future__ import annotations

import concurrent.futures
import contextlib
import gc
import multiprocessing
import sys
import warnings
from collections.abc import Callable, Iterator, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any, NoReturn, TypeVar

import cv2
import numpy as np
import numpy.typing as npt

from companion.vision.images import ImageReadError, read_image

__all__ = [
    "MIN_ITEMS_PER_WORKER",
    "can_fork",
    "forking",
    "map_images",
    "map_in_workers",
    "read_frame",
]

T = TypeVar("T")
Item = TypeVar("Item")

#: the fewest items a worker's share may be before one process does them all
MIN_ITEMS_PER_WORKER = 64

#: items a worker's task holds (the results come back a task at a time)
_CHUNK = 16


@dataclass(frozen=True, slots=True)
class _Pass:
    """What a pass's forked workers read, set before the fork."""

    make_job: Callable[[int], Callable[[Any], Any]]
    items: Sequence[Any]
    threads: int  # each worker's onnxruntime threads


@dataclass(frozen=True, slots=True)
class _Failed:
    """A worker's job (or, with `at` None, its start) raised: where, and what it said."""

    at: int | None
    message: str


_forked: _Pass | None = None
_worker_job: Callable[[Any], Any] | None = None
_worker_start_error: str | None = None


def can_fork() -> bool:
    """Whether this system starts processes by fork."""
    return "fork" in multiprocessing.get_all_start_methods()


def _forks_workers() -> bool:
    # Linux only: macOS can fork, but a child forked after its system libraries started
    # threads may crash in them (Python spawns there by default for that reason)
    return sys.platform.startswith("linux") and can_fork()


@contextlib.contextmanager
def forking() -> Iterator[None]:
    """Around the start of forked workers. A forked child inherits OpenCV's thread pool
    without its threads: here, cv2.setNumThreads in the child hung every time, and a child's
    OpenCV calls on large images once in 24 tries. With one thread at the fork there is no
    pool to inherit; this process gets its own back. torch resets its own pools in a forked
    child, so Python's warning (3.12+) on forking a process with threads is not for this
    fork."""
    threads = cv2.getNumThreads()
    cv2.setNumThreads(1)
    try:
        with warnings.catch_warnings():
            warnings.filterwarnings(
                "ignore",
                message=r".*use of fork\(\) may lead to deadlocks",
                category=DeprecationWarning,
            )
            yield
    finally:
        cv2.setNumThreads(threads)


def _start_worker() -> None:
    global _worker_job, _worker_start_error
    assert _forked is not None  # (set before the fork)
    try:
        _worker_job = _forked.make_job(_forked.threads)
    except Exception as exc:  # said with the first task: a failed start only breaks the pool
        _worker_start_error = f"{type(exc).__name__}: {exc}"


def _run_chunk(span: tuple[int, int]) -> list[Any] | _Failed:
    assert _forked is not None
    if _worker_job is None:
        return _Failed(None, _worker_start_error or "the worker did not start")
    out = []
    for i in range(*span):
        try:
            out.append(_worker_job(_forked.items[i]))
        except Exception as exc:
            return _Failed(i, f"{type(exc).__name__}: {exc}")
    return out


def map_in_workers(
    make_job: Callable[[int], Callable[[Item], T]], items: Sequence[Item], workers: int
) -> list[T]:
    """`[job(item) for item in items]` with `job = make_job(threads)`, made in each of `n` up
    to `workers` forked processes with `threads` = `workers // n` (the threads its
    onnxruntime sessions may take), or, where workers are not forked (not Linux) or they
    would have fewer than `MIN_ITEMS_PER_WORKER` items each, in this process alone with
    `threads` = `workers`. The job's result must pickle; `make_job` and the items need not
    (the workers inherit them). A job's error is raised here as the job raised it (see the
    module docstring); a worker that dies (killed for memory) is `BrokenProcessPool`, not a
    hang. One pass at a time in a process."""
    global _forked
    if workers < 1:
        raise ValueError(f"workers must be at least 1, got {workers}")
    n = min(workers, len(items) // MIN_ITEMS_PER_WORKER)
    if n <= 1 or not _forks_workers():
        job = make_job(workers)
        return [job(item) for item in items]
    if _forked is not None:  # the workers read one pass's job and items from this module
        raise RuntimeError("map_in_workers runs one pass at a time in a process")
    spans = [(i, min(i + _CHUNK, len(items))) for i in range(0, len(items), _CHUNK)]
    _forked = _Pass(make_job, items, workers // n)
    # the objects there are now stay out of the children's garbage collections, which would
    # otherwise write to (and so copy) every page of them that they share with this process
    gc.freeze()
    try:
        with (
            forking(),
            concurrent.futures.ProcessPoolExecutor(
                n, mp_context=multiprocessing.get_context("fork"), initializer=_start_worker
            ) as pool,
        ):
            chunks = list(pool.map(_run_chunk, spans))
    finally:
        _forked = None
        gc.unfreeze()
    results: list[T] = []
    for chunk in chunks:
        if isinstance(chunk, _Failed):
            _raise_here(make_job, items, chunk)
        results.extend(chunk)
    return results


def _raise_here(
    make_job: Callable[[int], Callable[[Item], T]], items: Sequence[Item], failed: _Failed
) -> NoReturn:
    """Raises the error a worker met, by doing here what failed there: its own exception,
    with its type, message and traceback, which need not pickle."""
    job = make_job(1)  # a start that failed there fails here
    if failed.at is not None:
        job(items[failed.at])
    # it did not fail again (it depends on more than the item): what the worker said
    raise RuntimeError(f"a worker process failed: {failed.message}")


def read_frame(path: Path) -> npt.NDArray[np.uint8]:
    """An image file, read whole (BGR uint8); `OSError` naming it where it cannot be read."""
    try:
        return read_image(path)
    except ImageReadError as exc:
        raise OSError(f"{path}: cannot read image ({exc.reason})") from None


def map_images(
    make_job: Callable[[int], Callable[[npt.NDArray[np.uint8]], T]],
    paths: Sequence[Path],
    workers: int,
) -> list[tuple[T, tuple[int, int]]]:
    """`map_in_workers` of a job on image files, each read in the worker: the job's result
    and the image's (height, width), in the order of `paths`."""

    def make_reading_job(threads: int) -> Callable[[Path], tuple[T, tuple[int, int]]]:
        job = make_job(threads)

        def run(path: Path) -> tuple[T, tuple[int, int]]:
            image = read_frame(path)
            return job(image), (int(image.shape[0]), int(image.shape[1]))

        return run

    return map_in_workers(make_reading_job, paths, workers)
