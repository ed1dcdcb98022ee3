"""sim.scene: rendered frames and their exact labels."""

from __future__ import annotations

import numpy as np
import pytest

from companion.sim.pad_geometry import pad_outline_px
from companion.sim.scene import (
    CONFUSING_DECAL_KINDS,
    DECAL_KINDS,
    DESIGNS,
    pad_boundary_m,
    render_random_scene,
)
from companion.vision.camera import PAPER_CAMERA, CameraModel

SMALL = CameraModel(fx=200.0, fy=200.0, cx=160.0, cy=120.0, width=320, height=240)


@pytest.mark.parametrize("design", DESIGNS)
def test_box_is_the_projected_outline(design: str) -> None:
    rng = np.random.default_rng(3)
    for _ in range(3):
        scene = render_random_scene(rng, SMALL, design=design)
        assert scene.image_bgr.shape == (240, 320, 3)
        assert scene.image_bgr.dtype == np.uint8
        assert scene.pad_design == design
        assert scene.bbox is not None and scene.outline_px is not None and scene.p_ned is not None
        x1, y1, x2, y2 = scene.bbox
        o = scene.outline_px
        # clipped to the image's extent: pixel centres are whole, so it spans -0.5 .. w - 0.5
        assert x1 == pytest.approx(max(o[:, 0].min(), -0.5))
        assert y1 == pytest.approx(max(o[:, 1].min(), -0.5))
        assert x2 == pytest.approx(min(o[:, 0].max(), 319.5))
        assert y2 == pytest.approx(min(o[:, 1].max(), 239.5))
        assert x2 - x1 > 5 and y2 - y1 > 5


@pytest.mark.parametrize("design", DESIGNS)
def test_the_pad_is_drawn_where_its_label_puts_it(design: str) -> None:
    # until renderer 3 the pad's texture was drawn about its texel n / 2 but pasted about
    # (n - 1) / 2: the pad sat 0.18 to 0.43 px south-east of its label
    from scipy.spatial.transform import Rotation

    from companion.sim.scene import _ground_coords, _pad_texture, _paste

    cam = CameraModel(fx=500.0, fy=500.0, cx=319.5, cy=239.5, width=640, height=480)
    # a nadir view, north up: camera x east, y south, z down
    cam_to_ned = Rotation.from_matrix(np.array([[0, -1, 0], [1, 0, 0], [0, 0, 1]], float))
    ys, xs = np.mgrid[0:480, 0:640]
    # the sizes `render_random_scene` gives: 2.5 texels to the pad's pixel, 96 to 1400 texels
    for height_m, n in ((2.5, 1400), (12.0, 625), (100.0, 96)):
        diameter = 2.0
        extent = diameter * 3.0
        _, alpha = _pad_texture(np.random.default_rng(1), design, n, extent, diameter)
        gn, ge, ground, _ = _ground_coords(cam, cam_to_ned, np.array([0.0, 0.0, height_m]))
        canvas = np.zeros((480, 640, 3), np.float32)
        blank = np.zeros((n, n, 3), np.uint8)
        a = _paste(canvas, gn, ge, ground, blank, alpha, (0.0, 0.0), extent)
        # the drawings are symmetric about the texture's middle (the octagon's tag sheet, on
        # the west, is absent with this seed) but for cv2's anti-aliased fill, which puts the
        # octagon's sheet 0.035 texels north
        centre = ((a * xs).sum() / a.sum(), (a * ys).sum() / a.sum())
        assert centre == pytest.approx((319.5, 239.5), abs=0.05), (height_m, n)


def test_round_outline_matches_pad_geometry() -> None:
    scene = render_random_scene(np.random.default_rng(5), PAPER_CAMERA, design="h_in_circle")
    assert scene.outline_px is not None and scene.p_ned is not None
    ref = pad_outline_px(
        scene.camera, scene.cam_to_ned, scene.p_ned, scene.pad_diameter_m, n_points=720
    )
    np.testing.assert_allclose(scene.outline_px, ref, atol=1e-6)


def test_octagon_boundary_is_circumscribed() -> None:
    pts = pad_boundary_m("octagon", 0.362)
    r = np.hypot(pts[:, 0], pts[:, 1])
    assert r.max() == pytest.approx(0.181)
    assert r.min() == pytest.approx(0.181 * np.cos(np.radians(22.5)), rel=1e-3)


def test_pad_free_and_reproducible() -> None:
    a = render_random_scene(np.random.default_rng(11), SMALL, pad_free=True)
    b = render_random_scene(np.random.default_rng(11), SMALL, pad_free=True)
    assert a.bbox is None and a.outline_px is None and a.p_ned is None
    assert a.pad_design == "none"
    np.testing.assert_array_equal(a.image_bgr, b.image_bgr)


def test_pad_free_decals_never_overlap() -> None:
    # Overlapping decals could compose a helipad (an H inside a ring) in a pad-free frame.
    several = 0
    for seed in range(40):
        scene = render_random_scene(np.random.default_rng([5, seed]), SMALL, pad_free=True)
        decals = scene.distractors_m
        assert 1 <= len(decals) <= 3
        several += len(decals) > 1
        for i, (n1, e1, s1) in enumerate(decals):
            for n2, e2, s2 in decals[i + 1 :]:
                assert np.hypot(n1 - n2, e1 - e2) > 0.707 * (s1 + s2)
    assert several >= 10


