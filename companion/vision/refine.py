"""The pad's outer outline inside a detection box, to sub-pixel precision.

`refine_outline(image, bbox)` finds edge points of the pad's outer boundary in and a little
around the box and returns them in raw pixels (OpenCV's convention: the centre of the top-left
pixel is (0, 0)), ready for `companion.estimation.localize.localize_outline`, with the ellipse
fitted through them and a quality score.

How:

1. The detector's box is tangent to the outline, so the ellipse inscribed in the box is a first
   guess. Rays from the box centre are searched from 0.6 to 1.35 times that guess's radius
   for the strongest radial intensity step (Gaussian-smoothed Sobel gradient projected on the
   ray, weighted toward the guess), once for each polarity (a dark pad on a light floor steps
   up outward, a light ring on dark ground steps down).
2. For each polarity an ellipse is fitted robustly (RANSAC over five-point `cv2.fitEllipse`
   fits, then a least-squares refit on the inliers), and the candidate that best agrees with
   the box (IoU of the ellipse's own box with it) and covers the most of its circumference
   wins; but when the two polarities found the two concentric edges of one ring (a light
   ring on dark ground has both), the outer one is the outline. A pad sheet's straight
   border, the H or a floor tile's edge do not fit one ellipse
   tangent to the box.
3. The step is searched again in a narrow band around the fitted ellipse along rays from its
   centre, located to sub-pixel by a parabola through the peak, and fitted once more; points
   farther than `inlier_px` from the final ellipse are dropped.

`quality` in [0, 1] is the product of the angular coverage (share of 16 sectors of the ellipse
holding inlier points), the inlier fraction of the final rays (of those whose point is inside
the image), and the IoU between the fitted ellipse's box (clipped to the image) and the
detection box. Below `min_quality`, with too few points, or when an edge of the fitted
ellipse's box is more than `max_edge_error` of the box size from the detection box's,
refinement fails with `OutlineNotFoundError`.

Only the part of the outline inside the image is searched: a pad cut by one border keeps its
visible arc; a box cut by two or more borders is refused.

A polygonal pad (the paper's octagon) is fitted by an ellipse too (its edge points lie within
about 4 % of the radius of it), and then recognised by the `n`-fold harmonic of the points'
radius about that ellipse (for `n` in `polygon_sides`, default 8): the points are then moved
radially onto the polygon's circumscribed ellipse, because a polygonal pad's diameter is its
circumscribed diameter (as `companion.sim.scene` and the paper's pad measure it);
`Outline.polygon_sides` says so. Where the pad's shape is known (`pad.shape` in the settings;
`pad_shape_options`), a round pad is never taken for a polygon and an octagon's points always
go onto its circumscribed ellipse, also where the harmonic is too faint to recognise it: on
validation frames 7 % of the octagons were fitted as circles through their sides (a median
7 % of range off) and 2 % of the round pads taken for octagons.

Exceptions::

    RefineError (ValueError)        every refinement failure; `reason` says why
     ├─ InvalidBoxError             a box that is NaN, empty, inverted or outside the image
     └─ OutlineNotFoundError        no ellipse of enough quality near the box
"""

from __future__ import annotations

import math
import operator
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any, Literal

import cv2
import numpy as np
import numpy.typing as npt

FloatArray = npt.NDArray[np.float64]

_SECTORS = 16
_MIN_POINTS = 10
_RANSAC_ITERATIONS = 120
_SAMPLE_STEP_PX = 0.5
# A polygon is recognised only from an outline seen nearly all round.
_POLYGON_MIN_COVERAGE = 0.8


#: the pad's shape as the settings give it (`pad.shape`): "auto" recognises an octagon by its
#: outline
PadShape = Literal["auto", "circle", "octagon"]
PAD_SHAPES: tuple[PadShape, ...] = ("auto", "circle", "octagon")


def pad_shape_options(shape: PadShape) -> dict[str, Any]:
    """`refine_outline`'s keyword arguments for a pad of `shape`: "circle", no polygon is
    recognised; "octagon", the outline is the octagon's (`known_sides=8`); "auto", the
    defaults (an octagon recognised by its harmonic)."""
    if shape == "circle":
        return {"polygon_sides": ()}
    if shape == "octagon":
        return {"known_sides": 8}
    if shape == "auto":
        return {}
    raise ValueError(f"pad shape must be one of {PAD_SHAPES}, got {shape!r}")


