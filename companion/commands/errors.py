"""How the long-running commands (train, train-refiner) report an error that ends them."""

from __future__ import annotations

import re
import sys
import traceback
from pathlib import Path

import companion

_OURS = Path(companion.__file__).resolve().parent


def raised_by_us(exc: BaseException) -> bool:
    """Whether `exc` was raised by a `raise` of the project's own code (a check that says
    what is wrong), not by a library it called or an operation that failed in it (numpy,
    torch, onnx; `a + b` of the wrong shapes: most likely a bug)."""
    if isinstance(exc, OSError):
        return True  # the environment's (a full disk, a file removed), said as it is
    frames = traceback.extract_tb(exc.__traceback__)
    if not frames:
        return True
    last = frames[-1]
    ours = Path(last.filename).resolve().is_relative_to(_OURS)
    return ours and re.match(r"raise\b", (last.line or "").lstrip()) is not None


def report(command: str, exc: BaseException) -> None:
    """One line on stderr; with the traceback before it where a library raised it, so that
    a bug hours into a run is not reported as bad input with nothing to go on."""
    if not raised_by_us(exc):
        traceback.print_exception(exc, file=sys.stderr)
    print(f"companion {command}: {exc}", file=sys.stderr)
