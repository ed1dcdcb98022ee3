"""`companion config check [FILE]`: validate a configuration and print the effective one."""

from __future__ import annotations

import argparse
import json
from pathlib import Path
from typing import Any

from companion.config import config_as_dict, load_config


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

    if args.file is not None and args.config is not None and Path(args.file) != args.config:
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
    return 0