class RefineError(ValueError):
    """The outline could not be refined; `reason` says why."""

    def __init__(self, reason: str) -> None:
        self.reason = reason
        super().__init__(reason)


class InvalidBoxError(RefineError):
    """The box is NaN, empty, inverted, or does not overlap the image."""


class OutlineNotFoundError(RefineError):
    """No ellipse of enough quality was found near the box."""


@dataclass(frozen=True, slots=True)
class Ellipse:
    """An ellipse in pixels: centre, semi-axes and the angle of the first axis from image x
    (degrees, toward image y)."""

    centre_px: tuple[float, float]
    semi_axes_px: tuple[float, float]
    angle_deg: float

    @property
    def bbox(self) -> tuple[float, float, float, float]:
        """The axis-aligned box tangent to the ellipse, (x1, y1, x2, y2)."""
        a, b = self.semi_axes_px
        t = math.radians(self.angle_deg)
        hw = math.sqrt((a * math.cos(t)) ** 2 + (b * math.sin(t)) ** 2)
        hh = math.sqrt((a * math.sin(t)) ** 2 + (b * math.cos(t)) ** 2)
        cx, cy = self.centre_px
        return (cx - hw, cy - hh, cx + hw, cy + hh)

    def distance_px(self, points_px: npt.ArrayLike) -> FloatArray:
        """Approximate distance of points (N, 2) from the ellipse, pixels (exact on a circle;
        along the ray from the centre otherwise)."""
        pts = np.asarray(points_px, dtype=np.float64).reshape(-1, 2)
        return np.asarray(_distances_px([self], pts)[0], dtype=np.float64)

    def radius_along(self, angles_rad: FloatArray) -> FloatArray:
        """Distance from the centre to the ellipse along image directions `angles_rad`."""
        t = math.radians(self.angle_deg)
        phi = angles_rad - t
        a, b = self.semi_axes_px
        return np.asarray(
            1.0 / np.sqrt((np.cos(phi) / a) ** 2 + (np.sin(phi) / b) ** 2), dtype=np.float64
        )


@dataclass(frozen=True, slots=True, eq=False)
class Outline:
    """The refined outline: its edge points (raw pixels, (N, 2)), the ellipse through them,
    and how much to trust it (see the module docstring)."""

    points_px: FloatArray
    ellipse: Ellipse
    quality: float
    rms_px: float
    coverage: float
    inlier_fraction: float
    box_iou: float
    polarity: int
    """+1: the image brightens outward across the outline; -1: it darkens."""
    polygon_sides: int | None = None
    """Set when the outline was taken for a regular polygon of this many sides, recognised
    by its harmonic or known (`known_sides`); the points and the ellipse are then those of
    its circumscribed ellipse (see the module docstring), while `quality`, `rms_px`,
    `coverage`, `inlier_fraction` and `box_iou` stay those of the fit before the move."""
    polygon_recognised: bool = False
    """Whether the outline's harmonic recognised the polygon (with `known_sides`, whether it
    would have, seen nearly all round: False where the polygon was only assumed)."""


def _check_box(bbox: Sequence[float] | FloatArray, width: int, height: int) -> FloatArray:
    box = np.asarray(bbox, dtype=np.float64).reshape(-1)
    if box.shape != (4,):
        raise InvalidBoxError(f"box must be (x1, y1, x2, y2), got {box.size} numbers")
    if not np.all(np.isfinite(box)):
        raise InvalidBoxError("box contains NaN or infinity")
    if box[2] <= box[0] or box[3] <= box[1]:
        raise InvalidBoxError(f"box has zero or negative size: {box.tolist()}")
    if box[2] <= 0 or box[3] <= 0 or box[0] >= width or box[1] >= height:
        raise InvalidBoxError(f"box {box.tolist()} does not overlap the {width}x{height} image")
    if box[0] < -width or box[1] < -height or box[2] > 2 * width or box[3] > 2 * height:
        # (a box of 1e9 px sized the search past memory: 5.6 GiB asked for)
        raise InvalidBoxError(
            f"box {box.tolist()} reaches more than the image's size past the {width}x{height} "
            "image (a detector's box lies inside it)"
        )
    return box


