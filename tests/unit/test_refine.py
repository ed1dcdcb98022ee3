"""Outline refinement on drawn pads with a known outline (anti-aliased by supersampling)."""

from __future__ import annotations

import math

import numpy as np
import numpy.typing as npt
import pytest
from scipy.spatial.transform import Rotation

from companion.estimation.frames import CameraMounting, rotation_from_euler_zyx
from companion.estimation.localize import localize_outline
from companion.sim.pad_geometry import bounding_box, pad_outline_px
from companion.vision import refine as refine_module
from companion.vision.camera import CameraModel
from companion.vision.refine import (
    Ellipse,
    InvalidBoxError,
    OutlineNotFoundError,
    refine_outline,
)

SUPER = 8
_SHIFT = 4


def _draw(
    size: tuple[int, int],
    polygon_px: npt.NDArray[np.float64],
    *,
    inside: int,
    outside: int,
    ring_px: float = 0.0,
    ring: int = 0,
    noise: float = 0.0,
    seed: int = 0,
) -> npt.NDArray[np.uint8]:
    """An image (h, w) with the polygon (raw pixels, centre convention) filled with `inside`
    on `outside`, optionally with a ring of width `ring_px` just inside its boundary."""
    w, h = size
    hi = np.full((h * SUPER, w * SUPER), outside, np.uint8)

    def fixed(p: npt.NDArray[np.float64]) -> npt.NDArray[np.int32]:
        return np.round(((p + 0.5) * SUPER - 0.5) * (1 << _SHIFT)).astype(np.int32)

    import cv2

    cv2.fillPoly(hi, [fixed(polygon_px)], inside, cv2.LINE_8, _SHIFT)
    if ring_px > 0:
        centre = polygon_px.mean(axis=0)
        inner = centre + (polygon_px - centre) * (
            1 - ring_px / np.linalg.norm(polygon_px - centre, axis=1, keepdims=True)
        )
        cv2.fillPoly(hi, [fixed(polygon_px)], ring, cv2.LINE_8, _SHIFT)
        cv2.fillPoly(hi, [fixed(inner)], inside, cv2.LINE_8, _SHIFT)
    img = cv2.resize(hi, (w, h), interpolation=cv2.INTER_AREA).astype(np.float64)
    if noise:
        img += np.random.default_rng(seed).normal(0, noise, img.shape)
    return np.clip(np.round(img), 0, 255).astype(np.uint8)


def _ellipse_points(e: Ellipse, n: int = 2000) -> npt.NDArray[np.float64]:
    t = np.linspace(0, 2 * np.pi, n, endpoint=False)
    a, b = e.semi_axes_px
    phi = np.radians(e.angle_deg)
    u, v = a * np.cos(t), b * np.sin(t)
    return np.column_stack(
        (
            e.centre_px[0] + u * np.cos(phi) - v * np.sin(phi),
            e.centre_px[1] + u * np.sin(phi) + v * np.cos(phi),
        )
    )


TRUE = Ellipse((151.3, 118.7), (61.0, 43.5), 25.0)


def _box(e: Ellipse) -> tuple[float, float, float, float]:
    return e.bbox


def test_ellipse_box_and_distance() -> None:
    pts = _ellipse_points(TRUE)
    np.testing.assert_allclose(TRUE.distance_px(pts), 0.0, atol=1e-9)
    np.testing.assert_allclose(bounding_box(pts), TRUE.bbox, atol=1e-3)
    circle = Ellipse((0.0, 0.0), (10.0, 10.0), 0.0)
    np.testing.assert_allclose(circle.distance_px([[13.0, 0.0], [0.0, 4.0]]), [3.0, 6.0])


@pytest.mark.parametrize(
    ("inside", "outside"), [(50, 210), (220, 60)], ids=["dark-on-light", "light-on-dark"]
)
def test_refine_recovers_a_filled_ellipse_to_sub_pixel(inside: int, outside: int) -> None:
    img = _draw((320, 240), _ellipse_points(TRUE), inside=inside, outside=outside, noise=2.0)
    out = refine_outline(img, _box(TRUE))
    d = TRUE.distance_px(out.points_px)
    assert len(out.points_px) > 100
    assert np.median(d) < 0.15 and d.max() < 0.6
    assert np.hypot(*np.subtract(out.ellipse.centre_px, TRUE.centre_px)) < 0.1
    assert out.quality > 0.9 and out.polarity == (1 if inside < outside else -1)


