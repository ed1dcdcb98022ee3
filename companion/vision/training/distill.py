"""Distillation: train a cheaper network to reproduce an exported model's outputs.

`companion train --distill-from MODEL.onnx --cfg CHEAPER.cfg` trains the network of the cfg
on the teacher's outputs instead of the labels: its objectness and class as soft targets, its
boxes, as decoded, weighted by its objectness, and, where the cfg replaces a block of the teacher's
layers by another of the same output depth, that block's output (feature matching). The
teacher is the exported model itself (`import_onnx`: no checkpoint needed).

The two cfgs are aligned section by section (`map_layers`): a layer the student has
unchanged gets the teacher's weights; the unchanged layers before the first change are the
trunk, run once a step for both networks and frozen, so that a step costs the trunk's
forward pass and the cheap tail's backward pass. The student's new layers start at random
with a batch norm in the folded form (`import_onnx`), so the whole student trains frozen.

A student of the teacher copies its behaviour, its box map included (`input.box_map` of the
teacher's card), and its threshold is chosen again on validation data as in training.
"""

from __future__ import annotations

import difflib
from dataclasses import dataclass

import torch
from torch.nn import functional

from companion.vision.training.model import Darknet, Section, YoloHead

OBJECTNESS_GAIN = 10.0
"""Weight of the objectness term: it decides detections and false positives, and is small
(the teacher's own entropy is subtracted, so a perfect copy scores 0)."""
BOX_GAIN = 10.0
"""Weight of the box term: a tenth of a cell off is a tenth of a small pad's width."""
COPIED_LR_RATIO = 0.2
"""Learning-rate ratio of the layers copied from the teacher (they already fit) to the new."""


class DistillError(ValueError):
    """The student cannot learn from the teacher: other heads, or nothing in common."""


@dataclass(frozen=True, slots=True)
class LayerMap:
    """How a student's layers relate to its teacher's (layer indices of each network)."""

    copied: dict[int, int]
    """Teacher layer -> student layer with the same section (and so the same weights)."""
    matched: tuple[tuple[int, int], ...]
    """(teacher, student) layers whose outputs the feature loss compares: the last layer of
    each teacher block the student replaces and of its replacement, where both are
    convolutions of the same depth."""
    trunk: int
    """Layers 0 .. trunk - 1 are the same in both: computed once, and frozen."""

    def new_layers(self, n_student: int) -> list[int]:
        """The student's layers with no counterpart in the teacher."""
        mapped = set(self.copied.values())
        return [j for j in range(n_student) if j not in mapped]


def _key(section: Section) -> tuple[str, tuple[tuple[str, str], ...]]:
    # the section as the network sees it; line numbers and comments aside
    return section.type, tuple(sorted(section.options.items()))


def _same_shapes(a: torch.nn.Module, b: torch.nn.Module) -> bool:
    sa, sb = a.state_dict(), b.state_dict()
    return sa.keys() == sb.keys() and all(sa[k].shape == sb[k].shape for k in sa)


def map_layers(teacher: Darknet, student: Darknet) -> LayerMap:
    """Aligns two networks' cfg sections. A pair of layers is copied where the sections are
    the same (or, for routes and shortcuts, which have no weights, the same kind at the same
    place of a block of equal length, since their layer numbers move with an insertion) and
    what they read is a copied or matched pair too: a section that reads another layer than
    its counterpart, or weights of another shape, makes a new layer, not a wrong copy."""
    a, b = [_key(x) for x in teacher.sections], [_key(x) for x in student.sections]
    candidates: list[tuple[int, int]] = []
    matched: list[tuple[int, int]] = []
    ops = difflib.SequenceMatcher(a=a, b=b, autojunk=False).get_opcodes()
    for tag, i1, i2, j1, j2 in ops:
        if tag == "equal":
            candidates += [(i1 + k, j1 + k) for k in range(i2 - i1)]
        elif tag == "replace":
            if i2 - i1 == j2 - j1:
                candidates += [
                    (i1 + k, j1 + k)
                    for k in range(i2 - i1)
                    if teacher.types[i1 + k] == student.types[j1 + k]
                    and teacher.types[i1 + k] in ("route", "shortcut")
                ]
            if (
                teacher.types[i2 - 1] == student.types[j2 - 1] == "convolutional"
                and teacher.depths[i2 - 1] == student.depths[j2 - 1]
            ):
                matched.append((i2 - 1, j2 - 1))
    pairs = set(matched) | {(-1, -1)}
    copied: dict[int, int] = {}
    for i, j in sorted(candidates):
        ins_t, ins_s = teacher.inputs_of(i), student.inputs_of(j)
        if (
            len(ins_t) == len(ins_s)
            and all((x, y) in pairs for x, y in zip(ins_t, ins_s, strict=True))
            and _same_shapes(teacher.layers[i], student.layers[j])
        ):
            copied[i] = j
            pairs.add((i, j))
    if not copied:
        raise DistillError("the student's cfg shares no layer with the teacher's")
    # the trunk: the same first layers, up to the first head (whose output the loss needs)
    trunk = 0
    while (
        trunk < min(len(teacher.layers), len(student.layers))
        and copied.get(trunk) == trunk
        and teacher.types[trunk] != "yolo"
    ):
        trunk += 1
    return LayerMap(copied=copied, matched=tuple(matched), trunk=trunk)