def _iou(a: Sequence[float], b: Sequence[float]) -> float:
    ix = max(0.0, min(a[2], b[2]) - max(a[0], b[0]))
    iy = max(0.0, min(a[3], b[3]) - max(a[1], b[1]))
    inter = ix * iy
    union = (a[2] - a[0]) * (a[3] - a[1]) + (b[2] - b[0]) * (b[3] - b[1]) - inter
    return inter / union if union > 0 else 0.0


def _from_cv(fit: tuple[Sequence[float], Sequence[float], float]) -> Ellipse | None:
    (cx, cy), (w, h), angle = fit
    if not (math.isfinite(cx) and math.isfinite(cy) and w > 0 and h > 0):
        return None
    if not (math.isfinite(w) and math.isfinite(h)):
        return None
    return Ellipse((float(cx), float(cy)), (float(w) / 2.0, float(h) / 2.0), float(angle))


def _fit(points: FloatArray) -> Ellipse | None:
    if len(points) < 5:
        return None
    try:
        return _from_cv(cv2.fitEllipseDirect(points.astype(np.float32).reshape(-1, 1, 2)))
    except cv2.error:
        return None


class _Gradients:
    """Smoothed image gradients over a window of the image, sampled at sub-pixel points."""

    def __init__(self, gray: npt.NDArray[np.float32], x0: int, y0: int, sigma_px: float):
        blurred = cv2.GaussianBlur(gray, (0, 0), sigma_px) if sigma_px > 0 else gray
        self.gx = cv2.Sobel(blurred, cv2.CV_32F, 1, 0, ksize=3, scale=1 / 8)
        self.gy = cv2.Sobel(blurred, cv2.CV_32F, 0, 1, ksize=3, scale=1 / 8)
        self.x0, self.y0 = x0, y0
        self.h, self.w = gray.shape

    def radial(self, xs: FloatArray, ys: FloatArray, dx: FloatArray, dy: FloatArray) -> FloatArray:
        """Gradient along (dx, dy) at image points (xs, ys) (same shape); NaN outside."""
        mx = (xs - self.x0).astype(np.float32)
        my = (ys - self.y0).astype(np.float32)
        gx = cv2.remap(
            self.gx, mx, my, cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT, borderValue=np.nan
        )
        gy = cv2.remap(
            self.gy, mx, my, cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT, borderValue=np.nan
        )
        inside = (mx >= 1) & (my >= 1) & (mx <= self.w - 2) & (my <= self.h - 2)
        out = gx * dx + gy * dy
        return np.asarray(np.where(inside, out, np.nan), dtype=np.float64)


def _search(
    grads: _Gradients,
    centre: tuple[float, float],
    angles: FloatArray,
    r_lo: FloatArray,
    r_hi: FloatArray,
    r_prior: FloatArray | None,
    prior_sigma: float,
    polarity: int,
    *,
    inner_px: float = 0.0,
    blur_px: float = 1.0,
) -> tuple[FloatArray, FloatArray]:
    """The strongest step of `polarity` along each ray, sub-pixel; returns points (M, 2) and
    their strengths (M,), for the rays where one was found.

    With `inner_px` > 0 the step is searched from `r_lo + inner_px` only, and the `inner_px`
    before it are searched for the opposite step of a thin line (a printed ring thinner than
    the blur): the two peaks then straddle the line's centre, about `blur_px` (the total blur,
    sigma) beyond each of its edges when it is unresolved, so the outer edge is taken at
    centre + sqrt((separation / 2)^2 - blur_px^2)."""
    span = float(np.max(r_hi - r_lo))
    n = max(3, math.ceil(span / _SAMPLE_STEP_PX) + 1)
    t = np.linspace(0.0, 1.0, n)
    radii = r_lo[:, None] + (r_hi - r_lo)[:, None] * t[None, :]
    dx = np.cos(angles)[:, None] * np.ones_like(radii)
    dy = np.sin(angles)[:, None] * np.ones_like(radii)
    xs = centre[0] + radii * dx
    ys = centre[1] + radii * dy
    g = polarity * grads.radial(xs, ys, dx, dy)
    score = np.nan_to_num(g, nan=-np.inf)
    if r_prior is not None:
        weight = np.exp(-0.5 * ((radii / r_prior[:, None] - 1.0) / prior_sigma) ** 2)
        score = np.where(score > 0, score * weight, score)
    if inner_px > 0:
        score = np.where(radii >= r_lo[:, None] + inner_px, score, -np.inf)
    k = np.argmax(score, axis=1)
    rows = np.arange(len(angles))
    best = score[rows, k]
    ok = np.isfinite(best) & (best > 0) & (k > 0) & (k < n - 1)
    rows, k = rows[ok], k[ok]
    step = (r_hi - r_lo)[rows] / (n - 1)
    r = radii[rows, k] + _peak_offset(g, rows, k) * step
    strength = g[rows, k]
    if inner_px > 0 and len(rows):
        # An opposite step just inside the peak, nearly as strong, makes a thin line (a ring
        # printed thinner than the blur): the peak is its outer edge, moved out by the blur.
        # (Looking outward too, for a light rim's inner edge, found the sheet's border and
        # floor tiles as often as the rim on the synthetic set, so it is not done.)
        col = np.arange(n)[None, :]
        reach = np.ceil(inner_px / step)[:, None]
        neg = np.nan_to_num(-g[rows], nan=-np.inf)
        rr = np.arange(len(rows))
        window = (col < k[:, None]) & (col >= k[:, None] - reach)
        opp = np.where(window, neg, -np.inf)
        j = np.argmax(opp, axis=1)
        thin = (opp[rr, j] > 0.4 * strength) & (j > 0)
        if np.any(thin):
            jt = j[thin]
            r_in = radii[rows[thin], jt] + _peak_offset(-g, rows[thin], jt) * step[thin]
            r_out = r[thin]
            half = np.sqrt(np.clip(((r_out - r_in) / 2) ** 2 - blur_px**2, 0.0, None))
            r[thin] = (r_out + r_in) / 2 + half
    pts = np.column_stack(
        (centre[0] + r * np.cos(angles[rows]), centre[1] + r * np.sin(angles[rows]))
    )
    return pts, strength


