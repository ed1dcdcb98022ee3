"""The `companion` console script (and `python -m companion`): `cli.main`, imported here so
that a Ctrl-C while the commands are still being imported (numpy, OpenCV, onnxruntime: about
a second) ends as quietly as one after, with the status 130 and no traceback."""

from __future__ import annotations


def run() -> None:
    """Runs `companion.cli.main` and exits with its status."""
    try:
        from companion.cli import main

        status = main()
    except KeyboardInterrupt:
        status = 130
    raise SystemExit(status)
