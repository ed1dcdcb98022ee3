"""Every frame and rotation of the system, in one place.

| frame           | axes                                                   |
|-----------------|--------------------------------------------------------|
| camera (OpenCV) | x right in the image, y down in the image, z optical axis |
| body FRD        | x forward, y right, z down                             |
| local NED       | x north, y east, z down; origin at the EKF origin      |
| local FRD       | NED turned by the vehicle's yaw only (ArduPilot's MAV_FRAME_LOCAL_FRD) |
| pad             | NED axes, origin at the pad centre, pad in the plane z = 0 |

Rotations are scipy `Rotation` objects named `<from>_to_<to>`: `body_to_ned.apply(v_body)`
gives the same vector in NED axes. Quaternions at boundaries (MAVLink, config, files) are
scalar-first (w, x, y, z).

Euler angles are aerospace Z-Y-X: yaw about z, then pitch about the new y, then roll about
the newest x (intrinsic rotations, scipy's "ZYX"), so that
`body_to_ned = Rz(yaw) @ Ry(pitch) @ Rx(roll)`. This is what MAVLink ATTITUDE carries.

Camera mounting: the reference orientation is the camera looking straight down with the top
of the image toward the nose. Then camera x (image right) is body +y, camera y (image down)
is body -x, camera z (optical axis) is body +z: a +90 degree turn about body z.

The paper's code (helipad-yolo, `optim/localize.py`) has the same camera and body axes but
writes the rotations the other way round, as matrices that take a vector's coordinates in the
first-named frame to the second: its `Rbc`, "a -90 degree rotation about the vertical", is
body -> camera, `CAM_DOWN_TO_BODY.inv()`; its `Rib` (the transposed matrix of Z-Y-X yaw,
pitch, roll) is NED -> body, `body_to_ned.inv()`; so its `Ric = Rbc @ Rib` is
`cam_to_ned.inv().as_matrix()`.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
import numpy.typing as npt
from scipy.spatial.transform import Rotation

FloatArray = npt.NDArray[np.float64]
QuaternionWXYZ = tuple[float, float, float, float]

#: camera (OpenCV) -> body FRD for a camera looking down, top of the image toward the nose.
CAM_DOWN_TO_BODY = Rotation.from_matrix([[0.0, -1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, 1.0]])


def rotation_from_quaternion_wxyz(q_wxyz: Sequence[float] | FloatArray) -> Rotation:
    """A rotation from a scalar-first quaternion (normalised here; zero or NaN is an error)."""
    q = np.asarray(q_wxyz, dtype=np.float64)
    if q.shape != (4,) or not np.all(np.isfinite(q)):
        raise ValueError(f"quaternion must be 4 finite numbers (w, x, y, z), got {q_wxyz!r}")
    norm = float(np.linalg.norm(q))
    if norm < 1e-9:
        raise ValueError("quaternion has zero norm")
    return Rotation.from_quat(q / norm, scalar_first=True)


def quaternion_wxyz(rotation: Rotation) -> QuaternionWXYZ:
    """The scalar-first quaternion of a rotation, with w >= 0."""
    q = rotation.as_quat(canonical=True, scalar_first=True)
    return (float(q[0]), float(q[1]), float(q[2]), float(q[3]))


def rotation_from_euler_zyx(yaw_rad: float, pitch_rad: float, roll_rad: float) -> Rotation:
    """body -> NED from aerospace Euler angles (yaw, pitch, roll), intrinsic Z-Y-X, radians."""
    return Rotation.from_euler("ZYX", [yaw_rad, pitch_rad, roll_rad])


def euler_zyx(rotation: Rotation) -> tuple[float, float, float]:
    """(yaw, pitch, roll) in radians of a body -> NED rotation; the inverse of
    `rotation_from_euler_zyx` (pitch in [-pi/2, pi/2])."""
    # scipy warns at gimbal lock; pitch of exactly +-90 degrees still comes back right.
    yaw, pitch, roll = rotation.as_euler("ZYX")
    return float(yaw), float(pitch), float(roll)


def yaw_rotation(yaw_rad: float) -> Rotation:
    """local FRD -> NED: a turn about the vertical by the vehicle's yaw."""
    return Rotation.from_euler("z", yaw_rad)


@dataclass(frozen=True, slots=True)
class CameraMounting:
    """Where and how the camera sits on the vehicle.

    `cam_to_body` rotates camera axes into body FRD axes; `offset_body_m` is the camera's
    optical centre in body FRD axes from the vehicle's reference point (metres).
    """

    cam_to_body: Rotation = CAM_DOWN_TO_BODY
    offset_body_m: tuple[float, float, float] = (0.0, 0.0, 0.0)

    @classmethod
    def from_euler_deg(
        cls,
        roll_deg: float = 0.0,
        pitch_deg: float = 0.0,
        yaw_deg: float = 0.0,
        offset_body_m: tuple[float, float, float] = (0.0, 0.0, 0.0),
    ) -> CameraMounting:
        """A camera turned from the reference (down, image top to the nose) by intrinsic
        Z-Y-X angles about the body axes."""
        turn = Rotation.from_euler("ZYX", [yaw_deg, pitch_deg, roll_deg], degrees=True)
        return cls(cam_to_body=turn * CAM_DOWN_TO_BODY, offset_body_m=offset_body_m)

    def cam_to_ned(self, body_to_ned: Rotation) -> Rotation:
        """The camera -> NED rotation for a vehicle attitude."""
        return body_to_ned * self.cam_to_body

    def target_from_vehicle_body(self, p_cam_ned: FloatArray, body_to_ned: Rotation) -> FloatArray:
        """The pad as seen from the vehicle's reference point, body FRD axes, from the
        camera -> pad vector in NED."""
        p_body_from_cam = body_to_ned.inv().apply(p_cam_ned)
        return np.asarray(p_body_from_cam + np.asarray(self.offset_body_m), dtype=np.float64)

    def target_from_vehicle_ned(self, p_cam_ned: FloatArray, body_to_ned: Rotation) -> FloatArray:
        """The pad as seen from the vehicle's reference point, NED axes."""
        offset_ned = body_to_ned.apply(np.asarray(self.offset_body_m, dtype=np.float64))
        return np.asarray(p_cam_ned + offset_ned, dtype=np.float64)


def ned_to_body_frd(v_ned: npt.ArrayLike, body_to_ned: Rotation) -> FloatArray:
    """A vector in NED axes expressed in body FRD axes."""
    return np.asarray(body_to_ned.inv().apply(np.asarray(v_ned, dtype=np.float64)))


def ned_to_local_frd(v_ned: npt.ArrayLike, yaw_rad: float) -> FloatArray:
    """A vector in NED axes expressed in local FRD axes (NED turned by yaw only)."""
    return np.asarray(yaw_rotation(yaw_rad).inv().apply(np.asarray(v_ned, dtype=np.float64)))
