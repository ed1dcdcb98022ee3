"""From a box (or the pad's outline) in the image, the attitude and the pad's size, to metres.

Every solver takes raw (distorted) pixels, the `CameraModel`, the camera -> NED rotation at the
frame's capture time, and the pad's diameter, and returns a `TargetFix` whose `p_ned` is the
vector from the camera to the pad centre in NED axes, metres.

Methods (`localize(..., method=...)` and `localize_outline`):

- `paper`: the published model. The box's top-left and bottom-right corners are taken as two
  ground points (z = 0); their projection constraints (four equations) plus a scale
  constraint (the two points are `corner_distance_m` apart, by default the pad diameter, as
  the paper chose) give five equations in five unknowns (x1, y1, x2, y2, h), solved with
  `scipy.optimize.least_squares(method="trf")` from a fixed initial guess; where it does
  not converge from there (far, oblique views), that is an error.
- `corners`: the same model in closed form: each corner ray meets the ground at h / d_z times
  the ray, so h = D / |d1/d1z - d2/d2z|. Agrees with `paper` to solver precision.
- `tangent`: each box edge back-projects to a plane through the camera tangent to the pad's
  round outline. For a circle of radius r, centre C and plane normal n (known from the
  attitude), the plane with unit normal m (pad on its positive side) is tangent iff
  m . C = r sqrt(1 - (m . n)^2): linear in C, so three or four edges give C by linear least
  squares. With lens distortion a straight box edge is not a straight line in the ideal
  image; the plane is taken through the edge's tangent point and the local direction of the
  undistorted edge there, and the tangent points are refined from the solution (exact at
  convergence). Edges on the image border carry no information and are dropped, and so is
  an edge whose tangent point (on the solved circle) lies outside the image: there the box's
  edge is where the border cuts the outline, not a tangent. An edge near the border that
  stops short of it is dropped too where the pad fixed by the other three edges crosses the
  border on its side (a box of a cut pad that does not quite reach the border).
- `outline`: points of the pad's outline are undistorted and fitted with a conic (by
  hyper-accurate least squares, unbiased under pixel noise to second order); the cone
  through it cut by a plane of the known normal is a circle whose centre and radius, scaled
  to the pad's radius, give the pad centre.

The covariance is the configured pixel noise (`pixel_sigma_px`, independent on each box edge
or outline point) propagated through each solver's Jacobian.

Exceptions::

    LocalizationError (ValueError)          every failure; `reason` says why (raised itself
     │                                      when the paper's solver does not converge)
     ├─ InvalidInputError                   NaN, empty or inverted box, a box outside the
     │                                      image, too few edges/points
     ├─ HorizonError                        a ray at or above the horizon
     └─ ImplausibleFixError                 pad behind the camera, above it, or too far
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Literal

import numpy as np
import numpy.typing as npt
from scipy.optimize import least_squares
from scipy.spatial.transform import Rotation

from companion.messages import TargetFix
from companion.vision.camera import CameraModel, ProjectionError

FloatArray = npt.NDArray[np.float64]
METHODS: tuple[str, ...] = ("paper", "corners", "tangent", "outline")

_DOWN = np.array([0.0, 0.0, 1.0])
# Rays whose NED z component is below this point at (or above) the horizon.
_HORIZON_EPS = 1e-9
# Finite-difference step for the covariance, pixels.
_FD_STEP_PX = 1e-2
# The tangent points are re-found from the solved circle until they move less than this.
_TANGENT_TOL_PX = 1e-4
_TANGENT_MAX_ITER = 6
_CIRCLE_SAMPLES = 64
# The paper's five residuals are dimensionless; a converged solve leaves about 1e-15.
_PAPER_MAX_RESIDUAL = 1e-6
# An edge this close to the image border (a fraction of the box's size) is checked against
# the pad that the other three edges fix: if that pad crosses the border, the edge is no
# tangent.
_BORDER_CHECK_FRACTION = 0.2
# ... and it crosses the border only where it reaches past it by more than this fraction of
# the box's size: the three-edge solve of a pad wholly in view near the border can reach past
# it by a little (on 532 validation frames with the shipped detector's boxes: without this, 5
# such pads lost an edge (p90 error 7.17 against 7.03 %); with it, 2)
_BORDER_CROSS_FRACTION = 0.05
# A box edge this close to its image border (pixels) may be where the border cuts the pad;
# two such edges at a corner leave the pad undetermined (only two tangents are known for
# sure): refused. Solved as tangents, a pad cut at the top-right corner with its box 1.5 px
# short of the right border came out at twice its height, with a sigma of 1 %. (A slack
# growing with the box, 3 % of it, refused good fixes of big pads near a border and caught
# no more bad ones, in a review's random descents.)
_CORNER_SLACK_PX = 3.0
# Outline points used for the covariance's Jacobian (it scales to the whole outline).
_OUTLINE_COV_POINTS = 12


class LocalizationError(ValueError):
    """The pad could not be localized; `reason` says why."""

    def __init__(self, reason: str) -> None:
        self.reason = reason
        super().__init__(reason)


class InvalidInputError(LocalizationError):
    """The box or outline itself is unusable (NaN, empty, inverted, too few edges or points)."""


class HorizonError(LocalizationError):
    """A ray of the box or outline points at or above the horizon: it never meets the ground."""


class ImplausibleFixError(LocalizationError):
    """The solution puts the pad behind the camera, above it, or implausibly far."""


Edge = Literal["left", "right", "top", "bottom"]


def localize(
    bbox: Sequence[float] | FloatArray,
    *,
    camera: CameraModel,
    cam_to_ned: Rotation,
    pad_diameter_m: float,
    method: str = "tangent",
    pixel_sigma_px: float = 1.0,
    corner_distance_m: float | None = None,
    border_margin_px: float = 1.0,
    max_range_m: float = 100.0,
) -> TargetFix:
    """Localizes the pad from its bounding box `(x1, y1, x2, y2)` in raw pixels.

    `method` is `"paper"`, `"corners"` or `"tangent"` (see the module docstring).
    `corner_distance_m` (paper/corners only) is the ground distance assumed between the box's
    top-left and bottom-right corners; unset, the pad diameter (the paper's choice).
    `border_margin_px` (tangent only): an edge this close to the image border is dropped.
    Raises a `LocalizationError` subclass, with its reason, for degenerate input.
    """
    box = _check_box(bbox)
    far_x, far_y = camera.width - 0.5, camera.height - 0.5
    if min(box[2], box[3]) <= -0.5 or box[0] >= far_x or box[1] >= far_y:
        raise InvalidInputError(
            f"box {box.tolist()} does not overlap the {camera.width}x{camera.height} image "
            "(a box from frames of another size than the calibration?)"
        )
    if not _within_reach(box.reshape(2, 2), camera):
        raise InvalidInputError(
            f"box {box.tolist()} reaches more than the image's size past the "
            f"{camera.width}x{camera.height} image (a detector's box lies inside it)"
        )
    _check_common(pad_diameter_m, pixel_sigma_px, max_range_m)
    if method in ("paper", "corners"):
        distance = pad_diameter_m if corner_distance_m is None else corner_distance_m
        if not (np.isfinite(distance) and distance > 0):
            raise InvalidInputError(f"corner distance must be positive, got {distance}")
        # Both methods solve the same model, so they share its covariance.
        p_ned, jac = _corners_with_jacobian(box, camera, cam_to_ned, distance)
        residual = 0.0
        if method == "paper":
            p_ned, residual = _solve_paper(box, camera, cam_to_ned, distance)
        fix = TargetFix(
            p_ned=p_ned,
            cov_ned=pixel_sigma_px**2 * jac @ jac.T,
            residual=residual,
            method=method,
            edges_used=("top_left", "bottom_right"),
        )
    elif method == "tangent":
        if not (np.isfinite(border_margin_px) and border_margin_px >= 0):
            # (NaN dropped every edge, and the message blamed the image border)
            raise InvalidInputError(f"border margin must be >= 0, got {border_margin_px}")
        try:
            fix = _solve_tangent(
                box, camera, cam_to_ned, pad_diameter_m / 2.0, pixel_sigma_px, border_margin_px
            )
        except (ProjectionError, np.linalg.LinAlgError) as exc:
            # a box too small to give independent tangents, or one whose tangent points
            # project nowhere (reaching far out of a strongly distorted image)
            raise InvalidInputError(f"box {box.tolist()}: no tangent solution: {exc}") from exc
    elif method == "outline":
        raise InvalidInputError("method 'outline' takes outline points: use localize_outline")
    else:
        raise InvalidInputError(f"unknown method {method!r}; expected one of {METHODS}")
    _check_plausible(fix.p_ned, cam_to_ned, max_range_m)
    return fix


def localize_outline(
    points_px: npt.ArrayLike,
    *,
    camera: CameraModel,
    cam_to_ned: Rotation,
    pad_diameter_m: float,
    pixel_sigma_px: float = 1.0,
    max_range_m: float = 100.0,
) -> TargetFix:
    """Localizes the pad from points of its round outer outline, shape (N, 2), raw pixels.

    Needs at least 6 points spread around the outline. The fix's `residual` is
    `|r1 - r2| / (r1 + r2)` of the two radii of the fitted outline in the pad plane (0 for a
    perfect circle under the given attitude).
    """
    pts = np.asarray(points_px, dtype=np.float64)
    if pts.ndim != 2 or pts.shape[1] != 2:
        raise InvalidInputError(f"outline points must have shape (N, 2), got {pts.shape}")
    if len(pts) < 6:
        raise InvalidInputError(f"need at least 6 outline points, got {len(pts)}")
    if not np.all(np.isfinite(pts)):
        raise InvalidInputError("outline points contain NaN or infinity")
    if not np.any(camera.contains(pts)) or not _within_reach(pts, camera):
        raise InvalidInputError(
            f"outline points do not lie on the {camera.width}x{camera.height} image (points "
            "from frames of another size than the calibration?)"
        )
    _check_common(pad_diameter_m, pixel_sigma_px, max_range_m)
    radius = pad_diameter_m / 2.0
    n_cam = cam_to_ned.inv().apply(_DOWN)
    xy = camera.undistort_points(pts)
    rays_ned = cam_to_ned.apply(np.column_stack((xy, np.ones(len(xy)))))
    if np.any(rays_ned[:, 2] <= _HORIZON_EPS):
        raise HorizonError("an outline point's ray is at or above the horizon")
    if float(np.ptp(pts, axis=0).min()) < _MIN_OUTLINE_SPAN_PX:
        raise InvalidInputError(
            f"outline points span under {_MIN_OUTLINE_SPAN_PX:g} px on an axis: not an outline"
        )
    try:
        centres, mismatch = _outline_centres(xy[None], n_cam, radius)
    except np.linalg.LinAlgError as exc:
        raise InvalidInputError(f"no conic fits the outline points: {exc}") from exc
    c_cam = centres[0]
    if not np.all(np.isfinite(c_cam)):
        raise InvalidInputError("no conic fits the outline points (degenerate, e.g. collinear)")

    # Jacobian on an even subsample, scaled to the whole outline: the fit averages the noise
    # of all N points, so its variance shrinks as M/N.
    m = min(_OUTLINE_COV_POINTS, len(pts))
    idx = np.linspace(0, len(pts), m, endpoint=False).astype(int)
    sub_px = pts[idx]
    sub_xy = xy[idx]
    step = _FD_STEP_PX
    shifted_px = np.concatenate((sub_px + np.array([step, 0.0]), sub_px + np.array([0.0, step])))
    shifted_xy = camera.undistort_points(shifted_px)
    batch = np.repeat(sub_xy[None], 2 * m + 1, axis=0)
    for k in range(2 * m):
        batch[k + 1, k % m] = shifted_xy[k]
    sub_centres, _ = _outline_centres(batch, n_cam, radius)
    jac_cam = (sub_centres[1:] - sub_centres[0]).T / step
    cov_cam = pixel_sigma_px**2 * (jac_cam @ jac_cam.T) * (m / len(pts))
    rot = cam_to_ned.as_matrix()
    p_ned = np.asarray(cam_to_ned.apply(c_cam), dtype=np.float64)
    fix = TargetFix(
        p_ned=p_ned,
        cov_ned=rot @ cov_cam @ rot.T,
        residual=float(mismatch[0]),
        method="outline",
        edges_used=(),
    )
    if c_cam[2] <= 0:
        raise ImplausibleFixError("the fitted pad lies behind the camera")
    _check_plausible(fix.p_ned, cam_to_ned, max_range_m)
    return fix


def _check_box(bbox: Sequence[float] | FloatArray) -> FloatArray:
    box = np.asarray(bbox, dtype=np.float64).reshape(-1)
    if box.shape != (4,):
        raise InvalidInputError(f"box must be (x1, y1, x2, y2), got {len(box)} numbers")
    if not np.all(np.isfinite(box)):
        raise InvalidInputError("box contains NaN or infinity")
    if box[2] <= box[0] or box[3] <= box[1]:
        raise InvalidInputError(f"box has zero or negative size: {box.tolist()}")
    return box


def _check_common(pad_diameter_m: float, pixel_sigma_px: float, max_range_m: float) -> None:
    if not (np.isfinite(pad_diameter_m) and pad_diameter_m > 0):
        raise InvalidInputError(f"pad diameter must be positive, got {pad_diameter_m}")
    if not (np.isfinite(pixel_sigma_px) and pixel_sigma_px >= 0):
        raise InvalidInputError(f"pixel sigma must be >= 0, got {pixel_sigma_px}")
    if not (max_range_m > 0):
        raise InvalidInputError(f"max range must be positive, got {max_range_m}")


def _within_reach(points_px: FloatArray, camera: CameraModel) -> bool:
    """Whether every point lies within the image's own size past its borders (what a pad
    cut by the border can reach; farther is a unit or size mistake, and the solvers would put
    the pad a micrometre from the camera)."""
    w, h = camera.width, camera.height
    x, y = points_px[:, 0], points_px[:, 1]
    return bool(np.all((x >= -w) & (x <= 2 * w) & (y >= -h) & (y <= 2 * h)))


def _check_plausible(p_ned: FloatArray, cam_to_ned: Rotation, max_range_m: float) -> None:
    if not np.all(np.isfinite(p_ned)):
        raise ImplausibleFixError("the solution is not finite")
    if cam_to_ned.inv().apply(p_ned)[2] <= 0:
        raise ImplausibleFixError("the solution puts the pad behind the camera")
    if p_ned[2] <= 0:
        raise ImplausibleFixError("the solution puts the pad above the camera")
    rng = float(np.linalg.norm(p_ned))
    if rng > max_range_m:
        raise ImplausibleFixError(f"the pad would be {rng:.1f} m away (max {max_range_m} m)")


def _corner_rays_ned(boxes: FloatArray, camera: CameraModel, cam_to_ned: Rotation) -> FloatArray:
    """Rays (NED) of the top-left and bottom-right corners of boxes (B, 4): shape (B, 2, 3)."""
    xy = camera.undistort_points(boxes.reshape(-1, 2))
    rays = np.column_stack((xy, np.ones(len(xy)))) @ cam_to_ned.as_matrix().T
    if np.any(rays[:, 2] <= _HORIZON_EPS * np.linalg.norm(rays, axis=1)):
        raise HorizonError("a box corner's ray is at or above the horizon")
    return np.asarray(rays.reshape(-1, 2, 3), dtype=np.float64)


def _solve_corners(
    boxes: FloatArray, camera: CameraModel, cam_to_ned: Rotation, distance_m: float
) -> FloatArray:
    """Closed-form `corners` solutions for boxes (B, 4): pad centres in NED, shape (B, 3)."""
    rays = _corner_rays_ned(boxes, camera, cam_to_ned)
    ground = rays / rays[:, :, 2:3]  # where each ray meets a plane 1 m below the camera
    separation = np.linalg.norm(ground[:, 0] - ground[:, 1], axis=1)
    if np.any(separation <= 0):
        raise InvalidInputError("the box corners back-project to one point")
    height = distance_m / separation
    return np.asarray(height[:, None] * ground.mean(axis=1), dtype=np.float64)


def _corners_with_jacobian(
    box: FloatArray, camera: CameraModel, cam_to_ned: Rotation, distance_m: float
) -> tuple[FloatArray, FloatArray]:
    """The `corners` solution for one box and its Jacobian (3x4) with respect to the box."""
    boxes = np.repeat(box[None], 5, axis=0)
    boxes[1:] += _FD_STEP_PX * np.eye(4)
    solved = _solve_corners(boxes, camera, cam_to_ned, distance_m)
    return solved[0], (solved[1:] - solved[0]).T / _FD_STEP_PX


def _solve_paper(
    box: FloatArray, camera: CameraModel, cam_to_ned: Rotation, distance_m: float
) -> tuple[FloatArray, float]:
    xy = camera.undistort_points([(box[0], box[1]), (box[2], box[3])])
    ned_to_cam = cam_to_ned.inv().as_matrix()

    def residuals(z: FloatArray) -> FloatArray:
        x1, y1, x2, y2, h = z
        p1 = ned_to_cam @ np.array([x1, y1, h])
        p2 = ned_to_cam @ np.array([x2, y2, h])
        # Projection constraints in ideal normalised image coordinates, and the scale
        # constraint relative to the distance, so that all five are dimensionless.
        return np.array(
            [
                p1[0] / p1[2] - xy[0, 0],
                p1[1] / p1[2] - xy[0, 1],
                p2[0] / p2[2] - xy[1, 0],
                p2[1] / p2[2] - xy[1, 1],
                np.hypot(x1 - x2, y1 - y2) / distance_m - 1.0,
            ]
        )

    # The paper's fixed initial guess: the corners a pad-size apart, 1 m below the camera.
    half = distance_m / 2.0
    z0 = np.array([-half, -half, half, half, 1.0])
    result = least_squares(
        residuals,
        z0,
        method="trf",
        bounds=([-np.inf] * 4 + [1e-9], [np.inf] * 5),
        xtol=1e-15,
        ftol=1e-15,
        gtol=1e-15,
        max_nfev=2000,
    )
    residual = float(np.linalg.norm(result.fun))
    if not residual < _PAPER_MAX_RESIDUAL:
        # From its fixed guess the solver can run to the bound h -> 0 (a far pad seen
        # obliquely): that is no solution, and the plausibility checks would call it a pad
        # behind or above the camera.
        raise LocalizationError(
            f"the paper's solver did not converge from its fixed initial guess (residual "
            f"{residual:.3g}); the corners method solves the same model in closed form"
        )
    x1, y1, x2, y2, h = result.x
    p_ned = np.array([(x1 + x2) / 2.0, (y1 + y2) / 2.0, h])
    return p_ned, residual


#: outline points spanning less than this on either axis are no pad's outline
_MIN_OUTLINE_SPAN_PX = 2.0

_EDGE_DIR = {
    "left": (0.0, 1.0),
    "right": (0.0, 1.0),
    "top": (1.0, 0.0),
    "bottom": (1.0, 0.0),
}


def _usable_edges(box: FloatArray, camera: CameraModel, margin_px: float) -> list[Edge]:
    # The image's border is at -0.5 and width - 0.5 (the centre of the top-left pixel is
    # (0, 0)): the margin is measured from there on every side alike.
    edges: list[Edge] = []
    if box[0] > -0.5 + margin_px:
        edges.append("left")
    if box[2] < camera.width - 0.5 - margin_px:
        edges.append("right")
    if box[1] > -0.5 + margin_px:
        edges.append("top")
    if box[3] < camera.height - 0.5 - margin_px:
        edges.append("bottom")
    return edges


def _corner_edges(box: FloatArray, camera: CameraModel) -> list[Edge]:
    """Two perpendicular edges of the box within `_CORNER_SLACK_PX` of their image borders
    (where the border may be cutting the pad on both sides of a corner), the nearer of each
    pair; or none."""
    gap: dict[Edge, float] = {
        "left": box[0] - (-0.5),
        "right": (camera.width - 0.5) - box[2],
        "top": box[1] - (-0.5),
        "bottom": (camera.height - 0.5) - box[3],
    }
    horizontal: tuple[Edge, Edge] = ("left", "right")
    vertical: tuple[Edge, Edge] = ("top", "bottom")
    across = min(horizontal, key=lambda e: gap[e])
    along = min(vertical, key=lambda e: gap[e])
    near = gap[across] <= _CORNER_SLACK_PX and gap[along] <= _CORNER_SLACK_PX
    return [across, along] if near else []


def _edge_planes(
    points_px: FloatArray,
    edges: Sequence[Edge],
    camera: CameraModel,
    inside_cam: FloatArray,
) -> tuple[FloatArray, FloatArray]:
    """Unit normals (camera axes) of the planes through each edge's tangent point and the
    local direction of the undistorted edge there, oriented toward `inside_cam`; and the
    tangent points' rays."""
    half = 0.5
    dirs = np.array([_EDGE_DIR[e] for e in edges])
    stacked = np.concatenate((points_px, points_px - half * dirs, points_px + half * dirs))
    xy = camera.undistort_points(stacked)
    k = len(edges)
    rays = np.column_stack((xy[:k], np.ones(k)))
    along = np.column_stack((xy[2 * k :] - xy[k : 2 * k], np.zeros(k)))
    normals = _cross(rays, along)
    normals /= np.linalg.norm(normals, axis=1, keepdims=True)
    normals *= np.sign(normals @ inside_cam)[:, None]
    return normals, rays