def _peak_offset(
    g: FloatArray, rows: npt.NDArray[np.int64], k: npt.NDArray[np.int64]
) -> FloatArray:
    """Sub-sample offset of the peaks g[rows, k], from a parabola through three samples."""
    n = g.shape[1]
    km, kp = np.clip(k - 1, 0, n - 1), np.clip(k + 1, 0, n - 1)
    a, b, c = g[rows, km], g[rows, k], g[rows, kp]
    denom = a - 2 * b + c
    with np.errstate(divide="ignore", invalid="ignore"):
        offset = np.where(denom < 0, 0.5 * (a - c) / denom, 0.0)
    return np.asarray(np.clip(np.nan_to_num(offset), -0.5, 0.5), dtype=np.float64)


def _distances_px(ellipses: Sequence[Ellipse], points: FloatArray) -> FloatArray:
    """`Ellipse.distance_px` of `points` (N, 2) for each ellipse, (K, N): one array operation
    for many ellipses (RANSAC scores its fits so)."""
    centres = np.array([e.centre_px for e in ellipses], dtype=np.float64)
    # math.cos/sin per ellipse, so that a batch gives each ellipse's values to the bit
    cos = np.array([math.cos(math.radians(e.angle_deg)) for e in ellipses])[:, None]
    sin = np.array([math.sin(math.radians(e.angle_deg)) for e in ellipses])[:, None]
    axes = np.array([e.semi_axes_px for e in ellipses], dtype=np.float64)
    a, b = axes[:, :1], axes[:, 1:]
    dx = points[None, :, 0] - centres[:, :1]
    dy = points[None, :, 1] - centres[:, 1:]
    u = dx * cos + dy * sin
    v = -dx * sin + dy * cos
    rho = np.sqrt((u / a) ** 2 + (v / b) ** 2)
    norm = np.hypot(u, v)
    with np.errstate(divide="ignore", invalid="ignore"):
        dist = np.where(rho > 0, norm * np.abs(1.0 - 1.0 / rho), np.minimum(a, b))
    return np.asarray(dist, dtype=np.float64)


# RANSAC fits this many samples between checks for a fit that every point agrees with.
_RANSAC_BATCH = 16


