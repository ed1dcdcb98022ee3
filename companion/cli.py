"""`companion <command>`: the command-line entry point.

Every command takes `--config FILE` and repeatable `--set dotted.key=value` overrides. Each
command lives in its own module under `companion.commands`, which exposes `register(sub,
common)`; this module only gathers them.
"""

from __future__ import annotations

import argparse
import contextlib
import json
import logging
import os
import sys
from collections.abc import Sequence
from pathlib import Path
from typing import Any, TextIO

from companion import __version__
from companion.commands import (
    autopilot_cmd,
    config_cmd,
    demo_cmd,
    detect_cmd,
    imu_cmd,
    localize_cmd,
    replay_cmd,
    train_cmd,
    train_refiner_cmd,
)
from companion.config import Config, ConfigError, LoggingConfig, load_config

COMMANDS = (
    config_cmd,
    localize_cmd,
    demo_cmd,
    detect_cmd,
    imu_cmd,
    train_cmd,
    train_refiner_cmd,
    autopilot_cmd,
    replay_cmd,
)


def common_options() -> argparse.ArgumentParser:
    """The options every command takes: `--config` and `--set`."""
    common = argparse.ArgumentParser(add_help=False)
    common.add_argument(
        "--config", type=Path, metavar="FILE", help="TOML configuration (default: built-in)"
    )
    common.add_argument(
        "--set",
        dest="overrides",
        action="append",
        default=[],
        metavar="KEY=VALUE",
        help="override one setting, e.g. --set pad.diameter_m=0.5 (repeatable)",
    )
    return common


class _JsonFormatter(logging.Formatter):
    def format(self, record: logging.LogRecord) -> str:
        entry = {
            "t": round(record.created, 6),
            "level": record.levelname,
            "logger": record.name,
            "message": record.getMessage(),
        }
        if record.exc_info:
            entry["exception"] = self.formatException(record.exc_info)
        return json.dumps(entry)


def configure_logging(settings: LoggingConfig) -> None:
    """Applies the `[logging]` settings to the root logger (stderr)."""
    handler = logging.StreamHandler()
    if settings.format == "json":
        handler.setFormatter(_JsonFormatter())
    else:
        handler.setFormatter(logging.Formatter("%(levelname)s %(name)s: %(message)s"))
    root = logging.getLogger()
    root.handlers[:] = [handler]
    root.setLevel(settings.level)


def config_from_args(args: argparse.Namespace) -> Config:
    """The configuration named by `--config` with the `--set` overrides applied; also
    applies its `[logging]` settings."""
    config = load_config(args.config, args.overrides)
    configure_logging(config.logging)
    return config


def build_parser() -> argparse.ArgumentParser:
    """The full argument parser."""
    parser = argparse.ArgumentParser(
        prog="companion", description="Lands a multirotor on a helipad by vision."
    )
    parser.add_argument("--version", action="version", version=f"companion {__version__}")
    sub = parser.add_subparsers(dest="command", required=True, metavar="COMMAND")
    common = common_options()
    for module in COMMANDS:
        module.register(sub, common)
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    """Runs one command; returns the process exit status."""
    watched = _WatchedOutput(sys.stdout)
    sys.stdout = watched
    try:
        return _main(argv, watched)
    finally:
        if sys.stdout is watched:
            sys.stdout = watched.stream


def _main(argv: Sequence[str] | None, out: _WatchedOutput) -> int:
    try:
        parser = build_parser()
        args = parser.parse_args(argv)
        configure_logging(LoggingConfig())
        status: int = args.run(args)
        # written out here, so that a full disk is reported as one (at the interpreter's exit
        # it was a traceback, or only "Exception ignored" and the status 120)
        out.flush()
    except ConfigError as exc:
        print(f"companion: bad configuration:\n{exc}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        return 130
    except BrokenPipeError:
        if out.error is None:
            raise  # another pipe's (a socket's, a subprocess's): its traceback names it
        # the reader went away (`companion localize --input big.jsonl | head`): stop quietly,
        # as `yes | head` does, and keep the interpreter's last flush from failing again
        _stdout_to_devnull()
        return 141  # 128 + SIGPIPE, what a shell reports for a writer the pipe stopped
    except SystemExit:
        # argparse's --help, --version and usage errors: written before it exits
        with contextlib.suppress(OSError):
            out.flush()
        if out.error is None:
            raise
        return _cannot_write(out.error)
    except OSError as exc:
        if out.error is None:
            raise  # another file's fault: its traceback names it
        # the output could not be written (`> /dev/full`, a full SD card): one line, as every
        # other failure gets, not a traceback
        return _cannot_write(exc)
    return status


class _WatchedOutput:
    """Standard output as the commands write it, keeping the error of a write that failed
    (after one, the stream's buffer is dropped: a second flush succeeds and tells nothing)."""

    def __init__(self, stream: TextIO) -> None:
        self.stream = stream
        self.error: OSError | None = None

    def write(self, text: str) -> int:
        try:
            return self.stream.write(text)
        except OSError as exc:
            self.error = exc
            raise

    def flush(self) -> None:
        try:
            self.stream.flush()
        except OSError as exc:
            self.error = exc
            raise

    def __getattr__(self, name: str) -> Any:
        return getattr(self.stream, name)


def _cannot_write(exc: OSError) -> int:
    if not isinstance(exc, BrokenPipeError):
        print(f"companion: cannot write the output: {exc.strerror or exc}", file=sys.stderr)
    # and the interpreter's last flush must not fail again
    _stdout_to_devnull()
    return 141 if isinstance(exc, BrokenPipeError) else 1


def _stdout_to_devnull() -> None:
    try:
        fd = sys.stdout.fileno()
    except (AttributeError, OSError, ValueError):  # replaced (a test's capture): nothing to do
        return
    devnull = os.open(os.devnull, os.O_WRONLY)
    try:
        os.dup2(devnull, fd)
    finally:
        os.close(devnull)