def _cross(a: FloatArray, b: FloatArray) -> FloatArray:
    # np.cross costs more in argument handling than in arithmetic for a few rows.
    return np.column_stack(
        (
            a[:, 1] * b[:, 2] - a[:, 2] * b[:, 1],
            a[:, 2] * b[:, 0] - a[:, 0] * b[:, 2],
            a[:, 0] * b[:, 1] - a[:, 1] * b[:, 0],
        )
    )


def _tangent_lstsq(
    normals: FloatArray, n_cam: FloatArray, radius: float
) -> tuple[FloatArray, float]:
    cos_mn = normals @ n_cam
    rhs = radius * np.sqrt(np.maximum(1.0 - cos_mn**2, 0.0))
    if len(normals) == 3:
        centre = np.linalg.solve(normals, rhs)
    else:
        centre = np.linalg.solve(normals.T @ normals, normals.T @ rhs)
    residual = float(np.linalg.norm(normals @ centre - rhs))
    return np.asarray(centre, dtype=np.float64), residual


def _circle_basis(n_cam: FloatArray) -> tuple[FloatArray, FloatArray]:
    helper = np.array([1.0, 0.0, 0.0]) if abs(n_cam[0]) < 0.9 else np.array([0.0, 1.0, 0.0])
    e1 = np.cross(n_cam, helper)
    e1 /= np.linalg.norm(e1)
    return e1, np.cross(n_cam, e1)