def _ransac(
    points: FloatArray, threshold_px: float, rng: np.random.Generator
) -> tuple[Ellipse, npt.NDArray[np.bool_]] | None:
    n = len(points)
    if n < _MIN_POINTS:
        return None
    too_big = 10 * (np.ptp(points, axis=0).max() + 1)
    best_inliers: npt.NDArray[np.bool_] | None = None
    best_count = 0
    done = 0
    # Each sample is drawn and fitted in turn, and the fits are scored a batch at a time (the
    # points' distances to all of them in one array operation: most of the time went on
    # scoring one fit after another). The result, and the generator's state after it, are
    # those of scoring each fit as it comes and stopping at the first that every point fits.
    while done < _RANSAC_ITERATIONS:
        state = rng.bit_generator.state
        batch = min(_RANSAC_BATCH, _RANSAC_ITERATIONS - done)
        fits: list[tuple[int, Ellipse]] = []
        for k in range(batch):
            e = _fit(points[rng.choice(n, 5, replace=False)])
            if e is not None and max(e.semi_axes_px) <= too_big:
                fits.append((k, e))
        done += batch
        if not fits:
            continue
        inliers = _distances_px([e for _, e in fits], points) < threshold_px
        counts = inliers.sum(axis=1)
        full = np.flatnonzero(counts == n)
        if len(full):
            # the first fit of every point ends the search: undo the draws after it
            last = fits[int(full[0])][0]
            rng.bit_generator.state = state
            for _ in range(last + 1):
                rng.choice(n, 5, replace=False)
            counts = counts[: int(full[0]) + 1]
            done = _RANSAC_ITERATIONS
        top = int(np.argmax(counts))  # the first of the highest, as a running best keeps
        if counts[top] > best_count:
            best_count, best_inliers = int(counts[top]), inliers[top]
    if best_inliers is None or best_count < _MIN_POINTS:
        return None
    e = _fit(points[best_inliers])
    if e is None:
        return None
    return e, e.distance_px(points) < threshold_px


def _coverage(ellipse: Ellipse, points: FloatArray) -> float:
    if len(points) == 0:
        return 0.0
    t = math.radians(ellipse.angle_deg)
    d = points - np.asarray(ellipse.centre_px)
    u = d[:, 0] * math.cos(t) + d[:, 1] * math.sin(t)
    v = -d[:, 0] * math.sin(t) + d[:, 1] * math.cos(t)
    a, b = ellipse.semi_axes_px
    phase = np.arctan2(v / b, u / a)
    sectors = np.floor((phase + np.pi) / (2 * np.pi) * _SECTORS).astype(int) % _SECTORS
    return len(np.unique(sectors)) / _SECTORS


def _polygon_mean_radius(sides: int) -> float:
    """Mean distance of a regular polygon's boundary from its centre, circumradius 1."""
    t = math.pi / sides
    return math.cos(t) * (sides / math.pi) * math.log(1.0 / math.cos(t) + math.tan(t))


def _polygon_harmonic(sides: int) -> float:
    """Amplitude of the `sides`-fold harmonic of a regular polygon's radius (circumradius
    1), by quadrature."""
    theta = np.linspace(0.0, 2.0 * np.pi / sides, 512, endpoint=False)
    phi = theta - np.pi / sides
    r = math.cos(math.pi / sides) / np.cos(phi)
    return float(2.0 * np.mean(r * np.cos(sides * theta)))


def _circumscribe(
    ellipse: Ellipse, points: FloatArray, sides: int, *, known: bool = False
) -> tuple[FloatArray, Ellipse, bool] | None:
    """If the points' radius about the ellipse (in its own normalised frame) carries the
    `sides`-fold harmonic of a regular polygon, the points moved radially onto the polygon's
    circumscribed ellipse, that ellipse and True; else None. With `known` (the pad is known to
    be that polygon) they are moved whatever the harmonic, and the flag says whether it would
    have recognised the polygon (also from an outline seen only in part, where the fit of the
    mean radius and the harmonic stays well posed)."""
    t = math.radians(ellipse.angle_deg)
    cos_t, sin_t = math.cos(t), math.sin(t)
    d = points - np.asarray(ellipse.centre_px)
    a, b = ellipse.semi_axes_px
    u = (d[:, 0] * cos_t + d[:, 1] * sin_t) / a
    v = (-d[:, 0] * sin_t + d[:, 1] * cos_t) / b
    rho = np.hypot(u, v)
    theta = np.arctan2(v, u)
    design = np.column_stack((np.ones_like(theta), np.cos(sides * theta), np.sin(sides * theta)))
    coef, *_ = np.linalg.lstsq(design, rho, rcond=None)
    resid = rho - design @ coef
    dof = max(1, len(rho) - 3)
    se = float(np.sqrt(resid @ resid / dof) * math.sqrt(2.0 / len(rho)))
    amplitude = float(math.hypot(coef[1], coef[2]))
    mean = float(coef[0])
    # Expected amplitude relative to the mean radius; blur rounds the corners, so accept
    # down to 40 % of it.
    expected = _polygon_harmonic(sides) / _polygon_mean_radius(sides)
    ratio = amplitude / mean
    recognised = amplitude > 6.0 * se and 0.4 * expected <= ratio <= 1.6 * expected
    if not (recognised or known):
        return None
    k = mean / _polygon_mean_radius(sides)
    scale = k / rho
    moved = np.asarray(ellipse.centre_px) + d * scale[:, None]
    return moved, Ellipse(ellipse.centre_px, (a * k, b * k), ellipse.angle_deg), recognised