def prepare_student(teacher: Darknet, student: Darknet, layer_map: LayerMap) -> list[int]:
    """Copies the teacher's anchors and its weights into the layers `layer_map` maps, gives
    the new layers' batch norms the folded form, freezes the trunk. Returns the new layers."""
    t_heads = [(h.stride, len(h.anchors), h.classes) for h in teacher.heads]
    s_heads = [(h.stride, len(h.anchors), h.classes) for h in student.heads]
    if t_heads != s_heads:
        raise DistillError(
            f"the student's heads (stride, anchors, classes) {s_heads} are not the teacher's "
            f"{t_heads}"
        )
    if (student.width, student.height) != (teacher.width, teacher.height):
        raise DistillError(
            f"the student's input {student.width}x{student.height} is not the teacher's "
            f"{teacher.width}x{teacher.height}"
        )
    student.set_anchors([a for h in teacher.heads for a in h.anchors])
    with torch.no_grad():
        for i, j in layer_map.copied.items():
            student.layers[j].load_state_dict(teacher.layers[i].state_dict())
        new = layer_map.new_layers(len(student.layers))
        for j in new:
            bn = getattr(student.layers[j], "bn", None)
            if isinstance(bn, torch.nn.BatchNorm2d):
                # the folded form: y = x + bias (scale 1, mean 0, variance 1 - eps)
                assert bn.running_mean is not None and bn.running_var is not None
                bn.weight.fill_(1.0)
                bn.bias.zero_()
                bn.running_mean.zero_()
                bn.running_var.fill_(1.0 - bn.eps)
        for j in range(layer_map.trunk):
            for p in student.layers[j].parameters():
                p.requires_grad_(False)
    return new


def distill_loss(
    student_heads: list[torch.Tensor],
    teacher_heads: list[torch.Tensor],
    features: list[tuple[torch.Tensor, torch.Tensor]],
    heads: list[YoloHead],
) -> tuple[torch.Tensor, torch.Tensor]:
    """The loss of the student's raw head tensors against the teacher's (`heads`: the
    teacher's, for their anchors and `xy_scale`), plus the feature term over (student,
    teacher) outputs. Returns (total, (box, objectness and class, feature) detached).

    Boxes are compared as the detector decodes them (the centre's offset in cells, the log
    of the size), weighted by the teacher's objectness: only where it sees a pad do its boxes
    mean anything, and a logit's difference where the sigmoid is flat means nothing. The
    objectness and class terms are cross-entropies less the teacher's own: a perfect copy
    scores 0 on every term."""
    device = student_heads[0].device  # the sums start there (stacked below: one device)
    box = torch.zeros((), device=device)
    obj = torch.zeros((), device=device)
    for s, t, head in zip(student_heads, teacher_heads, heads, strict=True):
        n = len(head.anchors)
        b, c, h, w = t.shape
        s5, t5 = s.float().view(b, n, c // n, h, w), t.float().view(b, n, c // n, h, w)
        p = torch.sigmoid(t5[:, :, 4])
        # at least 1: where the teacher sees no pad at all, its boxes and classes hardly count
        norm = p.sum().clamp(min=1.0)
        obj = obj + OBJECTNESS_GAIN * (
            functional.binary_cross_entropy_with_logits(s5[:, :, 4], p)
            - functional.binary_cross_entropy_with_logits(t5[:, :, 4], p)
        )
        if c // n > 5:
            q = torch.sigmoid(t5[:, :, 5:])
            cls = functional.binary_cross_entropy_with_logits(s5[:, :, 5:], q, reduction="none")
            cls = cls - functional.binary_cross_entropy_with_logits(
                t5[:, :, 5:], q, reduction="none"
            )
            obj = obj + (p * cls.sum(2)).sum() / norm
        dxy = head.xy_scale * (torch.sigmoid(s5[:, :, :2]) - torch.sigmoid(t5[:, :, :2]))
        dwh = s5[:, :, 2:4] - t5[:, :, 2:4]
        err = (dxy**2).sum(2) + (dwh**2).sum(2)
        box = box + BOX_GAIN * (p * err).sum() / norm
    feat = torch.zeros((), device=device)
    for s, t in features:
        feat = feat + ((s.float() - t.float()) ** 2).mean() / (t.float().var() + 1e-6)
    total = box + obj + feat
    return total, torch.stack([box, obj, feat]).detach()


class Distiller:
    """One step's forward passes: the trunk once, the teacher's tail, the student's tail."""

    def __init__(self, teacher: Darknet, student: Darknet, layer_map: LayerMap) -> None:
        self.teacher = teacher.eval()
        for p in self.teacher.parameters():
            p.requires_grad_(False)
        self.student = student
        self.map = layer_map

    def loss(self, x: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """The distillation loss on a batch of network inputs."""
        k = self.map.trunk
        t_rec = [i for i, _ in self.map.matched]
        s_rec = [j for _, j in self.map.matched]
        with torch.no_grad():
            if k:
                needed = (self.teacher.routed | self.student.routed | {k - 1}) & set(range(k))
                _, base = self.teacher.run(x, stop=k, record=needed)
                x_tail = base[k - 1]
            else:
                base, x_tail = {}, x
            t_heads, t_out = self.teacher.run(x_tail, start=k, outputs=base, record=t_rec)
        # the trunk's outputs are the same layers in both networks
        s_heads, s_out = self.student.run(x_tail, start=k, outputs=base, record=s_rec)
        feats = [(s_out[j], t_out[i]) for i, j in self.map.matched]
        return distill_loss(s_heads, t_heads, feats, self.teacher.heads)