def _tangent_points(
    centre: FloatArray,
    n_cam: FloatArray,
    radius: float,
    edges: Sequence[Edge],
    box: FloatArray,
    camera: CameraModel,
) -> FloatArray | None:
    """Where the distorted image of the circle touches each edge's line, refined in angle."""
    touch_px = _ring_extremes(centre, n_cam, radius, edges, camera)
    if touch_px is None:
        return None
    # Keep each point on its edge's line: only the coordinate along the edge is refined.
    for k, edge in enumerate(edges):
        if edge == "left":
            touch_px[k, 0] = box[0]
        elif edge == "right":
            touch_px[k, 0] = box[2]
        elif edge == "top":
            touch_px[k, 1] = box[1]
        else:
            touch_px[k, 1] = box[3]
    return touch_px


def _ring_extremes(
    centre: FloatArray,
    n_cam: FloatArray,
    radius: float,
    edges: Sequence[Edge],
    camera: CameraModel,
) -> FloatArray | None:
    """The raw pixel where the image of the circle reaches farthest toward each edge's side
    (least x for "left", and so on), refined in angle; None if part of it is behind the
    camera."""
    e1, e2 = _circle_basis(n_cam)
    theta = np.linspace(0.0, 2.0 * np.pi, _CIRCLE_SAMPLES, endpoint=False)
    ring = centre + radius * (np.cos(theta)[:, None] * e1 + np.sin(theta)[:, None] * e2)
    if np.any(ring[:, 2] <= 0):
        return None
    px = camera.ray_to_pixel(ring)
    step = theta[1] - theta[0]
    best_theta = []
    for edge in edges:
        coord = px[:, 0] if edge in ("left", "right") else px[:, 1]
        signed = coord if edge in ("left", "top") else -coord
        i = int(np.argmin(signed))
        a, b, c = signed[i - 1], signed[i], signed[(i + 1) % len(signed)]
        denom = a - 2 * b + c
        offset = 0.5 * (a - c) / denom if denom > 0 else 0.0
        best_theta.append(theta[i] + float(np.clip(offset, -1.0, 1.0)) * step)
    bt = np.array(best_theta)
    touch = centre + radius * (np.cos(bt)[:, None] * e1 + np.sin(bt)[:, None] * e2)
    return np.asarray(camera.ray_to_pixel(touch), dtype=np.float64)