def test_refine_tolerates_a_loose_box() -> None:
    img = _draw((320, 240), _ellipse_points(TRUE), inside=40, outside=200, noise=2.0)
    x1, y1, x2, y2 = TRUE.bbox
    loose = (x1 + 6, y1 - 4, x2 + 3, y2 - 7)  # a box a detector could give: off by ~5 %
    out = refine_outline(img, loose)
    assert np.median(TRUE.distance_px(out.points_px)) < 0.2


def test_refine_finds_the_outer_edge_of_a_thin_ring() -> None:
    # The circle-and-H sheet: a thin dark ring printed on white; its outer edge is the outline.
    circle = Ellipse((160.0, 120.0), (40.0, 40.0), 0.0)
    img = _draw((320, 240), _ellipse_points(circle), inside=225, outside=225, ring_px=1.0, ring=40)
    out = refine_outline(img, circle.bbox)
    d = np.hypot(*(out.points_px - circle.centre_px).T) - 40.0
    assert abs(np.median(d)) < 0.4


def test_refined_outline_localizes_the_pad(paper_camera: CameraModel) -> None:
    # The pad seen through the paper's distorted lens, tilted: refine, then localize_outline.
    body_to_ned = rotation_from_euler_zyx(0.4, np.radians(12.0), np.radians(-8.0))
    cam_to_ned: Rotation = CameraMounting().cam_to_ned(body_to_ned)
    p_ned = cam_to_ned.apply([0.15, -0.1, 1.6])
    outline = pad_outline_px(paper_camera, cam_to_ned, p_ned, 0.362, 720)
    img = _draw((640, 480), outline, inside=55, outside=200, noise=2.0)
    out = refine_outline(img, bounding_box(outline))
    fix = localize_outline(
        out.points_px, camera=paper_camera, cam_to_ned=cam_to_ned, pad_diameter_m=0.362
    )
    assert np.linalg.norm(fix.p_ned - p_ned) / np.linalg.norm(p_ned) < 0.005


def test_refine_keeps_the_visible_arc_of_a_pad_cut_by_the_border() -> None:
    e = Ellipse((290.0, 120.0), (50.0, 50.0), 0.0)
    img = _draw((320, 240), _ellipse_points(e), inside=40, outside=200)
    x1, y1, _, y2 = e.bbox
    out = refine_outline(img, (x1, y1, 319.0, y2))
    assert np.all(out.points_px[:, 0] < 318)
    assert np.median(e.distance_px(out.points_px)) < 0.3


def test_refine_fails_cleanly() -> None:
    blank = np.full((240, 320, 3), 128, np.uint8)
    with pytest.raises(OutlineNotFoundError) as info:
        refine_outline(blank, (100, 80, 200, 160))
    assert info.value.reason
    with pytest.raises(InvalidBoxError):
        refine_outline(blank, (100, 80, np.nan, 160))
    with pytest.raises(InvalidBoxError):
        refine_outline(blank, (100, 80, 90, 160))
    with pytest.raises(InvalidBoxError):
        refine_outline(blank, (400, 300, 500, 400))
    with pytest.raises(OutlineNotFoundError, match="too small"):
        refine_outline(blank, (10, 10, 13, 13))
    # A square is not an ellipse tangent to its box.
    square = np.array([[100, 60], [220, 60], [220, 180], [100, 180]], dtype=np.float64)
    img = _draw((320, 240), square, inside=40, outside=200)
    with pytest.raises(OutlineNotFoundError):
        refine_outline(img, (100, 60, 220, 180), min_quality=0.6)


def _drawn_octagon(
    camera: CameraModel, pad_in_cam_m: tuple[float, float, float]
) -> tuple[npt.NDArray[np.uint8], npt.NDArray[np.float64], Rotation, npt.NDArray[np.float64]]:
    """The paper's pad (a dark octagon 0.362 m across its corners) drawn at `pad_in_cam_m`
    from a tilted camera: the image, its corners (px), cam_to_ned and the pad's p_ned."""
    body_to_ned = rotation_from_euler_zyx(1.1, np.radians(-9.0), np.radians(6.0))
    cam_to_ned: Rotation = CameraMounting().cam_to_ned(body_to_ned)
    p_ned = cam_to_ned.apply(pad_in_cam_m)
    corners = pad_outline_px(camera, cam_to_ned, p_ned, 0.362, 8)
    img = _draw((640, 480), corners, inside=60, outside=210, noise=2.0)
    return img, corners, cam_to_ned, p_ned


