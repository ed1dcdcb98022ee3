"""The YOLO loss: CIoU on the boxes, BCE on objectness (IoU-aware target) and class.

Targets are assigned as in YOLOv3 to the grid cell holding the box centre, for every anchor
(of any head) whose width and height are within a factor `anchor_t` of the box's, and always
for the best-fitting anchor. On heads with `xy_scale` >= 2 (Darknet's `scale_x_y`), whose
cells reach half a cell past their edges, the two neighbouring cells nearest the centre are
assigned too, as YOLOv5 does: three times the positives, for faster and steadier training.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import torch
from torch import nn

from companion.vision.training.model import YoloHead


@dataclass(frozen=True, slots=True)
class LossWeights:
    """Gains of the loss terms and the per-head objectness balance (by stride)."""

    box: float = 0.05
    obj: float = 1.0
    cls: float = 0.5
    anchor_t: float = 4.0
    iou_ratio: float = 0.7
    balance: tuple[tuple[int, float], ...] = ((8, 4.0), (16, 1.0), (32, 0.4))

    def __post_init__(self) -> None:
        # outside [0, 1] the objectness targets leave [0, 1]: BCE trains towards nonsense
        if not 0.0 <= self.iou_ratio <= 1.0:
            raise ValueError(f"iou_ratio must be in [0, 1], got {self.iou_ratio}")


def bbox_ciou(a: torch.Tensor, b: torch.Tensor, eps: float = 1e-7) -> torch.Tensor:
    """Complete IoU of boxes (N, 4) given as (cx, cy, w, h)."""
    a1, a2 = a[:, :2] - a[:, 2:] / 2, a[:, :2] + a[:, 2:] / 2
    b1, b2 = b[:, :2] - b[:, 2:] / 2, b[:, :2] + b[:, 2:] / 2
    inter = (torch.min(a2, b2) - torch.max(a1, b1)).clamp(min=0).prod(1)
    union = a[:, 2] * a[:, 3] + b[:, 2] * b[:, 3] - inter + eps
    iou = inter / union
    cw = torch.max(a2, b2) - torch.min(a1, b1)
    c2 = (cw**2).sum(1) + eps
    rho2 = ((a[:, :2] - b[:, :2]) ** 2).sum(1)
    v = (4 / math.pi**2) * (
        torch.atan(b[:, 2] / (b[:, 3] + eps)) - torch.atan(a[:, 2] / (a[:, 3] + eps))
    ) ** 2
    with torch.no_grad():
        alpha = v / (v - iou + (1 + eps))
    return iou - (rho2 / c2 + v * alpha)


class YoloLoss(nn.Module):
    """Loss of the raw head outputs against targets (T, 6) = (image, class, cx, cy, w, h) in
    input pixels. Returns (total, (box, obj, cls) detached)."""

    def __init__(self, heads: list[YoloHead], weights: LossWeights | None = None) -> None:
        super().__init__()
        self.heads = heads
        self.w = weights or LossWeights()
        self.bce = nn.BCEWithLogitsLoss()
        balance = dict(self.w.balance)
        self.balance = [balance.get(h.stride, 1.0) for h in heads]

    def forward(
        self, outputs: list[torch.Tensor], targets: torch.Tensor
    ) -> tuple[torch.Tensor, torch.Tensor]:
        device = outputs[0].device
        lbox = torch.zeros((), device=device)
        lobj = torch.zeros((), device=device)
        lcls = torch.zeros((), device=device)
        all_anchors = torch.tensor(
            [a for h in self.heads for a in h.anchors], dtype=torch.float32, device=device
        )
        head_of = torch.tensor(
            [i for i, h in enumerate(self.heads) for _ in h.anchors], device=device
        )
        slot_of = torch.tensor([j for h in self.heads for j in range(len(h.anchors))])
        # which (target, anchor) pairs are positives
        if len(targets):
            wh = targets[:, 4:6]
            ratio = wh[:, None, :] / all_anchors[None, :, :]
            worst = torch.max(ratio, 1 / ratio).max(dim=2).values  # (T, A)
            positive = worst < self.w.anchor_t
            positive[torch.arange(len(targets), device=device), worst.argmin(dim=1)] = True
        else:
            positive = torch.zeros((0, len(all_anchors)), dtype=torch.bool, device=device)
        n_pos = 0
        for hi, (out, head) in enumerate(zip(outputs, self.heads, strict=True)):
            b, _, hs, ws = out.shape
            a = len(head.anchors)
            p = out.view(b, a, -1, hs, ws).permute(0, 1, 3, 4, 2)  # (B, A, H, W, 5+C)
            tobj = torch.zeros(p.shape[:4], device=device)
            t_idx, anc_global = torch.nonzero(positive & (head_of[None, :] == hi), as_tuple=True)
            if len(t_idx):
                tg = targets[t_idx]
                slot = slot_of.to(device)[anc_global]
                limit = torch.tensor([ws, hs], device=device)
                gxy = tg[:, 2:4] / head.stride
                # clamped first, so that a centre on the far edge is still in its own cell
                cells = torch.minimum(gxy.long().clamp(min=0), limit - 1)
                if head.xy_scale >= 2.0:
                    # A cell reaches half a cell past its edges: the two neighbours nearest
                    # the centre may predict the box too (YOLOv5's assignment).
                    frac = gxy - cells.float()
                    near = [
                        (torch.tensor([-1, 0]), (frac[:, 0] < 0.5) & (cells[:, 0] > 0)),
                        (torch.tensor([0, -1]), (frac[:, 1] < 0.5) & (cells[:, 1] > 0)),
                        (torch.tensor([1, 0]), (frac[:, 0] >= 0.5) & (cells[:, 0] < limit[0] - 1)),
                        (torch.tensor([0, 1]), (frac[:, 1] >= 0.5) & (cells[:, 1] < limit[1] - 1)),
                    ]
                    extra = [(tg[m], slot[m], cells[m] + off.to(device)) for off, m in near]
                    tg = torch.cat([tg] + [e[0] for e in extra])
                    slot = torch.cat([slot] + [e[1] for e in extra])
                    cells = torch.cat([cells] + [e[2] for e in extra])
                img = tg[:, 0].long()
                gi, gj = cells[:, 0], cells[:, 1]
                ps = p[img, slot, gj, gi]
                anc = torch.tensor(head.anchors, dtype=torch.float32, device=device)[slot]
                shift = (head.xy_scale - 1.0) / 2.0
                pxy = head.xy_scale * torch.sigmoid(ps[:, :2]) - shift + torch.stack((gi, gj), 1)
                pwh = torch.exp(ps[:, 2:4].clamp(max=6.0)) * anc
                pbox = torch.cat((pxy * head.stride, pwh), 1)
                ciou = bbox_ciou(pbox, tg[:, 2:6])
                lbox = lbox + (1.0 - ciou).mean()
                r = self.w.iou_ratio
                tobj[img, slot, gj, gi] = (1.0 - r) + r * ciou.detach().clamp(0)
                cls_t = torch.zeros_like(ps[:, 5:])
                cls_t[torch.arange(len(tg), device=device), tg[:, 1].long()] = 1.0
                lcls = lcls + self.bce(ps[:, 5:], cls_t)
                n_pos += len(tg)
            lobj = lobj + self.balance[hi] * self.bce(p[..., 4], tobj)
        total = self.w.box * lbox + self.w.obj * lobj + self.w.cls * lcls
        return total, torch.stack((lbox, lobj, lcls)).detach()
