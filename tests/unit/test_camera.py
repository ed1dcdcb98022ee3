"""CameraModel: distortion round trips, rays, calibration files."""

from __future__ import annotations

import re
from pathlib import Path

import cv2
import numpy as np
import pytest
from hypothesis import given
from hypothesis import strategies as st

from companion.config import ConfigError, load_config
from companion.vision.camera import (
    CalibrationError,
    CameraModel,
    ProjectionError,
    load_calibration,
)

# The whole 640x480 image: pixel centres at whole coordinates, so it spans -0.5 .. 639.5.
pixels = st.tuples(st.floats(-0.5, 639.5), st.floats(-0.5, 479.5))


@given(px=st.lists(pixels, min_size=1, max_size=20))
def test_pixel_ray_round_trip(paper_camera: CameraModel, px: list[tuple[float, float]]) -> None:
    pts = np.array(px)
    rays = paper_camera.pixel_to_ray(pts)
    np.testing.assert_allclose(np.linalg.norm(rays, axis=1), 1.0)
    assert np.all(rays[:, 2] > 0)
    np.testing.assert_allclose(paper_camera.ray_to_pixel(rays), pts, atol=1e-6)


def test_undistortion_converges_where_opencv_default_does_not(paper_camera: CameraModel) -> None:
    corner = np.array([[1.0, 1.0], [639.0, 479.0]])
    ours = paper_camera.undistort_points(corner)
    opencv_default = cv2.undistortPoints(
        corner.reshape(-1, 1, 2), paper_camera.matrix, paper_camera.dist_coeffs
    ).reshape(-1, 2)
    back = paper_camera.ray_to_pixel(np.column_stack((ours, np.ones(2))))
    np.testing.assert_allclose(back, corner, atol=1e-6)
    # OpenCV's five fixed steps leave a visible error in the corners with this lens.
    back_default = paper_camera.ray_to_pixel(np.column_stack((opencv_default, np.ones(2))))
    assert np.abs(back_default - corner).max() > 0.01


def test_ideal_pinhole_matches_the_formula() -> None:
    cam = CameraModel(fx=500.0, fy=400.0, cx=320.0, cy=240.0, width=640, height=480)
    assert not cam.has_distortion
    np.testing.assert_allclose(cam.ray_to_pixel([[1.0, -2.0, 4.0]]), [[445.0, 40.0]])
    np.testing.assert_allclose(cam.undistort_points([[445.0, 40.0]]), [[0.25, -0.5]])


def test_rays_behind_the_camera_have_no_pixel(paper_camera: CameraModel) -> None:
    with pytest.raises(ProjectionError):
        paper_camera.ray_to_pixel([[0.0, 0.0, -1.0]])
    with pytest.raises(ProjectionError):
        paper_camera.ray_to_pixel([[1.0, 0.0, 0.0]])


@pytest.mark.parametrize(
    "kwargs",
    [
        {"fx": 0.0},
        {"fy": -1.0},
        {"width": 0},
        {"cx": float("nan")},
        {"dist": (0.1, 0.0, 0.0, 0.0)},
    ],
)
def test_bad_parameters_are_rejected(kwargs: dict[str, object]) -> None:
    base: dict[str, object] = {
        "fx": 500.0,
        "fy": 500.0,
        "cx": 320.0,
        "cy": 240.0,
        "width": 640,
        "height": 480,
    }
    with pytest.raises(ValueError):
        CameraModel(**{**base, **kwargs})  # type: ignore[arg-type]


def test_opencv_yaml_round_trip(paper_camera: CameraModel, tmp_path: Path) -> None:
    path = tmp_path / "cam.yaml"
    paper_camera.to_opencv_yaml(path)
    assert CameraModel.from_opencv_yaml(path) == paper_camera
    assert load_calibration(path, width=1, height=1) == paper_camera


def test_yaml_as_opencv_writes_it(tmp_path: Path) -> None:
    # The layout OpenCV's calibration sample writes, with a 1x5 distortion row.
    path = tmp_path / "calib.yml"
    fs = cv2.FileStorage(str(path), cv2.FILE_STORAGE_WRITE)
    fs.write("image_width", 1280)
    fs.write("image_height", 720)
    fs.write("camera_matrix", np.array([[900.0, 0, 640], [0, 901.0, 360], [0, 0, 1]]))
    fs.write("distortion_coefficients", np.array([[-0.1, 0.01, 0.001, -0.002, 0.0]]))
    fs.release()
    cam = CameraModel.from_opencv_yaml(path)
    assert (cam.fx, cam.fy, cam.cx, cam.cy, cam.width, cam.height) == (
        900,
        901,
        640,
        360,
        1280,
        720,
    )
    assert cam.dist == pytest.approx((-0.1, 0.01, 0.001, -0.002, 0.0))


