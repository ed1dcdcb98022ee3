"""Export to ONNX and the model card: the contract with `companion.vision.detector`.

The ONNX graph has one input, `images`, float32 1x3xHxW, RGB scaled to 0..1, letterboxed
(aspect kept, centred, padded with 114/255), and one output per YOLO layer, raw (no sigmoid),
named `head_s<stride>` in cfg order (coarsest first for the shipped cfgs), each of shape
(1, A*(5+C), H/stride, W/stride), anchor-major, per anchor [tx, ty, tw, th, obj, cls...].

Decoding (YOLOv3): bx = (sigmoid(tx) + grid_x) * stride, by = (sigmoid(ty) + grid_y) * stride,
bw = exp(tw) * anchor_w, bh = exp(th) * anchor_h (anchors in input pixels), and
score = sigmoid(obj) * sigmoid(cls).

The graph's narrow convolution + pool stages are fused (`graph.fuse_conv_pools`): the same
outputs, computed faster by onnxruntime; the card's `graph.fused_conv_pools` lists them.
"""

from __future__ import annotations

import copy
import logging
import re
import shutil
import tempfile
import warnings
from pathlib import Path
from typing import Any

import numpy as np
import torch

from companion.files import replacing
from companion.vision.box_refiner import copy_named_refiner
from companion.vision.detector import BOX_MAPS, RESIZES
from companion.vision.training.card import git_commit, load_card, write_card
from companion.vision.training.graph import fuse_file, fused_convolutions, unphase_kernels
from companion.vision.training.model import Darknet, build_model, read_cfg

OPSET = 17
CARD_FORMAT = "companion-yolo/1"

log = logging.getLogger(__name__)


def head_names(model: Darknet) -> list[str]:
    """The ONNX output names, one per YOLO layer: `head_s32`, `head_s16`, `head_s8`."""
    return [f"head_s{h.stride}" for h in model.heads]


def export_onnx(
    model: Darknet | str | Path,
    path: Path | str,
    *,
    simplify: bool = True,
    fuse: bool = True,
) -> Path:
    """Writes `model` (a built network, or a cfg name or path for a randomly initialised one) to
    `path` as ONNX (opset 17, static input 1x3xHxW at the model's `width` x `height`).

    The graph is simplified with onnxslim when it is installed, and with `fuse` its narrow
    convolution + pool stages are fused (`graph.fuse_conv_pools`: the same outputs, checked,
    in less time). Returns the path. A test can make a small model with
    `export_onnx("helipad-tiny-3l-xs.cfg", tmp_path / "m.onnx")`.
    """
    net = build_model(model) if isinstance(model, str | Path) else model
    out = Path(path)
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_bytes(onnx_graph(net))
    if simplify:
        _simplify(out)
    if fuse:
        fuse_file(out)
    return out


def onnx_graph(net: Darknet) -> bytes:
    """`net` as a serialised ONNX graph, as `export_onnx` writes it before simplifying and
    fusing: opset 17, static input 1x3xHxW at the network's `width` x `height`, the batch
    norms folded into the convolutions, float32 whatever autocast is in force around the
    call (validation exports the network it scores from inside a bfloat16 training run), from
    a copy on the CPU where `net` lies on a GPU."""
    if any(p.device.type != "cpu" for p in net.parameters()):
        net = copy.deepcopy(net).cpu()
    was_training = net.training
    net.eval()
    dummy = torch.zeros(1, 3, net.height, net.width)
    try:
        # The TorchScript exporter needs no onnxscript; it warns that it is the old one.
        with (
            torch.no_grad(),
            torch.autocast("cpu", enabled=False),
            warnings.catch_warnings(),
            tempfile.TemporaryDirectory() as tmp,
        ):
            warnings.simplefilter("ignore", DeprecationWarning)
            warnings.simplefilter("ignore", UserWarning)
            torch.onnx.export(
                net,
                (dummy,),
                str(Path(tmp) / "network.onnx"),
                input_names=["images"],
                output_names=head_names(net),
                opset_version=OPSET,
                dynamo=False,
                do_constant_folding=True,
            )
            return (Path(tmp) / "network.onnx").read_bytes()
    finally:
        net.train(was_training)