def _initial_tangent_points(box: FloatArray, edges: Sequence[Edge]) -> FloatArray:
    mid_x, mid_y = (box[0] + box[2]) / 2.0, (box[1] + box[3]) / 2.0
    where = {
        "left": (box[0], mid_y),
        "right": (box[2], mid_y),
        "top": (mid_x, box[1]),
        "bottom": (mid_x, box[3]),
    }
    return np.array([where[e] for e in edges], dtype=np.float64)


def _solve_tangent(
    box: FloatArray,
    camera: CameraModel,
    cam_to_ned: Rotation,
    radius: float,
    pixel_sigma_px: float,
    margin_px: float,
) -> TargetFix:
    edges = _usable_edges(box, camera, margin_px)
    if len(edges) < 3:
        raise InvalidInputError(
            f"only {len(edges)} box edge(s) clear of the image border; the tangent method needs 3"
        )
    corner = _corner_edges(box, camera)
    if corner:
        raise InvalidInputError(
            f"the box reaches the image's corner (its {' and '.join(corner)} edges within "
            f"{_CORNER_SLACK_PX:g} px of the border): the pad may be cut by both borders, "
            "which leaves it undetermined"
        )
    n_cam = np.asarray(cam_to_ned.inv().apply(_DOWN), dtype=np.float64)
    centre_xy = camera.undistort_points([((box[0] + box[2]) / 2.0, (box[1] + box[3]) / 2.0)])[0]
    inside = np.array([centre_xy[0], centre_xy[1], 1.0])
    if len(edges) == 4:
        edges = _drop_edges_short_of_a_cut(box, camera, cam_to_ned, edges, n_cam, radius, inside)
    # An edge clear of the border is a tangent of the pad only where the pad touches it in
    # view: with more than half the pad cut off, the box's top and bottom are where the
    # border cuts the outline, and solving with them is wrong by up to half the range. So
    # drop each edge whose solved tangent point lies outside the image, and solve again.
    while True:
        centre, residual, points, normals = _tangent_centre(
            box, camera, cam_to_ned, edges, n_cam, radius, inside
        )
        touch = _tangent_points(centre, n_cam, radius, edges, box, camera)
        in_view = np.ones(len(edges), dtype=bool) if touch is None else camera.contains(touch)
        cut = [e for e, seen in zip(edges, in_view, strict=True) if not seen]
        if not cut:
            break
        edges = [e for e in edges if e not in cut]
        if len(edges) < 3:
            raise InvalidInputError(
                f"the pad touches its box's {' and '.join(cut)} edge outside the image (more "
                "than half of it cut off): too few tangents in view for the tangent method"
            )

    # Covariance: move each used edge by a small step with its tangent point, re-solve.
    # Only the moved edge's plane changes, so all moved planes come from one call.
    shifted = points.copy()
    for k, edge in enumerate(edges):
        shifted[k, 0 if edge in ("left", "right") else 1] += _FD_STEP_PX
    moved_normals, _ = _edge_planes(shifted, edges, camera, inside)
    cols = []
    for k in range(len(edges)):
        rows = normals.copy()
        rows[k] = moved_normals[k]
        c_shift, _ = _tangent_lstsq(rows, n_cam, radius)
        cols.append((c_shift - centre) / _FD_STEP_PX)
    jac_cam = np.column_stack(cols)
    rot = cam_to_ned.as_matrix()
    cov_ned = pixel_sigma_px**2 * rot @ (jac_cam @ jac_cam.T) @ rot.T
    return TargetFix(
        p_ned=np.asarray(rot @ centre, dtype=np.float64),
        cov_ned=cov_ned,
        residual=residual,
        method="tangent",
        edges_used=tuple(edges),
    )