def test_bad_calibration_files(tmp_path: Path) -> None:
    with pytest.raises(CalibrationError, match="no such"):
        CameraModel.from_opencv_yaml(tmp_path / "missing.yaml")
    path = tmp_path / "partial.yaml"
    fs = cv2.FileStorage(str(path), cv2.FILE_STORAGE_WRITE)
    fs.write("camera_matrix", np.eye(3))
    fs.release()
    with pytest.raises(CalibrationError, match="distortion_coefficients"):
        CameraModel.from_opencv_yaml(path)
    path.write_text("%YAML:1.0\ngarbage: [\n")  # OpenCV's parser raises on it
    with pytest.raises(CalibrationError, match="not a readable OpenCV YAML/XML file"):
        CameraModel.from_opencv_yaml(path)
    with pytest.raises(CalibrationError, match="3x3"):
        CameraModel.from_matrix(np.eye(2), np.zeros(5), width=10, height=10)
    with pytest.raises(CalibrationError, match="rational"):
        CameraModel.from_matrix(np.eye(3), np.ones(8), width=10, height=10)
    with pytest.raises(CalibrationError):
        CameraModel.from_npy(tmp_path / "a.npy", tmp_path / "b.npy", width=10, height=10)
    empty = tmp_path / "empty.yaml"
    empty.write_text("")
    with pytest.raises(CalibrationError, match="an empty file"):
        CameraModel.from_opencv_yaml(empty)
    # a pickled object array: numpy's own message advises allow_pickle=True, which runs code
    np.save(tmp_path / "m.npy", np.array([{"fx": 1}], dtype=object), allow_pickle=True)
    np.save(tmp_path / "d.npy", np.zeros(5))
    with pytest.raises(CalibrationError, match=r"m\.npy: it holds Python objects") as info:
        CameraModel.from_npy(tmp_path / "m.npy", tmp_path / "d.npy", width=10, height=10)
    assert "allow_pickle" not in str(info.value)


def test_the_paper_calibration_files(shared_data: Path, paper_camera: CameraModel) -> None:
    cam = load_calibration(shared_data / "helipad-yolo" / "camera", width=640, height=480)
    assert cam.fx == pytest.approx(paper_camera.fx, abs=0.05)
    assert cam.fy == pytest.approx(paper_camera.fy, abs=0.05)
    assert cam.cx == pytest.approx(paper_camera.cx, abs=0.05)
    assert cam.cy == pytest.approx(paper_camera.cy, abs=0.05)
    assert cam.dist == pytest.approx(paper_camera.dist, abs=5e-4)


def test_a_calibration_pair_read_at_another_image_size_is_refused(
    shared_data: Path,
) -> None:
    # the .npy pair holds no image size: the paper's 640x480 pair read at 1280x960 kept its
    # intrinsics (principal point x = 306 of 1280: every ray off by the scale)
    folder = shared_data / "helipad-yolo" / "camera"
    with pytest.raises(CalibrationError, match="another image size"):
        load_calibration(folder, width=1280, height=960)
    assert load_calibration(folder, width=640, height=480).width == 640


def test_a_camera_matrix_that_is_not_opencvs_is_refused(
    paper_camera: CameraModel, tmp_path: Path
) -> None:
    # MATLAB's IntrinsicMatrix is the transpose of OpenCV's: read as OpenCV's it gave
    # cx = cy = 0, a principal point in the image's corner, and fixes off by 30 degrees.
    k = paper_camera.matrix
    np.save(tmp_path / "cam_mat.npy", k.T)
    np.save(tmp_path / "dist.npy", np.asarray(paper_camera.dist))
    with pytest.raises(CalibrationError, match="transposed"):
        load_calibration(tmp_path, width=640, height=480)
    skewed = k.copy()
    skewed[0, 1] = 5.0
    with pytest.raises(CalibrationError, match="skew"):
        CameraModel.from_matrix(skewed, paper_camera.dist, width=640, height=480)
    with pytest.raises(CalibrationError, match="0, 0, 1"):
        CameraModel.from_matrix(np.zeros((3, 3)), paper_camera.dist, width=640, height=480)
    # A common scale is the same camera.
    scaled = CameraModel.from_matrix(2.0 * k, paper_camera.dist, width=640, height=480)
    assert scaled == paper_camera


