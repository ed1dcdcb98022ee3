"""The localization solvers against exact synthetic views of a round pad."""

from __future__ import annotations

from collections.abc import Iterator

import numpy as np
import pytest
from hypothesis import assume, given, settings
from hypothesis import strategies as st
from scipy.spatial.transform import Rotation

from companion.estimation.frames import CameraMounting, rotation_from_euler_zyx
from companion.estimation.localize import (
    HorizonError,
    ImplausibleFixError,
    InvalidInputError,
    LocalizationError,
    localize,
    localize_outline,
)
from companion.sim.pad_geometry import (
    NotInView,
    PadView,
    bounding_box,
    pad_outline_px,
    random_view,
    view_of_pad,
)
from companion.vision.camera import CameraModel

PAD_M = 0.362


@st.composite
def pad_views(draw: st.DrawFn, camera: CameraModel) -> PadView:
    """Roll and pitch within 35 degrees, any yaw, camera 0.5-20 m above the pad, the pad's
    centre anywhere in the image such that the whole pad is in view."""
    yaw = draw(st.floats(-np.pi, np.pi))
    pitch, roll = (np.radians(draw(st.floats(-35.0, 35.0))) for _ in range(2))
    height = draw(st.floats(0.5, 20.0))
    u, v = draw(st.floats(0.0, 1.0)), draw(st.floats(0.0, 1.0))
    body_to_ned = rotation_from_euler_zyx(yaw, pitch, roll)
    cam_to_ned = CameraMounting().cam_to_ned(body_to_ned)
    ray = cam_to_ned.apply(camera.pixel_to_ray([[u * camera.width, v * camera.height]])[0])
    assume(ray[2] > 0.05)
    try:
        return view_of_pad(camera, body_to_ned, ray * (height / ray[2]), PAD_M)
    except NotInView:
        assume(False)
        raise


def _rel_error(p: np.ndarray, view: PadView) -> float:
    return float(np.linalg.norm(p - view.p_ned) / view.range_m)


@settings(max_examples=150)
@given(data=st.data())
def test_tangent_is_exact_for_a_perfect_box(paper_camera: CameraModel, data: st.DataObject) -> None:
    view = data.draw(pad_views(paper_camera))
    fix = localize(view.bbox, camera=paper_camera, cam_to_ned=view.cam_to_ned, pad_diameter_m=PAD_M)
    assert fix.method == "tangent"
    assert fix.edges_used == ("left", "right", "top", "bottom")
    assert _rel_error(fix.p_ned, view) < 0.002


@settings(max_examples=150)
@given(data=st.data(), n_points=st.sampled_from([12, 64, 360]))
def test_outline_is_exact_for_a_perfect_outline(
    paper_camera: CameraModel, data: st.DataObject, n_points: int
) -> None:
    view = data.draw(pad_views(paper_camera))
    outline = pad_outline_px(paper_camera, view.cam_to_ned, view.p_ned, PAD_M, n_points)
    fix = localize_outline(
        outline, camera=paper_camera, cam_to_ned=view.cam_to_ned, pad_diameter_m=PAD_M
    )
    assert fix.method == "outline"
    assert _rel_error(fix.p_ned, view) < 0.002
    assert fix.residual < 1e-6


@settings(max_examples=100)
@given(data=st.data())
def test_corners_equals_paper(paper_camera: CameraModel, data: st.DataObject) -> None:
    view = data.draw(pad_views(paper_camera))
    kwargs = {"camera": paper_camera, "cam_to_ned": view.cam_to_ned, "pad_diameter_m": PAD_M}
    paper = localize(view.bbox, method="paper", **kwargs)  # type: ignore[arg-type]
    corners = localize(view.bbox, method="corners", **kwargs)  # type: ignore[arg-type]
    assert np.linalg.norm(paper.p_ned - corners.p_ned) < 1e-6
    assert paper.residual < 1e-9
    # (their covariances come from one Jacobian, so comparing them would test nothing; the
    # corners' is checked against a Monte Carlo run in test_covariance_matches_monte_carlo)


