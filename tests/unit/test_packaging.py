"""The package's data files are in its wheel: each file under companion/ that is not Python
source matches a `[tool.setuptools.package-data]` pattern of pyproject.toml."""

from __future__ import annotations

import tomllib
from pathlib import Path

ROOT = Path(__file__).resolve().parents[2]


def test_every_data_file_is_packaged() -> None:
    config = tomllib.loads((ROOT / "pyproject.toml").read_text())
    patterns = config["tool"]["setuptools"]["package-data"]["companion"]
    package = ROOT / "companion"
    data = [
        p.relative_to(package).as_posix()
        for p in package.rglob("*")
        if p.is_file() and p.suffix not in (".py", ".pyc") and "__pycache__" not in p.parts
    ]
    assert any(d.startswith("vision/training/cfg/") for d in data)
    # setuptools expands each pattern as a glob from the package's folder
    packaged = {p.relative_to(package).as_posix() for pat in patterns for p in package.glob(pat)}
    missing = sorted(set(data) - packaged)
    assert not missing, f"not in the wheel (pyproject.toml package-data): {missing}"
