"""Model cards on disk (JSON beside the ONNX model) and the code commit they record; no torch."""

from __future__ import annotations

import json
import subprocess
from collections.abc import Iterable, Sequence
from pathlib import Path
from typing import Any

from companion.vision.training.data import dataset_name


def git_commit(repo: Path | None = None) -> str:
    """The checked-out commit (with `+dirty` when the work tree differs), or "unknown"."""
    cwd = repo or Path(__file__).resolve().parents[3]
    try:
        sha = subprocess.run(
            ["git", "rev-parse", "HEAD"], cwd=cwd, capture_output=True, text=True, check=True
        ).stdout.strip()
        dirty = subprocess.run(
            ["git", "status", "--porcelain", "--", "companion/vision", "companion/sim"],
            cwd=cwd,
            capture_output=True,
            text=True,
            check=True,
        ).stdout.strip()
    except (OSError, subprocess.CalledProcessError):
        return "unknown"
    return sha + ("+dirty" if dirty else "")


def load_card(path: Path | str) -> dict[str, Any]:
    """Reads a model card."""
    card: dict[str, Any] = json.loads(Path(path).read_text())
    return card


def write_card(card: dict[str, Any], path: Path | str) -> Path:
    """Writes a model card as indented JSON."""
    out = Path(path)
    out.write_text(json.dumps(card, indent=2) + "\n")
    return out


def frame_counts(
    frames: Iterable[tuple[str, bool]], n_real: int, folders: Sequence[Path | str] = ()
) -> dict[str, Any]:
    """Frame counts for a model card from (folder, pad-free) per frame: in all, pad-free, by
    folder (its frames, pad-free ones), the real images; with `folders`, their names too."""
    by_folder: dict[str, list[int]] = {}
    for folder, pad_free in frames:
        n = by_folder.setdefault(folder, [0, 0])
        n[0] += 1
        n[1] += pad_free
    return {
        "synthetic": sum(a for a, _ in by_folder.values()),
        "synthetic_pad_free": sum(b for _, b in by_folder.values()),
        "synthetic_by_folder": {k: {"frames": a, "pad_free": b} for k, (a, b) in by_folder.items()},
        "real": n_real,
        **({"folders": [dataset_name(d) for d in folders]} if folders else {}),
    }
