"""Darknet `.cfg` files parsed into PyTorch, so that the network is data.

Supported sections: `[net]` (width, height, channels), `[convolutional]` (filters, size,
stride, pad, batch_normalize, activation leaky/linear/relu/mish/silu), `[maxpool]` (size 2
stride 1 pads right and bottom as Darknet does), `[route]` (concatenation of earlier layers),
`[upsample]` (nearest), `[shortcut]` (sum with an earlier layer) and `[yolo]` (mask, anchors,
classes). The network returns the raw tensor feeding each `[yolo]` layer, in file order, shape
(B, A*(5+C), Hs, Ws), anchor-major, per anchor [tx, ty, tw, th, obj, cls...].

Exceptions::

    CfgError (ValueError)   a cfg file that cannot be parsed or built
"""

from __future__ import annotations

import dataclasses
from collections.abc import Iterable
from dataclasses import dataclass, field
from importlib import resources
from pathlib import Path

import torch
from torch import nn

CFG_DIR = "cfg"


class CfgError(ValueError):
    """A cfg file that cannot be parsed or built into a network."""


@dataclass(slots=True)
class Section:
    """One `[type]` block of a cfg file and its options (strings)."""

    type: str
    options: dict[str, str] = field(default_factory=dict)
    line: int = 0

    def get_int(self, key: str, default: int | None = None, *, minimum: int | None = None) -> int:
        """The option `key` as an int (`default` where absent; None: it must be given), at
        least `minimum` where that is set."""
        if key not in self.options:
            if default is None:
                raise CfgError(f"line {self.line}: [{self.type}] needs {key}=")
            value = default
        else:
            try:
                value = int(self.options[key])
            except ValueError as exc:
                bad = self.options[key]
                raise CfgError(f"line {self.line}: {key}={bad!r} is not an int") from exc
        if minimum is not None and value < minimum:
            raise CfgError(f"line {self.line}: [{self.type}] {key}={value} must be >= {minimum}")
        return value

    def get_ints(self, key: str) -> list[int]:
        try:
            return [int(v) for v in self.options.get(key, "").split(",") if v.strip()]
        except ValueError as exc:
            raise CfgError(f"line {self.line}: {key}= must be integers") from exc

    def get_float(self, key: str, default: float) -> float:
        try:
            return float(self.options.get(key, default))
        except ValueError as exc:
            bad = self.options[key]
            raise CfgError(f"line {self.line}: {key}={bad!r} is not a number") from exc

    def get_floats(self, key: str) -> list[float]:
        try:
            return [float(v) for v in self.options.get(key, "").split(",") if v.strip()]
        except ValueError as exc:
            raise CfgError(f"line {self.line}: {key}= must be numbers") from exc


def parse_cfg(text: str) -> list[Section]:
    """The sections of a Darknet cfg (comments `#`/`;` and blank lines ignored)."""
    sections: list[Section] = []
    for number, raw in enumerate(text.splitlines(), start=1):
        line = raw.split("#", 1)[0].split(";", 1)[0].strip()
        if not line:
            continue
        if line.startswith("["):
            if not line.endswith("]"):
                raise CfgError(f"line {number}: unterminated section header {line!r}")
            sections.append(Section(line[1:-1].strip().lower(), {}, number))
        elif "=" in line:
            if not sections:
                raise CfgError(f"line {number}: option before any section")
            key, value = line.split("=", 1)
            sections[-1].options[key.strip()] = value.strip()
        else:
            raise CfgError(f"line {number}: expected key=value, got {line!r}")
    if not sections or sections[0].type != "net":
        raise CfgError("a cfg must start with a [net] section")
    return sections


def builtin_cfgs() -> list[str]:
    """The names of the cfg files shipped with the package."""
    root = resources.files("companion.vision.training").joinpath(CFG_DIR)
    return sorted(p.name for p in root.iterdir() if p.name.endswith(".cfg"))


