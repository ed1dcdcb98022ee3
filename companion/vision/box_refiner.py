"""A second stage that tightens the detector's boxes: a small CNN on a crop around each box.

The detector sees a 640x480 frame at 0.45 of its size and places box edges on its grid; a pad
20 px across in its input is 44 px in the frame. `BoxRefiner` cuts a square around each box
from the source image itself (`context` times the box's longer side, resampled to
`size_px` x `size_px`), and a network trained on exact synthetic labels and the real labelled
images predicts how far each of the box's four edges is from the pad's, in units of the box's
longer side. `HelipadDetector` runs it on its detections when its model card names one
(`box_refiner` in the card; `refine_boxes=False` turns it off).

A refiner may also verify: a second output, the probability that the box holds a pad, trained
on crops of the pads and of the detector's false candidates on pad-free training frames. Then
the detector scores each candidate `verified_score(network score, probability)`, the geometric
mean, and keeps those at its threshold: a candidate the network scores low but the verifier
is sure of can pass, one it scores high on a pad-like texture is dropped.

The contract with the exported refiner (format `companion-box-refiner/1`, a JSON card beside
the ONNX file with the same stem):

- input `input.name`, float32 `Nx3xSxS` (any N), RGB, values scaled by `input.scale`
  (1/255): the crop of `crop_box`, padded with `input.pad` (114) where it leaves the image;
- output `output.name`, float32 `Nx4`: the offsets `(dx1, dy1, dx2, dy2)` of the true box's
  edges from the given box's, divided by the given box's longer side;
- `verifier` (optional; absent or null: it does not verify): `verifier.output` names a
  float32 output `N` (or `Nx1`) of probabilities in [0, 1] that the box holds a pad;
- `max_box_side_px`: boxes with a longer side above it (source pixels of a frame of at most
  640 px a side, as the validation frames; a larger frame scales it by `frame_scale`) are left
  as they are,
  where the refiner did worse than the detector on validation (absent or null: no limit; 0:
  it refines no box). The verifier scores every box.
- `passes` (optional, 1 to 8, default 1): how many times a box is refined, each pass on a crop
  around the box the last one gave (a box far off gives a crop off-centre, at the wrong
  scale; the next crop is centred nearer the pad, at its scale); the probability is always
  the given box's, from the first pass. Where the refiner verifies, the detector runs the
  further passes only on the detections its threshold keeps.

Boxes are in OpenCV's pixel convention (the centre of the top-left pixel is (0, 0)), as the
synthetic labels are; refined boxes are clipped to `[-0.5, width - 0.5] x [-0.5, height - 0.5]`.

Errors are the detector's (`companion.vision.detector`): `ModelNotFoundError`,
`ModelCardError`, `ModelLoadError`, `InferenceError`.
"""

from __future__ import annotations

import filecmp
import logging
import math
from collections.abc import Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import cv2
import numpy as np
import numpy.typing as npt

from companion.files import copy_atomically
from companion.vision.detector import (
    InferenceError,
    ModelCardError,
    ModelLoadError,
    ModelNotFoundError,
    card_path_for,
    open_session,
    read_card_json,
    verified_score,
)

log = logging.getLogger(__name__)

__all__ = [
    "REFINER_FORMAT",
    "BoxRefiner",
    "BoxRefinerCard",
    "apply_offsets",
    "copy_named_refiner",
    "crop_box",
    "edge_offsets",
    "verified_score",
]

FloatArray = npt.NDArray[np.float64]
Float32Array = npt.NDArray[np.float32]
UInt8Array = npt.NDArray[np.uint8]

REFINER_FORMAT = "companion-box-refiner/1"
# A box's longer side is taken as at least this (px), so that a degenerate box still
# gives a crop of some context and finite offsets.
MIN_SIDE_PX = 4.0