def _edge_error(
    fitted: Sequence[float], box: Sequence[float] | FloatArray, width: int, height: int
) -> float:
    """Largest mismatch between the fitted outline's box and the detection box, over the
    box's edges, as a fraction of the box size. On an edge at the image border the fitted
    box need only reach the border."""
    size = max(box[2] - box[0], box[3] - box[1])
    errors = []
    for k, limit in ((0, 0.0), (1, 0.0), (2, width - 1.0), (3, height - 1.0)):
        at_border = abs(box[k] - limit) <= 1.5
        if at_border:
            beyond = fitted[k] <= limit + 1.0 if k < 2 else fitted[k] >= limit - 1.0
            errors.append(0.0 if beyond else abs(fitted[k] - limit))
        else:
            errors.append(abs(fitted[k] - box[k]))
    return float(max(errors) / size)


def _mean_radius(e: Ellipse) -> float:
    return math.sqrt(e.semi_axes_px[0] * e.semi_axes_px[1])


def _outer_candidate(
    candidates: list[tuple[float, Ellipse, int]],
    box: FloatArray,
    size: float,
    width: int,
    height: int,
) -> tuple[float, Ellipse, int]:
    """The better-scoring candidate, unless the two polarities found the two edges of one
    ring (a light ring on dark ground, a dark ring on paper): concentric, the outer at most
    25 % larger, nearly as good a fit and as close to the box. The outline is then the outer
    edge."""
    best = max(candidates, key=lambda c: c[0])
    if len(candidates) < 2:
        return best
    small, big = sorted(candidates, key=lambda c: _mean_radius(c[1]))
    shift = math.dist(small[1].centre_px, big[1].centre_px)
    ratio = _mean_radius(big[1]) / _mean_radius(small[1])
    if (
        shift < 0.03 * size
        and 1.0 < ratio < 1.25
        and big[0] >= 0.7 * small[0]
        and _edge_error(big[1].bbox, box, width, height)
        <= _edge_error(small[1].bbox, box, width, height) + 0.02
    ):
        return big
    return best


def _clip_box(
    box: Sequence[float] | FloatArray, width: int, height: int
) -> tuple[float, float, float, float]:
    return (
        min(max(box[0], 0.0), width - 1.0),
        min(max(box[1], 0.0), height - 1.0),
        min(max(box[2], 0.0), width - 1.0),
        min(max(box[3], 0.0), height - 1.0),
    )


def _sides(n: object, what: str) -> int:
    """`n` as a polygon's number of sides: an int or a numpy integer >= 3 (not 8.0, not a
    bool); `ValueError` naming `what` otherwise."""
    bad = ValueError(f"{what} must be integers >= 3, got {n!r}")
    if isinstance(n, bool):
        raise bad
    try:
        sides = operator.index(n)  # type: ignore[arg-type]
    except TypeError:
        raise bad from None
    if sides < 3:
        raise bad
    return sides