def read_cfg(name_or_path: str | Path) -> tuple[str, str]:
    """(name, text) of a shipped cfg (by file name) or of a cfg file on disk."""
    p = Path(name_or_path)
    if p.is_file():
        text = p.read_text()
        if not text.strip():
            raise CfgError(f"{p}: empty cfg file")
        # `build_model` takes text with a newline for cfg text, anything else for a name
        return p.name, text if text.endswith("\n") else text + "\n"
    res = resources.files("companion.vision.training").joinpath(CFG_DIR, str(name_or_path))
    if not res.is_file():
        raise CfgError(f"{name_or_path}: no such cfg file (shipped: {', '.join(builtin_cfgs())})")
    return str(name_or_path), res.read_text()


class BatchNorm2d(nn.BatchNorm2d):
    """`nn.BatchNorm2d` that, in training on a channels-last input of fewer than
    `CONTIGUOUS_BELOW` channels, normalises a contiguous copy and gives the result back
    channels-last. torch's channels-last kernel for the batch statistics is slow and
    inexact on so few channels: on the shipped cfg's first layer (4 channels, batch 16 at
    384x288; 2-core Skylake-SP) forward and backward took 246 ms against 115 ms with the two
    copies, and its output was 9e-4 off a float64 reference against 4e-7. With 8 channels
    the channels-last kernel is the faster (45 against 62 ms), so it is kept there; in
    evaluation, where only the running statistics are applied, the two take the same time."""

    CONTIGUOUS_BELOW = 8

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        if (
            self.training
            and self.num_features < self.CONTIGUOUS_BELOW
            and not x.is_contiguous()
            and x.is_contiguous(memory_format=torch.channels_last)
        ):
            y = super().forward(x.contiguous())
            return y.contiguous(memory_format=torch.channels_last)
        return super().forward(x)


class _MaxPoolS1(nn.Module):
    """Darknet's size-2 stride-1 maxpool: keeps the size by padding right and bottom."""

    def __init__(self, size: int) -> None:
        super().__init__()
        self.pad = nn.ReplicationPad2d((0, size - 1, 0, size - 1))
        self.pool = nn.MaxPool2d(size, 1)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.pool(self.pad(x))  # type: ignore[no-any-return]


class _Route(nn.Module):
    def __init__(self, layers: list[int]) -> None:
        super().__init__()
        self.layers = layers


class _Shortcut(nn.Module):
    def __init__(self, source: int) -> None:
        super().__init__()
        self.source = source


@dataclass(frozen=True, slots=True)
class YoloHead:
    """One `[yolo]` layer: the layer index, its stride, its anchors in input pixels and its
    centre scale (`scale_x_y`, see `companion.vision.detector`)."""

    layer: int
    stride: int
    anchors: tuple[tuple[float, float], ...]
    classes: int
    xy_scale: float = 1.0


def _activation(name: str, line: int) -> nn.Module | None:
    if name == "leaky":
        return nn.LeakyReLU(0.1, inplace=True)
    if name == "relu":
        return nn.ReLU(inplace=True)
    if name == "mish":
        return nn.Mish(inplace=True)
    if name in ("silu", "swish"):
        return nn.SiLU(inplace=True)
    if name == "linear":
        return None
    raise CfgError(f"line {line}: unsupported activation {name!r}")


