"""argparse value types, checks and the help formatter shared by the commands.

Each type refuses a value with `argparse.ArgumentTypeError`, which argparse reports as
"argument --NAME: ..." with exit status 2. NaN and infinity are never accepted: NaN passes
every comparison's negation (a loop "until t >= NaN" never ends).
"""

from __future__ import annotations

import argparse
import math
import os
from collections.abc import Callable
from pathlib import Path

from companion.vision.training.device import DeviceError, check_device


def finite(low: float, high: float = math.inf, *, above: bool = False) -> Callable[[str], float]:
    """A type: a finite number from `low` (excluded with `above`) to `high` (included)."""
    if low == -math.inf and high == math.inf:
        wanted = ""
    elif high < math.inf:
        wanted = f"in {'(' if above else '['}{low:g}, {high:g}]"
    else:
        wanted = f"{'>' if above else '>='} {low:g}"

    def parse(text: str) -> float:
        try:
            value = float(text)
        except ValueError:
            value = math.nan
        if not (math.isfinite(value) and (value > low if above else value >= low)) or value > high:
            raise argparse.ArgumentTypeError(
                f"must be a finite number{' ' if wanted else ''}{wanted}, got {text!r}"
            )
        return value

    return parse


def whole(low: int) -> Callable[[str], int]:
    """A type: an integer >= `low`."""

    def parse(text: str) -> int:
        try:
            value = int(text)
        except ValueError:
            value = low - 1
        if value < low:
            raise argparse.ArgumentTypeError(f"must be an integer >= {low}, got {text!r}")
        return value

    return parse


any_finite = finite(-math.inf)
positive_float = finite(0.0, above=True)
non_negative_float = finite(0.0)
fraction = finite(0.0, 1.0)
positive_int = whole(1)
non_negative_int = whole(0)  # a random seed


def size_wxh(text: str) -> tuple[int, int]:
    """A type: an input size, `WIDTHxHEIGHT` (or one number for a square)."""
    try:
        w, _, h = text.lower().partition("x")
        return int(w), int(h or w)
    except ValueError as exc:
        raise argparse.ArgumentTypeError(f"size must be WIDTHxHEIGHT, got {text!r}") from exc


def training_device(text: str) -> str:
    """A type: where a training run's steps run ("cpu", "cuda" or "cuda:N"; whether this
    machine has it is asked of torch when the run starts, before any frame is rendered)."""
    try:
        check_device(text)
    except DeviceError as exc:
        raise argparse.ArgumentTypeError(str(exc)) from exc
    return text


def unwritable_file(path: Path) -> str | None:
    """Why a file cannot be written at `path` (checked before a long job, so that its
    result is not lost at the end), or None."""
    if path.is_dir():
        return f"{path} is a folder; give a file"
    folder = path.parent
    if not folder.is_dir():
        return f"{path}: its folder {folder} does not exist"
    if not os.access(folder, os.W_OK | os.X_OK) or (path.exists() and not os.access(path, os.W_OK)):
        return f"{path}: not writable"
    return None


class DefaultsHelpFormatter(argparse.RawDescriptionHelpFormatter):
    """The description as written, and after each option's help its default, where it has
    one that says something (not None, a flag's False or an empty list) and the help does not
    already give one: `companion train --help` named few of its forty defaults."""

    def _get_help_string(self, action: argparse.Action) -> str | None:
        text = action.help or ""
        default = action.default
        if (
            not action.option_strings
            or default is None
            or default is False
            or default == []
            or default is argparse.SUPPRESS
            or "default" in text
        ):
            return action.help
        return f"{text} (default: %(default)s)".lstrip()
