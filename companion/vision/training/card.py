"""Model cards on disk (JSON beside the ONNX model) and the code commit they record; no torch.

Errors: `CardError` (a `ValueError`), a card file that is not a JSON object.
"""

from __future__ import annotations

import json
import logging
import subprocess
from collections.abc import Iterable, Mapping, Sequence
from pathlib import Path
from typing import Any

from companion.files import write_text_atomically
from companion.vision.training.data import dataset_names

log = logging.getLogger(__name__)


def git_commit(
    repo: Path | None = None, paths: Sequence[str] = ("companion/vision", "companion/sim")
) -> str:
    """The checked-out commit (with `+dirty` when the work tree differs under `paths`), or
    "unknown"."""
    cwd = repo or Path(__file__).resolve().parents[3]
    try:
        sha = subprocess.run(
            ["git", "rev-parse", "HEAD"], cwd=cwd, capture_output=True, text=True, check=True
        ).stdout.strip()
        dirty = subprocess.run(
            ["git", "status", "--porcelain", "--", *paths],
            cwd=cwd,
            capture_output=True,
            text=True,
            check=True,
        ).stdout.strip()
    except (OSError, subprocess.CalledProcessError):
        return "unknown"
    return sha + ("+dirty" if dirty else "")


class CardError(ValueError):
    """A model card file that cannot be read as a JSON object (the message names it)."""

    def __init__(self, path: Path, reason: str) -> None:
        self.path = path
        self.reason = reason
        super().__init__(f"{path}: {reason}")


def load_card(path: Path | str) -> dict[str, Any]:
    """Reads a model card; `CardError` naming the file where it is missing, not JSON, or not
    a JSON object."""
    p = Path(path)
    try:
        card = json.loads(p.read_text(encoding="utf-8"))
    except FileNotFoundError as exc:
        raise CardError(p, "no such model card") from exc
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as exc:
        raise CardError(p, f"not a readable JSON model card ({exc})") from exc
    if not isinstance(card, dict):
        raise CardError(p, f"not a model card (a JSON {type(card).__name__}, not an object)")
    return card


def move_tied_trigger(card: dict[str, Any], previous: float | None, threshold: float) -> bool:
    """Where the card's search pass is triggered at `previous`, its operating threshold before
    (a frame with no detection reported is the one searched), moves the trigger to the new
    `threshold`; returns whether it was tied (never where `previous` is None)."""
    search = card.get("search")
    if not isinstance(search, dict) or previous is None:
        return False
    if search.get("trigger_threshold") != previous:
        return False
    search["trigger_threshold"] = threshold
    return True


def write_card(card: dict[str, Any], path: Path | str) -> Path:
    """Writes a model card as indented JSON. Where it is a training run's card (`model.json`
    with the run's `summary.json` beside it), the summary's threshold, metrics, box refiner
    and search pass are set to the card's, so that the two do not disagree once the threshold
    is chosen again or a refiner linked; a summary that cannot be read is left as it is (the
    card is the record)."""
    out = Path(path)
    write_text_atomically(out, json.dumps(card, indent=2) + "\n")
    summary_path = out.parent / "summary.json"
    if out.name == "model.json" and summary_path.is_file():
        try:
            summary = json.loads(summary_path.read_text(encoding="utf-8"))
        except (OSError, UnicodeDecodeError, json.JSONDecodeError) as exc:
            log.warning(
                "%s: not updated to match %s, it cannot be read: %s", summary_path, out, exc
            )
            return out
        if isinstance(summary, dict):
            for key in ("operating_threshold", "metrics", "box_refiner", "search"):
                if key in card:
                    summary[key] = card[key]
                else:
                    summary.pop(key, None)
            write_text_atomically(summary_path, json.dumps(summary, indent=2) + "\n")
    return out


def frame_counts(
    frames: Iterable[tuple[str, bool]],
    n_real: int,
    folders: Sequence[Path | str] = (),
    *,
    rendered: Mapping[str, int | list[int]],
) -> dict[str, Any]:
    """Frame counts for a model card from (folder, pad-free) per frame of the folders given
    (`--train`, `--val`, the rendered series): those of the folders named in `rendered`
    (`synth.rendered_folders`) as `synthetic`, the others as `own` (your own frames), each
    with its pad-free ones; by folder (its frames, pad-free ones, whether rendered, and by
    which renderer); the real images; with `folders`, their names too."""
    by_folder: dict[str, list[int]] = {}
    for folder, pad_free in frames:
        n = by_folder.setdefault(folder, [0, 0])
        n[0] += 1
        n[1] += pad_free

    def total(synthetic: bool, column: int) -> int:
        return sum(n[column] for k, n in by_folder.items() if (k in rendered) == synthetic)

    return {
        "synthetic": total(True, 0),
        "synthetic_pad_free": total(True, 1),
        "own": total(False, 0),
        "own_pad_free": total(False, 1),
        "by_folder": {
            k: {
                "frames": a,
                "pad_free": b,
                "rendered": k in rendered,
                **({"renderer": rendered[k]} if k in rendered else {}),
            }
            for k, (a, b) in by_folder.items()
        },
        "real": n_real,
        **({"folders": dataset_names(folders)} if folders else {}),
    }