def test_tangent_median_error_with_half_pixel_noise_at_5m(paper_camera: CameraModel) -> None:
    rng = np.random.default_rng(2024)
    errors = []
    for _ in range(400):
        view = random_view(rng, paper_camera, PAD_M, height_m=(5.0, 5.0))
        noisy = np.asarray(view.bbox) + rng.normal(0.0, 0.5, 4)
        fix = localize(noisy, camera=paper_camera, cam_to_ned=view.cam_to_ned, pad_diameter_m=PAD_M)
        errors.append(_rel_error(fix.p_ned, view))
    assert np.median(errors) < 0.01


def test_paper_scale_constraint_underestimates_height_by_sqrt2_from_above(
    paper_camera: CameraModel,
) -> None:
    # Straight above the pad, the box's corners are a diameter times sqrt(2) apart on the
    # ground, so taking them a diameter apart (the paper) shrinks the whole solution.
    for yaw_deg in (0.0, 30.0, 45.0, 120.0):
        body_to_ned = rotation_from_euler_zyx(np.radians(yaw_deg), 0.0, 0.0)
        cam_to_ned = CameraMounting().cam_to_ned(body_to_ned)
        p_true = np.array([0.0, 0.0, 5.0])
        bbox = bounding_box(pad_outline_px(paper_camera, cam_to_ned, p_true, PAD_M))
        for method in ("paper", "corners"):
            fix = localize(
                bbox,
                camera=paper_camera,
                cam_to_ned=cam_to_ned,
                pad_diameter_m=PAD_M,
                method=method,
            )
            assert fix.p_ned[2] / p_true[2] == pytest.approx(1 / np.sqrt(2), rel=1e-3)
        # With the corner distance set to what it really is there, the model is right.
        fixed = localize(
            bbox,
            camera=paper_camera,
            cam_to_ned=cam_to_ned,
            pad_diameter_m=PAD_M,
            method="corners",
            corner_distance_m=PAD_M * np.sqrt(2),
        )
        assert fixed.p_ned[2] == pytest.approx(p_true[2], rel=1e-3)


def test_paper_height_ratio_at_other_attitudes(paper_camera: CameraModel) -> None:
    """Away from nadir the ratio is no constant: it follows where the box corners really fall
    on the ground, and ranges widely with tilt and the pad's place in the image."""
    rng = np.random.default_rng(11)
    spreads = {}
    for max_tilt in (0.0, 20.0, 35.0):
        ratios = []
        for _ in range(150):
            view = random_view(
                rng, paper_camera, PAD_M, height_m=(3.0, 10.0), max_tilt_deg=max_tilt
            )
            fix = localize(
                view.bbox,
                camera=paper_camera,
                cam_to_ned=view.cam_to_ned,
                pad_diameter_m=PAD_M,
                method="paper",
            )
            # Predicted independently: where the true corner rays meet the true ground.
            corners_px = np.array([view.bbox[:2], view.bbox[2:]])
            rays = view.cam_to_ned.apply(paper_camera.pixel_to_ray(corners_px))
            ground = rays * (view.p_ned[2] / rays[:, 2:3])
            predicted = PAD_M / np.linalg.norm(ground[0] - ground[1])
            ratio = fix.p_ned[2] / view.p_ned[2]
            assert ratio == pytest.approx(predicted, rel=1e-6)
            ratios.append(ratio)
        spreads[max_tilt] = (min(ratios), float(np.median(ratios)), max(ratios))
    for lo, median, hi in spreads.values():
        assert hi < 1.0  # always an underestimate over these cases
        assert median == pytest.approx(1 / np.sqrt(2), abs=0.02)
        assert lo < median < hi
    # The spread widens with tilt: at 35 degrees it is far from a fixed factor.
    assert spreads[35.0][0] < 0.55 and spreads[35.0][2] > 0.85
    assert spreads[0.0][2] - spreads[0.0][0] < spreads[35.0][2] - spreads[35.0][0]