def test_pad_is_visible_where_the_box_is() -> None:
    # the octagon is dark on a light sheet: the box holds both, so its contrast is high
    scene = render_random_scene(np.random.default_rng(2), SMALL, design="octagon")
    assert scene.bbox is not None
    x1, y1, x2, y2 = (int(v) for v in scene.bbox)
    patch = scene.image_bgr[y1 : y2 + 1, x1 : x2 + 1].astype(float)
    assert patch.std() > 10.0


def test_unknown_design_is_refused() -> None:
    with pytest.raises(ValueError, match="design"):
        render_random_scene(np.random.default_rng(0), SMALL, design="square")


def test_decal_kinds_are_the_ones_asked_for() -> None:
    seen: set[str] = set()
    hard: set[str] = set()
    for seed in range(30):
        rng = np.random.default_rng([6, seed])
        scene = render_random_scene(rng, SMALL, pad_free=True)
        assert len(scene.distractor_kinds) == len(scene.distractors_m)
        seen.update(scene.distractor_kinds)
        rng = np.random.default_rng([6, seed])
        scene = render_random_scene(rng, SMALL, pad_free=True, decal_kinds=CONFUSING_DECAL_KINDS)
        hard.update(scene.distractor_kinds)
    assert seen == set(DECAL_KINDS)
    assert hard == set(CONFUSING_DECAL_KINDS)


@pytest.mark.parametrize("kinds", [(), ("h_sheet", "sticker")])
def test_unknown_decal_kinds_are_refused(kinds: tuple[str, ...]) -> None:
    with pytest.raises(ValueError, match="decal_kinds"):
        render_random_scene(np.random.default_rng(0), SMALL, pad_free=True, decal_kinds=kinds)


def test_hard_negative_frames_show_only_pad_like_decals() -> None:
    from companion.vision.training.splits import HARD_NEGATIVE_FROM, PAD_FREE_FROM
    from companion.vision.training.synth import synthetic_scene

    for i in range(4):
        hard = synthetic_scene("train", HARD_NEGATIVE_FROM + i)
        assert hard.bbox is None and hard.distractor_kinds
        assert set(hard.distractor_kinds) <= set(CONFUSING_DECAL_KINDS)
        d = hard.pad_diameter_m
        assert all(0.6 * d <= s <= 1.4 * d for _, _, s in hard.distractors_m)
    # the pad-free series before it keeps every kind of decal
    kinds = {
        k for i in range(12) for k in synthetic_scene("val", PAD_FREE_FROM + i).distractor_kinds
    }
    assert kinds - set(CONFUSING_DECAL_KINDS)


def test_decals_at_pad_scale_are_pad_sized_and_where_the_pad_would_be() -> None:
    for seed in range(8):
        rng = np.random.default_rng([7, seed])
        scene = render_random_scene(
            rng,
            SMALL,
            pad_free=True,
            decal_kinds=CONFUSING_DECAL_KINDS,
            decals_at_pad_scale=True,
        )
        d = scene.pad_diameter_m
        assert scene.distractors_m
        for _, _, size_m in scene.distractors_m:
            assert 0.6 * d <= size_m <= 1.4 * d
        north, east, _ = scene.distractors_m[0]
        assert max(abs(north), abs(east)) <= 0.3 * d


def test_decals_at_pad_scale_need_a_pad_free_frame() -> None:
    with pytest.raises(ValueError, match="pad-free"):
        render_random_scene(np.random.default_rng(0), SMALL, decals_at_pad_scale=True)


# Geometry of stored frames as first rendered (at 3a223a5, before hard negatives at the pad's
# scale): a change in the generator's draws shows here before it silently re-renders every
# frame on disk differently.
_STORED = {
    ("train", 1): (
        1.7147173072811683,
        (-4.623956745913597, -2.968378633953599, 0.8990477719662232),
    ),
    ("train", 8): (
        1.8965287019327077,
        (-0.39175323127609984, 0.025991033756750086, 0.1509097141996457),
    ),
    ("val", 1_000_003): (
        0.3900562928175597,
        (-0.022504486675158347, -0.004233751900243328, 1.3174699585954488),
    ),
}


@pytest.mark.parametrize(("split", "index"), list(_STORED))
def test_frames_render_as_they_were_stored(split: str, index: int) -> None:
    from companion.vision.training.synth import synthetic_scene

    scene = synthetic_scene(split, index)  # type: ignore[arg-type]
    diameter, first_decal = _STORED[split, index]
    assert scene.pad_diameter_m == pytest.approx(diameter, rel=1e-9)
    assert scene.distractors_m[0] == pytest.approx(first_decal, rel=1e-9)


def test_tags_are_among_the_hard_negatives() -> None:
    # ArUco tags were among the pad-free frames' highest-scoring boxes
    assert {"tag", "ring", "h_sheet"} <= set(CONFUSING_DECAL_KINDS)