def _simplify(path: Path) -> bool:
    try:
        import onnxslim  # type: ignore[import-untyped,import-not-found,unused-ignore]
    except ImportError:
        # the [train] extra installs it; without it the graph goes out as exported, which
        # runs the same but is not what the card and README promise: said, not silent
        log.warning("onnxslim is not installed: %s is not simplified", path)
        return False
    import onnx

    slim = onnxslim.slim(onnx.load(str(path)))
    if slim is None:
        return False
    with replacing(path) as tmp:
        onnx.save(slim, str(tmp))
    return True


def import_onnx(path: Path | str, *, cfg: str | Path | None = None) -> Darknet:
    """The network of an exported model (the ONNX file and the card beside it) as a `Darknet`
    in eval mode, with its weights and its card's anchors: to fine-tune a shipped model, on
    your own pad for example, without the checkpoint it came from. `cfg` (a shipped name, a
    path or cfg text): the network's description where the card's `cfg` is not a shipped one.

    Export folded each batch norm into its convolution, so each such layer gets the folded
    weights and a batch norm that adds the folded bias and nothing else (scale 1, running
    mean 0, running variance 1 - eps): the network then computes what the graph does, in eval
    mode. In training mode a batch norm normalises by the batch's own statistics instead,
    which the folded weights never saw; `freeze_batch_norm` keeps them in eval mode. The
    result is checked against the graph on one input (onnxruntime): `ValueError` if the
    graph does not fit the cfg or computes something else."""
    import onnx
    from onnx import numpy_helper

    onnx_path = Path(path)
    card = load_card(onnx_path.with_suffix(".json"))
    try:
        size = (int(card["input"]["width"]), int(card["input"]["height"]))
        anchors = [tuple(map(float, a)) for o in card["outputs"] for a in o["anchors_px"]]
    except (KeyError, TypeError, ValueError) as exc:
        raise ValueError(f"{onnx_path.with_suffix('.json')}: not a model card ({exc})") from exc
    name = cfg if cfg is not None else onnx_cfg(onnx_path)[1]
    model = build_model(name, width=size[0], height=size[1])
    model.set_anchors([(a[0], a[1]) for a in anchors])
    if [a for h in model.heads for a in h.anchors] != anchors:
        raise ValueError(f"{onnx_path}: the card's anchors are not in the cfg's head order")
    graph = onnx.load(str(onnx_path)).graph
    weights = {i.name: numpy_helper.to_array(i) for i in graph.initializer}
    # The exporter names each node by the module it came from ("/layers.18/conv/Conv"); the
    # graph's order is only topological, and branches may come in either order.
    convs: dict[int, Any] = {}
    for node in graph.node:
        found = re.search(r"/layers\.(\d+)/", node.name)
        if node.op_type == "Conv" and found:
            convs[int(found.group(1))] = node
    layers: dict[int, tuple[torch.nn.Conv2d, torch.nn.BatchNorm2d | None]] = {}
    for i, m in enumerate(model.layers):
        conv = getattr(m, "conv", None)
        if isinstance(conv, torch.nn.Conv2d):
            bn = getattr(m, "bn", None)
            layers[i] = (conv, bn if isinstance(bn, torch.nn.BatchNorm2d) else None)
    if sorted(convs) != sorted(layers):
        raise ValueError(
            f"{onnx_path}: convolutions at layers {sorted(convs)}, the cfg has them at "
            f"{sorted(layers)}"
        )
    with torch.no_grad():
        for i, (conv, bn) in layers.items():
            node = convs[i]
            w = weights.get(node.input[1])
            b = weights[node.input[2]] if len(node.input) > 2 else np.zeros(conv.out_channels)
            if w is not None and w.shape[2:] == (4, 4) and conv.weight.shape[2:] == (3, 3):
                w, b = unphase_kernels(w, b)  # a fused convolution + pool (graph.py)
            if w is None or tuple(w.shape) != tuple(conv.weight.shape):
                got = None if w is None else tuple(w.shape)
                raise ValueError(
                    f"{onnx_path}: convolution {node.name} is {got}, the cfg's "
                    f"{tuple(conv.weight.shape)}"
                )
            conv.weight.copy_(torch.from_numpy(np.array(w, np.float32)))
            bias = torch.from_numpy(np.array(b, np.float32))
            if bn is not None:
                bn.weight.fill_(1.0)
                bn.bias.copy_(bias)
                running_mean, running_var = bn.running_mean, bn.running_var
                assert running_mean is not None and running_var is not None  # tracked stats
                running_mean.zero_()
                running_var.fill_(1.0 - bn.eps)
            elif conv.bias is not None:
                conv.bias.copy_(bias)
            elif np.any(b):
                raise ValueError(f"{onnx_path}: convolution {node.name} has a bias, the cfg's not")
    model.eval()
    _check_against_graph(model, onnx_path)
    return model