def _slid_left(
    view: PadView, camera: CameraModel, cut: float
) -> tuple[np.ndarray, np.ndarray] | None:
    """The pad slid left at its height until `cut` of its box's width is past the left
    border, as a detector clips a pad cut by it: its position and outline, or None where
    the outline cannot be drawn."""
    shift_px = view.bbox[0] + cut * (view.bbox[2] - view.bbox[0])
    depth = view.cam_to_ned.inv().apply(view.p_ned)[2]
    shift_cam = np.array([-shift_px * depth / camera.fx, 0.0, 0.0])
    p_ned = view.p_ned + view.cam_to_ned.apply(shift_cam)
    p_ned = p_ned * (view.p_ned[2] / p_ned[2])
    try:
        return p_ned, pad_outline_px(camera, view.cam_to_ned, p_ned, PAD_M)
    except ValueError:
        return None


def _cut_on_the_left(
    rng: np.random.Generator, camera: CameraModel
) -> Iterator[tuple[PadView, np.ndarray, tuple[float, float, float]]]:
    """Of 400 random views slid part out of view on the left with the outline's top and
    bottom extremes still inside: each view, its pad's position and its box's y1, x2, y2."""
    for _ in range(400):
        view = random_view(rng, camera, PAD_M, height_m=(1.0, 8.0))
        slid = _slid_left(view, camera, 0.3)
        if slid is None:
            continue
        p_ned, outline = slid
        inside = camera.contains(outline)
        top, bottom = np.argmin(outline[:, 1]), np.argmax(outline[:, 1])
        if inside.all() or not (inside[top] and inside[bottom]) or outline[:, 0].max() > 639:
            continue
        _, y1, x2, y2 = bounding_box(outline[inside])
        yield view, p_ned, (y1, x2, y2)


def test_tangent_drops_edges_on_the_image_border(paper_camera: CameraModel) -> None:
    rng = np.random.default_rng(5)
    solved = 0
    for view, p_ned, (y1, x2, y2) in _cut_on_the_left(rng, paper_camera):
        box = (0.0, y1, x2, y2)
        fix = localize(box, camera=paper_camera, cam_to_ned=view.cam_to_ned, pad_diameter_m=PAD_M)
        assert fix.edges_used == ("right", "top", "bottom")
        assert np.linalg.norm(fix.p_ned - p_ned) / np.linalg.norm(p_ned) < 0.002
        solved += 1
    assert solved >= 10


def test_tangent_refuses_a_pad_cut_past_its_tangent_points(paper_camera: CameraModel) -> None:
    # Past half the pad out of view, the box's top and bottom are where the border cuts the
    # outline, not tangents: a fix from them was off by up to half the range, and said so
    # with a small sigma. Now: refused, or (barely past half) still within 1 %.
    rng = np.random.default_rng(6)
    refused = accurate = 0
    for _ in range(400):
        view = random_view(rng, paper_camera, PAD_M, height_m=(1.0, 8.0))
        slid = _slid_left(view, paper_camera, rng.uniform(0.55, 0.85))
        if slid is None:
            continue
        p_ned, outline = slid
        inside = paper_camera.contains(outline)
        top, bottom = np.argmin(outline[:, 1]), np.argmax(outline[:, 1])
        if inside[top] or inside[bottom] or inside.sum() < 20 or outline[:, 0].max() > 639:
            continue
        _, y1, x2, y2 = bounding_box(outline[inside])
        if y1 < 3 or y2 > paper_camera.height - 3:
            continue
        box = (-0.5, y1, x2, y2)  # cut at the image's left edge
        try:
            fix = localize(
                box, camera=paper_camera, cam_to_ned=view.cam_to_ned, pad_diameter_m=PAD_M
            )
        except InvalidInputError as exc:
            assert "outside the image" in str(exc)
            refused += 1
            continue
        assert np.linalg.norm(fix.p_ned - p_ned) / np.linalg.norm(p_ned) < 0.01
        accurate += 1
    assert refused >= 20, (refused, accurate)