def test_partial_forces_the_pad_partly_out_of_view_without_moving_the_draws() -> None:
    seen = {True: 0, False: 0}
    for seed in range(12):
        chance = render_random_scene(np.random.default_rng(seed), SMALL)
        assert chance.outline_px is not None
        by_chance = not bool(np.all(SMALL.contains(chance.outline_px, 1.0)))
        seen[by_chance] += 1
        # forcing what chance gave renders the same frame: the draws after it are unchanged
        same = render_random_scene(np.random.default_rng(seed), SMALL, partial=by_chance)
        np.testing.assert_array_equal(same.image_bgr, chance.image_bgr)
        forced = render_random_scene(np.random.default_rng(seed), SMALL, partial=True)
        assert forced.outline_px is not None and forced.bbox is not None
        assert not np.all(SMALL.contains(forced.outline_px, 1.0))
        x1, y1, x2, y2 = forced.bbox  # clipped to the frame, and at least 12 px of it seen
        assert -0.5 <= x1 < x2 <= 319.5 and -0.5 <= y1 < y2 <= 239.5
        assert -0.5 in (x1, y1) or x2 == 319.5 or y2 == 239.5  # cut at the image's extent
        assert min(x2 - x1, y2 - y1) >= 12
        whole = render_random_scene(np.random.default_rng(seed), SMALL, partial=False)
        assert whole.outline_px is not None and np.all(SMALL.contains(whole.outline_px, 1.0))
    assert seen[False] > 0  # the seeds include frames wholly in view by chance
    with pytest.raises(ValueError, match="partial"):
        render_random_scene(np.random.default_rng(0), SMALL, pad_free=True, partial=True)


def test_the_close_pad_series_shows_a_pad_partly_out_of_view_in_every_frame() -> None:
    from companion.vision.training.splits import (
        CLOSE_PAD_FROM,
        HARD_NEGATIVE_FROM,
        PAD_FREE_FROM,
        synthetic_is_close_pad,
        synthetic_is_hard_negative,
        synthetic_is_pad_free,
    )
    from companion.vision.training.synth import synthetic_scene

    # the series below it keep their meaning
    assert [synthetic_is_pad_free(i) for i in (0, 1, 8, PAD_FREE_FROM, HARD_NEGATIVE_FROM)] == [
        True,
        False,
        True,
        True,
        True,
    ]
    assert synthetic_is_hard_negative(CLOSE_PAD_FROM - 1)
    assert not synthetic_is_close_pad(CLOSE_PAD_FROM - 1)
    for i in (CLOSE_PAD_FROM, CLOSE_PAD_FROM + 8, CLOSE_PAD_FROM + 3):  # +8: no pad-free 8th
        assert synthetic_is_close_pad(i)
        assert not synthetic_is_pad_free(i) and not synthetic_is_hard_negative(i)
    for i in range(CLOSE_PAD_FROM, CLOSE_PAD_FROM + 3):
        scene = synthetic_scene("train", i)
        assert scene.bbox is not None and scene.outline_px is not None
        assert not np.all(scene.camera.contains(scene.outline_px, 1.0))


# Frames in which, until renderer 2, the dark blob of a finger over the lens hid the whole pad
# (the image was the same with the pad or without it) while the label showed it.
@pytest.mark.parametrize(("split", "index"), [("test", 13), ("test", 437), ("val", 254)])
def test_a_finger_over_the_lens_never_hides_the_pad(
    split: str, index: int, monkeypatch: pytest.MonkeyPatch
) -> None:
    import companion.sim.scene as scene_module
    from companion.vision.training.synth import synthetic_scene

    with_pad = synthetic_scene(split, index)  # type: ignore[arg-type]
    texture = scene_module._pad_texture

    def transparent(*args: object, **kwargs: object) -> tuple[np.ndarray, np.ndarray]:
        tex, alpha = texture(*args, **kwargs)  # type: ignore[arg-type]  # the same draws
        return tex, np.zeros_like(alpha)

    monkeypatch.setattr(scene_module, "_pad_texture", transparent)
    without = synthetic_scene(split, index)  # type: ignore[arg-type]
    assert with_pad.bbox is not None
    x1, y1, x2, y2 = (int(v) for v in with_pad.bbox)
    diff = np.abs(with_pad.image_bgr.astype(float) - without.image_bgr.astype(float))
    inside = diff[y1 : y2 + 1, x1 : x2 + 1].mean()
    assert inside > diff.mean() + 10.0  # the pad is in the image where its box is


def test_hidden_fraction_is_the_occluded_share_of_the_mask() -> None:
    from companion.sim.scene import hidden_fraction

    mask = np.zeros((4, 4), np.float32)
    mask[:, :2] = 1.0
    weight = np.zeros((4, 4), np.float32)
    weight[:1, :] = 1.0  # over a quarter of the mask's pixels
    weight[1:, 1:] = 0.5
    assert hidden_fraction(weight, mask) == pytest.approx((2 + 3 * 0.5) / 8)
    assert hidden_fraction(weight, np.zeros_like(mask)) == 0.0