def refine_outline(
    image: npt.ArrayLike,
    bbox: Sequence[float] | FloatArray,
    *,
    n_rays: int = 180,
    margin: float = 0.35,
    inlier_px: float | None = None,
    min_quality: float = 0.5,
    min_size_px: float = 30.0,
    max_edge_error: float = 0.15,
    polygon_sides: Sequence[int] = (8,),
    known_sides: int | None = None,
    seed: int = 0,
) -> Outline:
    """The pad's outer outline near `bbox` (x1, y1, x2, y2), raw pixels; see the module
    docstring. Raises `InvalidBoxError` or `OutlineNotFoundError`.

    - `image`: BGR or grayscale uint8.
    - `n_rays`: rays searched around the outline.
    - `margin`: how far beyond the box the first search reaches, a fraction of its size.
    - `inlier_px`: the final fit's tolerance (default: 1 px plus 1 % of the box size).
    - `min_quality`: the least `quality` accepted.
    - `min_size_px`: narrower boxes are refused (an outline a few pixels across fixes the
      range worse than the box itself does).
    - `max_edge_error`: the most any edge of the fitted ellipse's box may differ from the
      detection box's, a fraction of the box size (an edge on the image border need only be
      reached).
    - `polygon_sides`: the regular polygons recognised (empty: none, as for a pad known to be
      round: `pad_shape_options("circle")`).
    - `known_sides`: the pad is known to be a regular polygon of this many sides
      (`pad_shape_options("octagon")`): its points always go onto the polygon's circumscribed
      ellipse, also where the harmonic is too faint to recognise it (a small or blurred
      octagon, whose sides' mean radius is 5 % short of the circumscribed one);
      `polygon_sides` is then not used (its entries are still checked).
    - `seed`: fixes RANSAC.
    """
    if known_sides is not None:
        known_sides = _sides(known_sides, "known_sides")
    polygon_sides = tuple(_sides(n, "polygon_sides entries") for n in polygon_sides)
    arr = np.asarray(image)
    # checked before OpenCV sees it: a float64, bool, 2-channel or empty image was a cv2.error
    if arr.ndim not in (2, 3) or arr.size == 0 or (arr.ndim == 3 and arr.shape[2] not in (1, 3, 4)):
        raise InvalidBoxError(f"image must be HxW, HxWx1, HxWx3 or HxWx4, got shape {arr.shape}")
    if arr.ndim == 3 and arr.shape[2] > 1 and arr.dtype not in (np.uint8, np.uint16, np.float32):
        # (only the colour conversion needs these; grey of any number type is cast)
        raise InvalidBoxError(f"a colour image must be uint8, uint16 or float32, got {arr.dtype}")
    if arr.ndim == 3:
        arr = arr[..., 0] if arr.shape[2] == 1 else cv2.cvtColor(arr[..., :3], cv2.COLOR_BGR2GRAY)
    height, width = arr.shape
    box = _check_box(bbox, width, height)
    bw, bh = box[2] - box[0], box[3] - box[1]
    size = max(bw, bh)
    if min(bw, bh) < min_size_px:
        raise OutlineNotFoundError(
            f"box too small to refine ({bw:.1f}x{bh:.1f} px, min {min_size_px:g} px)"
        )
    cut = int(box[0] <= 1.5) + int(box[1] <= 1.5)
    cut += int(box[2] >= width - 2.5) + int(box[3] >= height - 2.5)
    if cut >= 2:
        # Too little of the outline is left to fix an ellipse, and the box no longer bounds it.
        raise OutlineNotFoundError(f"the box is cut by the image border on {cut} sides")
    pad = margin * size + 4
    x0 = max(0, math.floor(box[0] - pad))
    y0 = max(0, math.floor(box[1] - pad))
    x1 = min(width, math.ceil(box[2] + pad) + 1)
    y1 = min(height, math.ceil(box[3] + pad) + 1)
    gray = arr[y0:y1, x0:x1].astype(np.float32)
    # Smooth in proportion to the pad's size: texture inside the pad and sensor noise fade,
    # the outline's step survives (its location does not move under a symmetric blur).
    sigma = float(np.clip(size / 150.0, 0.8, 3.0))
    grads = _Gradients(gray, x0, y0, sigma)
    # Total blur of an edge: ours, plus about half a pixel from the sensor and the optics.
    blur = math.hypot(sigma, 0.5)
    rng = np.random.default_rng(seed)
    tol = 1.0 + 0.01 * size if inlier_px is None else inlier_px
    ransac_tol = max(tol, 0.04 * size / 2 + 1.0)

    centre = ((box[0] + box[2]) / 2.0, (box[1] + box[3]) / 2.0)
    guess = Ellipse(centre, (bw / 2.0, bh / 2.0), 0.0)
    angles = np.linspace(-np.pi, np.pi, n_rays, endpoint=False)
    r_guess = guess.radius_along(angles)
    candidates: list[tuple[float, Ellipse, int]] = []
    for polarity in (1, -1):
        pts, _ = _search(
            grads, centre, angles, 0.6 * r_guess, 1.35 * r_guess, r_guess, 0.15, polarity
        )
        found = _ransac(pts, ransac_tol, rng)
        if found is None:
            continue
        e, inliers = found
        agree = _iou(_clip_box(e.bbox, width, height), _clip_box(box, width, height))
        score = agree * _coverage(e, pts[inliers]) * float(inliers.mean())
        candidates.append((score, e, polarity))
    if not candidates:
        raise OutlineNotFoundError("no elliptical edge near the box")
    _, ellipse, polarity = _outer_candidate(candidates, box, size, width, height)

    # Narrow search around the fitted ellipse, along rays from its centre; fit again.
    band = max(2.0, 0.05 * size)
    for _ in range(2):
        c = ellipse.centre_px
        r_fit = ellipse.radius_along(angles)
        inner = 3.0 * blur + 1.0
        pts, _ = _search(
            grads,
            c,
            angles,
            np.maximum(r_fit - band - inner, 1.0),
            r_fit + band,
            None,
            1.0,
            polarity,
            inner_px=inner,
            blur_px=blur,
        )
        # Points at the image border are where the pad is cut off, not its outline.
        keep = (
            (pts[:, 0] > 1.5)
            & (pts[:, 1] > 1.5)
            & (pts[:, 0] < width - 2.5)
            & (pts[:, 1] < height - 2.5)
        )
        pts = pts[keep]
        if len(pts) < _MIN_POINTS:
            raise OutlineNotFoundError(f"only {len(pts)} outline points found")
        inliers = ellipse.distance_px(pts) < max(tol, band / 2)
        refit = _fit(pts[inliers])
        if refit is None:
            raise OutlineNotFoundError("the outline points do not fit an ellipse")
        ellipse = refit
        band = max(1.5, 3.0 * tol)

    dist = ellipse.distance_px(pts)
    inliers = dist < tol
    points = pts[inliers]
    if len(points) < _MIN_POINTS:
        raise OutlineNotFoundError(f"only {len(points)} outline points within {tol:.1f} px")
    coverage = _coverage(ellipse, points)
    c = ellipse.centre_px
    r_fit = ellipse.radius_along(angles)
    on_ellipse = np.column_stack((c[0] + r_fit * np.cos(angles), c[1] + r_fit * np.sin(angles)))
    visible = (
        (on_ellipse[:, 0] > 1.5)
        & (on_ellipse[:, 1] > 1.5)
        & (on_ellipse[:, 0] < width - 2.5)
        & (on_ellipse[:, 1] < height - 2.5)
    )
    fraction = len(points) / max(1, int(visible.sum()))
    agree = _iou(_clip_box(ellipse.bbox, width, height), _clip_box(box, width, height))
    quality = coverage * min(1.0, fraction) * agree
    edge_error = _edge_error(ellipse.bbox, box, width, height)
    if edge_error > max_edge_error:
        raise OutlineNotFoundError(
            f"the fitted outline's box is {edge_error:.0%} of the box size off one of its "
            f"edges (max {max_edge_error:.0%})"
        )
    if quality < min_quality:
        raise OutlineNotFoundError(
            f"outline quality {quality:.2f} below {min_quality} (coverage {coverage:.2f}, "
            f"inliers {fraction:.2f}, box IoU {agree:.2f})"
        )
    sides = None
    recognised = False
    if known_sides is not None:
        moved = _circumscribe(ellipse, points, known_sides, known=True)
        assert moved is not None  # known: always moved
        points, ellipse, sides = moved[0], moved[1], known_sides
        recognised = moved[2] and coverage >= _POLYGON_MIN_COVERAGE
    elif coverage >= _POLYGON_MIN_COVERAGE:
        for n in polygon_sides:
            moved = _circumscribe(ellipse, points, n)
            if moved is not None:
                points, ellipse, sides, recognised = moved[0], moved[1], n, True
                break
    return Outline(
        points_px=np.asarray(points, dtype=np.float64),
        polygon_sides=sides,
        polygon_recognised=recognised,
        ellipse=ellipse,
        quality=float(quality),
        rms_px=float(np.sqrt(np.mean(dist[inliers] ** 2))),
        coverage=float(coverage),
        inlier_fraction=float(min(1.0, fraction)),
        box_iou=float(agree),
        polarity=polarity,
    )