@pytest.mark.parametrize("short_px", [1.5, 3.0, 5.0])
def test_tangent_drops_a_box_edge_that_stops_short_of_the_border(
    paper_camera: CameraModel, short_px: float
) -> None:
    # A detector's box around a pad cut by the border often ends a pixel or more short of it
    # (28 % of the shipped detector's boxes on rendered cut pads). That edge was solved as a
    # tangent: off by a tenth of the range, at 3 to 8 sigma. The other three edges put the
    # pad across the border, so it is no tangent.
    rng = np.random.default_rng(15)
    solved = 0
    for view, p_ned, (y1, x2, y2) in _cut_on_the_left(rng, paper_camera):
        if short_px > 0.2 * (x2 + 0.5):
            continue  # checked within a fifth of the box's size of the border
        box = (-0.5 + short_px, y1, x2, y2)
        fix = localize(box, camera=paper_camera, cam_to_ned=view.cam_to_ned, pad_diameter_m=PAD_M)
        assert fix.edges_used == ("right", "top", "bottom")
        assert np.linalg.norm(fix.p_ned - p_ned) / np.linalg.norm(p_ned) < 0.002
        solved += 1
    assert solved >= 10


def test_tangent_keeps_an_edge_near_the_border_of_a_pad_in_view(
    paper_camera: CameraModel,
) -> None:
    # ... and a pad wholly in view, a pixel or two from the border, keeps all four.
    rng = np.random.default_rng(16)
    checked = 0
    while checked < 40:
        view = random_view(rng, paper_camera, PAD_M, height_m=(1.0, 8.0))
        box = np.asarray(view.bbox)
        gaps = np.array(
            [box[0] + 0.5, box[1] + 0.5, 639.5 - box[2], 479.5 - box[3]], dtype=np.float64
        )
        if not 1.5 < gaps.min() < 6.0:
            continue
        fix = localize(box, camera=paper_camera, cam_to_ned=view.cam_to_ned, pad_diameter_m=PAD_M)
        assert len(fix.edges_used) == 4
        assert _rel_error(fix.p_ned, view) < 0.002
        checked += 1


def test_the_border_margin_is_the_same_on_every_side() -> None:
    # The image's border is at -0.5 and width - 0.5: a box edge 1.3 px from it is kept (the
    # margin is 1 px) on the right as on the left. Measured from 0 and width, the left one
    # was dropped and the right one kept.
    camera = CameraModel(fx=500.0, fy=500.0, cx=319.5, cy=239.5, width=640, height=480)
    cam_to_ned = CameraMounting().cam_to_ned(Rotation.identity())
    for side in (-1.0, 1.0):
        # camera x is image right; the pad's extreme at 1.3 px from the left or right border
        radius_px = 20.0
        centre_x = 319.5 + side * (319.5 + 0.5 - 1.3 - radius_px)
        ray = camera.pixel_to_ray([[centre_x, 239.5]])[0]
        p_ned = cam_to_ned.apply(ray / ray[2] * (500.0 * PAD_M / 2 / radius_px))
        bbox = bounding_box(pad_outline_px(camera, cam_to_ned, p_ned, PAD_M))
        fix = localize(bbox, camera=camera, cam_to_ned=cam_to_ned, pad_diameter_m=PAD_M)
        assert len(fix.edges_used) == 4, (side, bbox, fix.edges_used)
        assert np.linalg.norm(fix.p_ned - p_ned) / np.linalg.norm(p_ned) < 1e-6


def test_outline_is_unbiased_under_pixel_noise(paper_camera: CameraModel) -> None:
    # The plain algebraic conic fit grows a noisy outline: with a 20 px outline, 1 px noise
    # and 180 points the pad came out 2 % near, several times its own sigma.
    rng = np.random.default_rng(17)
    body_to_ned = rotation_from_euler_zyx(0.3, np.radians(20.0), np.radians(-10.0))
    cam_to_ned = CameraMounting().cam_to_ned(body_to_ned)
    ray = cam_to_ned.apply(paper_camera.pixel_to_ray([[306.0, 222.0]])[0])
    p_ned = ray * (paper_camera.fx * PAD_M / 20.0)
    outline = pad_outline_px(paper_camera, cam_to_ned, p_ned, PAD_M, 180)
    kwargs = {"camera": paper_camera, "cam_to_ned": cam_to_ned, "pad_diameter_m": PAD_M}
    sigma = localize_outline(outline, **kwargs).cov_ned  # type: ignore[arg-type]
    fixes = np.array(
        [
            localize_outline(outline + rng.normal(0.0, 1.0, outline.shape), **kwargs).p_ned  # type: ignore[arg-type]
            for _ in range(300)
        ]
    )
    range_m = float(np.linalg.norm(p_ned))
    assert np.linalg.norm(fixes.mean(axis=0) - p_ned) / range_m < 0.003
    rms = np.sqrt(np.mean(np.sum((fixes - p_ned) ** 2, axis=1)))
    assert rms / np.sqrt(np.trace(sigma)) == pytest.approx(1.0, abs=0.2)