def test_contains_spans_the_outer_edges_of_the_border_pixels(paper_camera: CameraModel) -> None:
    # Pixel centres at whole coordinates: a 640x480 image spans -0.5 .. 639.5, -0.5 .. 479.5
    # (the extent localize and the detector's boxes use). It took 0 .. 640 before: a point
    # inside the first column was out, one past the last column in.
    inside = [[-0.5, 100.0], [-0.25, 100.0], [639.5, 100.0], [100.0, -0.4], [100.0, 479.5]]
    outside = [[-0.6, 100.0], [639.9, 100.0], [640.0, 480.0], [100.0, 479.9], [np.nan, 1.0]]
    assert paper_camera.contains(inside).all()
    assert not paper_camera.contains(outside).any()
    # A margin is measured from those edges.
    assert paper_camera.contains([[0.5, 100.0], [638.5, 100.0], [100.0, 478.5]], 1.0).all()
    assert not paper_camera.contains([[0.4, 100.0], [638.6, 100.0], [100.0, 478.6]], 1.0).any()


def test_points_and_rays_that_have_no_image_are_refused(paper_camera: CameraModel) -> None:
    # Each of these came back as NaN pixels or rays, or as rows cut across the input.
    for ray in ([0.0, 0.0, np.nan], [np.inf, 0.0, 1.0], [0.0, np.nan, 1.0]):
        with pytest.raises(ProjectionError, match="not finite"):
            paper_camera.ray_to_pixel([ray])
    with pytest.raises(ValueError, match="finite"):
        paper_camera.undistort_points([[np.nan, 10.0]])
    with pytest.raises(ValueError, match="finite"):
        paper_camera.pixel_to_ray([[10.0, np.inf]])
    with pytest.raises(ValueError, match=r"shape \(N, 3\)"):
        paper_camera.ray_to_pixel([[100.0, 200.0], [300.0, 400.0], [1.0, 1.0]])
    with pytest.raises(ValueError, match=r"shape \(N, 2\)"):
        paper_camera.pixel_to_ray([[0.1, 0.2, 1.0], [0.0, 0.0, 1.0]])
    with pytest.raises(ValueError, match=r"shape \(N, 2\)"):
        paper_camera.contains([1.0, 2.0, 3.0, 4.0])
    # One point, OpenCV's (N, 1, 2) and no points at all still work.
    one = paper_camera.undistort_points([320.0, 240.0])
    np.testing.assert_allclose(paper_camera.undistort_points([[[320.0, 240.0]]]), one)
    assert paper_camera.undistort_points(np.zeros((0, 2))).shape == (0, 2)
    assert paper_camera.ray_to_pixel(np.zeros((0, 3))).shape == (0, 2)


@pytest.mark.parametrize(
    "matrix",
    [
        "camera_matrix: [500.0, 0, 320, 0, 500, 240, 0, 0, 1]\n",
        "camera_matrix: 500.0\n",
    ],
)
def test_a_calibration_node_that_is_not_an_opencv_matrix(tmp_path: Path, matrix: str) -> None:
    # OpenCV asserts on these (cv2.error); it escaped from the loader, and from
    # `companion config check`, as a traceback.
    path = tmp_path / "calib.yaml"
    path.write_text(
        "%YAML:1.0\n---\nimage_width: 640\nimage_height: 480\n"
        + matrix
        + "distortion_coefficients: !!opencv-matrix\n"
        "  rows: 1\n  cols: 5\n  dt: d\n  data: [0.0, 0.0, 0.0, 0.0, 0.0]\n"
    )
    with pytest.raises(CalibrationError, match="camera_matrix is not a matrix"):
        CameraModel.from_opencv_yaml(path)


def _ros_camera_info(camera: CameraModel, model: str = "plumb_bob", dist: str = "") -> str:
    # the layout ROS's camera_calibration writes (ost.yaml): no %YAML header, no `dt`
    k = ", ".join(f"{float(v)!r}" for v in camera.matrix.ravel())
    d = dist or ", ".join(f"{v!r}" for v in camera.dist)
    n = d.count(",") + 1
    return (
        f"image_width: {camera.width}\nimage_height: {camera.height}\n"
        "camera_name: downward\n"
        f"camera_matrix:\n  rows: 3\n  cols: 3\n  data: [{k}]\n"
        f"distortion_model: {model}\n"
        f"distortion_coefficients:\n  rows: 1\n  cols: {n}\n  data: [{d}]\n"
        "rectification_matrix:\n  rows: 3\n  cols: 3\n  data: [1, 0, 0, 0, 1, 0, 0, 0, 1]\n"
        "projection_matrix:\n  rows: 3\n  cols: 4\n"
        "  data: [400.0, 0, 300, 0, 0, 400, 200, 0, 0, 0, 1, 0]\n"
    )


def test_a_ros_camera_info_file_is_read_as_the_same_camera(
    paper_camera: CameraModel, tmp_path: Path
) -> None:
    path = tmp_path / "ost.yaml"
    path.write_text(_ros_camera_info(paper_camera))
    assert load_calibration(path, width=1, height=1) == paper_camera
    # rational_polynomial is OpenCV's 8 coefficients: read where k4..k6 are zero
    eight = ", ".join(f"{v!r}" for v in (*paper_camera.dist, 0.0, 0.0, 0.0))
    path.write_text(_ros_camera_info(paper_camera, "rational_polynomial", eight))
    assert load_calibration(path, width=1, height=1) == paper_camera