def resize_onnx(
    src: Path | str, dst: Path | str, width: int, height: int, *, cfg: str | Path | None = None
) -> dict[str, Any]:
    """Writes the network of an exported model (`src` and the card beside it) to `dst` at
    another input size, `width` x `height` (multiples of its largest stride), with the same
    weights: the network is convolutional, so it runs at any such size, and one trained with
    scale augmentation sees its pads at sizes it was trained on. Fewer input pixels cost
    less time and small pads. `cfg` as for `import_onnx`. `dst` may be `src`.

    The card beside `dst` is the source's with the new size, the new graph's fused stages and
    `training.resized_from` (the source's path, size, threshold and code commit); its
    threshold and figures were taken at the old size, so the validation and held-out figures
    are dropped and the threshold must be chosen again (`evaluate.rethreshold_model`, which
    `companion train --resize` runs). Returns the card."""
    import onnx

    src_path, out = Path(src), Path(dst)
    source = import_onnx(src_path, cfg=cfg)
    card = load_card(src_path.with_suffix(".json"))
    name = cfg if cfg is not None else onnx_cfg(src_path)[1]
    net = build_model(name, width=width, height=height)
    net.set_anchors([a for head in source.heads for a in head.anchors])
    net.load_state_dict(source.state_dict())
    net.eval()
    with tempfile.TemporaryDirectory() as tmp:
        # the source is read by now: `dst` may be `src`
        staged = export_onnx(net, Path(tmp) / "model.onnx")
        _check_against_graph(net, staged)
        out.parent.mkdir(parents=True, exist_ok=True)
        with replacing(out) as new:
            shutil.copyfile(staged, new)
    inp = card["input"]
    card["training"] = dict(card.get("training") or {})
    card["training"]["resized_from"] = {
        "model": str(src_path),
        "width": inp["width"],
        "height": inp["height"],
        "operating_threshold": card.get("operating_threshold"),
        "code_commit": card.get("code_commit"),
    }
    card["input"] = {**inp, "width": width, "height": height}
    card["graph"] = {"fused_conv_pools": fused_convolutions(onnx.load(str(out)))}
    metrics = card.setdefault("metrics", {})
    metrics.pop("held_out", None)
    metrics.pop("validation", None)
    card["code_commit"] = git_commit()
    write_card(card, out.with_suffix(".json"))
    # the refiner works on the source image, whatever the network's size: it goes along
    copy_named_refiner(src_path.with_suffix(".json"), out.with_suffix(".json"))
    return card