def test_covariance_matches_monte_carlo(paper_camera: CameraModel) -> None:
    rng = np.random.default_rng(3)
    view = random_view(rng, paper_camera, PAD_M, height_m=(5.0, 5.0), max_tilt_deg=20.0)
    sigma = 0.5
    kwargs = {"camera": paper_camera, "cam_to_ned": view.cam_to_ned, "pad_diameter_m": PAD_M}
    for method in ("tangent", "corners"):
        predicted = localize(view.bbox, method=method, pixel_sigma_px=sigma, **kwargs).cov_ned  # type: ignore[arg-type]
        samples = np.array(
            [
                localize(
                    np.asarray(view.bbox) + rng.normal(0.0, sigma, 4),
                    method=method,
                    **kwargs,  # type: ignore[arg-type]
                ).p_ned
                for _ in range(400)
            ]
        )
        empirical = np.cov(samples.T)
        assert np.trace(predicted) == pytest.approx(np.trace(empirical), rel=0.2)
        # The dominant direction (along the line of sight: range) agrees.
        _, v_p = np.linalg.eigh(predicted)
        _, v_e = np.linalg.eigh(empirical)
        assert abs(v_p[:, -1] @ v_e[:, -1]) > 0.95

    outline = view.outline_px[::32]
    predicted = localize_outline(outline, pixel_sigma_px=sigma, **kwargs).cov_ned  # type: ignore[arg-type]
    samples = np.array(
        [
            localize_outline(outline + rng.normal(0.0, sigma, outline.shape), **kwargs).p_ned  # type: ignore[arg-type]
            for _ in range(300)
        ]
    )
    assert np.trace(predicted) == pytest.approx(np.trace(np.cov(samples.T)), rel=0.35)


def test_outline_with_noise_beats_tangent_with_the_same_noise(paper_camera: CameraModel) -> None:
    rng = np.random.default_rng(8)
    err_t, err_o = [], []
    for _ in range(150):
        view = random_view(rng, paper_camera, PAD_M, height_m=(3.0, 10.0))
        kwargs = {"camera": paper_camera, "cam_to_ned": view.cam_to_ned, "pad_diameter_m": PAD_M}
        box = np.asarray(view.bbox) + rng.normal(0, 0.5, 4)
        outline = view.outline_px[::64] + rng.normal(0, 0.5, (64, 2))
        err_t.append(_rel_error(localize(box, **kwargs).p_ned, view))  # type: ignore[arg-type]
        err_o.append(_rel_error(localize_outline(outline, **kwargs).p_ned, view))  # type: ignore[arg-type]
    assert np.median(err_o) < np.median(err_t)


def test_ideal_pinhole_camera_solves_in_one_step() -> None:
    camera = CameraModel(fx=500.0, fy=500.0, cx=320.0, cy=240.0, width=640, height=480)
    view = random_view(np.random.default_rng(1), camera, 1.0)
    fix = localize(view.bbox, camera=camera, cam_to_ned=view.cam_to_ned, pad_diameter_m=1.0)
    assert np.linalg.norm(fix.p_ned - view.p_ned) / view.range_m < 1e-6


# --- degenerate input: a typed error with a reason, never a wrong number ------------------

LEVEL = CameraMounting().cam_to_ned(Rotation.identity())


