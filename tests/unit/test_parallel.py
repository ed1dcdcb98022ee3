"""Passes over frames in forked worker processes (`companion.vision.training.parallel`)."""

from __future__ import annotations

import gc
import os
from collections.abc import Callable
from pathlib import Path

import cv2
import numpy as np
import pytest

from companion.vision.training import parallel


class _TwoPartError(Exception):
    """An exception that does not pickle back (its __init__ takes two arguments)."""

    def __init__(self, item: int, why: str) -> None:
        super().__init__(f"item {item}: {why}")


@pytest.fixture
def small_passes(monkeypatch: pytest.MonkeyPatch, process_pools: list[int]) -> list[int]:
    """Pools for passes of a few items; the pools started, as `process_pools`."""
    monkeypatch.setattr(parallel, "MIN_ITEMS_PER_WORKER", 2)
    return process_pools


def _job(threads: int) -> Callable[[int], tuple[int, int, int]]:
    return lambda item: (item * item, threads, os.getpid())


def test_a_pass_in_workers_gives_what_one_process_gives_in_order(small_passes: list[int]) -> None:
    items = list(range(41))  # three chunks of 16, the last part-full
    alone = parallel.map_in_workers(_job, items, 1)
    assert small_passes == []
    assert [r[:2] for r in alone] == [(i * i, 1) for i in items]
    shared = parallel.map_in_workers(_job, items, 4)
    assert small_passes == [4]
    assert [r[0] for r in shared] == [i * i for i in items]
    assert {r[1] for r in shared} == {1}  # 4 workers of the 4 threads asked: 1 each
    assert os.getpid() not in {r[2] for r in shared}
    # 5 items, at least 2 a worker: 2 workers, sharing the 4 threads asked
    assert {r[1] for r in parallel.map_in_workers(_job, items[:5], 4)} == {2}
    assert small_passes == [4, 2]
    # 3 items: one worker would be all there is, so this process does them, on 4 threads
    assert {r[1:] for r in parallel.map_in_workers(_job, items[:3], 4)} == {(4, os.getpid())}
    assert parallel._forked is None and gc.get_freeze_count() == 0


def test_a_workers_error_is_raised_here_with_its_own_type(small_passes: list[int]) -> None:
    def make_job(threads: int) -> Callable[[int], int]:
        def job(item: int) -> int:
            if item == 29:
                raise _TwoPartError(item, "unreadable")
            return item

        return job

    with pytest.raises(_TwoPartError, match="item 29: unreadable"):
        parallel.map_in_workers(make_job, list(range(40)), 2)
    assert small_passes == [2]
    assert parallel._forked is None and gc.get_freeze_count() == 0


def test_a_worker_that_cannot_start_raises_the_start_error_here(small_passes: list[int]) -> None:
    def make_job(threads: int) -> Callable[[int], int]:
        raise _TwoPartError(0, "no model there")

    with pytest.raises(_TwoPartError, match="no model there"):
        parallel.map_in_workers(make_job, list(range(10)), 2)
    assert small_passes == [2]


def test_an_error_met_in_a_worker_alone_is_said(small_passes: list[int]) -> None:
    parent = os.getpid()

    def make_job(threads: int) -> Callable[[int], int]:
        def job(item: int) -> int:
            if os.getpid() != parent and item == 3:
                raise OSError("disk gone")
            return item

        return job

    with pytest.raises(RuntimeError, match="a worker process failed: OSError: disk gone"):
        parallel.map_in_workers(make_job, list(range(10)), 2)


def test_one_pass_at_a_time(small_passes: list[int], monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setattr(parallel, "_forked", object())  # a pass under way
    with pytest.raises(RuntimeError, match="one pass at a time"):
        parallel.map_in_workers(_job, list(range(10)), 2)
    with pytest.raises(ValueError, match="workers must be at least 1, got 0"):
        parallel.map_in_workers(_job, list(range(10)), 0)


def test_workers_are_forked_on_linux_only(
    small_passes: list[int], monkeypatch: pytest.MonkeyPatch
) -> None:
    monkeypatch.setattr(parallel.sys, "platform", "darwin")
    out = parallel.map_in_workers(_job, list(range(10)), 2)
    assert small_passes == [] and {r[1:] for r in out} == {(2, os.getpid())}


def test_forking_keeps_opencv_to_one_thread_and_gives_its_threads_back() -> None:
    before = cv2.getNumThreads()
    try:
        cv2.setNumThreads(3)
        with parallel.forking():
            assert cv2.getNumThreads() == 1
        assert cv2.getNumThreads() == 3
    finally:
        cv2.setNumThreads(before)


def test_images_are_read_in_the_workers_with_their_sizes(
    small_passes: list[int], tmp_path: Path
) -> None:
    paths = []
    for i in range(6):
        path = tmp_path / f"{i}.png"
        cv2.imwrite(str(path), np.full((10 + i, 20, 3), i, np.uint8))
        paths.append(path)
    found = parallel.map_images(lambda threads: lambda im: int(im[0, 0, 0]), paths, 3)
    assert small_passes == [3]
    assert found == [(i, (10 + i, 20)) for i in range(6)]
    (tmp_path / "bad.png").write_bytes(b"not an image")
    with pytest.raises(OSError, match=r"bad\.png: cannot read image"):
        parallel.map_images(lambda threads: lambda im: 0, [*paths, tmp_path / "bad.png"], 3)
