"""Shared fixtures: the paper's camera, the shared data folder, hypothesis profiles."""

from __future__ import annotations

import os
from pathlib import Path

import pytest
from hypothesis import HealthCheck, settings

from companion.vision.camera import PAPER_CAMERA, CameraModel

REPO = Path(__file__).resolve().parent.parent
SHARED_DATA = Path(os.environ.get("COMPANION_SHARED_DATA", REPO.parent / "shared" / "data"))

settings.register_profile(
    "default",
    deadline=None,
    suppress_health_check=[HealthCheck.too_slow],
    derandomize=True,
    print_blob=True,
)
settings.load_profile("default")


@pytest.fixture(scope="session")
def paper_camera() -> CameraModel:
    """The 640x480 Pi Camera V2 calibration from the paper's rig."""
    return PAPER_CAMERA


@pytest.fixture(scope="session")
def shared_data() -> Path:
    """`../shared/data`, or a skip saying it is absent."""
    if not SHARED_DATA.is_dir():
        pytest.skip(f"the paper authors' data is not at {SHARED_DATA}")
    return SHARED_DATA


@pytest.fixture
def process_pools(monkeypatch: pytest.MonkeyPatch) -> list[int]:
    """The worker counts of the process pools started while the test runs (the passes over
    frames of `companion.vision.training.parallel`), in order; skips where no pool forks."""
    import concurrent.futures
    from typing import Any

    from companion.vision.training import parallel

    if not parallel.can_fork():
        pytest.skip("this system cannot fork")
    pools: list[int] = []

    class CountedPool(concurrent.futures.ProcessPoolExecutor):
        def __init__(self, workers: int, **kwargs: Any) -> None:
            pools.append(workers)
            super().__init__(workers, **kwargs)

    monkeypatch.setattr(concurrent.futures, "ProcessPoolExecutor", CountedPool)
    return pools