def test_an_octagon_is_recognised_and_moved_onto_its_circumscribed_ellipse(
    paper_camera: CameraModel,
) -> None:
    # The paper's pad: a dark octagon whose diameter is its circumscribed circle's.
    img, corners, cam_to_ned, p_ned = _drawn_octagon(paper_camera, (-0.2, 0.1, 1.4))
    out = refine_outline(img, bounding_box(corners))
    assert out.polygon_sides == 8 and out.polygon_recognised
    fix = localize_outline(
        out.points_px, camera=paper_camera, cam_to_ned=cam_to_ned, pad_diameter_m=0.362
    )
    assert np.linalg.norm(fix.p_ned - p_ned) / np.linalg.norm(p_ned) < 0.01
    plain = refine_outline(img, bounding_box(corners), polygon_sides=())
    assert plain.polygon_sides is None and not plain.polygon_recognised
    # a pad known to be round is never taken for an octagon, this one included
    from companion.vision.refine import pad_shape_options

    assert pad_shape_options("circle") == {"polygon_sides": ()}
    known_round = refine_outline(img, bounding_box(corners), **pad_shape_options("circle"))
    assert known_round.polygon_sides is None
    known = refine_outline(img, bounding_box(corners), **pad_shape_options("octagon"))
    assert known.polygon_sides == 8 and known.polygon_recognised
    np.testing.assert_allclose(known.points_px, out.points_px)


def test_an_octagon_known_from_the_settings_is_circumscribed_where_it_is_not_recognised(
    paper_camera: CameraModel,
) -> None:
    # Cut by the left border: seen only three quarters round, too little to recognise it
    # (a circle through its sides: about 4 % of range off); known, its corners are placed.
    from companion.vision.refine import pad_shape_options

    img, corners, cam_to_ned, p_ned = _drawn_octagon(paper_camera, (-0.6, 0.1, 1.4))
    box = np.clip(bounding_box(corners), -0.5, [639.5, 479.5, 639.5, 479.5])

    def error(outline: refine_module.Outline) -> float:
        fix = localize_outline(
            outline.points_px, camera=paper_camera, cam_to_ned=cam_to_ned, pad_diameter_m=0.362
        )
        return float(np.linalg.norm(fix.p_ned - p_ned) / np.linalg.norm(p_ned))

    auto = refine_outline(img, box, **pad_shape_options("auto"))
    known = refine_outline(img, box, **pad_shape_options("octagon"))
    assert auto.coverage < 0.8 and auto.polygon_sides is None and error(auto) > 0.03
    assert known.polygon_sides == 8 and not known.polygon_recognised  # assumed, not seen
    assert error(known) < min(0.015, error(auto) / 3)
    assert refine_outline(img, box, **pad_shape_options("circle")).polygon_sides is None


@pytest.mark.parametrize("index", [613, 982])
def test_a_blurred_rendered_octagon_known_from_the_settings_is_circumscribed(index: int) -> None:
    # Two synthetic validation frames whose octagon, seen whole, is not recognised (its
    # harmonic lost in the blur and noise): a circle through its sides' mean radius.
    from companion.vision.refine import pad_shape_options
    from companion.vision.training.synth import synthetic_scene

    scene = synthetic_scene("val", index)
    assert scene.pad_design == "octagon" and scene.bbox is not None and scene.p_ned is not None
    p_ned = scene.p_ned

    def error(outline: refine_module.Outline) -> float:
        fix = localize_outline(
            outline.points_px,
            camera=scene.camera,
            cam_to_ned=scene.cam_to_ned,
            pad_diameter_m=scene.pad_diameter_m,
        )
        return float(np.linalg.norm(fix.p_ned - p_ned) / np.linalg.norm(p_ned))

    auto = refine_outline(scene.image_bgr, scene.bbox)
    known = refine_outline(scene.image_bgr, scene.bbox, **pad_shape_options("octagon"))
    assert auto.polygon_sides is None and auto.coverage == 1.0 and error(auto) > 0.06
    assert known.polygon_sides == 8 and not known.polygon_recognised
    assert error(known) < min(0.02, error(auto) / 3)


