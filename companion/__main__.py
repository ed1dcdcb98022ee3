"""`python -m companion` is the `companion` console script."""

from companion.console import run

run()
