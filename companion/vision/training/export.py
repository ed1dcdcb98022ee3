"""Export to ONNX and the model card: the contract with `companion.vision.detector`.

The ONNX graph has one input, `images`, float32 1x3xHxW, RGB scaled to 0..1, letterboxed
(aspect kept, centred, padded with 114/255), and one output per YOLO layer, raw (no sigmoid),
named `head_s<stride>` in cfg order (coarsest first for the shipped cfgs), each of shape
(1, A*(5+C), H/stride, W/stride), anchor-major, per anchor [tx, ty, tw, th, obj, cls...].

Decoding (YOLOv3): bx = (sigmoid(tx) + grid_x) * stride, by = (sigmoid(ty) + grid_y) * stride,
bw = exp(tw) * anchor_w, bh = exp(th) * anchor_h (anchors in input pixels), and
score = sigmoid(obj) * sigmoid(cls).
"""

from __future__ import annotations

import tempfile
import warnings
from pathlib import Path
from typing import Any

import torch

from companion.vision.training.card import git_commit, write_card
from companion.vision.training.model import Darknet, build_model

OPSET = 17
CARD_FORMAT = "companion-yolo/1"


def head_names(model: Darknet) -> list[str]:
    """The ONNX output names, one per YOLO layer: `head_s32`, `head_s16`, `head_s8`."""
    return [f"head_s{h.stride}" for h in model.heads]


def export_onnx(
    model: Darknet | str | Path,
    path: Path | str,
    *,
    simplify: bool = True,
) -> Path:
    """Writes `model` (a built network, or a cfg name or path for a randomly initialised one) to
    `path` as ONNX (opset 17, static input 1x3xHxW at the model's `width` x `height`).

    The graph is simplified with onnxslim when it is installed. Returns the path. A test can
    make a small model with `export_onnx("helipad-tiny-3l-xs.cfg", tmp_path / "m.onnx")`.
    """
    net = build_model(model) if isinstance(model, str | Path) else model
    out = Path(path)
    out.parent.mkdir(parents=True, exist_ok=True)
    was_training = net.training
    net.eval()
    dummy = torch.zeros(1, 3, net.height, net.width)
    try:
        # The TorchScript exporter needs no onnxscript; it warns that it is the old one.
        with torch.no_grad(), warnings.catch_warnings():
            warnings.simplefilter("ignore", DeprecationWarning)
            warnings.simplefilter("ignore", UserWarning)
            torch.onnx.export(
                net,
                (dummy,),
                str(out),
                input_names=["images"],
                output_names=head_names(net),
                opset_version=OPSET,
                dynamo=False,
                do_constant_folding=True,
            )
    finally:
        net.train(was_training)
    if simplify:
        _simplify(out)
    return out


def _simplify(path: Path) -> bool:
    try:
        import onnxslim  # type: ignore[import-untyped,import-not-found,unused-ignore]
    except ImportError:
        return False
    import onnx

    slim = onnxslim.slim(onnx.load(str(path)))
    if slim is None:
        return False
    onnx.save(slim, str(path))
    return True


def model_card(
    model: Darknet,
    *,
    cfg_name: str,
    operating_threshold: float,
    nms_iou: float = 0.45,
    datasets: dict[str, Any] | None = None,
    metrics: dict[str, Any] | None = None,
    training: dict[str, Any] | None = None,
    class_names: tuple[str, ...] = ("helipad",),
    code_commit: str | None = None,
) -> dict[str, Any]:
    """The model card (format `companion-yolo/1`) describing an exported network."""
    return {
        "format": CARD_FORMAT,
        "input": {
            "name": "images",
            "width": model.width,
            "height": model.height,
            "color": "RGB",
            "scale": 1.0 / 255.0,
            "letterbox_pad": 114,
        },
        "outputs": [
            {
                "name": name,
                "stride": head.stride,
                "anchors_px": [[round(w, 2), round(h, 2)] for w, h in head.anchors],
                "xy_scale": head.xy_scale,
            }
            for name, head in zip(head_names(model), model.heads, strict=True)
        ],
        "class_names": list(class_names),
        "operating_threshold": operating_threshold,
        "nms_iou": nms_iou,
        "cfg": cfg_name,
        "datasets": datasets or {},
        "metrics": metrics or {},
        "training": training or {},
        "code_commit": code_commit or git_commit(),
    }


def tiny_test_model(directory: Path | str | None = None) -> tuple[Path, Path]:
    """A randomly initialised smallest-variant model and its card, for tests of the runtime:
    returns (onnx path, card path)."""
    root = Path(directory or tempfile.mkdtemp(prefix="companion-model-"))
    net = build_model("helipad-tiny-3l-xs.cfg")
    onnx_path = export_onnx(net, root / "model.onnx")
    card = model_card(net, cfg_name="helipad-tiny-3l-xs.cfg", operating_threshold=0.5)
    return onnx_path, write_card(card, root / "model.json")
