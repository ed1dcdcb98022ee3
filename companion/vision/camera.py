"""The pinhole camera with OpenCV's distortion model.

Pixel coordinates are continuous, OpenCV's convention: the centre of the top-left pixel is
(0, 0), x grows to the right and y downwards, so a `width` x `height` image spans
-0.5 .. width - 0.5 and -0.5 .. height - 0.5. Camera axes are OpenCV's: x right in the image,
y down in the image, z along the optical axis.

Exceptions::

    CalibrationError (ValueError)   a calibration file is missing, unreadable or malformed
    ProjectionError (ValueError)    a ray that does not reach the image plane (z <= 0, or not
                                    finite)

Points and rays of the wrong shape, and pixels that are not finite, are a plain `ValueError`.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np
import numpy.typing as npt

FloatArray = npt.NDArray[np.float64]

# Fixed-point undistortion converges slowly with the strong k3 of small lenses (OpenCV's
# default stops after 5 steps, off by tenths of a pixel in the corners); iterate to a
# reprojection error of 1e-9 px instead.
_UNDISTORT_CRITERIA = (cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, 300, 1e-9)
# A camera matrix's skew, relative to fx, that the model (which has none) may drop: it moves
# a pixel by at most about half this times fx (under 0.3 px at 640x480).
_MAX_SKEW = 1e-3


def _rows(values: npt.ArrayLike, n: int, what: str) -> FloatArray:
    """`values` as float rows of `n` (one row, (N, n), or OpenCV's (N, 1, n)); any other
    shape is an error, not rows cut across."""
    arr = np.asarray(values, dtype=np.float64)
    if arr.size == 0:
        return np.zeros((0, n))
    if arr.ndim == 0 or arr.shape[-1] != n:
        raise ValueError(f"{what} must have shape (N, {n}), got {arr.shape}")
    return arr.reshape(-1, n)


class CalibrationError(ValueError):
    """A calibration file is missing, unreadable or malformed."""


#: The field of view, across either axis of the image, a calibration may give (a pinhole
#: with Brown-Conrady distortion: wider lenses need a fisheye model).
MIN_FOV_DEG = 1.0
MAX_FOV_DEG = 170.0


class ProjectionError(ValueError):
    """A ray points away from the image plane and has no pixel."""


@dataclass(frozen=True, slots=True)
class CameraModel:
    """Intrinsics (pixels) and distortion (k1, k2, p1, p2, k3) of one camera at one image size."""

    fx: float
    fy: float
    cx: float
    cy: float
    width: int
    height: int
    dist: tuple[float, float, float, float, float] = (0.0, 0.0, 0.0, 0.0, 0.0)

    def __post_init__(self) -> None:
        values = (self.fx, self.fy, self.cx, self.cy, *self.dist)
        if not all(np.isfinite(v) for v in values):
            raise ValueError(f"camera parameters must be finite: {self}")
        if self.fx <= 0 or self.fy <= 0:
            raise ValueError(f"focal lengths must be positive (fx={self.fx}, fy={self.fy})")
        if self.width <= 0 or self.height <= 0:
            raise ValueError(f"image size must be positive ({self.width}x{self.height})")
        if len(self.dist) != 5:
            raise ValueError(f"dist must be (k1, k2, p1, p2, k3), got {self.dist}")

    def check_no_fold(self) -> None:
        """Raises `CalibrationError` where the distortion folds back inside the image
        (`distortion_fold_px`): a calibration fitted without targets near the corners, whose
        rays there are wrong; or where the focal lengths give a field of view no camera of
        this model has (`MIN_FOV_DEG` to `MAX_FOV_DEG` across: a focal length in millimetres,
        3.04 for the Pi Camera v2's 597 px, put every pad within a metre). Calibration files
        and settings are checked; models built in code (the renderer's random lenses) are
        not."""
        problem = self.field_of_view_problem()
        if problem is not None:
            raise CalibrationError(problem[1])
        fold = self.distortion_fold_px()
        if fold is not None:
            raise CalibrationError(
                f"the distortion (k1, k2, k3 = {self.dist[0]:g}, {self.dist[1]:g}, "
                f"{self.dist[4]:g}) folds back {fold:.0f} px from the principal point, inside "
                f"the {self.width}x{self.height} image: pixels past it have two rays or none. "
                "The fit was not constrained there: calibrate again with the target in the "
                "image's corners"
            )

    def field_of_view_problem(self) -> tuple[str, str] | None:
        """The focal length whose field of view no camera of this model has (`MIN_FOV_DEG` to
        `MAX_FOV_DEG` across its image side), as `("fx" or "fy", why)`, or None."""
        for axis, f, size in (("x", self.fx, self.width), ("y", self.fy, self.height)):
            fov = math.degrees(2.0 * math.atan(size / (2.0 * f)))
            if not MIN_FOV_DEG <= fov <= MAX_FOV_DEG:
                hint = (
                    ": a focal length in pixels is needed (millimetres given?)"
                    if fov > MAX_FOV_DEG
                    else ""
                )
                return f"f{axis}", (
                    f"f{axis} = {f:g} px gives a field of view of {fov:.1f} degrees across the "
                    f"{size} px image (a camera of this model has {MIN_FOV_DEG:g} to "
                    f"{MAX_FOV_DEG:g}){hint}"
                )
        return None

    def distortion_fold_px(self) -> float | None:
        """Where the radial distortion stops growing with the angle off the axis (its
        distorted radius, in pixels along x, from the principal point) if that lies inside
        the image, else None. Past such a fold, rays farther out come back nearer the centre,
        so undistorting a pixel there has no unique answer."""
        k1, k2, _, _, k3 = self.dist
        # d/dr of r (1 + k1 r^2 + k2 r^4 + k3 r^6), in s = r^2: 1 + 3 k1 s + 5 k2 s^2 + 7 k3 s^3
        coeffs = np.trim_zeros(np.array([7.0 * k3, 5.0 * k2, 3.0 * k1, 1.0]), "f")
        roots = np.roots(coeffs) if len(coeffs) > 1 else np.zeros(0)
        s = [float(r.real) for r in roots if abs(r.imag) <= 1e-12 * abs(r) and r.real > 0]
        if not s:
            return None
        r = math.sqrt(min(s))
        r_fold = r * (1.0 + k1 * r**2 + k2 * r**4 + k3 * r**6)
        xs = (np.array([-0.5, self.width - 0.5]) - self.cx) / self.fx
        ys = (np.array([-0.5, self.height - 0.5]) - self.cy) / self.fy
        r_corner = float(np.max(np.hypot(xs[:, None], ys[None, :])))
        return r_fold * self.fx if r_fold < r_corner else None

    @property
    def matrix(self) -> FloatArray:
        """The 3x3 camera matrix K."""
        return np.array(
            [[self.fx, 0.0, self.cx], [0.0, self.fy, self.cy], [0.0, 0.0, 1.0]], dtype=np.float64
        )

    @property
    def dist_coeffs(self) -> FloatArray:
        """Distortion as OpenCV wants it: (k1, k2, p1, p2, k3)."""
        return np.asarray(self.dist, dtype=np.float64)

    @property
    def has_distortion(self) -> bool:
        """False for an ideal pinhole (all distortion coefficients zero)."""
        return any(self.dist)

    def undistort_points(self, points_px: npt.ArrayLike) -> FloatArray:
        """Raw (distorted) pixels, shape (N, 2), to ideal normalised coordinates (x/z, y/z)."""
        pts = _rows(points_px, 2, "pixels")
        if not np.all(np.isfinite(pts)):
            raise ValueError("pixels must be finite (NaN or infinity has no ray)")
        if not self.has_distortion:
            return np.column_stack(
                ((pts[:, 0] - self.cx) / self.fx, (pts[:, 1] - self.cy) / self.fy)
            )
        out = cv2.undistortPoints(
            pts.reshape(-1, 1, 2),
            self.matrix,
            self.dist_coeffs,
            criteria=_UNDISTORT_CRITERIA,
        )
        return np.asarray(out, dtype=np.float64).reshape(-1, 2)

    def pixel_to_ray(self, points_px: npt.ArrayLike) -> FloatArray:
        """Raw pixels, shape (N, 2), to unit rays in camera axes, shape (N, 3)."""
        xy = self.undistort_points(points_px)
        rays = np.column_stack((xy, np.ones(len(xy))))
        return np.asarray(rays / np.linalg.norm(rays, axis=1, keepdims=True), dtype=np.float64)

    def ray_to_pixel(self, rays: npt.ArrayLike) -> FloatArray:
        """Rays (or points) in camera axes, shape (N, 3), to raw pixels, shape (N, 2).

        Raises `ProjectionError` for a ray with z <= 0 (behind or beside the camera) or one
        that is not finite.
        """
        pts = _rows(rays, 3, "rays")
        if not np.all(np.isfinite(pts)):
            raise ProjectionError("ray is not finite: it has no pixel")
        if np.any(pts[:, 2] <= 0):
            raise ProjectionError("ray has z <= 0: it does not reach the image plane")
        if not self.has_distortion:
            x = pts[:, 0] / pts[:, 2]
            y = pts[:, 1] / pts[:, 2]
            return np.column_stack((self.fx * x + self.cx, self.fy * y + self.cy))
        out, _ = cv2.projectPoints(
            pts.reshape(-1, 1, 3), np.zeros(3), np.zeros(3), self.matrix, self.dist_coeffs
        )
        return np.asarray(out, dtype=np.float64).reshape(-1, 2)

    def contains(self, points_px: npt.ArrayLike, margin_px: float = 0.0) -> npt.NDArray[np.bool_]:
        """Which pixels lie inside the image, `margin_px` from its border: the image's extent
        is -0.5 .. width - 0.5 (and -0.5 .. height - 0.5), the outer edges of its border
        pixels, as the pixel centres sit at whole coordinates."""
        pts = _rows(points_px, 2, "pixels")
        lo = margin_px - 0.5
        return np.asarray(
            (pts[:, 0] >= lo)
            & (pts[:, 0] <= self.width - 0.5 - margin_px)
            & (pts[:, 1] >= lo)
            & (pts[:, 1] <= self.height - 0.5 - margin_px)
        )

    @classmethod
    def from_matrix(
        cls, matrix: npt.ArrayLike, dist: npt.ArrayLike, *, width: int, height: int
    ) -> CameraModel:
        """From a 3x3 camera matrix and OpenCV distortion (4, 5 or more coefficients);
        distortion that folds back inside the image is refused (`check_no_fold`).

        The matrix must be OpenCV's `[[fx, 0, cx], [0, fy, cy], [0, 0, 1]]` (up to a common
        scale): a transposed one (MATLAB's `IntrinsicMatrix` layout) or one with a skew this
        model cannot represent is a `CalibrationError`, not a camera with its principal
        point at the image's corner.
        """
        k = np.asarray(matrix, dtype=np.float64)
        if k.shape != (3, 3):
            raise CalibrationError(f"camera matrix must be 3x3, got shape {k.shape}")
        if not np.all(np.isfinite(k)) or not k[2, 2] > 0:
            raise CalibrationError(
                f"camera matrix must end in the row (0, 0, 1), got {k[2].tolist()}"
            )
        k = k / k[2, 2]
        tol = 1e-9 * max(abs(k[0, 0]), abs(k[1, 1]), 1.0)
        if max(abs(k[1, 0]), abs(k[2, 0]), abs(k[2, 1])) > tol:
            hint = (
                " (it looks transposed: MATLAB's IntrinsicMatrix is the transpose of OpenCV's)"
                if abs(k[0, 2]) <= tol and abs(k[1, 2]) <= tol
                else ""
            )
            raise CalibrationError(
                f"camera matrix must be [[fx, 0, cx], [0, fy, cy], [0, 0, 1]], got "
                f"{np.round(k, 6).tolist()}{hint}"
            )
        if abs(k[0, 1]) > _MAX_SKEW * abs(k[0, 0]):
            raise CalibrationError(
                f"camera matrix has a skew of {k[0, 1]:g} px; this camera model has none"
            )
        d5 = five_distortion_coefficients(dist)
        try:
            camera = cls(
                fx=float(k[0, 0]),
                fy=float(k[1, 1]),
                cx=float(k[0, 2]),
                cy=float(k[1, 2]),
                width=int(width),
                height=int(height),
                dist=d5,
            )
        except ValueError as exc:
            raise CalibrationError(str(exc)) from exc
        camera.check_no_fold()
        return camera

    @classmethod
    def from_opencv_yaml(cls, path: Path | str) -> CameraModel:
        """Reads a calibration written by `cv2.FileStorage` (as OpenCV's calibration sample
        does), or a ROS camera_info YAML file (as ROS's `camera_calibration` writes it).

        Keys: `camera_matrix` (or `K`), `distortion_coefficients` (or `dist_coeffs`, `D`),
        `image_width` and `image_height`; in ROS's layout each matrix is a map of `rows`,
        `cols` and `data`, and `distortion_model` must be `plumb_bob` or
        `rational_polynomial` (its k4..k6 zero). ROS's `rectification_matrix` and
        `projection_matrix` are for rectified stereo images and are not read.
        """
        file = Path(path)
        if not file.is_file():
            raise CalibrationError(f"{file}: no such calibration file")
        if file.stat().st_size == 0:  # OpenCV's message: "returned a result with an exception set"
            raise CalibrationError(f"{file}: an empty file, not an OpenCV YAML/XML calibration")
        try:
            fs = cv2.FileStorage(str(file), cv2.FILE_STORAGE_READ)
        except (cv2.error, SystemError) as exc:  # OpenCV's parser raises on malformed YAML
            reason = str(exc).strip().splitlines()[-1] if str(exc).strip() else type(exc).__name__
            if "returned a result with an exception set" in reason:
                # (an image given as the file: OpenCV's own words name only its class)
                reason = "OpenCV could not parse it"
            raise CalibrationError(
                f"{file}: not a readable OpenCV YAML/XML file: {reason}"
            ) from None
        try:
            if not fs.isOpened():
                raise CalibrationError(f"{file}: not a readable OpenCV YAML/XML file")

            def first_mat(*names: str) -> FloatArray | None:
                for name in names:
                    node = fs.getNode(name)
                    if node.empty():
                        continue
                    keys = set(node.keys()) if node.isMap() else set()
                    if keys >= {"rows", "cols", "data"} and "dt" not in keys:  # ROS's layout
                        return _ros_matrix(node, f"{file}: {name}")
                    # OpenCV asserts (cv2.error) on a node that is not a matrix: a plain
                    # list, a number.
                    try:
                        return np.asarray(node.mat(), dtype=np.float64)
                    except cv2.error:
                        raise CalibrationError(
                            f"{file}: {name} is not a matrix (OpenCV's !!opencv-matrix with "
                            "rows, cols, dt and data, or ROS camera_info's rows, cols and data)"
                        ) from None
                return None

            model = fs.getNode("distortion_model")
            if not model.empty():
                name = model.string() if model.isString() else None
                if name not in _ROS_DISTORTION_MODELS:
                    shown = "that is not a name" if name is None else repr(name)
                    raise CalibrationError(
                        f"{file}: distortion_model {shown} is not supported "
                        f"(only {' and '.join(_ROS_DISTORTION_MODELS)}: OpenCV's k1, k2, p1, "
                        "p2, k3; a fisheye lens's equidistant model is another projection)"
                    )

            matrix = first_mat("camera_matrix", "K", "cameraMatrix")
            dist = first_mat("distortion_coefficients", "dist_coeffs", "D", "distCoeffs")
            if matrix is None or dist is None:
                raise CalibrationError(
                    f"{file}: needs camera_matrix and distortion_coefficients nodes"
                )
            w_node, h_node = fs.getNode("image_width"), fs.getNode("image_height")
            if w_node.empty() or h_node.empty():
                raise CalibrationError(f"{file}: needs image_width and image_height")
            width, height = int(w_node.real()), int(h_node.real())
        finally:
            fs.release()
        try:
            return cls.from_matrix(matrix, dist, width=width, height=height)
        except CalibrationError as exc:
            raise CalibrationError(f"{file}: {exc}") from exc

    @classmethod
    def from_npy(
        cls, matrix_path: Path | str, dist_path: Path | str, *, width: int, height: int
    ) -> CameraModel:
        """Reads a 3x3 camera matrix and a distortion vector saved with `numpy.save`."""
        arrays = []
        for path in (matrix_path, dist_path):
            try:
                arrays.append(np.load(Path(path), allow_pickle=False))
            except (OSError, ValueError) as exc:
                reason = str(exc)
                if "allow_pickle" in reason:
                    # numpy's message suggests allow_pickle=True, which would run the file's code
                    reason = "it holds Python objects, not an array of numbers (not loaded: unsafe)"
                raise CalibrationError(f"cannot read calibration {path}: {reason}") from exc
        matrix, dist = arrays
        return cls.from_matrix(matrix, dist, width=width, height=height)

    def to_opencv_yaml(self, path: Path | str) -> None:
        """Writes this calibration in the layout `from_opencv_yaml` reads."""
        fs = cv2.FileStorage(str(path), cv2.FILE_STORAGE_WRITE)
        try:
            fs.write("image_width", self.width)
            fs.write("image_height", self.height)
            fs.write("camera_matrix", self.matrix)
            fs.write("distortion_coefficients", self.dist_coeffs.reshape(1, 5))
        finally:
            fs.release()


def five_distortion_coefficients(
    dist: npt.ArrayLike,
) -> tuple[float, float, float, float, float]:
    """OpenCV distortion of 4, 5, 8, 12 or 14 coefficients as (k1, k2, p1, p2, k3): 4 (k1, k2,
    p1, p2) with k3 = 0; more only where the rational and prism terms past k3 are all zero
    (this camera model has none). Otherwise a `CalibrationError` saying so."""
    d = np.asarray(dist, dtype=np.float64).ravel()
    if d.size not in (4, 5, 8, 12, 14):
        raise CalibrationError(
            "distortion is 4, 5, 8, 12 or 14 coefficients in OpenCV's order (k1, k2, p1, p2[, "
            f"k3[, ...]]), got {d.size}"
        )
    if not np.all(np.isfinite(d)):
        raise CalibrationError(f"distortion coefficients must be finite, got {d.tolist()}")
    if d.size > 5 and np.any(d[5:] != 0):
        raise CalibrationError(
            "only (k1, k2, p1, p2, k3) are supported; the rational/prism terms are not zero"
        )
    d5 = np.zeros(5)
    d5[: min(5, d.size)] = d[:5]
    return (float(d5[0]), float(d5[1]), float(d5[2]), float(d5[3]), float(d5[4]))


#: ROS camera_info's distortion models that are OpenCV's polynomial one (sensor_msgs'
#: distortion_models.h); "equidistant" is the fisheye projection, another model
_ROS_DISTORTION_MODELS = ("plumb_bob", "rational_polynomial")


def _ros_matrix(node: cv2.FileNode, where: str) -> FloatArray:
    """A ROS camera_info matrix node (`rows`, `cols`, `data`: a flat list, row by row)."""
    rows, cols, data = (node.getNode(k) for k in ("rows", "cols", "data"))
    if not (rows.isInt() and cols.isInt() and data.isSeq()):
        raise CalibrationError(f"{where}: rows and cols must be integers and data a list")
    values = [data.at(i) for i in range(data.size())]
    if not all(v.isReal() or v.isInt() for v in values):
        raise CalibrationError(f"{where}: data holds something that is not a number")
    r, c = int(rows.real()), int(cols.real())
    if r < 1 or c < 1 or len(values) != r * c:
        raise CalibrationError(f"{where}: {len(values)} values for {r} rows and {c} cols")
    return np.array([v.real() for v in values], dtype=np.float64).reshape(r, c)


#: The Raspberry Pi Camera V2 at 640x480 as calibrated on the paper's rig (the authors'
#: published `cam_mat.npy` and `dist.npy`); the default camera of the configuration.
PAPER_CAMERA = CameraModel(
    fx=597.0,
    fy=596.6,
    cx=306.0,
    cy=222.0,
    width=640,
    height=480,
    dist=(0.107, 0.0548, -0.00735, 0.00446, 1.309),
)


def load_calibration(path: Path | str, *, width: int, height: int) -> CameraModel:
    """Loads an OpenCV YAML/XML file, or a folder holding `cam_mat.npy` and `dist.npy`.

    `width` and `height` are used where the source has no image size (the `.npy` pair);
    there a principal point outside the middle half of that image is a `CalibrationError`:
    the pair was made at another size (the paper's 640x480 pair read at 1280x960 put it at
    x = 306 of 1280, and every ray off by the scale).
    """
    p = Path(path)
    if p.is_dir():
        try:
            camera = CameraModel.from_npy(
                p / "cam_mat.npy", p / "dist.npy", width=width, height=height
            )
        except CalibrationError as exc:
            if str(p) in str(exc):  # a file of it named already
                raise
            raise CalibrationError(f"{p}: {exc}") from exc
        if abs(camera.cx - (width - 1) / 2) > width / 4 or abs(camera.cy - (height - 1) / 2) > (
            height / 4
        ):
            raise CalibrationError(
                f"{p}: the principal point ({camera.cx:.1f}, {camera.cy:.1f}) is far from the "
                f"middle of a {width}x{height} image: the calibration was made at another "
                "image size (the .npy pair holds none: set camera.width and camera.height to it)"
            )
        return camera
    return CameraModel.from_opencv_yaml(p)