def _drop_edges_short_of_a_cut(
    box: FloatArray,
    camera: CameraModel,
    cam_to_ned: Rotation,
    edges: list[Edge],
    n_cam: FloatArray,
    radius: float,
    inside: FloatArray,
) -> list[Edge]:
    """The edges, less each one near the image border that the pad crosses.

    A detector's box around a pad cut by the border often stops a pixel or more short of it
    (28 % of the shipped detector's boxes on rendered cut pads): that edge is then kept as a
    tangent, and the solve puts the pad where it touches the box inside the image, off by a
    tenth of the range with a small sigma. The other three edges say otherwise: the pad they
    fix reaches past the border on that side. So such an edge is dropped (and a pad whose box
    has two is refused: too few tangents remain)."""
    size = max(box[2] - box[0], box[3] - box[1])
    border = {
        "left": box[0] - (-0.5),
        "top": box[1] - (-0.5),
        "right": (camera.width - 0.5) - box[2],
        "bottom": (camera.height - 0.5) - box[3],
    }
    dropped: list[Edge] = []
    for edge in edges:
        if border[edge] > _BORDER_CHECK_FRACTION * size:
            continue
        others = [e for e in edges if e != edge]
        centre, _, _, _ = _tangent_centre(box, camera, cam_to_ned, others, n_cam, radius, inside)
        if centre[2] <= 0:
            continue
        reach = _ring_extremes(centre, n_cam, radius, [edge], camera)
        if reach is None:
            continue
        # past the border by more than the three-edge solve's own error on a pad in view
        over = _BORDER_CROSS_FRACTION * size
        beyond = {
            "left": reach[0, 0] < -0.5 - over,
            "top": reach[0, 1] < -0.5 - over,
            "right": reach[0, 0] > camera.width - 0.5 + over,
            "bottom": reach[0, 1] > camera.height - 0.5 + over,
        }
        if beyond[edge]:
            dropped.append(edge)
    if len(dropped) > 1:
        raise InvalidInputError(
            f"the pad crosses the image border beyond its box's {' and '.join(dropped)} "
            "edges: too few tangents in view for the tangent method"
        )
    return [e for e in edges if e not in dropped]


