"""The layout rules (README, "Layout"): who may import what."""

from __future__ import annotations

import ast
from pathlib import Path

from tests.conftest import REPO

PACKAGE = REPO / "companion"


def _imports(path: Path) -> set[str]:
    names: set[str] = set()
    for node in ast.walk(ast.parse(path.read_text(encoding="utf-8"))):
        if isinstance(node, ast.Import):
            names.update(alias.name for alias in node.names)
        elif isinstance(node, ast.ImportFrom) and node.module:
            names.add(node.module)
    return names


def test_estimation_and_vision_never_import_link() -> None:
    for folder in ("estimation", "vision"):
        for path in (PACKAGE / folder).rglob("*.py"):
            bad = {
                n
                for n in _imports(path)
                if n == "companion.link" or n.startswith("companion.link.")
            }
            assert not bad, f"{path.relative_to(REPO)} imports {bad}"


def test_pymavlink_is_imported_in_link_only() -> None:
    for path in PACKAGE.rglob("*.py"):
        if (PACKAGE / "link") in path.parents:
            continue
        bad = {n for n in _imports(path) if n.split(".")[0] == "pymavlink"}
        assert not bad, f"{path.relative_to(REPO)} imports {bad}"


def test_torch_stays_in_the_training_extra() -> None:
    training = PACKAGE / "vision" / "training"
    for path in PACKAGE.rglob("*.py"):
        if training in path.parents or path == training:
            continue
        # Commands may import torch lazily inside a function; module level is checked here.
        tree = ast.parse(path.read_text(encoding="utf-8"))
        module_level = {
            alias.name.split(".")[0]
            for node in tree.body
            if isinstance(node, ast.Import)
            for alias in node.names
        } | {
            node.module.split(".")[0]
            for node in tree.body
            if isinstance(node, ast.ImportFrom) and node.module
        }
        assert "torch" not in module_level, f"{path.relative_to(REPO)} imports torch"