@pytest.mark.parametrize(
    "bbox",
    [
        (300.0, 200.0, 300.0, 260.0),  # zero width
        (300.0, 260.0, 340.0, 200.0),  # inverted
        (float("nan"), 200.0, 340.0, 260.0),
        (300.0, 200.0, float("inf"), 260.0),
        (1.0, 2.0, 3.0),
        (700.0, 100.0, 740.0, 140.0),  # beyond the 640x480 image: a box of another size
        (100.0, -60.0, 140.0, -20.0),
    ],
)
@pytest.mark.parametrize("method", ["paper", "corners", "tangent"])
def test_bad_boxes_are_invalid_input(
    paper_camera: CameraModel, bbox: tuple[float, ...], method: str
) -> None:
    with pytest.raises(InvalidInputError) as info:
        localize(bbox, camera=paper_camera, cam_to_ned=LEVEL, pad_diameter_m=PAD_M, method=method)
    assert info.value.reason


@pytest.mark.parametrize("method", ["paper", "corners", "tangent"])
def test_rays_above_the_horizon(paper_camera: CameraModel, method: str) -> None:
    # The camera pitched up to look at the sky: no ray of the box meets the ground.
    up = CameraMounting().cam_to_ned(rotation_from_euler_zyx(0.0, np.radians(120.0), 0.0))
    with pytest.raises(HorizonError):
        localize(
            (300, 200, 340, 240),
            camera=paper_camera,
            cam_to_ned=up,
            pad_diameter_m=PAD_M,
            method=method,
        )


def test_paper_solver_that_does_not_converge_says_so(paper_camera: CameraModel) -> None:
    # A far pad seen obliquely: from the paper's fixed initial guess the solver runs to the
    # bound h -> 0 (residual 0.24), which was reported as "a pad behind the camera".
    body_to_ned = rotation_from_euler_zyx(*np.radians([90.0, 60.0, 65.0]))
    view = view_of_pad(paper_camera, body_to_ned, np.array([90.0, 0.0, 20.0]), PAD_M)
    kwargs = {"camera": paper_camera, "cam_to_ned": view.cam_to_ned, "pad_diameter_m": PAD_M}
    corners = localize(view.bbox, method="corners", **kwargs)  # type: ignore[arg-type]
    assert np.isfinite(corners.p_ned).all()
    with pytest.raises(LocalizationError, match="did not converge") as info:
        localize(view.bbox, method="paper", **kwargs)  # type: ignore[arg-type]
    assert type(info.value) is LocalizationError


def test_pad_implausibly_far(paper_camera: CameraModel) -> None:
    with pytest.raises(ImplausibleFixError, match="max"):
        localize(
            (305.0, 221.0, 306.0, 222.0),
            camera=paper_camera,
            cam_to_ned=LEVEL,
            pad_diameter_m=PAD_M,
            max_range_m=50.0,
        )


def test_too_few_edges_in_view(paper_camera: CameraModel) -> None:
    with pytest.raises(InvalidInputError, match="needs 3"):
        localize(
            (0.0, 100.0, 640.0, 300.0), camera=paper_camera, cam_to_ned=LEVEL, pad_diameter_m=PAD_M
        )


def test_bad_pad_size_and_method(paper_camera: CameraModel) -> None:
    box = (300.0, 200.0, 340.0, 240.0)
    with pytest.raises(InvalidInputError):
        localize(box, camera=paper_camera, cam_to_ned=LEVEL, pad_diameter_m=0.0)
    with pytest.raises(InvalidInputError, match="unknown method"):
        localize(box, camera=paper_camera, cam_to_ned=LEVEL, pad_diameter_m=1.0, method="magic")
    with pytest.raises(InvalidInputError, match="localize_outline"):
        localize(box, camera=paper_camera, cam_to_ned=LEVEL, pad_diameter_m=1.0, method="outline")