def test_pad_shapes_are_the_settings_ones_and_bad_ones_are_refused() -> None:
    from typing import get_args

    from companion.config import PadConfig
    from companion.vision.refine import PAD_SHAPES, pad_shape_options

    assert get_args(PadConfig.model_fields["shape"].annotation) == PAD_SHAPES
    assert pad_shape_options("auto") == {}
    with pytest.raises(ValueError, match="pad shape"):
        pad_shape_options("hexagon")  # type: ignore[arg-type]
    img = _draw((320, 240), _ellipse_points(TRUE), inside=50, outside=210)
    for bad in (2, 8.0, True, False):
        with pytest.raises(ValueError, match="known_sides"):
            refine_outline(img, _box(TRUE), known_sides=bad)  # type: ignore[arg-type]
    as_numpy = refine_outline(img, _box(TRUE), known_sides=np.int64(8))  # type: ignore[arg-type]
    assert as_numpy.polygon_sides == 8
    for entries in ((8, 2), (8.0,), (True,)):
        with pytest.raises(ValueError, match="polygon_sides"):
            refine_outline(img, _box(TRUE), polygon_sides=entries)  # type: ignore[arg-type]


def test_a_circle_is_not_taken_for_a_polygon() -> None:
    img = _draw((320, 240), _ellipse_points(TRUE), inside=50, outside=210, noise=3.0)
    assert refine_outline(img, _box(TRUE)).polygon_sides is None


def test_refine_refuses_a_box_cut_by_two_borders_or_far_from_the_outline() -> None:
    e = Ellipse((300.0, 225.0), (50.0, 50.0), 0.0)
    img = _draw((320, 240), _ellipse_points(e), inside=40, outside=200)
    with pytest.raises(OutlineNotFoundError, match="2 sides"):
        refine_outline(img, (250.0, 175.0, 319.0, 239.0))
    inner = Ellipse((160.0, 120.0), (40.0, 40.0), 0.0)
    img = _draw((320, 240), _ellipse_points(inner), inside=40, outside=200)
    with pytest.raises(OutlineNotFoundError, match="off one of its edges"):
        refine_outline(img, (120.0, 80.0, 215.0, 160.0), max_edge_error=0.1)


def test_a_light_ring_on_dark_ground_gives_its_outer_edge() -> None:
    # A standard helipad's ring painted on the ground: both of its edges are strong steps.
    circle = Ellipse((160.0, 120.0), (50.0, 50.0), 0.0)
    img = _draw(
        (320, 240),
        _ellipse_points(circle),
        inside=90,
        outside=90,
        ring_px=5.0,
        ring=230,
        noise=2.0,
    )
    out = refine_outline(img, circle.bbox)
    d = np.hypot(*(out.points_px - circle.centre_px).T) - 50.0
    assert abs(np.median(d)) < 0.4
    assert out.polarity == -1


def _ransac_one_by_one(
    points: npt.NDArray[np.float64], threshold_px: float, rng: np.random.Generator
) -> tuple[Ellipse, npt.NDArray[np.bool_]] | None:
    """RANSAC as it was written first: each fit scored as it comes, stopping at the first that
    every point fits. The batched `_ransac` must give the same, and leave `rng` the same."""
    n = len(points)
    if n < refine_module._MIN_POINTS:
        return None
    best, best_count = None, 0
    for _ in range(refine_module._RANSAC_ITERATIONS):
        e = refine_module._fit(points[rng.choice(n, 5, replace=False)])
        if e is None or max(e.semi_axes_px) > 10 * (np.ptp(points, axis=0).max() + 1):
            continue
        inliers = e.distance_px(points) < threshold_px
        if int(inliers.sum()) > best_count:
            best_count, best = int(inliers.sum()), inliers
            if best_count == n:
                break
    if best is None or best_count < refine_module._MIN_POINTS:
        return None
    e = refine_module._fit(points[best])
    assert e is not None
    return e, e.distance_px(points) < threshold_px