def onnx_cfg(path: Path | str) -> tuple[str, str]:
    """(name, text) of the cfg an exported model's card gives: its `cfg_text` where it holds
    one, else the shipped cfg its `cfg` names (`ValueError` where it names none)."""
    card_path = Path(path).with_suffix(".json")
    card = load_card(card_path)
    name, text = card.get("cfg"), card.get("cfg_text")
    if not isinstance(name, str) or not name:
        raise ValueError(f"{card_path}: the card names no cfg")
    if isinstance(text, str) and text.strip():
        return name, text if text.endswith("\n") else text + "\n"
    return read_cfg(name)


def _check_against_graph(model: Darknet, onnx_path: Path) -> None:
    import onnxruntime as ort

    x = np.random.default_rng(0).random((1, 3, model.height, model.width), dtype=np.float32)
    session = ort.InferenceSession(str(onnx_path), providers=["CPUExecutionProvider"])
    got = session.run(head_names(model), {session.get_inputs()[0].name: x})
    with torch.no_grad():
        mine = [t.numpy() for t in model(torch.from_numpy(x))]
    for name, a, b in zip(head_names(model), mine, got, strict=True):
        if a.shape != b.shape or not np.allclose(a, b, rtol=1e-3, atol=1e-3):
            raise ValueError(f"{onnx_path}: the imported network's {name} differs from the graph's")


def freeze_batch_norm(model: torch.nn.Module) -> None:
    """Puts every batch norm of `model` in eval mode (its running statistics used and kept,
    its scale and shift still trained), the rest as it is; call after each `model.train()`."""
    for m in model.modules():
        if isinstance(m, torch.nn.BatchNorm2d):
            m.eval()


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
    onnx_path: Path | str | None = None,
    box_map: str = "pixel_centres",
    resize: str | None = None,
    cfg_text: str | None = None,
) -> dict[str, Any]:
    """The model card (format `companion-yolo/1`) describing an exported network (`cfg_text`,
    where given, the network's cfg, written as `cfg_text`: a cfg of your own is known by its
    file name only, which another folder does not find); with
    `onnx_path`, the graph's rewrites too (`graph.fused_conv_pools`: the convolutions fused
    with their pools). `box_map`: how the network's boxes map back to input pixels
    (`companion.vision.detector.BOX_MAPS`): "pixel_centres", as training maps its labels, or
    a teacher's where the network learnt from one. `resize` (`companion.vision.detector.
    RESIZES`): the letterbox resize `operating_threshold` was chosen at, written as
    `input.resize`, the runtime's default for the model; unset, the card has none (`linear`)."""
    if box_map not in BOX_MAPS:
        raise ValueError(f"box_map must be one of {list(BOX_MAPS)}, got {box_map!r}")
    if resize is not None and resize not in RESIZES:
        raise ValueError(f"resize must be one of {list(RESIZES)}, got {resize!r}")
    card = {
        "format": CARD_FORMAT,
        "input": {
            "name": "images",
            "width": model.width,
            "height": model.height,
            "color": "RGB",
            "scale": 1.0 / 255.0,
            "letterbox_pad": 114,
            "box_map": box_map,
            **({"resize": resize} if resize is not None else {}),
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
        **({"cfg_text": cfg_text} if cfg_text is not None else {}),
        "datasets": datasets or {},
        "metrics": metrics or {},
        "training": training or {},
        "code_commit": code_commit or git_commit(),
    }
    if onnx_path is not None:
        import onnx

        card["graph"] = {"fused_conv_pools": fused_convolutions(onnx.load(str(onnx_path)))}
    return card


def tiny_test_model(directory: Path | str | None = None) -> tuple[Path, Path]:
    """A randomly initialised smallest-variant model and its card, for tests of the runtime:
    returns (onnx path, card path)."""
    root = Path(directory or tempfile.mkdtemp(prefix="companion-model-"))
    net = build_model("helipad-tiny-3l-xs.cfg")
    onnx_path = export_onnx(net, root / "model.onnx")
    card = model_card(
        net, cfg_name="helipad-tiny-3l-xs.cfg", operating_threshold=0.5, onnx_path=onnx_path
    )
    return onnx_path, write_card(card, root / "model.json")
