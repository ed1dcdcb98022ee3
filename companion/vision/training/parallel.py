"""Passes over many frames shared out to forked worker processes, for the training tools'
validation, thresholds and mining: the detector runs on one onnxruntime thread, and its
Python (decoding, NMS, the refiner's crops) on one core, so processes are what spread a pass
over the machine's cores.

Workers are forked where the system can fork (their job is built in each, never pickled; the
frames a pass reads from memory are inherited, copy-on-write); elsewhere, or for a pass too
short to pay for the fork (about 0.1 s), one process does it all. Results come back in order,
the same as one process would give: each frame's work depends on that frame alone.
"""

from __future__ import annotations

import concurrent.futures
import contextlib
import multiprocessing
import warnings
from collections.abc import Callable, Iterator, Sequence
from pathlib import Path
from typing import Any, TypeVar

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

#: what a pass's forked workers read, set before the fork: (job factory, items)
_forked: tuple[Callable[[int], Callable[[Any], Any]], Sequence[Any]] | None = None
_worker_job: Callable[[Any], Any] | None = None


def can_fork() -> bool:
    """Whether this system starts processes by fork."""
    return "fork" in multiprocessing.get_all_start_methods()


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
    global _worker_job
    assert _forked is not None  # (set before the fork)
    _worker_job = _forked[0](1)


def _run_chunk(span: tuple[int, int]) -> list[Any]:
    assert _forked is not None and _worker_job is not None
    return [_worker_job(item) for item in _forked[1][span[0] : span[1]]]


def map_in_workers(
    make_job: Callable[[int], Callable[[Item], T]], items: Sequence[Item], workers: int
) -> list[T]:
    """`[job(item) for item in items]` with `job = make_job(threads)`, made in each of up to
    `workers` forked processes with `threads` 1, or, where the system cannot fork or they
    would have fewer than `MIN_ITEMS_PER_WORKER` items each, in this process alone with
    `threads` = `workers` (the threads its onnxruntime sessions may take). The job's result
    must pickle; `make_job` and the items need not (the workers inherit them). An exception
    in a job is raised here; a worker that dies (killed for memory) is `BrokenProcessPool`,
    not a hang."""
    global _forked
    if workers < 1:
        raise ValueError(f"workers must be at least 1, got {workers}")
    n = min(workers, len(items) // MIN_ITEMS_PER_WORKER)
    if n <= 1 or not can_fork():
        job = make_job(workers)
        return [job(item) for item in items]
    if _forked is not None:  # the workers read one pass's job and items from this module
        raise RuntimeError("map_in_workers runs one pass at a time in a process")
    spans = [(i, min(i + _CHUNK, len(items))) for i in range(0, len(items), _CHUNK)]
    _forked = (make_job, items)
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
    return [result for chunk in chunks for result in chunk]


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
