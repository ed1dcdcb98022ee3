"""`companion config check [FILE]`: validate a configuration and print the effective one."""

from __future__ import annotations

import argparse
import json
from pathlib import Path
from typing import Any

from companion.config import config_as_dict, load_config, unreadable_file


def register(sub: Any, common: argparse.ArgumentParser) -> None:
    """Adds `config` and its `check` subcommand."""
    parser = sub.add_parser("config", help="work with configuration files")
    inner = parser.add_subparsers(dest="config_command", required=True, metavar="SUBCOMMAND")
    check = inner.add_parser(
        "check",
        parents=[common],
        help="validate a configuration file and print the effective configuration as JSON",
    )
    check.add_argument("file", nargs="?", help="TOML file (default: --config, else built-in)")
    check.set_defaults(run=run_check)


def run_check(args: argparse.Namespace) -> int:
    """Validates; prints the effective configuration (JSON) or raises `ConfigError`."""
    import sys

    from companion.cli import configure_logging

    if args.file is not None and args.config is not None and not _same_file(args.file, args.config):
        # one of the two would be checked and the other silently not
        print(
            f"companion config check: FILE ({args.file}) and --config ({args.config}) name "
            "two files: give one",
            file=sys.stderr,
        )
        return 2
    path = args.file if args.file is not None else args.config
    config = load_config(path, args.overrides)
    configure_logging(config.logging)
    print(json.dumps(config_as_dict(config), indent=2))
    # files read only when they are used: found here, before the flight (the signing key
    # passed, then the link failed to open)
    key_file = config.autopilot.signing_key_file
    key = unreadable_file(key_file, "a signing key")
    if key is None and key_file is not None:
        from companion.link.mavlink import TransportError, load_signing_key

        try:
            load_signing_key(key_file)  # read as the link will: a mistyped hex key is refused
        except TransportError as exc:
            key = f"{key_file}: {exc.reason}"
    if key is not None:
        print(f"companion config check: autopilot.signing_key_file: {key}", file=sys.stderr)
        return 2
    model = _unreadable_model(config.detector.model_path)
    if model is not None:
        print(f"companion config check: detector.model_path: {model}", file=sys.stderr)
        return 2
    imu = config.attitude.mpu9250.calibration_file
    if imu is not None and imu.exists() and not imu.is_file():
        print(
            f"companion config check: attitude.mpu9250.calibration_file: {imu}: not a file",
            file=sys.stderr,
        )
        return 2
    if imu is not None and not imu.exists():
        # (the file `imu calibrate` writes: not there yet is no fault)
        print(
            f"companion config check: note: attitude.mpu9250.calibration_file {imu} does not "
            "exist yet (`companion imu calibrate` writes it; `imu stream` needs it)",
            file=sys.stderr,
        )
    return 0


def _same_file(a: str | Path, b: str | Path) -> bool:
    try:
        return Path(a).resolve() == Path(b).resolve() or Path(a).samefile(b)
    except OSError:  # one of them missing: loading it says so
        return False


def _unreadable_model(path: Path | None) -> str | None:
    """Why the detector could not load the model a setting names (the file or the model card
    beside it), or None; the network itself is read only when the detector opens."""
    if path is None:
        return None
    problem = unreadable_file(path, "an ONNX model")
    if problem is not None:
        return problem
    from companion.vision.detector import DetectorError, ModelCard, card_path_for

    try:
        ModelCard.load(card_path_for(path))
    except DetectorError as exc:  # missing, unreadable or malformed
        return str(exc)
    return None
