"""The helipad detector: a three-head tiny YOLO in ONNX, run with onnxruntime.

`HelipadDetector` is the one adapter around onnxruntime. It loads an ONNX model and its model
card (the JSON file beside it with the same stem; by default the pair shipped in
`companion/vision/models/`), letterboxes any BGR image to the model's input, runs it, decodes
the raw YOLO heads, applies non-maximum suppression and returns `Detection`s in the input
image's pixels, best first::

    from companion.vision.detector import HelipadDetector
    det = HelipadDetector()                  # the shipped model
    dets = det.detect(image_bgr)             # list of Detection, best first
    dets[0].bbox                             # (x1, y1, x2, y2) in input pixels
    dets[0].score

The contract with the exported model (format `companion-yolo/1`), read from the card, never
assumed:

- input `card.input.name`, float32 `1x3xHxW`, RGB, values scaled by `scale` (1/255), the
  image letterboxed: resized with its aspect kept (`cv2.INTER_AREA` in training; here the
  card's `input.resize`, the resize its thresholds were chosen at, bilinear where it has
  none: see `letterbox`), centred, padded with `letterbox_pad` (114) on every channel;
- one output per head, `(1, A*(5+C), Hs, Ws)`, anchor-major, each anchor's channels
  `[tx, ty, tw, th, obj, cls_0 .. cls_{C-1}]`; decoded as YOLOv3 does, with Darknet's
  `scale_x_y` (the head's `xy_scale`, 1 when the card omits it):
  `bx = (xy_scale * sigmoid(tx) - (xy_scale - 1) / 2 + gx) * stride` (and `by` alike),
  `bw = exp(tw) * anchor_w`, `bh = exp(th) * anchor_h` (anchors in letterboxed pixels),
  `score = sigmoid(obj) * sigmoid(cls)`.

Boxes are in OpenCV's pixel convention (the centre of the top-left pixel is (0, 0)), the
convention of `companion.sim.scene`'s exact labels, of `CameraModel` and of `localize`. They
come back through the inverse of the letterbox's map that the model was trained with, which
its card names in `input.box_map`:

- `"pixel_centres"`: `cv2.resize` by `s` maps x to `(x + 0.5) * s - 0.5`, so a box moves with
  the pixels under it; training has mapped its labels so since 8bcd5fd
  (`companion.vision.training.data`), and `export_onnx` writes it;
- `"scaled"`, the default for cards without the key: x to `x * s`, as training mapped its
  labels before; its flips and quarter turns also put labels a pixel off, and the network
  learnt the mean of that. The shipped model was trained so: with `"pixel_centres"` its
  held-out boxes moved a third of a pixel further from the labels (synthetic median IoU
  0.877 -> 0.869).

They are clipped to the image: `[-0.5, width - 0.5] x [-0.5, height - 0.5]` with
`"pixel_centres"` (its pixels' extent), `[0, width] x [0, height]` with `"scaled"`, as before.

Where the card names a box refiner (`box_refiner.model`, a file beside the card), `detect`
tightens each detection's box with it (`companion.vision.box_refiner`: a small network on a crop
of the source image around the box), and of refined boxes that overlap by more than
`REFINED_NMS_IOU` (copies of one pad) keeps the best; `refine_boxes=False` gives the
network's boxes. Where that refiner also verifies, a detection's score is `verified_score` of
the network's score and the verifier's pad probability (their geometric mean), and the card's
`operating_threshold` is for those scores (the network's candidates are verified down to
the square of the threshold, never under `MIN_VERIFIED_SCORE`, 0.001, unless the threshold
itself is lower: then down to the threshold); with `refine_boxes=False` the
scores are the network's and the default threshold is
`box_refiner.operating_threshold_unrefined`.

Where the card also names a search pass (`search`: an input size and a trigger threshold) and
the refiner verifies, a frame whose candidates all verify under the trigger (no pad found)
is searched again: the same network at the larger input (its graph resized in memory,
`resized_graph`; the `onnx` package reads it), whose candidates are verified, their scores
multiplied by the card's `score_scale`, and kept with the first pass's. Small pads, a few
pixels across in the first pass's input, are found so; a frame where the first pass finds
the pad costs no more, one where it does not costs the second pass too (`searches` counts
them; `search=False` turns it off).

Blocking: `detect` runs the network in the calling thread; `detect_async` runs it in a worker
thread so that the event loop only routes frames. One session may be used from several
threads (onnxruntime's `run` is thread-safe).

Exceptions::

    DetectorError (RuntimeError)      every detector failure
     ├─ ModelNotFoundError            the ONNX file or its model card does not exist
     ├─ ModelCardError (+ValueError)  the model card is unreadable, malformed or unsupported
     ├─ ModelLoadError                onnxruntime refused the model, or it does not match its card
     ├─ InvalidImageError (+ValueError) an image that is not HxW, HxWx1, HxWx3 or HxWx4 uint8
     └─ InferenceError                onnxruntime failed while running
"""

from __future__ import annotations

import asyncio
import collections
import dataclasses
import enum
import json
import math
import threading
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from importlib import resources
from pathlib import Path
from typing import TYPE_CHECKING, Any, Literal

import cv2
import numpy as np
import numpy.typing as npt

from companion.config import DetectorConfig
from companion.messages import Detection

if TYPE_CHECKING:
    from companion.vision.box_refiner import BoxRefiner

__all__ = [
    "BOX_MAPS",
    "CARD_FORMAT",
    "DEFAULT_MAX_DETECTIONS",
    "MIN_VERIFIED_SCORE",
    "REFINED_NMS_IOU",
    "Detection",
    "DetectorError",
    "HeadSpec",
    "HelipadDetector",
    "InferenceError",
    "InvalidImageError",
    "Letterbox",
    "ModelCard",
    "ModelCardError",
    "ModelLoadError",
    "ModelNotFoundError",
    "SearchSpec",
    "decode_head",
    "letterbox",
    "nms",
    "open_session",
    "postprocess",
    "read_card_json",
    "resized_graph",
    "shipped_model_path",
    "verified_score",
]

FloatArray = npt.NDArray[np.float64]
Float32Array = npt.NDArray[np.float32]
IntArray = npt.NDArray[np.int64]
UInt8Array = npt.NDArray[np.uint8]

CARD_FORMAT = "companion-yolo/1"
DEFAULT_MAX_DETECTIONS = 10
#: where the box refiner verifies, candidates the network scores under this are not verified
#: (nor kept) unless the threshold is lower still (then those under the threshold are not):
#: their verified scores would be under 0.032, and at a threshold of 0.001 (for an AP)
#: verifying them all took 168 ms a frame against 24 ms for the network alone
MIN_VERIFIED_SCORE = 0.001
#: refined boxes overlapping more than this are one pad's, and only the higher-scoring one is
#: kept: the refiner moves several of the network's candidates around a pad onto it, and the
#: copies would be false positives (on the 400 synthetic validation frames the shipped
#: pipeline's mAP@0.5 went 0.966 -> 0.967, and 0.972 -> 0.974 on renderer 2's; 0.6 to 0.75
#: gave the same within 0.0005, 0.5 less)
REFINED_NMS_IOU = 0.7
_MODEL_PACKAGE = "companion.vision"
_MODEL_NAME = "models/helipad.onnx"
# Candidates kept for NMS, highest scores first: bounds the post-processing time when a
# badly thresholded model lights up every cell.
_MAX_CANDIDATES = 1000