class Darknet(nn.Module):
    """A network built from cfg sections; `forward` returns the raw yolo-head tensors."""

    def __init__(self, sections: list[Section]) -> None:
        super().__init__()
        net = sections[0]
        self.width = net.get_int("width", 416)
        self.height = net.get_int("height", 416)
        channels = net.get_int("channels", 3)
        if channels != 3:
            # the network reads colour frames: another depth failed at the first forward pass
            raise CfgError(f"line {net.line}: [net] channels={channels}: the frames have 3")
        self.layers = nn.ModuleList()
        out_channels: list[int] = []
        strides: list[int] = []
        heads: list[YoloHead] = []
        ch, stride = channels, 1
        for index, sec in enumerate(sections[1:]):

            def ref(i: int, sec: Section = sec, index: int = index) -> int:
                j = i if i >= 0 else index + i
                if not 0 <= j < index:
                    raise CfgError(f"line {sec.line}: layer {i} does not refer to an earlier one")
                return j

            module: nn.Module
            if sec.type == "convolutional":
                filters = sec.get_int("filters", minimum=1)
                size = sec.get_int("size", 1, minimum=1)
                conv_stride = sec.get_int("stride", 1, minimum=1)
                pad = (
                    (size - 1) // 2
                    if sec.get_int("pad", 0)
                    else sec.get_int("padding", 0, minimum=0)
                )
                bn = bool(sec.get_int("batch_normalize", 0))
                groups = sec.get_int("groups", 1)
                if groups < 1 or ch % groups or filters % groups:
                    raise CfgError(
                        f"line {sec.line}: groups={groups} must divide the {ch} input "
                        f"channels and the {filters} filters"
                    )
                seq = nn.Sequential()
                seq.add_module(
                    "conv",
                    nn.Conv2d(ch, filters, size, conv_stride, pad, groups=groups, bias=not bn),
                )
                if bn:
                    seq.add_module("bn", BatchNorm2d(filters, momentum=0.03, eps=1e-4))
                act = _activation(sec.options.get("activation", "linear"), sec.line)
                if act is not None:
                    seq.add_module("act", act)
                module, ch, stride = seq, filters, stride * conv_stride
            elif sec.type == "maxpool":
                size = sec.get_int("size", 2, minimum=1)
                pool_stride = sec.get_int("stride", 2, minimum=1)
                if pool_stride == 1:
                    module = _MaxPoolS1(size)
                else:
                    module = nn.MaxPool2d(size, pool_stride, (size - 1) // 2)
                stride *= pool_stride
            elif sec.type == "upsample":
                factor = sec.get_int("stride", 2, minimum=1)
                module = nn.Upsample(scale_factor=factor, mode="nearest")
                if stride % factor:
                    raise CfgError(f"line {sec.line}: upsample below stride 1")
                stride //= factor
            elif sec.type == "route":
                layers = [ref(i) for i in sec.get_ints("layers")]
                if not layers:
                    raise CfgError(f"line {sec.line}: [route] needs layers=")
                if len({strides[j] for j in layers}) != 1:
                    raise CfgError(f"line {sec.line}: routed layers differ in stride")
                module = _Route(layers)
                ch, stride = sum(out_channels[j] for j in layers), strides[layers[0]]
            elif sec.type == "shortcut":
                source = ref(sec.get_int("from"))
                if out_channels[source] != ch:
                    raise CfgError(f"line {sec.line}: shortcut adds tensors of different depth")
                module = _Shortcut(source)
            elif sec.type == "yolo":
                anchors = sec.get_floats("anchors")
                mask = sec.get_ints("mask") or list(range(len(anchors) // 2))
                classes = sec.get_int("classes", 1)
                if classes != 1:
                    # a stock Darknet cfg says 80: it trained, and the runtime refused the model
                    raise CfgError(
                        f"line {sec.line}: classes={classes}: companion detects one class, helipad"
                    )
                if len(anchors) % 2 or any(not 0 <= 2 * m + 1 < len(anchors) for m in mask):
                    raise CfgError(f"line {sec.line}: mask refers past the anchors")
                pairs = [(anchors[2 * m], anchors[2 * m + 1]) for m in mask]
                if ch != len(mask) * (5 + classes):
                    need = len(mask) * (5 + classes)
                    raise CfgError(
                        f"line {sec.line}: the layer before [yolo] has {ch} filters; "
                        f"{len(mask)} anchors and {classes} classes need {need}"
                    )
                xy_scale = sec.get_float("scale_x_y", 1.0)
                if not 1.0 <= xy_scale <= 4.0:
                    raise CfgError(f"line {sec.line}: scale_x_y must be in [1, 4], got {xy_scale}")
                heads.append(YoloHead(index, stride, tuple(pairs), classes, xy_scale))
                module = nn.Identity()
            else:
                raise CfgError(f"line {sec.line}: unsupported section [{sec.type}]")
            self.layers.append(module)
            out_channels.append(ch)
            strides.append(stride)
        if not heads:
            raise CfgError("the cfg has no [yolo] layer")
        self.heads: list[YoloHead] = heads
        self.sections: list[Section] = sections[1:]
        """The cfg's layer sections, one per layer."""
        self.depths: list[int] = out_channels
        """Each layer's output depth (channels)."""
        self.types = [s.type for s in self.sections]
        self.routed: frozenset[int] = frozenset(
            {j for m in self.layers if isinstance(m, _Route) for j in m.layers}
            | {m.source for m in self.layers if isinstance(m, _Shortcut)}
        )
        """The layers whose outputs a route or shortcut reads."""

    def inputs_of(self, i: int) -> list[int]:
        """The layers layer `i` reads (-1: the image)."""
        module = self.layers[i]
        if isinstance(module, _Route):
            return list(module.layers)
        if isinstance(module, _Shortcut):
            return [i - 1, module.source]
        return [i - 1]

    @property
    def strides(self) -> list[int]:
        return [h.stride for h in self.heads]

    @property
    def anchors(self) -> list[tuple[tuple[float, float], ...]]:
        return [h.anchors for h in self.heads]

    def set_anchors(self, anchors: list[tuple[float, float]]) -> None:
        """Replaces the anchors (input pixels), sorted small to large, handing the largest to
        the coarsest head: the heads are taken in order of decreasing stride."""
        n = sum(len(h.anchors) for h in self.heads)
        if len(anchors) != n:
            raise ValueError(f"need {n} anchors, got {len(anchors)}")
        ordered = sorted(anchors, key=lambda a: a[0] * a[1])
        by_stride = sorted(range(len(self.heads)), key=lambda i: self.heads[i].stride)
        start = 0
        new = list(self.heads)
        for i in by_stride:
            k = len(self.heads[i].anchors)
            new[i] = dataclasses.replace(self.heads[i], anchors=tuple(ordered[start : start + k]))
            start += k
        self.heads = new

    def forward(self, x: torch.Tensor) -> list[torch.Tensor]:
        return self.run(x)[0]

    def run(
        self,
        x: torch.Tensor,
        *,
        start: int = 0,
        stop: int | None = None,
        outputs: dict[int, torch.Tensor] | None = None,
        record: Iterable[int] = (),
    ) -> tuple[list[torch.Tensor], dict[int, torch.Tensor]]:
        """Layers `start` up to `stop` (default: the last) on `x`, the input of layer `start`
        (the image, or layer `start - 1`'s output), with `outputs` holding the earlier layers'
        outputs that routes and shortcuts need. Returns the yolo-head tensors reached and the
        outputs kept: `outputs`' own, those later layers need, and those of `record` (for
        distillation, which compares a layer's output to another network's)."""
        kept = dict(outputs or {})
        wanted = self.routed | set(record)
        heads: list[torch.Tensor] = []
        for i in range(start, len(self.layers) if stop is None else stop):
            module = self.layers[i]
            if isinstance(module, _Route):
                parts = [kept[j] for j in module.layers]
                x = parts[0] if len(parts) == 1 else torch.cat(parts, 1)
            elif isinstance(module, _Shortcut):
                x = x + kept[module.source]
            elif self.types[i] == "yolo":
                # in the usual layout whatever the network's (training runs channels-last),
                # for the loss's views; a no-op, and no graph node, when it is already so
                heads.append(x.contiguous())
            else:
                x = module(x)
            if i in wanted:
                kept[i] = x
        return heads, kept


def build_model(cfg: str | Path, *, width: int | None = None, height: int | None = None) -> Darknet:
    """A network from a shipped cfg name, a cfg path, or cfg text (anything with a newline);
    `width` and `height` override the `[net]` input size."""
    text = str(cfg) if "\n" in str(cfg) else read_cfg(cfg)[1]
    sections = parse_cfg(text)
    if width is not None:
        sections[0].options["width"] = str(width)
    if height is not None:
        sections[0].options["height"] = str(height)
    model = Darknet(sections)
    if model.width % max(model.strides) or model.height % max(model.strides):
        raise CfgError(
            f"input {model.width}x{model.height} must be a multiple of the largest stride "
            f"{max(model.strides)}"
        )
    return model
