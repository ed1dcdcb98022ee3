"""Exact images of a round pad: its outline and bounding box as a camera sees it.

Used to make test cases, benchmarks and the demo with known answers: the pad circle is
projected densely through the real (distorted) camera model, so boxes and outlines carry the
lens exactly as a detector would see it.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import numpy.typing as npt
from scipy.spatial.transform import Rotation

from companion.estimation.frames import CameraMounting, rotation_from_euler_zyx
from companion.vision.camera import CameraModel

FloatArray = npt.NDArray[np.float64]


class NotInView(ValueError):
    """The pad is not (wholly) in front of the camera or inside the image."""


def pad_outline_px(
    camera: CameraModel,
    cam_to_ned: Rotation,
    p_ned: FloatArray,
    pad_diameter_m: float,
    n_points: int = 4096,
) -> FloatArray:
    """Raw pixels of `n_points` evenly spaced on the pad's circle, shape (n_points, 2).

    `p_ned` is the camera -> pad-centre vector in NED; the pad lies level (normal = down).
    """
    theta = np.linspace(0.0, 2.0 * np.pi, n_points, endpoint=False)
    r = pad_diameter_m / 2.0
    ring_ned = np.asarray(p_ned, dtype=np.float64) + r * np.column_stack(
        (np.cos(theta), np.sin(theta), np.zeros_like(theta))
    )
    ring_cam = cam_to_ned.inv().apply(ring_ned)
    if np.any(ring_cam[:, 2] <= 1e-6):
        raise NotInView("part of the pad is behind the camera")
    return camera.ray_to_pixel(ring_cam)


def bounding_box(points_px: npt.ArrayLike) -> tuple[float, float, float, float]:
    """The axis-aligned box (x1, y1, x2, y2) around points."""
    pts = np.asarray(points_px, dtype=np.float64)
    x1, y1 = pts.min(axis=0)
    x2, y2 = pts.max(axis=0)
    return float(x1), float(y1), float(x2), float(y2)


@dataclass(frozen=True, slots=True, eq=False)
class PadView:
    """One synthetic view: the attitude, the true camera -> pad vector, box and outline."""

    body_to_ned: Rotation
    cam_to_ned: Rotation
    p_ned: FloatArray
    bbox: tuple[float, float, float, float]
    outline_px: FloatArray

    @property
    def range_m(self) -> float:
        """True camera -> pad distance, metres."""
        return float(np.linalg.norm(self.p_ned))


def view_of_pad(
    camera: CameraModel,
    body_to_ned: Rotation,
    p_ned: FloatArray,
    pad_diameter_m: float,
    mounting: CameraMounting | None = None,
    n_points: int = 4096,
    margin_px: float = 2.0,
) -> PadView:
    """The exact view of a level pad at `p_ned` from the camera; raises `NotInView` unless the
    whole pad is inside the image, `margin_px` from its border."""
    cam_to_ned = (mounting or CameraMounting()).cam_to_ned(body_to_ned)
    outline = pad_outline_px(camera, cam_to_ned, p_ned, pad_diameter_m, n_points)
    if not np.all(camera.contains(outline, margin_px)):
        raise NotInView("the pad is not wholly inside the image")
    return PadView(
        body_to_ned=body_to_ned,
        cam_to_ned=cam_to_ned,
        p_ned=np.asarray(p_ned, dtype=np.float64),
        bbox=bounding_box(outline),
        outline_px=outline,
    )


def random_view(
    rng: np.random.Generator,
    camera: CameraModel,
    pad_diameter_m: float,
    *,
    height_m: tuple[float, float] = (0.5, 20.0),
    max_tilt_deg: float = 35.0,
    mounting: CameraMounting | None = None,
    n_points: int = 4096,
    max_tries: int = 1000,
) -> PadView:
    """A random view with the whole pad in the image: roll and pitch uniform within
    `max_tilt_deg`, any yaw, camera height uniform in `height_m`, the pad centre at a uniform
    random pixel (rejected until the whole pad fits)."""
    for _ in range(max_tries):
        yaw, pitch, roll = (
            rng.uniform(-np.pi, np.pi),
            *np.radians(rng.uniform(-max_tilt_deg, max_tilt_deg, size=2)),
        )
        body_to_ned = rotation_from_euler_zyx(yaw, pitch, roll)
        height = rng.uniform(*height_m)
        cam_to_ned = (mounting or CameraMounting()).cam_to_ned(body_to_ned)
        pixel = rng.uniform((0.0, 0.0), (camera.width, camera.height))
        ray_cam = camera.pixel_to_ray(pixel[None])[0]
        ray_ned = cam_to_ned.apply(ray_cam)
        if ray_ned[2] <= 0.05:
            continue
        p_ned = ray_ned * (height / ray_ned[2])
        try:
            return view_of_pad(camera, body_to_ned, p_ned, pad_diameter_m, mounting, n_points)
        except NotInView:
            continue
    raise NotInView(f"no view with the whole pad in the image after {max_tries} tries")