def _tangent_centre(
    box: FloatArray,
    camera: CameraModel,
    cam_to_ned: Rotation,
    edges: Sequence[Edge],
    n_cam: FloatArray,
    radius: float,
    inside: FloatArray,
) -> tuple[FloatArray, float, FloatArray, FloatArray]:
    """The pad's centre (camera axes) tangent to `edges` of `box`, with the residual, the
    tangent points and the normals of the edge planes it was solved from."""
    points = _initial_tangent_points(box, edges)
    normals, rays = _edge_planes(points, edges, camera, inside)
    if np.any(cam_to_ned.apply(rays)[:, 2] <= _HORIZON_EPS):
        raise HorizonError("a box edge's ray is at or above the horizon")
    centre, residual = _tangent_lstsq(normals, n_cam, radius)
    # Without distortion the edge planes are exact at once; with it, re-find where the
    # solved circle touches each edge and solve again until those points settle.
    for _ in range(_TANGENT_MAX_ITER if camera.has_distortion else 0):
        if centre[2] <= 0:
            break
        new_points = _tangent_points(centre, n_cam, radius, edges, box, camera)
        if new_points is None:
            break
        moved = float(np.max(np.abs(new_points - points)))
        points = new_points
        normals, _ = _edge_planes(points, edges, camera, inside)
        centre, residual = _tangent_lstsq(normals, n_cam, radius)
        if moved < _TANGENT_TOL_PX:
            break
    return centre, residual, points, normals