def test_bad_outlines(paper_camera: CameraModel) -> None:
    kwargs = {"camera": paper_camera, "cam_to_ned": LEVEL, "pad_diameter_m": PAD_M}
    with pytest.raises(InvalidInputError, match="at least 6"):
        localize_outline(np.zeros((5, 2)), **kwargs)  # type: ignore[arg-type]
    with pytest.raises(InvalidInputError, match="NaN"):
        localize_outline(np.full((8, 2), np.nan), **kwargs)  # type: ignore[arg-type]
    with pytest.raises(InvalidInputError, match="shape"):
        localize_outline(np.zeros((8, 3)), **kwargs)  # type: ignore[arg-type]
    # Points on a line are no ellipse.
    line = np.column_stack((np.linspace(100, 200, 20), np.linspace(100, 150, 20)))
    with pytest.raises(LocalizationError):
        localize_outline(line, **kwargs)  # type: ignore[arg-type]


_IDEAL = CameraModel(fx=500, fy=500, cx=319.5, cy=239.5, width=640, height=480)


def test_a_pad_cut_at_an_image_corner_is_refused_not_put_at_twice_its_height() -> None:
    """A pad 1 m below the camera, its centre on the top-right corner pixel: only its left
    and bottom tangents are in view. Its box stopping 1.5 px short of the right border was
    solved as a tangent there: 2.0 m down, with a sigma of 1 %."""
    from companion.estimation.frames import CAM_DOWN_TO_BODY

    kwargs = {"camera": _IDEAL, "cam_to_ned": CAM_DOWN_TO_BODY, "pad_diameter_m": 1.0}
    for box in ((390, -0.5, 638, 250), (390, 1.0, 638, 250), (1.5, 230, 250, 479.5)):
        with pytest.raises(InvalidInputError, match="reaches the image's corner"):
            localize(box, **kwargs)  # type: ignore[arg-type]
    # a pad cut by one border only, well clear of the corner, is still solved, and so is one
    # wholly in view 6 px from two borders (a slack of 3 % of the box refused it)
    fix = localize((100, -0.5, 300, 150), **kwargs)  # type: ignore[arg-type]
    assert fix.p_ned[2] == pytest.approx(2.5, rel=1e-3)
    fix = localize((5.5, 5.5, 255.5, 255.5), **kwargs)  # type: ignore[arg-type]
    assert fix.p_ned[2] == pytest.approx(2.0, rel=1e-3)


def test_boxes_and_outlines_far_off_the_image_and_degenerate_boxes_are_refused() -> None:
    # a box a billion pixels wide put the pad half a micrometre below the camera; an outline
    # of another frame size was solved; a box of 1e-9 px raised numpy's LinAlgError
    from companion.estimation.frames import CAM_DOWN_TO_BODY

    kwargs = {"camera": _IDEAL, "cam_to_ned": CAM_DOWN_TO_BODY, "pad_diameter_m": 1.0}
    for method in ("corners", "paper", "tangent"):
        for box in ((100, 100, 1e9, 300), (-1e9, -1e9, 1e9, 1e9), (160, 260, 200, 1500)):
            with pytest.raises(InvalidInputError, match="reaches more than the image's size"):
                localize(box, method=method, **kwargs)  # type: ignore[arg-type]
    with pytest.raises(LocalizationError):
        localize((320, 240, 320 + 1e-9, 240 + 1e-9), **kwargs)  # type: ignore[arg-type]
    theta = np.linspace(0, 2 * np.pi, 32)
    elsewhere = np.column_stack((1000 + 40 * np.cos(theta), 800 + 40 * np.sin(theta)))
    with pytest.raises(InvalidInputError, match="do not lie on the 640x480 image"):
        localize_outline(elsewhere, **kwargs)  # type: ignore[arg-type]


def test_a_border_margin_that_is_no_number_is_refused() -> None:
    # NaN dropped every edge, and the message blamed the image border
    from companion.estimation.frames import CAM_DOWN_TO_BODY

    with pytest.raises(InvalidInputError, match="border margin must be >= 0"):
        localize(
            (280, 200, 340, 260),
            camera=_IDEAL,
            cam_to_ned=CAM_DOWN_TO_BODY,
            pad_diameter_m=1.0,
            border_margin_px=float("nan"),
        )