def _ransac_cases(rng: np.random.Generator, count: int) -> list[tuple[np.ndarray, float]]:
    """Point sets of every kind RANSAC meets: clean outlines (a fit of every point ends the
    search early), outlines with outliers, pure noise (many ties and fits rejected as too
    big), short arcs; at tolerances from tight to loose."""
    out = []
    for k in range(count):
        n = int(rng.integers(5, 60))
        t = rng.uniform(-np.pi, np.pi, n) if k % 4 != 3 else rng.uniform(0, 1.0, n)
        p = np.column_stack((50 + 20 * np.cos(t), 40 + 12 * np.sin(t)))
        p += rng.normal(0, 0.2 if k % 4 == 0 else 0.5, p.shape)
        if k % 4 == 1:
            p[: n // 3] = rng.uniform(0, 100, (n // 3, 2))
        elif k % 4 == 2:
            p = rng.uniform(0, 30, (n, 2))
        out.append((p, float(rng.choice([0.3, 1.0, 1.5, 3.0, 10.0]))))
    for _ in range(count // 2):  # few clean points: early stops, after some rejected fits
        t = rng.uniform(-3.0, 3.0, int(rng.integers(10, 30)))
        p = np.column_stack((50 + 20 * np.cos(t), 40 + 12 * np.sin(t)))
        out.append((p + rng.normal(0, 0.2, p.shape), 1.0))
    return out


def test_batched_ransac_is_the_one_by_one_search() -> None:
    # The same inliers, and the generator left the same (the early stop must undo the draws
    # after the fit of every point), on 600 point sets: fewer let a tie broken the other way
    # or a miscounted early stop through.
    mismatches = 0
    for k, (points, tol) in enumerate(_ransac_cases(np.random.default_rng(123), 400)):
        a, b = np.random.default_rng(k), np.random.default_rng(k)
        want = _ransac_one_by_one(points, tol, a)
        got = refine_module._ransac(points, tol, b)
        same = (got is None) == (want is None) and a.bit_generator.state == b.bit_generator.state
        if same and got is not None and want is not None:
            same = got[0] == want[0] and np.array_equal(got[1], want[1])
        mismatches += not same
    assert mismatches == 0


def test_batched_distances_are_distance_px() -> None:
    rng = np.random.default_rng(3)
    ellipses = [
        Ellipse(tuple(rng.uniform(0, 100, 2)), tuple(rng.uniform(1, 40, 2)), rng.uniform(0, 180))
        for _ in range(20)
    ]
    points = rng.uniform(-20, 120, (200, 2))
    points[0] = ellipses[0].centre_px  # at a centre: the smaller semi-axis

    def one(e: Ellipse) -> np.ndarray:  # the formula, one ellipse at a time
        t = math.radians(e.angle_deg)
        d = points - np.asarray(e.centre_px)
        u = d[:, 0] * math.cos(t) + d[:, 1] * math.sin(t)
        v = -d[:, 0] * math.sin(t) + d[:, 1] * math.cos(t)
        a, b = e.semi_axes_px
        rho = np.sqrt((u / a) ** 2 + (v / b) ** 2)
        with np.errstate(divide="ignore", invalid="ignore"):
            return np.where(rho > 0, np.hypot(u, v) * np.abs(1.0 - 1.0 / rho), min(a, b))

    batch = refine_module._distances_px(ellipses, points)
    assert np.array_equal(batch, np.array([one(e) for e in ellipses]))
    assert np.array_equal(ellipses[3].distance_px(points), batch[3])


def test_images_and_boxes_refine_cannot_take_are_invalid_box_errors() -> None:
    # float64, bool, 2-channel and empty images were cv2.errors; a box of 1e9 px asked for
    # 5.6 GiB
    from companion.vision.refine import InvalidBoxError, OutlineNotFoundError, refine_outline

    good = np.full((96, 128, 3), 200, np.uint8)
    for image in (
        good.astype(np.float64),
        good.astype(bool),
        good[..., :2],
        np.zeros((0, 0, 3), np.uint8),
    ):
        with pytest.raises(InvalidBoxError, match="image must be"):
            refine_outline(image, (40, 20, 80, 60))
    # grey of any number type is taken (it is cast), as before
    grey = good[..., 0].astype(np.float64) / 255.0
    with pytest.raises(OutlineNotFoundError):
        refine_outline(grey, (40, 20, 80, 60))  # a blank image: no outline, but no cv2.error
    for box in ((10, 10, 1e9, 60), (-1e5, 10, 60, 60)):
        with pytest.raises(InvalidBoxError, match="reaches more than the image's size"):
            refine_outline(good, box)
