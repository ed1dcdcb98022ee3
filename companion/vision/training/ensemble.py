"""Box refiners merged into one: the members run on the same crops, their offsets and pad
probabilities averaged, in one ONNX graph that the runtime (`companion.vision.box_refiner`)
loads as it loads any refiner.

Two refiners trained on different candidates (the shipped one on the first pass's, one on
the search pass's too) err on different non-pads: the mean of their probabilities lets the
threshold that keeps false positives under their limit fall lower, so that more pads are kept
at it. Each member's weights are stored as float16 and cast back to float32 in the graph
(onnxruntime folds the casts when it loads it), so that two members take the file size of
one; the arithmetic stays float32.
"""

from __future__ import annotations

import hashlib
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np
import onnx
from onnx import TensorProto, compose, helper, numpy_helper

from companion.files import replacing
from companion.vision.box_refiner import BoxRefinerCard
from companion.vision.training.card import git_commit, write_card

__all__ = ["ENSEMBLE_RULE", "EnsembleError", "check_members", "merge_refiners"]

#: how the members' outputs are combined (the card's `ensemble.rule`)
ENSEMBLE_RULE = "the mean of the members' offsets and the mean of their pad probabilities"
#: card keys every member must share: the crop they read and the outputs they give
_SHARED_KEYS = ("format", "input", "output")


class EnsembleError(ValueError):
    """The refiners cannot be merged (the message says which and why)."""


def _half_weights(graph: onnx.GraphProto, prefix: str) -> None:
    """Stores the float32 initializers of `graph` as float16, each cast back to float32
    by a node at the head of the graph under its old name."""
    casts = []
    for init in graph.initializer:
        if init.data_type != TensorProto.FLOAT:
            continue
        value = numpy_helper.to_array(init).astype(np.float16)
        name = init.name
        init.CopyFrom(numpy_helper.from_array(value, f"{name}/f16"))
        casts.append(
            helper.make_node(
                "Cast", [f"{name}/f16"], [name], to=TensorProto.FLOAT, name=f"{prefix}cast/{name}"
            )
        )
    nodes = [*casts, *graph.node]
    del graph.node[:]
    graph.node.extend(nodes)


def check_members(members: Sequence[Path | str]) -> list[dict[str, Any]]:
    """The cards of `members`, checked as `merge_refiners` needs them (see there), and no
    graph given twice (by its bytes; the graphs are not parsed): for a command to refuse them
    before any frame is rendered."""
    paths = [Path(m) for m in members]
    if len(paths) < 2:
        raise EnsembleError(f"an ensemble needs two refiners or more, got {len(paths)}")
    cards = [BoxRefinerCard.load(p.with_suffix(".json")).raw for p in paths]  # each valid
    for p, raw in zip(paths, cards, strict=True):
        if not raw.get("verifier"):
            raise EnsembleError(f"{p}: does not verify (no `verifier` in its card)")
        shared = [(k, raw[k], cards[0][k]) for k in _SHARED_KEYS]
        shared.append(
            ("verifier.output", raw["verifier"]["output"], cards[0]["verifier"]["output"])
        )
        for key, got, want in shared:
            if got != want:
                raise EnsembleError(f"{p}: its card's `{key}` differs from {paths[0]}'s")
    digests: dict[str, Path] = {}
    for p in paths:
        # the graph alone: the cards must agree on the crop anyway (`_SHARED_KEYS`)
        digest = hashlib.sha256(p.read_bytes()).hexdigest()
        if digest in digests:
            # the mean would weigh it twice and add nothing: surely not what was meant
            raise EnsembleError(f"{p}: the same refiner as {digests[digest]} (one graph)")
        digests[digest] = p
    return cards


def merge_refiners(
    members: Sequence[Path | str], out: Path | str, *, half: bool = True
) -> dict[str, Any]:
    """Writes the refiner `out` (ONNX, and its card beside it) that averages `members`
    (two or more verifying refiners of one input and output format); returns the card.

    The card is the first member's (its `verifier`, `passes` and `max_box_side_px` too,
    until `validate_refiner` sets the last two for the ensemble), less its `training` and
    `validation`, with `ensemble`: the members' file names, digests, passes, box limits,
    verifiers and training figures, and `ENSEMBLE_RULE`. Raises `EnsembleError` for fewer
    than two members, a member that does not verify, or members whose crops, outputs or
    ONNX opsets differ (an operator's meaning follows its opset), and a refiner given twice."""
    paths = [Path(m) for m in members]
    cards = check_members(paths)
    in_name = cards[0]["input"]["name"]
    out_names = [cards[0]["output"]["name"], cards[0]["verifier"]["output"]]
    graphs: list[onnx.ModelProto] = []
    for k, p in enumerate(paths):
        model = onnx.load(str(p))
        names = [o.name for o in model.graph.output]
        if [i.name for i in model.graph.input] != [in_name] or sorted(names) != sorted(out_names):
            raise EnsembleError(f"{p}: its graph's inputs or outputs are not its card's")
        if graphs and list(model.opset_import) != list(graphs[0].opset_import):
            raise EnsembleError(f"{p}: its ONNX opsets differ from {paths[0]}'s")
        model = compose.add_prefix(model, f"m{k}/", rename_inputs=False)
        if half:
            _half_weights(model.graph, f"m{k}/")
        graphs.append(model)
    first = graphs[0]
    nodes = [n for g in graphs for n in g.graph.node]
    inits = [i for g in graphs for i in g.graph.initializer]
    for name in out_names:
        nodes.append(
            helper.make_node(
                "Mean", [f"m{k}/{name}" for k in range(len(graphs))], [name], name=f"mean/{name}"
            )
        )
    outputs = []
    for o in first.graph.output:
        o2 = onnx.ValueInfoProto()
        o2.CopyFrom(o)
        o2.name = o.name.removeprefix("m0/")
        outputs.append(o2)
    graph = helper.make_graph(
        nodes, "box_refiner_ensemble", list(first.graph.input), outputs, inits
    )
    merged = helper.make_model(graph, opset_imports=list(first.opset_import))
    merged.ir_version = first.ir_version
    onnx.checker.check_model(merged, full_check=True)
    target = Path(out)
    target.parent.mkdir(parents=True, exist_ok=True)
    with replacing(target) as tmp:
        onnx.save(merged, str(tmp))
    card = dict(cards[0])
    card["ensemble"] = {
        "rule": ENSEMBLE_RULE,
        "weights": "float16" if half else "float32",
        "members": [
            {
                "model": p.name,
                "sha256": hashlib.sha256(p.read_bytes()).hexdigest(),
                "passes": raw.get("passes", 1),
                "max_box_side_px": raw.get("max_box_side_px"),
                "verifier": raw["verifier"],
                "training": raw.get("training"),
                "code_commit": raw.get("code_commit"),
            }
            for p, raw in zip(paths, cards, strict=True)
        ],
    }
    # the first member's own: the ensemble was not trained, and is validated anew
    for key in ("training", "validation"):
        card.pop(key, None)
    card["code_commit"] = git_commit()
    write_card(card, target.with_suffix(".json"))
    return card