def _fit_conics(u: FloatArray) -> FloatArray:
    """Conics (a, b, c, d, e, f) of a x^2 + b xy + c y^2 + d x + e y + f = 0 through batches
    of normalised points, shape (B, N, 2), by the hyper-accurate least squares of Kanatani and
    Rangarajan (2011; its leading terms): the conic's scatter matrix M is minimised against
    N = (Taubin's first-order noise normalisation) + (the second-order bias of x^2 and y^2),
    M theta = lambda N theta at the least |lambda|.

    The plain fit (M's least eigenvector) is biased toward a larger outline under noise, so
    the pad came out near: 4 % of the range with a 15 px outline and 1 px noise, 1 % at
    30 px, several times its own sigma with 180 points. Without noise both are exact."""
    x, y = u[..., 0], u[..., 1]
    design = np.stack((x * x, x * y, y * y, x, y, np.ones_like(x)), axis=2)
    scatter = np.einsum("bni,bnj->bij", design, design) / x.shape[1]
    # The mean over the points of J_x J_x^T + J_y J_y^T, J_x = d(row)/dx = (2x, y, 0, 1, 0, 0)
    # and J_y = (0, x, 2y, 0, 1, 0): the first-order covariance of a row per unit noise,
    # from the rows' own means (x^2, xy, y^2, x, y, 1).
    xx, xy, yy, mx, my, _ = np.moveaxis(design.mean(axis=1), 1, 0)
    first = np.zeros((len(u), 6, 6))
    first[:, 0, 0] = 4 * xx
    first[:, 1, 1] = xx + yy
    first[:, 2, 2] = 4 * yy
    first[:, 3, 3] = first[:, 4, 4] = 1.0
    for i, j, value in ((0, 1, 2 * xy), (0, 3, 2 * mx), (1, 2, 2 * xy), (1, 3, my)):
        first[:, i, j] = first[:, j, i] = value
    for i, j, value in ((1, 4, mx), (2, 4, 2 * my)):
        first[:, i, j] = first[:, j, i] = value
    # noise raises E[x^2] and E[y^2] by its variance: the (1, 0, 1, 0, 0, 0) direction
    bias = np.einsum("bi,j->bij", design.mean(axis=1), np.array([1.0, 0.0, 1.0, 0.0, 0.0, 0.0]))
    normaliser = first + bias + np.transpose(bias, (0, 2, 1))
    lam, vecs = np.linalg.eig(np.linalg.solve(normaliser, scatter))
    k = np.argmin(np.abs(lam), axis=1)
    return np.asarray(np.real(vecs[np.arange(len(u)), :, k]), dtype=np.float64)