Resize = Literal["area", "area_fast", "linear"]
BoxMap = Literal["pixel_centres", "scaled"]
#: how boxes map into the letterboxed input (see the module docstring)
BOX_MAPS: tuple[BoxMap, ...] = ("pixel_centres", "scaled")
_INTERPOLATION = {"area": cv2.INTER_AREA, "linear": cv2.INTER_LINEAR}
#: the letterbox's resizes (see `letterbox`)
RESIZES: tuple[Resize, ...] = ("area", "area_fast", "linear")


def _whole_factor(w: int, h: int, new_w: int, new_h: int) -> int:
    """The largest whole k with w/k >= new_w and h/k >= new_h that divides both w and h (1
    where none does): INTER_AREA by it takes OpenCV's fast path of k x k means."""
    k = int(min(w / new_w, h / new_h))
    while k > 1 and (w % k or h % k):
        k -= 1
    return max(k, 1)


def resize_image(
    image: npt.NDArray[Any], size: tuple[int, int], resize: Resize
) -> npt.NDArray[Any]:
    """`image` resized to `size` = (width, height) by the letterbox's `resize` (see
    `letterbox`); pixel (x, y) maps to `((x + 0.5) * s - 0.5)` with each resize.
    `ValueError` for a resize not in `RESIZES`."""
    if resize not in RESIZES:
        raise ValueError(f"resize must be one of {list(RESIZES)}, got {resize!r}")
    if resize == "area_fast":
        h, w = image.shape[:2]
        k = _whole_factor(w, h, *size)
        if k > 1:
            image = cv2.resize(image, (w // k, h // k), interpolation=cv2.INTER_AREA)
        if image.shape[1] == size[0] and image.shape[0] == size[1]:
            return image
        return cv2.resize(image, size, interpolation=cv2.INTER_LINEAR)
    return cv2.resize(image, size, interpolation=_INTERPOLATION[resize])


class DetectorError(RuntimeError):
    """The detector failed; the subclass says where."""


class ModelNotFoundError(DetectorError):
    """The ONNX model or its model card does not exist."""

    def __init__(self, path: Path, what: str, hint: str = "") -> None:
        self.path = path
        super().__init__(f"{what} not found: {path}" + (f" {hint}" if hint else ""))


class ModelCardError(DetectorError, ValueError):
    """The model card is unreadable, malformed, or of an unsupported format."""

    def __init__(self, path: Path | None, reason: str) -> None:
        self.path = path
        self.reason = reason
        super().__init__(f"{path}: {reason}" if path is not None else reason)


class ModelLoadError(DetectorError):
    """onnxruntime could not load the model, or the model does not match its card."""


class InvalidImageError(DetectorError, ValueError):
    """The image is not an HxW, HxWx1, HxWx3 (BGR) or HxWx4 (BGRA) uint8 array."""


class InferenceError(DetectorError):
    """onnxruntime failed while running the model."""


@dataclass(frozen=True, slots=True)
class HeadSpec:
    """One YOLO head: its output name, stride (letterboxed pixels per cell), anchors and the
    centre scale (Darknet's `scale_x_y`: 2 lets a cell reach half a cell past its edges)."""

    name: str
    stride: int
    anchors_px: tuple[tuple[float, float], ...]
    xy_scale: float = 1.0


@dataclass(frozen=True, slots=True)
class SearchSpec:
    """`search`: where a frame's first pass finds no detection scoring `trigger_threshold` or
    more (verified scores), the same network runs again on it at this larger input, whose
    candidates are verified and kept with the first pass's (see `HelipadDetector.detect`)."""

    width_px: int
    height_px: int
    trigger_threshold: float
    score_scale: float = 1.0
    """The search pass's verified scores are multiplied by this (`score_scale`, in (0, 1]):
    its candidates, on frames where the first pass found nothing, can so be held to a higher
    bar than the first pass's at the one threshold."""


@dataclass(frozen=True, slots=True)
class ModelCard:
    """What the detector needs from a model card (`companion-yolo/1`); `raw` keeps it all."""

    input_name: str
    input_width_px: int
    input_height_px: int
    scale: float
    letterbox_pad: int
    heads: tuple[HeadSpec, ...]
    class_names: tuple[str, ...]
    operating_threshold: float
    nms_iou: float
    box_map: BoxMap = "scaled"
    resize: Resize = "linear"
    """`input.resize`: the letterbox resize the card's thresholds were chosen at (see
    `letterbox`), the detector's default; "linear" for cards without the key."""
    box_refiner: str | None = None
    """The box refiner's ONNX file (`companion.vision.box_refiner`), relative to the card's
    folder; None: the model has none."""
    unrefined_threshold: float | None = None
    """`box_refiner.operating_threshold_unrefined`: the threshold for the network's own
    scores, where the card's refiner verifies (its `operating_threshold` is then for the
    verified scores) and `refine_boxes=False` turns it off; None: `operating_threshold`."""
    search: SearchSpec | None = None
    """The search pass (`search`); None: the card names none."""
    raw: Mapping[str, Any] = field(default_factory=dict, compare=False, repr=False)

    @property
    def n_classes(self) -> int:
        """Number of classes."""
        return len(self.class_names)

    @classmethod
    def from_dict(cls, data: Any, path: Path | None = None) -> ModelCard:
        """Validates a parsed card; raises `ModelCardError` naming the bad key."""

        def fail(reason: str) -> ModelCardError:
            return ModelCardError(path, reason)

        if not isinstance(data, Mapping):
            raise fail("a model card must be a JSON object")
        fmt = data.get("format")
        if fmt != CARD_FORMAT:
            raise fail(f"format must be {CARD_FORMAT!r}, got {fmt!r}")
        inp = data.get("input")
        if not isinstance(inp, Mapping):
            raise fail("input: must be an object")
        try:
            name = _str(inp.get("name"), "input.name")
            width = _posint(inp.get("width"), "input.width")
            height = _posint(inp.get("height"), "input.height")
            color = inp.get("color", "RGB")
            if color != "RGB":
                raise ValueError(f"input.color: only 'RGB' is supported, got {color!r}")
            scale = _posfloat(inp.get("scale", 1.0 / 255.0), "input.scale")
            pad = inp.get("letterbox_pad", 114)
            if not isinstance(pad, int) or isinstance(pad, bool) or not 0 <= pad <= 255:
                raise ValueError(f"input.letterbox_pad: must be an integer 0..255, got {pad!r}")
            box_map = inp.get("box_map", "scaled")
            if box_map not in BOX_MAPS:
                raise ValueError(f"input.box_map: must be one of {list(BOX_MAPS)}, got {box_map!r}")
            resize = inp.get("resize", "linear")
            if resize not in RESIZES:
                raise ValueError(f"input.resize: must be one of {list(RESIZES)}, got {resize!r}")
            outputs = data.get("outputs")
            if not isinstance(outputs, Sequence) or isinstance(outputs, str) or not outputs:
                raise ValueError("outputs: must be a non-empty list")
            heads = tuple(_head(o, f"outputs[{i}]") for i, o in enumerate(outputs))
            if len({h.name for h in heads}) != len(heads):
                raise ValueError("outputs: names must be unique")
            names = data.get("class_names")
            if (
                not isinstance(names, Sequence)
                or isinstance(names, str)
                or not names
                or not all(isinstance(n, str) for n in names)
            ):
                raise ValueError("class_names: must be a non-empty list of strings")
            threshold = _unit(data.get("operating_threshold"), "operating_threshold")
            nms_iou = _unit(data.get("nms_iou", 0.45), "nms_iou")
            refiner_block = data.get("box_refiner")
            refiner = unrefined = None
            if refiner_block is not None:
                if not isinstance(refiner_block, Mapping):
                    raise ValueError("box_refiner: must be an object or null")
                refiner = refiner_block.get("model")
                if not isinstance(refiner, str) or not refiner or Path(refiner).is_absolute():
                    raise ValueError(
                        f"box_refiner.model: must be a relative file name, got {refiner!r}"
                    )
                raw_unrefined = refiner_block.get("operating_threshold_unrefined")
                if raw_unrefined is not None:
                    unrefined = _unit(raw_unrefined, "box_refiner.operating_threshold_unrefined")
            search = _search(data.get("search"), max(h.stride for h in heads))
        except ValueError as exc:
            raise fail(str(exc)) from exc
        return cls(
            input_name=name,
            input_width_px=width,
            input_height_px=height,
            scale=scale,
            letterbox_pad=pad,
            heads=heads,
            class_names=tuple(names),
            operating_threshold=threshold,
            nms_iou=nms_iou,
            box_map=box_map,
            resize=resize,
            box_refiner=refiner,
            unrefined_threshold=unrefined,
            search=search,
            raw=dict(data),
        )

    @classmethod
    def load(cls, path: Path | str) -> ModelCard:
        """Reads a card from a JSON file; `ModelNotFoundError` or `ModelCardError` if bad."""
        return cls.from_dict(read_card_json(path, "model card"), Path(path))


def read_card_json(path: Path | str, what: str) -> Any:
    """The parsed JSON of a card; `ModelNotFoundError` (naming `what`) where the file is
    missing, `ModelCardError` where it is not readable JSON."""
    p = Path(path)
    if not p.is_file():
        raise ModelNotFoundError(p, what)
    try:
        return json.loads(p.read_text(encoding="utf-8"))
    except (OSError, UnicodeDecodeError, json.JSONDecodeError, RecursionError) as exc:
        # RecursionError: JSON nested deeper than Python's recursion limit
        raise ModelCardError(p, f"not readable JSON: {exc}") from exc


def _str(value: Any, key: str) -> str:
    if not isinstance(value, str) or not value:
        raise ValueError(f"{key}: must be a non-empty string, got {value!r}")
    return value


def _posint(value: Any, key: str) -> int:
    if not isinstance(value, int) or isinstance(value, bool) or value <= 0:
        raise ValueError(f"{key}: must be a positive integer, got {value!r}")
    return value


def _posfloat(value: Any, key: str) -> float:
    if (
        not isinstance(value, int | float)
        or isinstance(value, bool)
        or not math.isfinite(value)
        or value <= 0
    ):
        raise ValueError(f"{key}: must be a positive number, got {value!r}")
    return float(value)


def _unit(value: Any, key: str) -> float:
    v = _posfloat(value, key)
    if v >= 1:
        raise ValueError(f"{key}: must be in (0, 1), got {value!r}")
    return v


def _search(value: Any, stride: int) -> SearchSpec | None:
    if value is None:
        return None
    if not isinstance(value, Mapping):
        raise ValueError("search: must be an object or null")
    width = _posint(value.get("width"), "search.width")
    height = _posint(value.get("height"), "search.height")
    if width % stride or height % stride:
        raise ValueError(
            f"search: {width}x{height} must be a multiple of the largest stride, {stride}"
        )
    trigger = _unit(value.get("trigger_threshold"), "search.trigger_threshold")
    scale = _posfloat(value.get("score_scale", 1.0), "search.score_scale")
    if scale > 1:
        raise ValueError(f"search.score_scale: must be in (0, 1], got {scale!r}")
    return SearchSpec(
        width_px=width, height_px=height, trigger_threshold=trigger, score_scale=scale
    )


def _head(value: Any, key: str) -> HeadSpec:
    if not isinstance(value, Mapping):
        raise ValueError(f"{key}: must be an object")
    name = _str(value.get("name"), f"{key}.name")
    stride = _posint(value.get("stride"), f"{key}.stride")
    anchors = value.get("anchors_px")
    if not isinstance(anchors, Sequence) or isinstance(anchors, str) or not anchors:
        raise ValueError(f"{key}.anchors_px: must be a non-empty list of [w, h]")
    pairs = []
    for j, a in enumerate(anchors):
        if not isinstance(a, Sequence) or isinstance(a, str) or len(a) != 2:
            raise ValueError(f"{key}.anchors_px[{j}]: must be [w, h]")
        pairs.append(
            (
                _posfloat(a[0], f"{key}.anchors_px[{j}][0]"),
                _posfloat(a[1], f"{key}.anchors_px[{j}][1]"),
            )
        )
    xy_scale = value.get("xy_scale", 1.0)
    if isinstance(xy_scale, bool) or not isinstance(xy_scale, int | float):
        raise ValueError(f"{key}.xy_scale: must be a number, got {xy_scale!r}")
    if not 1.0 <= float(xy_scale) <= 4.0:
        raise ValueError(f"{key}.xy_scale: must be in [1, 4], got {xy_scale}")
    return HeadSpec(name=name, stride=stride, anchors_px=tuple(pairs), xy_scale=float(xy_scale))


# --- letterbox --------------------------------------------------------------------------------


@dataclass(frozen=True, slots=True)
class Letterbox:
    """How an image of `source_*_px` was fitted into the network input.

    The image was resized to `resized_*_px` (one scale, aspect kept, rounded to whole pixels)
    and placed with its top-left pixel at `(left_px, top_px)` of the input. Boxes map by
    `box_map` (the module docstring says which model takes which):

    - "pixel_centres": `x_input = (x + 0.5) * scale_x - 0.5 + left_px`, with the scale
      `cv2.resize` applied, `scale_x = resized_width_px / source_width_px` (`scale_y` alike):
      boxes move with the pixels;
    - "scaled" (the default, as before the key existed): `x_input = x * scale_x + left_px`,
      with the requested scale `min(input_width / width, input_height / height)` on both axes.
    """

    source_width_px: int
    source_height_px: int
    input_width_px: int
    input_height_px: int
    scale_x: float
    scale_y: float
    left_px: int
    top_px: int
    resized_width_px: int
    resized_height_px: int
    box_map: BoxMap = "scaled"

    @classmethod
    def fit(
        cls,
        width: int,
        height: int,
        input_width: int,
        input_height: int,
        box_map: BoxMap = "scaled",
    ) -> Letterbox:
        """The letterbox of a `width` x `height` image into `input_width` x `input_height`;
        `ValueError` for a `box_map` not in `BOX_MAPS`."""
        if box_map not in BOX_MAPS:
            raise ValueError(f"box_map must be one of {list(BOX_MAPS)}, got {box_map!r}")
        if min(width, height, input_width, input_height) <= 0:
            raise InvalidImageError(
                f"cannot letterbox {width}x{height} into {input_width}x{input_height}"
            )
        scale = min(input_width / width, input_height / height)
        new_w = min(input_width, max(1, round(width * scale)))
        new_h = min(input_height, max(1, round(height * scale)))
        return cls(
            source_width_px=width,
            source_height_px=height,
            input_width_px=input_width,
            input_height_px=input_height,
            # the scale cv2.resize applies; "scaled" kept the requested one, as before
            scale_x=scale if box_map == "scaled" else new_w / width,
            scale_y=scale if box_map == "scaled" else new_h / height,
            left_px=(input_width - new_w) // 2,
            top_px=(input_height - new_h) // 2,
            resized_width_px=new_w,
            resized_height_px=new_h,
            box_map=box_map,
        )

    @property
    def resized_size_px(self) -> tuple[int, int]:
        """(width, height) of the resized image inside the input."""
        return self.resized_width_px, self.resized_height_px

    def to_input(self, boxes: npt.ArrayLike) -> FloatArray:
        """Boxes (N, 4) in source pixels to letterboxed input pixels."""
        b = np.asarray(boxes, dtype=np.float64).reshape(-1, 4)
        s = np.array([self.scale_x, self.scale_y, self.scale_x, self.scale_y])
        o = np.array([self.left_px, self.top_px, self.left_px, self.top_px], dtype=np.float64)
        if self.box_map == "scaled":
            return np.asarray(b * s + o, dtype=np.float64)
        return np.asarray((b + 0.5) * s - 0.5 + o, dtype=np.float64)

    def to_source(self, boxes: npt.ArrayLike, *, clip: bool = True) -> FloatArray:
        """Boxes (N, 4) in letterboxed input pixels back to source pixels, clipped to the
        source image (see the module docstring) unless `clip` is false."""
        b = np.asarray(boxes, dtype=np.float64).reshape(-1, 4)
        s = np.array([self.scale_x, self.scale_y, self.scale_x, self.scale_y])
        o = np.array([self.left_px, self.top_px, self.left_px, self.top_px], dtype=np.float64)
        scaled = self.box_map == "scaled"
        out = (b - o) / s if scaled else (b - o + 0.5) / s - 0.5
        if clip:
            w, h = self.source_width_px, self.source_height_px
            edge = 0.0 if scaled else 0.5
            out = np.clip(out, -edge, np.array([w, h, w, h], dtype=np.float64) - edge)
        return np.asarray(out, dtype=np.float64)


def _as_bgr(image: npt.ArrayLike | None) -> UInt8Array:
    if image is None:
        raise InvalidImageError("no image (None): cv2.imread returns None for unreadable files")
    arr = np.asarray(image)
    if arr.dtype != np.uint8:
        raise InvalidImageError(f"image must be uint8, got {arr.dtype}")
    if arr.ndim >= 2 and (arr.shape[0] == 0 or arr.shape[1] == 0):  # before OpenCV sees it
        raise InvalidImageError(f"image is empty: {arr.shape}")
    if arr.ndim == 2 or (arr.ndim == 3 and arr.shape[2] == 1):
        arr = cv2.cvtColor(arr.reshape(arr.shape[:2]), cv2.COLOR_GRAY2BGR)
    elif arr.ndim == 3 and arr.shape[2] == 4:
        arr = cv2.cvtColor(arr, cv2.COLOR_BGRA2BGR)
    elif not (arr.ndim == 3 and arr.shape[2] == 3):
        raise InvalidImageError(f"image must be HxW, HxWx1, HxWx3 or HxWx4, got {arr.shape}")
    if arr.shape[0] == 0 or arr.shape[1] == 0:
        raise InvalidImageError(f"image is empty: {arr.shape}")
    return np.asarray(arr, dtype=np.uint8)


def letterbox(
    image_bgr: npt.ArrayLike,
    input_width: int,
    input_height: int,
    *,
    pad_value: int = 114,
    scale: float = 1.0 / 255.0,
    resize: Resize = "linear",
    box_map: BoxMap = "scaled",
) -> tuple[Float32Array, Letterbox]:
    """The network input for a BGR image: float32 (1, 3, H, W), RGB, times `scale`.

    Resized with its aspect kept (`resize`, `resize_image`: "linear", `cv2.INTER_LINEAR`,
    the default here; "area", `cv2.INTER_AREA` as training resizes, several times slower at
    a scale that is not a whole fraction; or "area_fast", `cv2.INTER_AREA` by the largest
    whole factor that divides both sides, OpenCV's fast path of k x k means, then
    `cv2.INTER_LINEAR` for the rest, faster than "linear" below half size), centred (the
    left/top padding rounded down), padded with `pad_value`. `box_map`: how the returned
    `Letterbox` maps boxes (see `Letterbox`). Bilinear at 0.45 (640x480 to 288x216) mixes
    the 4 source pixels nearest each output pixel with uneven weights (one alone where the
    output lands on it), so most of a small pad's sensor noise reaches the network; means
    over the about 5 pixels under it average the noise down, as in training. Raises
    `InvalidImageError` for a bad image, `ValueError` for an unknown `resize` or `box_map`.
    """
    if resize not in RESIZES:  # here too: an image of the resized size is not resized
        raise ValueError(f"resize must be one of {list(RESIZES)}, got {resize!r}")
    img: npt.NDArray[Any] = _as_bgr(image_bgr)
    h, w = img.shape[:2]
    box = Letterbox.fit(w, h, input_width, input_height, box_map)
    new_w, new_h = box.resized_size_px
    if (new_w, new_h) != (w, h):
        img = resize_image(img, (new_w, new_h), resize)
    # Straight into the NCHW float tensor, channel by channel (BGR -> RGB), converted and
    # scaled in one pass: the same float32 values as converting and then scaling in place, in
    # a third of the time (0.5 against 1.4 ms at 384x288 on a 2.0 GHz Xeon), and a third of
    # the time of cv2.dnn.blobFromImage.
    blob = np.empty((1, 3, input_height, input_width), dtype=np.float32)
    if (new_w, new_h) != (input_width, input_height):
        blob.fill(np.float32(pad_value) * np.float32(scale))
    region = blob[0, :, box.top_px : box.top_px + new_h, box.left_px : box.left_px + new_w]
    for k in range(3):
        np.multiply(img[:, :, 2 - k], np.float32(scale), out=region[k])
    return blob, box


# --- decoding and NMS -------------------------------------------------------------------------


def _sigmoid(x: npt.NDArray[Any]) -> FloatArray:
    # clipped: exp of a wild logit must not overflow (a warning, and an error under pytest)
    # (np.minimum/np.maximum: the same values as np.clip, without its per-call overhead)
    z = np.minimum(np.maximum(np.asarray(x, dtype=np.float64), -60.0), 60.0)
    return np.asarray(1.0 / (1.0 + np.exp(-z)), dtype=np.float64)


def _logit(p: float) -> float:
    return math.log(p / (1.0 - p))


def decode_head(
    raw: npt.ArrayLike,
    stride: int,
    anchors_px: Sequence[tuple[float, float]],
    n_classes: int,
    score_threshold: float = 0.0,
    xy_scale: float = 1.0,
) -> tuple[FloatArray, FloatArray, IntArray]:
    """Decodes one raw YOLO head `(1, A*(5+C), Hs, Ws)` (see the module docstring).

    Returns boxes (N, 4) as `(x1, y1, x2, y2)` in letterboxed input pixels, their scores (N,)
    and class ids (N,), for the cells and anchors scoring at least `score_threshold` (the
    best class of each).
    """
    t = np.asarray(raw)
    n_anchors = len(anchors_px)
    per = 5 + n_classes
    if t.ndim != 4 or t.shape[0] != 1 or t.shape[1] != n_anchors * per:
        raise ModelLoadError(
            f"head must have shape (1, {n_anchors * per}, H, W) for {n_anchors} anchors and "
            f"{n_classes} classes, got {t.shape}"
        )
    _, _, gh, gw = t.shape
    v = t.reshape(n_anchors, per, gh, gw)
    obj = v[:, 4]
    # score <= sigmoid(obj): skip every cell whose objectness alone is below the threshold.
    if score_threshold > 0:
        keep = obj >= _logit(min(score_threshold, 1.0 - 1e-12))
    else:
        keep = np.ones(obj.shape, dtype=bool)
    a_idx, gy, gx = np.nonzero(keep)
    if len(a_idx) == 0:
        return np.zeros((0, 4)), np.zeros(0), np.zeros(0, dtype=np.int64)
    sel = v[a_idx, :, gy, gx].astype(np.float64)  # (N, 5 + C)
    # Few rows, so the cost is per numpy call: one sigmoid for every column (tw and th unused).
    sig = _sigmoid(sel)
    cls_prob = sig[:, 5:]
    class_id = np.argmax(cls_prob, axis=1).astype(np.int64)
    score = sig[:, 4] * cls_prob[np.arange(len(sel)), class_id]
    good = score >= score_threshold
    sel, sig, score, class_id = sel[good], sig[good], score[good], class_id[good]
    a_idx, gx, gy = a_idx[good], gx[good], gy[good]
    anchors = np.asarray(anchors_px, dtype=np.float64)[a_idx]
    shift = (xy_scale - 1.0) / 2.0
    centre = (xy_scale * sig[:, 0:2] - shift + np.column_stack((gx, gy))) * stride
    # Clamp the exponent: a wild logit must not overflow to inf (and then NaN boxes).
    half = np.exp(np.minimum(np.maximum(sel[:, 2:4], -20.0), 20.0)) * anchors / 2
    boxes = np.concatenate((centre - half, centre + half), axis=1)
    return boxes, score, class_id


#: the most boxes `nms` compares all pairs of at once: past it the matrices (0.5 MB each at
#: 256) are bound by memory, and the loop over kept boxes is as fast (3 ms at 300 boxes)
_ALL_PAIRS_NMS_MAX = 256


def nms(
    boxes: npt.ArrayLike,
    scores: npt.ArrayLike,
    iou_threshold: float,
    max_keep: int | None = None,
) -> IntArray:
    """Greedy non-maximum suppression: indices of the boxes kept, highest score first.

    A box is dropped when its IoU with a kept, higher-scoring box exceeds `iou_threshold`.
    Ties in score keep the earlier box.
    """
    b = np.asarray(boxes, dtype=np.float64).reshape(-1, 4)
    s = np.asarray(scores, dtype=np.float64).reshape(-1)
    if len(b) != len(s):
        raise ValueError(f"{len(b)} boxes but {len(s)} scores")
    if not 0.0 <= iou_threshold <= 1.0:  # NaN too: it kept only the best box
        raise ValueError(f"iou_threshold must be in [0, 1], got {iou_threshold}")
    order = np.argsort(-s, kind="stable")
    area = np.clip(b[:, 2] - b[:, 0], 0, None) * np.clip(b[:, 3] - b[:, 1], 0, None)
    keep: list[int] = []
    limit = len(b) if max_keep is None else max_keep
    if len(b) <= _ALL_PAIRS_NMS_MAX:
        # Every pair's IoU at once, by the loop's own arithmetic, then the greedy pass over
        # rows: the same boxes kept, in a tenth of the time at 100 boxes (0.25 against 2.8
        # ms: the loop below pays some 30 us a kept box), which validation's low score
        # floor (0.001) gives a network still learning
        sb, sa = b[order], area[order]
        inter = np.clip(
            np.minimum(sb[:, None, 2], sb[None, :, 2]) - np.maximum(sb[:, None, 0], sb[None, :, 0]),
            0,
            None,
        ) * np.clip(
            np.minimum(sb[:, None, 3], sb[None, :, 3]) - np.maximum(sb[:, None, 1], sb[None, :, 1]),
            0,
            None,
        )
        union = sa[:, None] + sa[None, :] - inter
        over = np.where(union > 0, inter / np.where(union > 0, union, 1.0), 0.0) > iou_threshold
        dropped = np.zeros(len(b), dtype=bool)
        for k in range(len(b)):
            if len(keep) >= limit:
                break
            if not dropped[k]:
                keep.append(int(order[k]))
                dropped |= over[k]
        return np.asarray(keep, dtype=np.int64)
    while len(order) and len(keep) < limit:
        i = int(order[0])
        keep.append(i)
        rest = order[1:]
        xx1 = np.maximum(b[i, 0], b[rest, 0])
        yy1 = np.maximum(b[i, 1], b[rest, 1])
        xx2 = np.minimum(b[i, 2], b[rest, 2])
        yy2 = np.minimum(b[i, 3], b[rest, 3])
        inter = np.clip(xx2 - xx1, 0, None) * np.clip(yy2 - yy1, 0, None)
        union = area[i] + area[rest] - inter
        iou = np.where(union > 0, inter / np.where(union > 0, union, 1.0), 0.0)
        order = rest[iou <= iou_threshold]
    return np.asarray(keep, dtype=np.int64)


def postprocess(
    outputs: Mapping[str, npt.ArrayLike],
    card: ModelCard,
    box: Letterbox,
    *,
    score_threshold: float,
    nms_iou: float,
    max_detections: int,
) -> list[Detection]:
    """Raw head outputs (by name) to detections in source pixels: decode every head, keep
    scores >= `score_threshold`, per-class NMS, map back through the letterbox, clip."""
    all_boxes, all_scores, all_ids = [], [], []
    for head in card.heads:
        if head.name not in outputs:
            raise ModelLoadError(f"the model has no output {head.name!r}")
        b, s, c = decode_head(
            outputs[head.name],
            head.stride,
            head.anchors_px,
            card.n_classes,
            score_threshold,
            head.xy_scale,
        )
        all_boxes.append(b)
        all_scores.append(s)
        all_ids.append(c)
    boxes = np.concatenate(all_boxes)
    scores = np.concatenate(all_scores)
    ids = np.concatenate(all_ids)
    if len(scores) > _MAX_CANDIDATES:
        top = np.argsort(-scores, kind="stable")[:_MAX_CANDIDATES]
        boxes, scores, ids = boxes[top], scores[top], ids[top]
    src = box.to_source(boxes)
    valid = (src[:, 2] > src[:, 0]) & (src[:, 3] > src[:, 1])
    src, scores, ids = src[valid], scores[valid], ids[valid]
    # Per-class NMS in one pass: shift each class's boxes apart so that classes never overlap.
    offset = ids[:, None].astype(np.float64) * (
        2.0 + max(box.source_width_px, box.source_height_px)
    )
    kept = nms(src + offset, scores, nms_iou, max_detections)
    return [
        Detection(
            bbox=(float(src[k, 0]), float(src[k, 1]), float(src[k, 2]), float(src[k, 3])),
            score=float(scores[k]),
            class_id=int(ids[k]),
            label=card.class_names[int(ids[k])],
        )
        for k in kept
    ]


# --- the onnxruntime adapter ------------------------------------------------------------------


def _with_box(d: Detection, box: npt.ArrayLike, score: float | None = None) -> Detection:
    b = np.asarray(box, dtype=np.float64).reshape(4)
    return dataclasses.replace(
        d,
        bbox=(float(b[0]), float(b[1]), float(b[2]), float(b[3])),
        score=d.score if score is None else score,
    )


def _one_per_pad(dets: list[Detection]) -> list[Detection]:
    """Refined detections, best first, without the copies of one pad (`REFINED_NMS_IOU`)."""
    if len(dets) < 2:
        return dets
    keep = nms([d.bbox for d in dets], [d.score for d in dets], REFINED_NMS_IOU)
    return [dets[int(i)] for i in keep]


def verified_score(network_score: float, probability: float) -> float:
    """A candidate's score where the refiner verifies: the geometric mean of the network's
    score and the verifier's probability, both in [0, 1]. A detector at threshold t so needs
    the network's candidates down to t**2 only."""
    return math.sqrt(min(max(network_score, 0.0), 1.0) * min(max(probability, 0.0), 1.0))


def shipped_model_path() -> Path:
    """Where the model shipped in the package lives (it may not exist in a source checkout)."""
    return Path(str(resources.files(_MODEL_PACKAGE).joinpath(_MODEL_NAME)))


def card_path_for(model_path: Path) -> Path:
    """The model card of a model: the file beside it with the suffix `.json`."""
    return model_path.with_suffix(".json")


def resized_graph(path: Path, input_name: str, width: int, height: int) -> bytes:
    """The ONNX model at `path` with its input `input_name` made 1x3x`height`x`width`, the
    shapes of its outputs and intermediate values left to onnxruntime to infer: the same
    graph and weights, for a convolutional network, which runs at any multiple of its
    strides. `ModelLoadError` where the file is not a readable ONNX model or has no such
    input; a graph whose operators fix a size shows as outputs of the wrong shape (which
    `HelipadDetector` checks)."""
    import onnx

    try:
        model = onnx.load(str(path))
    except Exception as exc:  # onnx raises protobuf's and its own untyped errors
        raise ModelLoadError(f"{path}: not a readable ONNX model: {exc}") from exc
    inputs = [i for i in model.graph.input if i.name == input_name]
    if not inputs or len(inputs[0].type.tensor_type.shape.dim) != 4:
        raise ModelLoadError(f"{path}: no 4-d input {input_name!r}")
    dims = inputs[0].type.tensor_type.shape.dim
    dims[2].dim_value, dims[3].dim_value = height, width
    for output in model.graph.output:
        output.type.tensor_type.ClearField("shape")
    del model.graph.value_info[:]
    return bytes(model.SerializeToString())


def open_session(path: Path, threads: int, graph: bytes | None = None) -> Any:
    """An onnxruntime CPU session for `path` (or for `graph`, a serialised model, `path`
    then naming it in errors): `threads` intra-op threads, sequential execution, every graph
    optimisation; `ModelLoadError` where onnxruntime refuses it."""
    import onnxruntime as ort

    options = ort.SessionOptions()
    options.intra_op_num_threads = threads
    options.inter_op_num_threads = 1
    options.execution_mode = ort.ExecutionMode.ORT_SEQUENTIAL
    options.graph_optimization_level = ort.GraphOptimizationLevel.ORT_ENABLE_ALL
    options.log_severity_level = 3
    try:
        return ort.InferenceSession(
            str(path) if graph is None else graph,
            sess_options=options,
            providers=["CPUExecutionProvider"],
        )
    except Exception as exc:  # onnxruntime raises its own untyped errors
        raise ModelLoadError(f"{path}: onnxruntime cannot load it: {exc}") from exc


class _State(enum.Enum):
    OPEN = "open"
    CLOSED = "closed"


class HelipadDetector:
    """Finds helipads in BGR images with an ONNX YOLO model (see the module docstring).

    `model_path` unset loads the shipped model; the card is `card_path`, else the model's path
    with the suffix `.json`. `score_threshold` and `nms_iou` unset take the card's
    `operating_threshold` and `nms_iou`. `threads` sets onnxruntime's intra-op threads; the
    graph runs sequentially on one inter-op thread. `resize` is the letterbox's resize (see
    `letterbox`); unset, the card's `input.resize`. `input_size_px` (width, height) runs the
    network at another input size than the card's (`resized_graph`: the same weights; the
    `onnx` package reads the graph), where the card's thresholds, chosen at its own size, do
    not hold. `search` runs the card's search pass (`ModelCard.search`) where it names one and
    the refiner verifies (see `detect`). Use it as a context manager or call `close()`; a
    closed detector refuses to run.
    """

    def __init__(
        self,
        model_path: Path | str | None = None,
        *,
        card_path: Path | str | None = None,
        score_threshold: float | None = None,
        nms_iou: float | None = None,
        max_detections: int = DEFAULT_MAX_DETECTIONS,
        threads: int = 1,
        resize: Resize | None = None,
        refine_boxes: bool = True,
        input_size_px: tuple[int, int] | None = None,
        search: bool = True,
    ) -> None:
        path = shipped_model_path() if model_path is None else Path(model_path)
        if not path.is_file():
            # `--model runs/mypad`: a training run's folder, whose model is in it
            hint = "(a folder: name the .onnx file in it)" if path.is_dir() else ""
            raise ModelNotFoundError(path, "ONNX model", hint)
        card_file = card_path_for(path) if card_path is None else Path(card_path)
        self.card = ModelCard.load(card_file)
        graph = None
        if input_size_px is not None and input_size_px != (
            self.card.input_width_px,
            self.card.input_height_px,
        ):
            width, height = input_size_px
            stride = max(h.stride for h in self.card.heads)
            if min(width, height) <= 0 or width % stride or height % stride:
                raise ValueError(
                    f"input_size_px must be positive multiples of the stride {stride}, "
                    f"got {input_size_px}"
                )
            graph = resized_graph(path, self.card.input_name, width, height)
            self.card = dataclasses.replace(self.card, input_width_px=width, input_height_px=height)
        self.model_path = path
        self.box_refiner: BoxRefiner | None = None
        if refine_boxes and self.card.box_refiner is not None:
            # imported here: box_refiner imports this module's errors and session opener
            from companion.vision.box_refiner import BoxRefiner

            self.box_refiner = BoxRefiner(card_file.parent / self.card.box_refiner, threads=threads)
        self.verifies = self.box_refiner is not None and self.box_refiner.verifies
        """Whether scores are verified (see the module docstring)."""
        if score_threshold is not None:
            self.score_threshold = score_threshold
        elif self.verifies or self.card.unrefined_threshold is None:
            self.score_threshold = self.card.operating_threshold
        else:
            self.score_threshold = self.card.unrefined_threshold
        self.nms_iou = self.card.nms_iou if nms_iou is None else nms_iou
        if not 0.0 < self.score_threshold < 1.0:
            raise ValueError(f"score_threshold must be in (0, 1), got {self.score_threshold}")
        if not 0.0 < self.nms_iou < 1.0:
            raise ValueError(f"nms_iou must be in (0, 1), got {self.nms_iou}")
        if max_detections < 1:
            raise ValueError(f"max_detections must be >= 1, got {max_detections}")
        if threads < 1:
            raise ValueError(f"threads must be >= 1, got {threads}")
        if resize is None:
            resize = self.card.resize
        if resize not in RESIZES:
            raise ValueError(f"resize must be one of {list(RESIZES)}, got {resize!r}")
        self.max_detections = max_detections
        self.threads = threads
        self.resize: Resize = resize
        self._session = self._open_session(path, threads, graph)
        self._output_names = [h.name for h in self.card.heads]
        self._state = _State.OPEN
        # `detect` calls under way by thread, which `close()` waits for (but its own thread's)
        self._calls: collections.Counter[int] = collections.Counter()
        self._idle = threading.Condition()
        # the card's heads (strides, anchors, classes) against what the graph computes: a
        # card that does not match its model would otherwise give wrong boxes, silently
        self._check_output_shapes(card_file, resized=graph is not None)
        self.searches = 0
        """How many `detect` calls have run the search pass."""
        self._searcher: HelipadDetector | None = None
        spec = self.card.search
        if search and spec is not None and self.verifies and graph is None:
            self._searcher = HelipadDetector(
                path,
                card_path=card_file,
                nms_iou=self.nms_iou,
                max_detections=max_detections,
                threads=threads,
                resize=resize,
                refine_boxes=False,
                input_size_px=(spec.width_px, spec.height_px),
                search=False,
            )

    @classmethod
    def from_config(cls, config: DetectorConfig) -> HelipadDetector:
        """A detector with the settings of the `[detector]` configuration section."""
        return cls(
            config.model_path,
            score_threshold=config.score_threshold,
            nms_iou=config.nms_iou,
            max_detections=config.max_detections,
            threads=config.threads,
            resize=config.resize,
            refine_boxes=config.refine_boxes,
            search=config.search,
        )

    @property
    def search(self) -> SearchSpec | None:
        """The search pass `detect` runs (`ModelCard.search`), or None where it runs none."""
        return None if self._searcher is None else self.card.search

    def _check_output_shapes(self, card_file: Path, *, resized: bool) -> None:
        """Runs the network once on a blank input: each head must be (1, anchors x (5 +
        classes), input size over its stride) as the card says (a card written for another
        model, or a graph that fixes another input size, gives another shape, or fails)."""
        w, h = self.input_size_px
        try:
            outputs = self.run_raw(np.zeros((1, 3, h, w), np.float32))
        except InferenceError as exc:
            raise ModelLoadError(f"{self.model_path}: it does not run at {w}x{h}: {exc}") from exc
        for head in self.card.heads:
            depth = len(head.anchors_px) * (5 + self.card.n_classes)
            want = (1, depth, h // head.stride, w // head.stride)
            if outputs[head.name].shape != want:
                raise ModelLoadError(
                    f"{self.model_path}: at {w}x{h} its output {head.name!r} is "
                    f"{outputs[head.name].shape}, where the card {card_file} (its head's "
                    f"stride {head.stride}, {len(head.anchors_px)} anchors, "
                    f"{self.card.n_classes} classes) makes it {want}"
                    + ("; or the graph fixes its size" if resized else "")
                )

    def _open_session(self, path: Path, threads: int, graph: bytes | None = None) -> Any:
        session = open_session(path, threads, graph)
        card = self.card
        inputs = {i.name: i for i in session.get_inputs()}
        if card.input_name not in inputs:
            raise ModelLoadError(f"{path}: no input {card.input_name!r} (it has {sorted(inputs)})")
        shape = list(inputs[card.input_name].shape)
        expected = [1, 3, card.input_height_px, card.input_width_px]
        if len(shape) != 4 or any(
            isinstance(d, int) and d != e for d, e in zip(shape, expected, strict=True)
        ):
            raise ModelLoadError(
                f"{path}: input shape {shape} does not match the card's {expected}"
            )
        outputs = {o.name for o in session.get_outputs()}
        missing = [h.name for h in card.heads if h.name not in outputs]
        if missing:
            raise ModelLoadError(f"{path}: outputs {missing} named by the card are missing")
        return session

    @property
    def input_size_px(self) -> tuple[int, int]:
        """The network input (width, height)."""
        return self.card.input_width_px, self.card.input_height_px

    @property
    def closed(self) -> bool:
        """Whether `close()` was called."""
        return self._state is _State.CLOSED

    def preprocess(self, image_bgr: npt.ArrayLike) -> tuple[Float32Array, Letterbox]:
        """The network input for an image, and the letterbox that maps boxes back."""
        return letterbox(
            image_bgr,
            self.card.input_width_px,
            self.card.input_height_px,
            pad_value=self.card.letterbox_pad,
            scale=self.card.scale,
            resize=self.resize,
            box_map=self.card.box_map,
        )

    def run_raw(self, blob: Float32Array) -> dict[str, Float32Array]:
        """Runs the network on a prepared input; the raw head outputs by name."""
        session = self._session  # `close()` drops it once the calls under way are done
        if session is None:
            raise RuntimeError("HelipadDetector is closed")
        try:
            values = session.run(self._output_names, {self.card.input_name: blob})
        except Exception as exc:  # onnxruntime raises its own untyped errors
            raise InferenceError(f"onnxruntime failed: {exc}") from exc
        return {
            name: np.asarray(v, dtype=np.float32)
            for name, v in zip(self._output_names, values, strict=True)
        }

    def detect(self, image_bgr: npt.ArrayLike) -> list[Detection]:
        """Helipads in a BGR (or grayscale, BGRA) uint8 image, best first, boxes in its
        pixels, clipped to it. Raises `InvalidImageError` for a bad image.

        Where the refiner verifies, every candidate is verified (the network's best
        `max_detections`, and never fewer than `DEFAULT_MAX_DETECTIONS`, after NMS: the
        verifier reorders them), and where no verified score reaches the search pass's
        `trigger_threshold` (`ModelCard.search`), the network runs again at the search
        pass's larger input and its candidates are verified too (their scores times its
        `score_scale`); the refined boxes of both, copies of one pad dropped, are kept from
        the threshold.

        A `close()` from another thread waits for the calls under way to finish; a call
        after it raises `RuntimeError`."""
        me = threading.get_ident()
        with self._idle:
            if self._state is not _State.OPEN:
                raise RuntimeError("HelipadDetector is closed")
            self._calls[me] += 1
        try:
            return self._detect(image_bgr)
        finally:
            with self._idle:
                self._calls[me] -= 1
                if not self._calls[me]:
                    del self._calls[me]
                self._idle.notify_all()

    def _detect(self, image_bgr: npt.ArrayLike) -> list[Detection]:
        image = _as_bgr(image_bgr)  # once: the letterbox and the refiner's crops read it
        thr = self.score_threshold
        refiner = self.box_refiner
        if refiner is None or not self.verifies:
            dets = self._candidates(image, thr)
            if refiner is None or not dets:
                return dets
            boxes = refiner.refine(image, [d.bbox for d in dets])
            return _one_per_pad([_with_box(d, b) for d, b in zip(dets, boxes, strict=True)])
        # a verified score of at least t needs a network score of at least t**2
        floor = max(thr * thr, min(thr, MIN_VERIFIED_SCORE))
        search, searcher = self.search, self._searcher  # None, None where it runs none
        # at any threshold (an AP's, the operating one) the trigger sees the same candidates
        first_floor = floor if search is None else min(floor, search.trigger_threshold**2)
        # and at any `max_detections` the verifier (and the trigger) sees the same candidates:
        # it reorders them, so the best verified one need not be the network's best
        pool = max(self.max_detections, DEFAULT_MAX_DETECTIONS)
        first = self._verified(image, self._candidates(image, first_floor, pool))
        scored = [d for d in first if d.score >= thr]
        if (
            search is not None
            and searcher is not None
            and not any(d.score >= search.trigger_threshold for d in first)
        ):
            self.searches += 1
            # a scaled score of at least t needs a network score of at least (t / scale)**2
            scale = search.score_scale
            search_floor = max(floor, min(1.0, thr / scale) ** 2)
            found = self._verified(image, searcher._candidates(image, search_floor, pool))
            found = [dataclasses.replace(d, score=d.score * scale) for d in found]
            scored += [d for d in found if d.score >= thr]
        # the copies of one pad dropped before the count is cut, so that they do not take
        # the places of other detections (what a cut list kept comes first all the same)
        kept = _one_per_pad(sorted(scored, key=lambda d: -d.score))[: self.max_detections]
        if refiner.card.passes > 1 and kept:
            more = refiner.refine(image, [d.bbox for d in kept], passes=refiner.card.passes - 1)
            kept = _one_per_pad([_with_box(d, b) for d, b in zip(kept, more, strict=True)])
        return kept

    def _candidates(
        self, image: UInt8Array, score_threshold: float, keep: int | None = None
    ) -> list[Detection]:
        """The network's candidates scoring `score_threshold` or more, after NMS, at most
        `keep` (`max_detections` where None)."""
        blob, box = self.preprocess(image)
        return postprocess(
            self.run_raw(blob),
            self.card,
            box,
            score_threshold=score_threshold,
            nms_iou=self.nms_iou,
            max_detections=self.max_detections if keep is None else keep,
        )

    def _verified(self, image: UInt8Array, dets: list[Detection]) -> list[Detection]:
        """`dets` refined once, each scored `verified_score` of its score and the
        verifier's probability."""
        if not dets or self.box_refiner is None:
            return dets
        boxes, probs = self.box_refiner.refine_and_verify(image, [d.bbox for d in dets], passes=1)
        return [
            _with_box(d, b, verified_score(d.score, float(p)))
            for d, b, p in zip(dets, boxes, probs, strict=True)
        ]

    async def detect_async(self, image_bgr: npt.ArrayLike) -> list[Detection]:
        """`detect` in a worker thread, so that the event loop is never blocked."""
        return await asyncio.to_thread(self.detect, image_bgr)

    def close(self) -> None:
        """Releases the session once the `detect` calls under way in other threads have
        finished (it blocks for as long: a frame's detect takes milliseconds; from the event
        loop, a `detect_async` call under way is waited for too); later calls to `detect`
        raise `RuntimeError`."""
        me = threading.get_ident()
        with self._idle:
            self._state = _State.CLOSED  # no new call starts
            # releasing the sessions under a running call failed it part-way ("BoxRefiner
            # is closed" after the network had run); a call on this thread (close() from a
            # signal handler, say) cannot finish while we wait, so it is not waited for
            self._idle.wait_for(lambda: not self._calls.keys() - {me})
        self._session = None
        if self.box_refiner is not None:
            self.box_refiner.close()
        if self._searcher is not None:
            self._searcher.close()

    def __enter__(self) -> HelipadDetector:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def __repr__(self) -> str:
        w, h = self.input_size_px
        return (
            f"HelipadDetector({str(self.model_path)!r}, input={w}x{h}, "
            f"score_threshold={self.score_threshold}, nms_iou={self.nms_iou}, "
            f"state={self._state.value})"
        )