@dataclass(frozen=True, slots=True)
class BoxRefinerCard:
    """What the runtime needs to know about an exported box refiner (see the module doc)."""

    input_name: str
    size_px: int
    context: float
    scale: float
    pad: int
    output_name: str
    max_box_side_px: float | None
    verifier_output: str | None = None
    """The output of pad probabilities (None: the refiner does not verify)."""
    passes: int = 1
    """How many times a box is refined: each pass crops around the box the last one gave."""
    raw: dict[str, Any] = field(default_factory=dict, compare=False, repr=False)

    @classmethod
    def from_dict(cls, data: Any, path: Path | None = None) -> BoxRefinerCard:
        """Validates a parsed card; raises `ModelCardError` naming the bad key."""
        if not isinstance(data, Mapping):
            raise ModelCardError(path, "a box refiner card must be a JSON object")
        try:
            fmt = data.get("format")
            if fmt != REFINER_FORMAT:
                raise ValueError(f"format must be {REFINER_FORMAT!r}, got {fmt!r}")
            inp, out = data.get("input"), data.get("output")
            if not isinstance(inp, Mapping):
                raise ValueError("input: must be an object")
            if not isinstance(out, Mapping):
                raise ValueError("output: must be an object")
            name, out_name = inp.get("name"), out.get("name")
            if not isinstance(name, str) or not name:
                raise ValueError(f"input.name: must be a non-empty string, got {name!r}")
            if not isinstance(out_name, str) or not out_name:
                raise ValueError(f"output.name: must be a non-empty string, got {out_name!r}")
            size = inp.get("size_px")
            if not isinstance(size, int) or isinstance(size, bool) or not 8 <= size <= 1024:
                raise ValueError(f"input.size_px: must be an integer 8..1024, got {size!r}")
            context = _positive(inp.get("context"), "input.context")
            if context < 1.0:
                raise ValueError(f"input.context: must be >= 1 (the box fits), got {context}")
            scale = _positive(inp.get("scale", 1.0 / 255.0), "input.scale")
            pad = inp.get("pad", 114)
            if not isinstance(pad, int) or isinstance(pad, bool) or not 0 <= pad <= 255:
                raise ValueError(f"input.pad: must be an integer 0..255, got {pad!r}")
            limit = data.get("max_box_side_px")
            max_side = None if limit is None else _non_negative(limit, "max_box_side_px")
            verifier = data.get("verifier")
            verifier_output = None
            if verifier is not None:
                if not isinstance(verifier, Mapping):
                    raise ValueError("verifier: must be an object or null")
                verifier_output = verifier.get("output")
                if not isinstance(verifier_output, str) or not verifier_output:
                    raise ValueError(
                        f"verifier.output: must be a non-empty string, got {verifier_output!r}"
                    )
                if verifier_output == out_name:
                    raise ValueError(f"verifier.output: must differ from output.name {out_name!r}")
            passes = data.get("passes", 1)
            if not isinstance(passes, int) or isinstance(passes, bool) or not 1 <= passes <= 8:
                raise ValueError(f"passes: must be an integer 1..8, got {passes!r}")
        except ValueError as exc:
            raise ModelCardError(path, str(exc)) from exc
        return cls(
            name,
            size,
            context,
            scale,
            pad,
            out_name,
            max_side,
            verifier_output,
            passes,
            dict(data),
        )

    @classmethod
    def load(cls, path: Path | str) -> BoxRefinerCard:
        """Reads a card from a JSON file; `ModelNotFoundError` or `ModelCardError` if bad."""
        return cls.from_dict(read_card_json(path, "box refiner card"), Path(path))


def _number(value: Any, key: str) -> float:
    if isinstance(value, bool) or not isinstance(value, int | float) or not math.isfinite(value):
        raise ValueError(f"{key}: must be a finite number, got {value!r}")
    return float(value)


def _positive(value: Any, key: str) -> float:
    if not _number(value, key) > 0:
        raise ValueError(f"{key}: must be > 0, got {value!r}")
    return float(value)


def _non_negative(value: Any, key: str) -> float:
    if not _number(value, key) >= 0:
        raise ValueError(f"{key}: must be >= 0, got {value!r}")
    return float(value)


def _longer_sides(boxes: FloatArray) -> FloatArray:
    sides = np.maximum(boxes[:, 2] - boxes[:, 0], boxes[:, 3] - boxes[:, 1])
    return np.asarray(np.maximum(sides, MIN_SIDE_PX), dtype=np.float64)


