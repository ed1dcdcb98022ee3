"""Frames and rotations against explicit formulas and scipy, on thousands of rotations."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given
from hypothesis import strategies as st
from scipy.spatial.transform import Rotation

from companion.estimation.frames import (
    CAM_DOWN_TO_BODY,
    CameraMounting,
    euler_zyx,
    ned_to_body_frd,
    ned_to_local_frd,
    quaternion_wxyz,
    rotation_from_euler_zyx,
    rotation_from_quaternion_wxyz,
)

N = 5000


def _rz(a: float) -> np.ndarray:
    c, s = np.cos(a), np.sin(a)
    return np.array([[c, -s, 0], [s, c, 0], [0, 0, 1]])


def _ry(a: float) -> np.ndarray:
    c, s = np.cos(a), np.sin(a)
    return np.array([[c, 0, s], [0, 1, 0], [-s, 0, c]])


def _rx(a: float) -> np.ndarray:
    c, s = np.cos(a), np.sin(a)
    return np.array([[1, 0, 0], [0, c, -s], [0, s, c]])


def _quat_matrix(w: float, x: float, y: float, z: float) -> np.ndarray:
    # The textbook DCM of a unit scalar-first quaternion (active rotation).
    return np.array(
        [
            [1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
            [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
            [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)],
        ]
    )


def test_euler_zyx_is_rz_ry_rx_on_thousands_of_angles() -> None:
    rng = np.random.default_rng(0)
    angles = rng.uniform([-np.pi, -np.pi / 2, -np.pi], [np.pi, np.pi / 2, np.pi], (N, 3))
    for yaw, pitch, roll in angles:
        r = rotation_from_euler_zyx(yaw, pitch, roll)
        np.testing.assert_allclose(r.as_matrix(), _rz(yaw) @ _ry(pitch) @ _rx(roll), atol=1e-12)
        np.testing.assert_allclose(euler_zyx(r), (yaw, pitch, roll), atol=1e-9)


def test_quaternions_are_scalar_first_on_thousands_of_rotations() -> None:
    for r in Rotation.random(N, rng=1):
        q = quaternion_wxyz(r)
        assert q[0] >= 0
        np.testing.assert_allclose(_quat_matrix(*q), r.as_matrix(), atol=1e-12)
        np.testing.assert_allclose(
            rotation_from_quaternion_wxyz(q).as_matrix(), r.as_matrix(), atol=1e-12
        )


@given(
    q=st.tuples(*[st.floats(-1.0, 1.0)] * 4).filter(lambda q: float(np.linalg.norm(q)) > 1e-3),
    scale=st.floats(0.01, 100.0),
)
def test_quaternions_are_normalised_and_sign_free(
    q: tuple[float, float, float, float], scale: float
) -> None:
    a = rotation_from_quaternion_wxyz(np.array(q) * scale)
    b = rotation_from_quaternion_wxyz(-np.array(q))
    assert a.approx_equal(b, atol=1e-9)


@pytest.mark.parametrize("bad", [(0, 0, 0, 0), (1, 0, 0), (float("nan"), 0, 0, 1)])
def test_bad_quaternions(bad: tuple[float, ...]) -> None:
    with pytest.raises(ValueError):
        rotation_from_quaternion_wxyz(bad)


def test_reference_mounting_looks_down_with_image_top_to_the_nose() -> None:
    # Image right -> body right, image down -> body backward, optical axis -> body down.
    np.testing.assert_allclose(CAM_DOWN_TO_BODY.apply([1, 0, 0]), [0, 1, 0], atol=1e-15)
    np.testing.assert_allclose(CAM_DOWN_TO_BODY.apply([0, 1, 0]), [-1, 0, 0], atol=1e-15)
    np.testing.assert_allclose(CAM_DOWN_TO_BODY.apply([0, 0, 1]), [0, 0, 1], atol=1e-15)
    assert CameraMounting.from_euler_deg().cam_to_body.approx_equal(CAM_DOWN_TO_BODY)


def test_mounting_turns_compose_on_the_body_side() -> None:
    # A camera yawed 90 degrees right: the top of the image points to the vehicle's right.
    m = CameraMounting.from_euler_deg(yaw_deg=90.0)
    np.testing.assert_allclose(m.cam_to_body.apply([0, -1, 0]), [0, 1, 0], atol=1e-12)
    # Positive pitch tilts the optical axis (body down) toward the nose, as the nose-up
    # pitch of the vehicle does.
    m = CameraMounting.from_euler_deg(pitch_deg=30.0)
    axis = m.cam_to_body.apply([0, 0, 1])
    np.testing.assert_allclose(
        axis, [np.sin(np.radians(30)), 0, np.cos(np.radians(30))], atol=1e-12
    )


def test_cam_to_ned_and_back_on_thousands_of_rotations() -> None:
    mounting = CameraMounting.from_euler_deg(3.0, -4.0, 10.0, offset_body_m=(0.1, -0.05, 0.02))
    rng = np.random.default_rng(2)
    attitudes = Rotation.random(N, rng=3)
    v_cam = rng.normal(size=(N, 3))
    for body_to_ned, v in zip(attitudes, v_cam, strict=True):
        cam_to_ned = mounting.cam_to_ned(body_to_ned)
        expected = body_to_ned.as_matrix() @ mounting.cam_to_body.as_matrix() @ v
        np.testing.assert_allclose(cam_to_ned.apply(v), expected, atol=1e-12)
        v_ned = cam_to_ned.apply(v)
        np.testing.assert_allclose(
            ned_to_body_frd(v_ned, body_to_ned), mounting.cam_to_body.apply(v), atol=1e-12
        )


def test_target_from_vehicle_includes_the_camera_offset() -> None:
    mounting = CameraMounting(offset_body_m=(0.2, 0.0, 0.1))
    body_to_ned = rotation_from_euler_zyx(np.radians(90.0), 0.0, 0.0)  # facing east
    p_cam_ned = np.array([0.0, 0.0, 5.0])
    np.testing.assert_allclose(
        mounting.target_from_vehicle_body(p_cam_ned, body_to_ned), [0.2, 0.0, 5.1], atol=1e-12
    )
    # The camera is 0.2 m ahead of the reference point, and ahead is east.
    np.testing.assert_allclose(
        mounting.target_from_vehicle_ned(p_cam_ned, body_to_ned), [0.0, 0.2, 5.1], atol=1e-12
    )


def test_local_frd_is_ned_turned_by_yaw_only() -> None:
    rng = np.random.default_rng(4)
    for yaw, v in zip(rng.uniform(-np.pi, np.pi, N), rng.normal(size=(N, 3)), strict=True):
        expected = _rz(yaw).T @ v
        np.testing.assert_allclose(ned_to_local_frd(v, yaw), expected, atol=1e-12)
        # With no roll or pitch, local FRD and body FRD agree.
        body = rotation_from_euler_zyx(yaw, 0.0, 0.0)
        np.testing.assert_allclose(ned_to_body_frd(v, body), expected, atol=1e-12)


def test_the_papers_matrices_are_ours_inverted() -> None:
    # The authors' optim/localize.py: Rbc = R_ZYX(-90, 0, 0) (body -> camera),
    # Rib = R_ZYX(yaw, pitch, roll).T (NED -> body), Ric = Rbc @ Rib (NED -> camera).
    rbc = Rotation.from_euler("ZYX", [-90.0, 0.0, 0.0], degrees=True).as_matrix()
    np.testing.assert_allclose(rbc, CAM_DOWN_TO_BODY.inv().as_matrix(), atol=1e-15)
    rng = np.random.default_rng(5)
    for yaw, pitch, roll in rng.uniform([-np.pi, -1.5, -np.pi], [np.pi, 1.5, np.pi], (200, 3)):
        rib = Rotation.from_euler("ZYX", [yaw, pitch, roll]).as_matrix().T
        ric = rbc @ rib
        cam_to_ned = CameraMounting().cam_to_ned(rotation_from_euler_zyx(yaw, pitch, roll))
        np.testing.assert_allclose(ric, cam_to_ned.inv().as_matrix(), atol=1e-12)
