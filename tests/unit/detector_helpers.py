"""Helpers for the detector tests: hand-made head tensors and a tiny ONNX model with constant
outputs that follows the `companion-yolo/1` contract, and a constant box refiner."""

from __future__ import annotations

import json
import math
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from companion.vision.box_refiner import REFINER_FORMAT

INPUT_W = 64
INPUT_H = 64
HEADS: tuple[tuple[str, int, tuple[tuple[float, float], ...]], ...] = (
    ("head_s32", 32, ((40.0, 30.0), (60.0, 50.0))),
    ("head_s16", 16, ((16.0, 12.0), (24.0, 20.0))),
    ("head_s8", 8, ((6.0, 5.0), (10.0, 8.0))),
)
N_CLASSES = 1
PER_ANCHOR = 5 + N_CLASSES


def logit(p: float) -> float:
    return math.log(p / (1.0 - p))


def empty_heads(background_logit: float = -12.0) -> dict[str, np.ndarray[Any, Any]]:
    """Raw heads with every objectness and class logit at `background_logit`."""
    heads = {}
    for name, stride, anchors in HEADS:
        t = np.zeros((1, len(anchors) * PER_ANCHOR, INPUT_H // stride, INPUT_W // stride))
        for a in range(len(anchors)):
            t[0, a * PER_ANCHOR + 4] = background_logit
            t[0, a * PER_ANCHOR + 5] = background_logit
        heads[name] = t.astype(np.float32)
    return heads


def place(
    heads: dict[str, np.ndarray[Any, Any]],
    head: str,
    anchor: int,
    gx: int,
    gy: int,
    box_xywh: tuple[float, float, float, float],
    score_sqrt: float,
) -> None:
    """Writes the raw logits that decode to `box_xywh` (centre, size, letterboxed pixels) with
    objectness and class probability both `score_sqrt` at one cell and anchor."""
    name, stride, anchors = next(h for h in HEADS if h[0] == head)
    cx, cy, w, h = box_xywh
    fx, fy = cx / stride - gx, cy / stride - gy
    assert 0 < fx < 1 and 0 < fy < 1, "the centre must fall inside the chosen cell"
    base = anchor * PER_ANCHOR
    t = heads[name]
    t[0, base + 0, gy, gx] = logit(fx)
    t[0, base + 1, gy, gx] = logit(fy)
    t[0, base + 2, gy, gx] = math.log(w / anchors[anchor][0])
    t[0, base + 3, gy, gx] = math.log(h / anchors[anchor][1])
    t[0, base + 4, gy, gx] = logit(score_sqrt)
    t[0, base + 5, gy, gx] = logit(score_sqrt)


def card(operating_threshold: float = 0.5) -> dict[str, Any]:
    return {
        "format": "companion-yolo/1",
        "input": {
            "name": "images",
            "width": INPUT_W,
            "height": INPUT_H,
            "color": "RGB",
            "scale": 1 / 255,
            "letterbox_pad": 114,
        },
        "outputs": [
            {"name": name, "stride": stride, "anchors_px": [list(a) for a in anchors]}
            for name, stride, anchors in HEADS
        ],
        "class_names": ["helipad"],
        "operating_threshold": operating_threshold,
        "nms_iou": 0.45,
    }


def write_constant_model(
    directory: Path,
    heads: dict[str, np.ndarray[Any, Any]],
    name: str = "helipad",
    box_map: str | None = None,
) -> Path:
    """Writes `<name>.onnx` (input "images" 1x3x64x64; each output the constant head plus
    0 times the input's mean, so that the input is used) and `<name>.json` (with
    `input.box_map` where given)."""
    import onnx
    from onnx import TensorProto, helper, numpy_helper

    nodes = [
        helper.make_node("ReduceMean", ["images"], ["mean"], keepdims=0),
        helper.make_node("Mul", ["mean", "zero"], ["nothing"]),
    ]
    inits = [numpy_helper.from_array(np.zeros((), dtype=np.float32), "zero")]
    outputs = []
    for head_name, t in heads.items():
        inits.append(numpy_helper.from_array(t.astype(np.float32), f"{head_name}_const"))
        nodes.append(helper.make_node("Add", [f"{head_name}_const", "nothing"], [head_name]))
        outputs.append(helper.make_tensor_value_info(head_name, TensorProto.FLOAT, list(t.shape)))
    graph = helper.make_graph(
        nodes,
        "constant-heads",
        [helper.make_tensor_value_info("images", TensorProto.FLOAT, [1, 3, INPUT_H, INPUT_W])],
        outputs,
        initializer=inits,
    )
    model = helper.make_model(graph, opset_imports=[helper.make_opsetid("", 17)])
    model.ir_version = 8
    onnx.checker.check_model(model)
    path = directory / f"{name}.onnx"
    onnx.save(model, str(path))
    data = card()
    if box_map is not None:
        data["input"]["box_map"] = box_map
    (directory / f"{name}.json").write_text(json.dumps(data), encoding="utf-8")
    return path


#: the side of the constant box refiner's crops
SIZE = 32


def refiner_card(**edits: Any) -> dict[str, Any]:
    data: dict[str, Any] = {
        "format": REFINER_FORMAT,
        "input": {"name": "crops", "size_px": SIZE, "context": 2.0, "scale": 1 / 255, "pad": 114},
        "output": {"name": "offsets"},
        "max_box_side_px": None,
    }
    data.update(edits)
    return data


def write_constant_refiner(
    directory: Path,
    offsets: tuple[float, float, float, float],
    name: str = "box",
    *,
    probability: tuple[float, float] | None = None,
    **edits: Any,
) -> Path:
    """`<name>.onnx`: every crop's offsets the constant `offsets` (plus 0 times the crop's
    mean, so that the input is used), and its card `<name>.json`. With `probability` (k, c)
    it verifies too: output `pad_probability` is k times the crop's mean (of its scaled
    input, in [0, 1]) plus c."""
    onnx = pytest.importorskip("onnx", reason="building a test model needs the onnx package")
    from onnx import TensorProto, helper, numpy_helper

    nodes = [
        helper.make_node("ReduceMean", ["crops", "axes"], ["mean"], keepdims=1),
        helper.make_node("Reshape", ["mean", "col"], ["mean_n1"]),
        helper.make_node("Mul", ["mean_n1", "zero"], ["zeros_n1"]),
        helper.make_node("Add", ["zeros_n1", "const"], ["offsets"]),
    ]
    inits = [
        numpy_helper.from_array(np.array([1, 2, 3], np.int64), "axes"),
        numpy_helper.from_array(np.array([-1, 1], np.int64), "col"),
        numpy_helper.from_array(np.zeros((), np.float32), "zero"),
        numpy_helper.from_array(np.array([offsets], np.float32), "const"),
    ]
    outputs = [helper.make_tensor_value_info("offsets", TensorProto.FLOAT, ["n", 4])]
    if probability is not None:
        nodes += [
            helper.make_node("Reshape", ["mean", "flat"], ["mean_n"]),
            helper.make_node("Mul", ["mean_n", "k"], ["k_mean"]),
            helper.make_node("Add", ["k_mean", "c"], ["pad_probability"]),
        ]
        inits += [
            numpy_helper.from_array(np.array([-1], np.int64), "flat"),
            numpy_helper.from_array(np.array(probability[0], np.float32), "k"),
            numpy_helper.from_array(np.array(probability[1], np.float32), "c"),
        ]
        outputs.append(helper.make_tensor_value_info("pad_probability", TensorProto.FLOAT, ["n"]))
        edits = {"verifier": {"output": "pad_probability"}, **edits}
    graph = helper.make_graph(
        nodes,
        "constant-offsets",
        [helper.make_tensor_value_info("crops", TensorProto.FLOAT, ["n", 3, SIZE, SIZE])],
        outputs,
        initializer=inits,
    )
    model = helper.make_model(graph, opset_imports=[helper.make_opsetid("", 18)])
    model.ir_version = 8
    onnx.checker.check_model(model)
    path = directory / f"{name}.onnx"
    onnx.save(model, str(path))
    (directory / f"{name}.json").write_text(json.dumps(refiner_card(**edits)), encoding="utf-8")
    return path