def crop_box(
    image_bgr: UInt8Array, box: npt.ArrayLike, size_px: int, context: float, pad: int = 114
) -> UInt8Array:
    """The `size_px` x `size_px` crop centred on `box` (x1, y1, x2, y2; source pixels) that
    spans `context` times its longer side, padded with `pad` outside the image.

    The map is `u = s * (x - cx) + (size_px - 1) / 2` with `s = size_px / side`, pixel
    centres to pixel centres, so the box's centre lands on the crop's. Where the crop shrinks
    the image more than twice, its region is first halved with `cv2.INTER_AREA` (2x2 means)
    until it does not, so that the bilinear resampling does not alias. That region is made
    whole blocks of 2**n pixels by padding it with `pad` past the image's right and bottom
    edges, so every image pixel the crop spans is in it (training cuts its crops with this
    function too)."""
    if not (isinstance(size_px, int | np.integer) and size_px >= 1):
        raise ValueError(f"size_px must be an integer >= 1, got {size_px!r}")
    if not (math.isfinite(context) and context > 0):
        raise ValueError(f"context must be a finite number > 0, got {context!r}")
    b = np.asarray(box, dtype=np.float64).reshape(4)
    if not np.all(np.isfinite(b)):
        raise ValueError(f"box must be finite, got {b.tolist()}")
    cx, cy = (b[0] + b[2]) / 2.0, (b[1] + b[3]) / 2.0
    side = float(_longer_sides(b[None])[0]) * context
    s = size_px / side
    src: npt.NDArray[Any] = image_bgr
    s_x = s_y = s
    if s < 0.5:
        # Halve the region first, n times with INTER_AREA (2x2 means: OpenCV's fast path;
        # one fractional shrink took 1 ms here), leaving the warp a scale in (0.5, 1].
        h, w = image_bgr.shape[:2]
        # at most blocks of twice the image: past that the image is under a crop pixel
        # either way (a box side of 1e7 px asked for 206 GB)
        n = min(math.floor(math.log2(1.0 / s)), math.ceil(math.log2(max(w, h))) + 1)
        k = 2**n
        x0 = max(0, math.floor(cx - side / 2) - k)
        y0 = max(0, math.floor(cy - side / 2) - k)
        # whole blocks from (x0, y0); the margin of k covers what the floor cuts off
        x1 = x0 + (math.ceil(cx + side / 2) + k - x0) // k * k
        y1 = y0 + (math.ceil(cy + side / 2) + k - y0) // k * k
        # past the image only the block across its edge is needed: the warp gives `pad`
        # beyond the region as well (a huge box would otherwise pad a huge region)
        x1 = min(x1, x0 + -((x0 - w) // k) * k)
        y1 = min(y1, y0 + -((y0 - h) // k) * k)
        if min(x1, w) > x0 and min(y1, h) > y0:
            # the part of the last block past the image's edge is filled with `pad`, as the
            # warp fills what lies outside (cutting to whole blocks inside the image lost up
            # to k - 1 of its last columns and rows)
            right, bottom = max(0, x1 - w), max(0, y1 - h)
            src = image_bgr[y0 : y1 - bottom, x0 : x1 - right]
            if right or bottom:
                src = cv2.copyMakeBorder(
                    src, 0, bottom, 0, right, cv2.BORDER_CONSTANT, value=(pad, pad, pad)
                )
            for _ in range(n):
                half = (src.shape[1] // 2, src.shape[0] // 2)
                src = cv2.resize(src, half, interpolation=cv2.INTER_AREA)
            # pixel centre x of the image is (x - x0 + 0.5) / k - 0.5 in the shrunk region
            cx, cy = (cx - x0 + 0.5) / k - 0.5, (cy - y0 + 0.5) / k - 0.5
            s_x = s_y = s * k
    c = (size_px - 1) / 2.0
    m = np.array([[s_x, 0.0, c - s_x * cx], [0.0, s_y, c - s_y * cy]], dtype=np.float64)
    out = cv2.warpAffine(
        src,
        m,
        (size_px, size_px),
        flags=cv2.INTER_LINEAR,
        borderMode=cv2.BORDER_CONSTANT,
        borderValue=(pad, pad, pad),
    )
    return np.asarray(out, dtype=np.uint8)


def edge_offsets(boxes: npt.ArrayLike, targets: npt.ArrayLike) -> FloatArray:
    """The refiner's training target: `targets - boxes` (N, 4), divided by each box's longer
    side (at least `MIN_SIDE_PX`). `apply_offsets` inverts it."""
    b = np.asarray(boxes, dtype=np.float64).reshape(-1, 4)
    t = np.asarray(targets, dtype=np.float64).reshape(-1, 4)
    return np.asarray((t - b) / _longer_sides(b)[:, None], dtype=np.float64)


def apply_offsets(boxes: npt.ArrayLike, offsets: npt.ArrayLike) -> FloatArray:
    """Boxes (N, 4) moved by the refiner's offsets (N, 4), in units of their longer sides."""
    b = np.asarray(boxes, dtype=np.float64).reshape(-1, 4)
    o = np.asarray(offsets, dtype=np.float64).reshape(-1, 4)
    return np.asarray(b + o * _longer_sides(b)[:, None], dtype=np.float64)


def crop_batch(image_bgr: UInt8Array, boxes: FloatArray, card: BoxRefinerCard) -> Float32Array:
    """The network input for `boxes` of one image: (N, 3, S, S) float32 RGB, scaled."""
    crops = np.stack([crop_box(image_bgr, b, card.size_px, card.context, card.pad) for b in boxes])
    rgb = crops[..., ::-1].transpose(0, 3, 1, 2).astype(np.float32)
    return np.ascontiguousarray(rgb * np.float32(card.scale))


def copy_named_refiner(src_card: Path | str, dst_card: Path | str) -> Path | None:
    """Where the detector card `src_card` names a box refiner, copies it (model and card)
    into the folder of `dst_card`, the detector's copy, which names it by file name; returns
    the copied model's path (None where the card names none)."""
    src, dst = Path(src_card), Path(dst_card)
    data = read_card_json(src, "model card")
    named = data.get("box_refiner") if isinstance(data, Mapping) else None
    name = named.get("model") if isinstance(named, Mapping) else None
    if not isinstance(name, str):
        return None
    model, target = src.parent / name, dst.parent / name
    if model.resolve() != target.resolve():
        pairs = ((model, target), (card_path_for(model), card_path_for(target)))
        for a, _ in pairs:
            if not a.is_file():
                raise ModelNotFoundError(a, "box refiner named by the card")
        if target.is_file() and not filecmp.cmp(model, target, shallow=False):
            # another detector's card in that folder may name it: said, not refused, since
            # exporting again after linking a new refiner means to replace it
            log.warning(
                "%s: replaced by %s, the refiner %s names (a detector there whose card names "
                "it now runs this one)",
                target,
                model,
                src,
            )
        target.parent.mkdir(parents=True, exist_ok=True)
        for a, b in pairs:
            copy_atomically(a, b)
    return target


def frame_scale(width_px: int, height_px: int) -> float:
    """How much longer a frame's longer side is than 640 px (1 up to 640): the box-size limit
    was chosen on validation frames of at most 640 px a side (640x480, 640x360, 600x400,
    640x640, 480x640), and is for the pad's size relative to the frame (both networks see
    resampled images), so a 4000x3000 frame's pads may be 6.25 times larger."""
    return max(1.0, width_px / 640.0, height_px / 640.0)


class BoxRefiner:
    """Runs an exported box refiner with onnxruntime (the card beside the model, or
    `card_path`); `threads` as for `HelipadDetector`."""

    def __init__(
        self, model_path: Path | str, *, card_path: Path | str | None = None, threads: int = 1
    ) -> None:
        path = Path(model_path)
        if not path.is_file():
            raise ModelNotFoundError(path, "box refiner ONNX model")
        if threads < 1:
            raise ValueError(f"threads must be >= 1, got {threads}")
        self.card = BoxRefinerCard.load(card_path_for(path) if card_path is None else card_path)
        self.model_path = path
        self._session = open_session(path, threads)
        inputs = {i.name: i for i in self._session.get_inputs()}
        if self.card.input_name not in inputs:
            raise ModelLoadError(
                f"{path}: no input {self.card.input_name!r} (it has {sorted(inputs)})"
            )
        shape = list(inputs[self.card.input_name].shape)
        s = self.card.size_px
        if len(shape) != 4 or any(
            isinstance(d, int) and d != e for d, e in zip(shape[1:], [3, s, s], strict=True)
        ):
            raise ModelLoadError(f"{path}: input shape {shape} is not Nx3x{s}x{s}")
        outputs = {o.name for o in self._session.get_outputs()}
        self._outputs = [self.card.output_name]
        if self.card.verifier_output is not None:
            self._outputs.append(self.card.verifier_output)
        missing = [o for o in self._outputs if o not in outputs]
        if missing:
            raise ModelLoadError(f"{path}: no output {missing[0]!r} (it has {sorted(outputs)})")

    @property
    def verifies(self) -> bool:
        """Whether the refiner also gives each box a pad probability (its card's `verifier`)."""
        return self.card.verifier_output is not None

    def run(self, image_bgr: UInt8Array, boxes: npt.ArrayLike) -> tuple[FloatArray, FloatArray]:
        """The network's edge offsets (N, 4) and pad probabilities (N,; NaN where the
        refiner does not verify) for `boxes` of a BGR uint8 image, every box; `ValueError`
        for a box that is not finite."""
        session = self._session  # a `close()` from another thread lets this call finish
        if session is None:
            raise RuntimeError("BoxRefiner is closed")
        b = np.asarray(boxes, dtype=np.float64).reshape(-1, 4)
        if not np.all(np.isfinite(b)):
            raise ValueError(f"boxes must be finite, got {b[~np.isfinite(b).all(axis=1)][0]}")
        if not len(b):
            return np.zeros((0, 4)), np.zeros(0)
        blob = crop_batch(image_bgr, b, self.card)
        try:
            out = session.run(self._outputs, {self.card.input_name: blob})
        except Exception as exc:  # onnxruntime raises its own untyped errors
            raise InferenceError(f"onnxruntime failed on the box refiner: {exc}") from exc
        o = np.asarray(out[0], dtype=np.float64)
        if o.shape != (len(b), 4):
            raise InferenceError(f"box refiner output has shape {o.shape}, not ({len(b)}, 4)")
        if len(out) == 1:
            return o, np.full(len(b), np.nan)
        p = np.asarray(out[1], dtype=np.float64)
        if p.shape not in ((len(b),), (len(b), 1)):
            raise InferenceError(f"verifier output has shape {p.shape}, not ({len(b)},)")
        p = p.reshape(-1)
        if not np.all((p >= 0.0) & (p <= 1.0)):  # NaN fails too
            raise InferenceError("verifier output is not a probability in [0, 1]")
        return o, p

    def offsets(self, image_bgr: UInt8Array, boxes: npt.ArrayLike) -> FloatArray:
        """The network's edge offsets (N, 4) for `boxes` of a BGR uint8 image, every box."""
        return self.run(image_bgr, boxes)[0]

    def refine(
        self, image_bgr: UInt8Array, boxes: npt.ArrayLike, *, passes: int | None = None
    ) -> FloatArray:
        """`boxes` (N, 4; source pixels) of a BGR uint8 image, tightened `passes` times (the
        card's `passes` where None), clipped to the image; boxes longer than the card's
        `max_box_side_px` come back as they were. `ValueError` for a box that is not finite."""
        return self.refine_and_verify(image_bgr, boxes, passes=passes)[0]

    def refine_and_verify(
        self, image_bgr: UInt8Array, boxes: npt.ArrayLike, *, passes: int | None = None
    ) -> tuple[FloatArray, FloatArray]:
        """`refine`'s boxes and the pad probability of each given box (NaN where the
        refiner does not verify): the probabilities and the first pass from one run of the
        network, each further pass another run on the boxes it moves."""
        n = self.card.passes if passes is None else passes
        if n < 1:
            raise ValueError(f"passes must be >= 1, got {n}")
        out = np.asarray(boxes, dtype=np.float64).reshape(-1, 4).copy()
        if not len(out):
            return out, np.zeros(0)
        offsets, probs = self.run(image_bgr, out)  # the given boxes' probabilities
        h, w = image_bgr.shape[:2]
        upper = np.array([w, h, w, h], dtype=np.float64) - 0.5
        limit = self.card.max_box_side_px
        if limit is not None:
            limit *= frame_scale(w, h)
        for k in range(n):
            idx = np.flatnonzero(
                np.ones(len(out), bool) if limit is None else _longer_sides(out) <= limit
            )
            if not len(idx):
                break
            step = offsets[idx] if k == 0 else self.run(image_bgr, out[idx])[0]
            moved = np.clip(apply_offsets(out[idx], step), -0.5, upper)
            # a box the network collapsed (nothing in it forbids that) keeps the old one
            ok = (moved[:, 2] > moved[:, 0]) & (moved[:, 3] > moved[:, 1])
            out[idx[ok]] = moved[ok]
        return out, probs

    def close(self) -> None:
        """Releases the session; later calls raise `RuntimeError`."""
        self._session = None

    def __repr__(self) -> str:
        return f"BoxRefiner({str(self.model_path)!r}, size={self.card.size_px})"