@pytest.mark.parametrize(
    ("model", "dist", "match"),
    [
        ("equidistant", "0.1, 0.01, 0.0, 0.0", "equidistant.* not supported"),
        ("rational_polynomial", "0.1, 0.01, 0, 0, 0.2, 0.05, 0, 0", "rational/prism terms"),
        ("''", "0.1, 0.01, 0.0, 0.0, 0.0", "distortion_model '' is not supported"),
        ("[a, b]", "0.1, 0.01, 0.0, 0.0, 0.0", "distortion_model that is not a name"),
        ("plumb_bob", "0.1, 0.01, 0.0, 0.0, 0.0, 0.0", "6 values for 1 rows and 5 cols"),
        ("plumb_bob", "0.1, 0.01, zero, 0.0, 0.0", "not a number"),
    ],
)
def test_a_ros_camera_info_this_camera_model_cannot_follow_is_refused(
    paper_camera: CameraModel, tmp_path: Path, model: str, dist: str, match: str
) -> None:
    path = tmp_path / "ost.yaml"
    text = _ros_camera_info(paper_camera, model, dist)
    if "6 values" in match:  # the data longer than rows x cols say
        text = text.replace("cols: 6", "cols: 5")
    path.write_text(text)
    with pytest.raises(CalibrationError, match=match):
        load_calibration(path, width=640, height=480)


def test_a_distortion_that_folds_back_inside_the_image_is_refused(tmp_path: Path) -> None:
    # A strong negative k3 fitted on targets that never reached the corners: the distorted
    # radius peaks before the corner, so the corner pixel has no ray that projects back to it
    # (undistorting it returned a ray that lands 100+ px away) and pixels short of it two.
    folding = (-0.4, 0.1, 0.0, 0.0, -0.2)
    k = np.array([[500.0, 0, 320], [0, 500, 240], [0, 0, 1]])
    raw = CameraModel(fx=500, fy=500, cx=320, cy=240, width=640, height=480, dist=folding)
    corner = np.array([[639.5, 479.5]])
    back = raw.ray_to_pixel(raw.pixel_to_ray(corner))
    assert np.linalg.norm(back - corner) > 10.0
    assert raw.distortion_fold_px() == pytest.approx(293, abs=1)
    with pytest.raises(CalibrationError, match="folds back 293 px"):
        CameraModel.from_matrix(k, folding, width=640, height=480)
    # the middle of the same sensor (the fold past its corners) and a mild barrel are fine
    middle = np.array([[500.0, 0, 160], [0, 500, 120], [0, 0, 1]])
    small = CameraModel.from_matrix(middle, folding, width=320, height=240)
    assert small.distortion_fold_px() is None
    mild = CameraModel.from_matrix(k, (-0.1, 0.01, 0.0, 0.0, 0.0), width=640, height=480)
    np.testing.assert_allclose(mild.ray_to_pixel(mild.pixel_to_ray(corner)), corner, atol=1e-6)
    # settings given directly are checked too, against the key
    with pytest.raises(ConfigError, match=r"dist: the distortion .* folds back"):
        load_config(overrides=["camera.dist=[-0.4, 0.1, 0, 0, -0.2]"])


def test_a_calibration_folder_names_itself_in_what_is_wrong(tmp_path: Path) -> None:
    # six coefficients in dist.npy: refused without the folder's path, where a YAML names its
    np.save(tmp_path / "cam_mat.npy", np.array([[597.0, 0, 306], [0, 596, 222], [0, 0, 1]]))
    np.save(tmp_path / "dist.npy", np.zeros(6))
    with pytest.raises(CalibrationError, match=rf"^{re.escape(str(tmp_path))}: distortion is 4"):
        load_calibration(tmp_path, width=640, height=480)


def test_a_focal_length_in_millimetres_is_refused(paper_camera: CameraModel) -> None:
    # the Pi Camera v2's 3.04 mm for its 597 px: every pad came out within a metre
    k = [[3.04, 0.0, 306.0], [0.0, 3.04, 222.0], [0.0, 0.0, 1.0]]
    says = r"fx = 3\.04 px gives a field of view of 178\.9 degrees"
    with pytest.raises(CalibrationError, match=says):
        CameraModel.from_matrix(k, paper_camera.dist, width=640, height=480)
    with pytest.raises(CalibrationError, match="field of view"):
        CameraModel.from_matrix(np.diag([1e6, 1e6, 1.0]), np.zeros(5), width=640, height=480)
    # a wide lens of this model is no fault
    CameraModel.from_matrix(np.diag([200.0, 200.0, 1.0]), np.zeros(5), width=640, height=480)