def _outline_centres(
    xy: FloatArray, n_cam: FloatArray, radius: float
) -> tuple[FloatArray, FloatArray]:
    """Pad centres (camera axes) from batches of undistorted outline points, shape (B, N, 2);
    also the relative radius mismatch of each fitted outline in the pad plane."""
    mean = xy.mean(axis=1, keepdims=True)
    scale = np.sqrt(2.0) / np.sqrt(((xy - mean) ** 2).sum(axis=2)).mean(axis=1)
    u = (xy - mean) * scale[:, None, None]
    a, b, c, d, e, f = np.moveaxis(_fit_conics(u), 1, 0)
    conic_u = np.stack(
        (
            np.stack((a, b / 2, d / 2), axis=1),
            np.stack((b / 2, c, e / 2), axis=1),
            np.stack((d / 2, e / 2, f), axis=1),
        ),
        axis=1,
    )
    # u = T [x, y, 1]: back to ideal normalised image coordinates.
    batch = len(xy)
    t = np.zeros((batch, 3, 3))
    t[:, 0, 0] = scale
    t[:, 1, 1] = scale
    t[:, 0, 2] = -scale * mean[:, 0, 0]
    t[:, 1, 2] = -scale * mean[:, 0, 1]
    t[:, 2, 2] = 1.0
    conic = np.transpose(t, (0, 2, 1)) @ conic_u @ t
    # The cone X^T conic X = 0, cut by the plane n . X = 1 with X = M [a, b, 1].
    e1, e2 = _circle_basis(n_cam)
    basis = np.column_stack((e1, e2, n_cam))
    plane = basis.T @ conic @ basis
    k2 = plane[:, :2, :2]
    det = np.linalg.det(k2)
    if np.any(det <= 0):
        raise InvalidInputError("the outline is not an ellipse under this attitude")
    centre_2d = -np.linalg.solve(k2, plane[:, :2, 2:3])[..., 0]
    k0 = plane[:, 2, 2] + np.einsum("bi,bi->b", plane[:, :2, 2], centre_2d)
    half_trace = (k2[:, 0, 0] + k2[:, 1, 1]) / 2.0
    spread = np.hypot((k2[:, 0, 0] - k2[:, 1, 1]) / 2.0, k2[:, 0, 1])
    eig = np.column_stack((half_trace - spread, half_trace + spread))
    radii_sq = -k0[:, None] / eig
    if np.any(radii_sq <= 0):
        raise InvalidInputError("the outline's conic has no real points")
    radii = np.sqrt(radii_sq)
    r_fit = np.sqrt(radii[:, 0] * radii[:, 1])
    distance = radius / r_fit
    centres = distance[:, None] * (n_cam + centre_2d[:, 0:1] * e1 + centre_2d[:, 1:2] * e2)
    mismatch = np.abs(radii[:, 0] - radii[:, 1]) / (radii[:, 0] + radii[:, 1])
    return centres, mismatch
