"""What the benchmark scripts share: the machine a run was on, and its JSON put out so that
nothing is lost (`--out` written before standard output, which may be full or closed)."""

from __future__ import annotations

import argparse
import json
import math
import os
import platform
import sys
from pathlib import Path
from typing import Any

from companion.commands.argtypes import unwritable_file


def machine() -> dict[str, str | int | None]:
    """The Python, platform and processor the figures were measured on: its model name as
    the kernel gives it (`platform.processor()` says only x86_64 on Linux, and timings are
    compared across machines by it) and the cores this process may run on."""
    return {
        "python": sys.version.split()[0],
        "platform": platform.platform(),
        "processor": platform.processor() or platform.machine(),
        "cpu_model": _cpu_model(),
        "cpus_usable": len(os.sched_getaffinity(0))
        if hasattr(os, "sched_getaffinity")
        else os.cpu_count(),
    }


def _cpu_model(cpuinfo: Path = Path("/proc/cpuinfo")) -> str | None:
    """The first `model name` in /proc/cpuinfo (None where there is none: not Linux, ARM)."""
    try:
        text = cpuinfo.read_text(errors="replace")
    except OSError:
        return None
    for line in text.splitlines():
        key, sep, value = line.partition(":")
        if sep and key.strip() in ("model name", "Model"):
            return value.strip()
    return None


#: the repository's root: files inside it are named relative to it in a result
REPO_ROOT = Path(__file__).resolve().parents[1]


def shown_path(path: Path | str, root: Path = REPO_ROOT) -> str:
    """`path` as a result names it: relative to the repository where it lies inside (the
    shipped model is the same file on every machine, wherever the clone is), else absolute."""
    resolved = Path(path).resolve()
    try:
        return resolved.relative_to(root).as_posix()
    except ValueError:
        return str(resolved)


def finite(value: Any) -> Any:
    """JSON has no NaN: undefined figures become null."""
    if isinstance(value, float) and not math.isfinite(value):
        return None
    if isinstance(value, dict):
        return {k: finite(v) for k, v in value.items()}
    if isinstance(value, list | tuple):
        return [finite(v) for v in value]
    return value


def emit(report: dict[str, Any], out: Path | None) -> None:
    """Writes `report` as JSON to `out` (where given), then prints it."""
    text = json.dumps(finite(report), indent=2, default=float)
    if out is not None:  # first: a full standard output must not lose it
        out.write_text(text + "\n", encoding="utf-8")
    print(text)


def check_out(parser: argparse.ArgumentParser, out: Path | None) -> None:
    """Refuses (a usage error) an `--out` that cannot be written: checked before the run, so
    that its result is not lost at the end."""
    if out is not None and (problem := unwritable_file(out)) is not None:
        parser.error(f"--out {problem}")
