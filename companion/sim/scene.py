"""Rendered camera frames of a helipad, with exact labels from the geometry.

A frame is made by casting every raw pixel's ray (through the real, distorted camera model) onto
the level ground plane and sampling procedural textures there: the pad (with its paper sheet),
the floor (tiles with reflections, concrete, asphalt, grass, gravel, a table top), decals that
look a little like a pad (an H alone, a ring alone, an ArUco tag). Clutter, occluders, light,
sensor noise, blur and JPEG artefacts are then applied in the image. The box and the outline
come from projecting the pad's outer boundary through the same camera, so they are exact. An
occluder covers at most about a fifth of the pad (`MAX_LENS_HIDDEN_FRACTION` for the dark blob
of a finger over the lens), so that every labelled pad is in the image.

Pad designs (the outer boundary is what the box is drawn around):

- `octagon`: the paper's pad, a dark octagon with a white H and four white stars on a paper
  sheet; boundary the octagon (diameter = circumscribed circle).
- `circle_h_sheet`: yolo-mark-helipad's white sheet with a thin black circle, a black H and small
  triangles; boundary the circle.
- `h_in_circle`: a standard helipad, a white or yellow ring around a white H on the ground;
  boundary the ring's outer circle.

Pixels are OpenCV's (centre of the top-left pixel at (0, 0)). Ground-plane coordinates are NED
metres relative to the pad centre; the pad texture is drawn with north up.
"""

from __future__ import annotations

import functools
from dataclasses import dataclass

import cv2
import numpy as np
import numpy.typing as npt
from scipy.spatial.transform import Rotation

from companion.estimation.frames import CameraMounting, rotation_from_euler_zyx
from companion.sim.pad_geometry import bounding_box
from companion.vision.camera import PAPER_CAMERA, CameraModel, ProjectionError

FloatArray = npt.NDArray[np.float64]
F32 = npt.NDArray[np.float32]
U8 = npt.NDArray[np.uint8]

DESIGNS = ("octagon", "circle_h_sheet", "h_in_circle")


_DIAMETER_M = {"octagon": 0.362, "circle_h_sheet": 0.25, "h_in_circle": 2.0}

#: the distractor decals a frame may show (the order is part of every rendered frame: the
#: generator picks by index, so reordering it renders every stored frame differently)
DECAL_KINDS = ("h_sheet", "ring", "h_square", "tag", "text", "disc", "square_ring")
#: the decals a detector confuses with pads most (a pad's parts: an H, a ring, a disc, a
#: square outline; and ArUco tags), for hard-negative frames
CONFUSING_DECAL_KINDS = ("h_sheet", "ring", "h_square", "tag", "disc", "square_ring")
#: with `render_random_scene(decals_at_pad_scale=True)`, each decal's extent over the absent
#: pad's diameter is drawn uniformly from this range
PAD_SCALE_DECAL_RANGE = (0.6, 1.4)
#: the most of a pad's pixels (by opacity) that the dark blob of a finger over a corner of the
#: lens may hide; where it would hide more it is left out of the frame (until renderer 2 it
#: could hide the whole pad, which was labelled all the same)
MAX_LENS_HIDDEN_FRACTION = 0.2
#: bumped with every change that draws a frame differently: stored frames carry it (3: the
#: pad drawn where its label is, not half a texel south-east of it; a box cut by the frame's
#: edge clipped to the image's extent, -0.5 .. w - 0.5, not to the last pixel's centre)
RENDERER_VERSION = 3


class SceneError(RuntimeError):
    """No acceptable camera pose was found for the requested scene."""


@dataclass(frozen=True, eq=False)
class RenderedScene:
    """One rendered frame and its exact ground truth."""

    image_bgr: npt.NDArray[np.uint8]
    """HxWx3 uint8."""
    bbox: tuple[float, float, float, float] | None
    """The pad's box (x1, y1, x2, y2), raw pixels, clipped to the image; None if pad-free."""
    outline_px: FloatArray | None
    """(N, 2) raw pixels of the pad's outer boundary (may extend past the image)."""
    pad_design: str
    """"octagon", "circle_h_sheet", "h_in_circle" or "none"."""
    pad_diameter_m: float
    """Diameter of the outer boundary (octagon: circumscribed circle)."""
    camera: CameraModel
    cam_to_ned: Rotation
    p_ned: FloatArray | None
    """Camera -> pad centre, NED metres."""
    distractors_m: tuple[tuple[float, float, float], ...] = ()
    """The pad-like decals on the ground: (north, east) of each centre from the pad's (or,
    pad-free, the point the pad would have been at), and its size, metres."""
    distractor_kinds: tuple[str, ...] = ()
    """The kind (one of `DECAL_KINDS`) of each decal in `distractors_m`."""


# --------------------------------------------------------------------------- geometry


def pad_boundary_m(design: str, diameter_m: float, n_points: int = 720) -> FloatArray:
    """The pad's outer boundary in the ground plane, (N, 2) of (north, east) metres from the
    pad centre: a circle, or for the octagon its polygon (flat top in the texture) sampled
    densely along the edges."""
    r = diameter_m / 2.0
    if design == "octagon":
        ang = np.radians(22.5 + 45.0 * np.arange(9))
        verts = np.column_stack((r * np.sin(ang), r * np.cos(ang)))  # (north, east)
        per_edge = max(2, n_points // 8)
        t = np.linspace(0.0, 1.0, per_edge, endpoint=False)[:, None]
        edges = [verts[i] + t * (verts[i + 1] - verts[i]) for i in range(8)]
        return np.asarray(np.vstack(edges), dtype=np.float64)
    theta = np.linspace(0.0, 2.0 * np.pi, n_points, endpoint=False)
    return np.column_stack((r * np.cos(theta), r * np.sin(theta)))


def project_ground_points(
    camera: CameraModel, cam_to_ned: Rotation, p_ned: FloatArray, points_ne_m: FloatArray
) -> FloatArray:
    """Raw pixels of ground-plane points given relative to the pad centre (north, east)."""
    pts = np.column_stack(
        (points_ne_m[:, 0], points_ne_m[:, 1], np.zeros(len(points_ne_m)))
    ) + np.asarray(p_ned, dtype=np.float64)
    return camera.ray_to_pixel(cam_to_ned.inv().apply(pts))


@functools.lru_cache(maxsize=8)
def _normalised_grid(camera: CameraModel) -> F32:
    """Undistorted normalised coordinates (x/z, y/z) of every raw pixel, (H, W, 2)."""
    xs, ys = np.meshgrid(np.arange(camera.width), np.arange(camera.height))
    pts = np.column_stack((xs.ravel(), ys.ravel())).astype(np.float64)
    xy = camera.undistort_points(pts)
    return xy.reshape(camera.height, camera.width, 2).astype(np.float32)


def _ground_coords(
    camera: CameraModel, cam_to_ned: Rotation, p_ned: FloatArray
) -> tuple[F32, F32, npt.NDArray[np.bool_], F32]:
    """For every raw pixel: the ground point it sees (north, east metres from the pad centre),
    whether it sees the ground at all, and the range to it (metres)."""
    xy = _normalised_grid(camera)
    r = cam_to_ned.as_matrix().astype(np.float32)
    x, y = xy[..., 0], xy[..., 1]
    rn = r[0, 0] * x + r[0, 1] * y + r[0, 2]
    re = r[1, 0] * x + r[1, 1] * y + r[1, 2]
    rd = r[2, 0] * x + r[2, 1] * y + r[2, 2]
    height = float(p_ned[2])
    ground = rd > 0.02
    t = np.where(ground, height / np.maximum(rd, 0.02), 0.0).astype(np.float32)
    gn = (t * rn - float(p_ned[0])).astype(np.float32)
    ge = (t * re - float(p_ned[1])).astype(np.float32)
    rng_m = (t * np.sqrt(rn * rn + re * re + rd * rd)).astype(np.float32)
    return gn, ge, ground, rng_m


# --------------------------------------------------------------------------- textures


def _tileable_noise(rng: np.random.Generator, size: int = 256, octaves: int = 5) -> F32:
    """Fractal value noise in [0, 1], seamlessly tileable, (size, size)."""
    out = np.zeros((size, size), np.float32)
    amp, total = 1.0, 0.0
    for o in range(octaves):
        cells = 4 * 2**o
        g = rng.random((cells, cells)).astype(np.float32)
        g = np.tile(g, (3, 3))
        up = cv2.resize(g, (size * 3, size * 3), interpolation=cv2.INTER_CUBIC)
        out += amp * up[size : 2 * size, size : 2 * size]
        total += amp
        amp *= 0.55
    out /= total
    lo, hi = float(out.min()), float(out.max())
    return ((out - lo) / max(hi - lo, 1e-6)).astype(np.float32)


def _sample_wrap(tex: F32 | U8, u: F32, v: F32) -> F32:
    """Samples a tileable texture at texel coordinates (wrapping)."""
    return np.asarray(
        cv2.remap(tex, u, v, interpolation=cv2.INTER_LINEAR, borderMode=cv2.BORDER_WRAP),
        dtype=np.float32,
    )


def _random_color(rng: np.random.Generator, lo: float, hi: float) -> FloatArray:
    base = rng.uniform(lo, hi)
    return np.clip(base + rng.normal(0.0, 0.04 * (hi - lo) + 4.0, 3), 0, 255)


def _floor(rng: np.random.Generator, gn: F32, ge: F32, rng_m: F32, kind: str) -> tuple[F32, bool]:
    """The floor's colour at each ground point, (H, W, 3) float BGR 0..255, and whether it is
    glossy (gets reflections)."""
    h, w = gn.shape
    ang = rng.uniform(0, np.pi)
    ca, sa = np.cos(ang), np.sin(ang)
    a = (ca * gn - sa * ge).astype(np.float32)
    b = (sa * gn + ca * ge).astype(np.float32)
    noise = _tileable_noise(rng)
    n = noise.shape[0]
    # Far away a texel covers many pixels' worth of ground: fade the fine texture with range.
    fade = np.clip(1.5 / (1.0 + 0.15 * rng_m), 0.15, 1.0)[..., None]
    if kind == "tiles":
        tile_m = rng.uniform(0.3, 0.8)
        base = _random_color(rng, 150, 235)
        fa, fb = a / tile_m, b / tile_m
        ia, ib = np.floor(fa), np.floor(fb)
        da = np.minimum(fa - ia, 1 - (fa - ia)) * tile_m
        db = np.minimum(fb - ib, 1 - (fb - ib)) * tile_m
        grout = np.minimum(da, db) < rng.uniform(0.002, 0.006)
        tile_var = (np.sin(ia * 12.9898 + ib * 78.233) * 43758.5453) % 1.0
        vein_scale = rng.uniform(0.3, 1.2)
        veins = _sample_wrap(noise, (a / vein_scale * n) % n, (b / vein_scale * n) % n)
        veins = np.abs(veins - 0.5) < 0.02
        col = np.ones((h, w, 3), np.float32) * base.astype(np.float32)
        col *= (1.0 + 0.06 * (tile_var[..., None] - 0.5)).astype(np.float32)
        col -= (18.0 * veins[..., None] * fade).astype(np.float32)
        grout_col = base * rng.uniform(0.6, 0.85)
        col = np.where(grout[..., None], grout_col.astype(np.float32), col)
        return col, True
    scale = {"concrete": 1.5, "asphalt": 0.6, "grass": 0.8, "gravel": 0.25, "table": 2.0}[kind]
    tex = _sample_wrap(noise, (a / scale * n) % n, (b / scale * n) % n)
    fine = _sample_wrap(noise, (a / (scale * 0.07) * n) % n, (b / (scale * 0.07) * n) % n)
    if kind == "concrete":
        base, amp_c, amp_f = _random_color(rng, 110, 190), 40.0, 20.0
    elif kind == "asphalt":
        base, amp_c, amp_f = _random_color(rng, 40, 90), 15.0, 35.0
    elif kind == "grass":
        g = rng.uniform(70, 140)
        base = np.array([g * 0.35, g, g * 0.55]) + rng.normal(0, 8, 3)
        amp_c, amp_f = 45.0, 40.0
    elif kind == "gravel":
        base, amp_c, amp_f = _random_color(rng, 90, 170), 25.0, 70.0
    else:  # table: dark, worn
        base, amp_c, amp_f = _random_color(rng, 25, 70), 25.0, 10.0
    shade = amp_c * (tex - 0.5) + amp_f * (fine - 0.5) * fade[..., 0]
    shaded = base.astype(np.float32)[None, None, :] + shade[..., None]
    if kind == "grass":
        shaded[..., 1] += 15.0 * (fine - 0.5)
    return shaded.astype(np.float32), kind in ("table", "concrete")


def _star(cx: float, cy: float, r: float, rot: float = -np.pi / 2) -> npt.NDArray[np.int32]:
    k = np.arange(10)
    rad = np.where(k % 2 == 0, r, r * 0.4)
    ang = rot + k * np.pi / 5
    return np.column_stack((cx + rad * np.cos(ang), cy + rad * np.sin(ang))).astype(np.int32)


def _h_polygon(
    cx: float, cy: float, height: float, width: float, stroke: float
) -> list[npt.NDArray[np.int32]]:
    hw, hh, s = width / 2, height / 2, stroke
    left = np.array(
        [[cx - hw, cy - hh], [cx - hw + s, cy - hh], [cx - hw + s, cy + hh], [cx - hw, cy + hh]]
    )
    right = left + np.array([width - s, 0.0])
    bar = np.array(
        [
            [cx - hw + s, cy - s / 2],
            [cx + hw - s, cy - s / 2],
            [cx + hw - s, cy + s / 2],
            [cx - hw + s, cy + s / 2],
        ]
    )
    return [p.astype(np.int32) for p in (left, right, bar)]


def _pad_texture(
    rng: np.random.Generator, design: str, n: int, extent_m: float, diameter_m: float
) -> tuple[U8, F32]:
    """The pad (and its sheet) as an (n, n) BGR texture with alpha, covering a square of
    `extent_m` centred on the pad, north up."""
    px = n / extent_m  # texels per metre
    # cv2 draws with texel centres at whole coordinates, so the texture's middle, where
    # `_paste` puts the pad's centre, is (n - 1) / 2 (n / 2 drew the pad half a texel off)
    c = (n - 1) / 2.0
    r = diameter_m / 2 * px
    img = np.zeros((n, n, 3), np.uint8)
    alpha = np.zeros((n, n), np.uint8)
    paper = np.clip(rng.uniform(205, 250) + rng.normal(0, 4, 3), 0, 255)
    sh = 8  # sub-pixel bits for cv2 drawing

    def pts(a: npt.ArrayLike) -> npt.NDArray[np.int32]:
        return np.asarray(np.round(np.asarray(a) * (1 << sh)), dtype=np.int32)

    if design in ("octagon", "circle_h_sheet"):
        # the sheet: a rectangle around the pad, sometimes with a tag beside it
        if design == "octagon":
            half_w = r * rng.uniform(1.03, 1.6)
            half_h = r * rng.uniform(1.02, 1.25)
        else:
            half_w = r * rng.uniform(1.05, 1.4)
            half_h = r * rng.uniform(1.05, 1.4)
        rect = np.array(
            [
                [c - half_w, c - half_h],
                [c + half_w, c - half_h],
                [c + half_w, c + half_h],
                [c - half_w, c + half_h],
            ]
        )
        cv2.fillPoly(img, [pts(rect)], paper.tolist(), cv2.LINE_AA, sh)
        cv2.fillPoly(alpha, [pts(rect)], 255, cv2.LINE_AA, sh)
        if design == "octagon" and rng.random() < 0.3:
            # the flight recordings: an ArUco tag on a second sheet beside the pad
            tag_side = 0.18 / 0.362 * 2 * r
            off = 0.245 / 0.362 * 2 * r + rng.uniform(0, 0.2) * r
            tx = c - off
            sheet2 = np.array(
                [
                    [tx - tag_side * 0.7, c - tag_side * 0.65],
                    [c - half_w + 2, c - tag_side * 0.65],
                    [c - half_w + 2, c + tag_side * 0.65],
                    [tx - tag_side * 0.7, c + tag_side * 0.65],
                ]
            )
            cv2.fillPoly(img, [pts(sheet2)], paper.tolist(), cv2.LINE_AA, sh)
            cv2.fillPoly(alpha, [pts(sheet2)], 255, cv2.LINE_AA, sh)
            side = max(8, int(tag_side))
            marker = cv2.aruco.generateImageMarker(
                cv2.aruco.getPredefinedDictionary(cv2.aruco.DICT_6X6_250),
                int(rng.integers(0, 250)),
                side,
            )
            x0, y0 = int(tx - side / 2), int(c - side / 2)
            if x0 >= 0 and y0 >= 0 and x0 + side <= n and y0 + side <= n:
                img[y0 : y0 + side, x0 : x0 + side] = marker[..., None]
    if design == "octagon":
        dark = np.clip(rng.uniform(35, 80) + rng.normal(0, 3, 3), 0, 255).tolist()
        ang = np.radians(22.5 + 45.0 * np.arange(8))
        octa = np.column_stack((c + r * np.cos(ang), c - r * np.sin(ang)))
        cv2.fillPoly(img, [pts(octa)], dark, cv2.LINE_AA, sh)
        white = np.clip(paper + 5, 0, 255).tolist()
        inner = np.column_stack((c + 0.9 * r * np.cos(ang), c - 0.9 * r * np.sin(ang)))
        lw = max(1, round(0.012 * r))
        cv2.polylines(img, [pts(inner)], True, white, lw, cv2.LINE_AA, sh)
        for p in _h_polygon(c, c, 0.62 * r, 0.48 * r, 0.1 * r):
            cv2.fillPoly(img, [pts(p)], white, cv2.LINE_AA, sh)
        for dx, dy in ((0, -1), (0, 1), (-1, 0), (1, 0)):
            star = _star(c + dx * 0.56 * r, c + dy * 0.56 * r, 0.11 * r)
            cv2.fillPoly(img, [pts(star.astype(np.float64))], white, cv2.LINE_AA, sh)
    elif design == "circle_h_sheet":
        ink = np.clip(rng.uniform(20, 70) + rng.normal(0, 3, 3), 0, 255).tolist()
        lw = max(1, round(0.012 * r))
        cv2.circle(
            img,
            (int(c * (1 << sh)), int(c * (1 << sh))),
            int((r - lw / 2) * (1 << sh)),
            ink,
            lw,
            cv2.LINE_AA,
            sh,
        )
        for p in _h_polygon(c, c, 0.3 * r, 0.26 * r, 0.05 * r):
            cv2.fillPoly(img, [pts(p)], ink, cv2.LINE_AA, sh)
        tri = np.array([[c + 0.52 * r, c - 0.1 * r], [c + 0.52 * r, c + 0.1 * r], [c + 0.7 * r, c]])
        cv2.fillPoly(img, [pts(tri)], ink, cv2.LINE_AA, sh)
        if rng.random() < 0.5:
            tri2 = np.array(
                [[c - 0.52 * r, c - 0.07 * r], [c - 0.52 * r, c + 0.07 * r], [c - 0.65 * r, c]]
            )
            cv2.fillPoly(img, [pts(tri2)], ink, cv2.LINE_AA, sh)
    else:  # h_in_circle
        if rng.random() < 0.5:
            mat = np.clip(
                rng.choice(
                    [np.array([60, 120, 50]), np.array([80, 80, 80]), np.array([40, 40, 150])]
                )
                + rng.normal(0, 12, 3),
                0,
                255,
            ).tolist()
            cv2.circle(img, (int(c * (1 << sh)),) * 2, int(r * (1 << sh)), mat, -1, cv2.LINE_AA, sh)
            cv2.circle(
                alpha, (int(c * (1 << sh)),) * 2, int(r * (1 << sh)), 255, -1, cv2.LINE_AA, sh
            )
        ring = (
            np.clip(rng.uniform(215, 250) + rng.normal(0, 4, 3), 0, 255)
            if rng.random() < 0.6
            else np.array([30, rng.uniform(180, 220), rng.uniform(220, 250)])
        ).tolist()
        ring_w = rng.uniform(0.06, 0.12) * r
        cv2.circle(
            img,
            (int(c * (1 << sh)),) * 2,
            int((r - ring_w / 2) * (1 << sh)),
            ring,
            max(1, int(ring_w)),
            cv2.LINE_AA,
            sh,
        )
        cv2.circle(
            alpha,
            (int(c * (1 << sh)),) * 2,
            int((r - ring_w / 2) * (1 << sh)),
            255,
            max(1, int(ring_w)),
            cv2.LINE_AA,
            sh,
        )
        white = np.clip(rng.uniform(215, 250) + rng.normal(0, 4, 3), 0, 255).tolist()
        for p in _h_polygon(c, c, 0.9 * r, 0.6 * r, 0.14 * r):
            cv2.fillPoly(img, [pts(p)], white, cv2.LINE_AA, sh)
            cv2.fillPoly(alpha, [pts(p)], 255, cv2.LINE_AA, sh)
    # print grain and wear
    grain = rng.normal(0, rng.uniform(1, 5), (n, n, 1)).astype(np.float32) if n <= 768 else 0.0
    out = np.clip(img.astype(np.float32) + grain, 0, 255).astype(np.uint8)
    return out, alpha.astype(np.float32) / 255.0


def _decal_texture(
    rng: np.random.Generator, n: int, kinds: tuple[str, ...] = DECAL_KINDS
) -> tuple[U8, F32, float, str]:
    """A pad-like distractor of one of `kinds`: an H alone, a ring alone, a square with an H,
    a tag, text, a disc, a square outline. Returns the texture, its alpha, its size in metres
    and its kind."""
    kind = str(rng.choice(list(kinds)))
    img = np.zeros((n, n, 3), np.uint8)
    alpha = np.zeros((n, n), np.float32)
    paper = np.clip(rng.uniform(190, 250) + rng.normal(0, 6, 3), 0, 255).tolist()
    ink = np.clip(rng.uniform(10, 90) + rng.normal(0, 10, 3), 0, 255).tolist()
    c = (n - 1) / 2  # the texture's middle (see `_pad_texture`)
    size_m = float(rng.uniform(0.15, 1.5))
    if kind == "h_sheet":
        img[:] = paper
        alpha[:] = 1
        for p in _h_polygon(c, c, 0.5 * n, 0.4 * n, 0.08 * n):
            cv2.fillPoly(img, [p], ink, cv2.LINE_AA)
    elif kind == "ring":
        col = paper if rng.random() < 0.5 else ink
        cv2.circle(
            img,
            (int(c), int(c)),
            int(0.45 * n),
            col,
            max(1, int(rng.uniform(0.01, 0.1) * n)),
            cv2.LINE_AA,
        )
        cv2.circle(alpha, (int(c), int(c)), int(0.45 * n), 1.0, max(1, int(0.1 * n)), cv2.LINE_AA)
        img = np.where(alpha[..., None] > 0, img, 0).astype(np.uint8)
        alpha = (img.max(axis=2) > 0).astype(np.float32)
    elif kind == "h_square":
        img[:] = ink
        alpha[:] = 1
        for p in _h_polygon(c, c, 0.6 * n, 0.45 * n, 0.1 * n):
            cv2.fillPoly(img, [p], paper, cv2.LINE_AA)
    elif kind == "tag":
        img[:] = paper
        alpha[:] = 1
        side = int(0.8 * n)
        m = cv2.aruco.generateImageMarker(
            cv2.aruco.getPredefinedDictionary(cv2.aruco.DICT_6X6_250),
            int(rng.integers(0, 250)),
            side,
        )
        o = (n - side) // 2
        img[o : o + side, o : o + side] = m[..., None]
        size_m = float(rng.uniform(0.15, 0.35))
    elif kind == "text":
        img[:] = paper
        alpha[:] = 1
        for i in range(int(rng.integers(2, 7))):
            word = "".join(rng.choice(list("AHOXEKTL0ZI"), size=int(rng.integers(1, 5))))
            cv2.putText(
                img,
                word,
                (int(0.05 * n), int((0.15 + 0.14 * i) * n)),
                cv2.FONT_HERSHEY_SIMPLEX,
                n / 200,
                ink,
                max(1, n // 80),
                cv2.LINE_AA,
            )
    elif kind == "disc":
        cv2.circle(img, (int(c), int(c)), int(0.45 * n), ink, -1, cv2.LINE_AA)
        cv2.circle(alpha, (int(c), int(c)), int(0.45 * n), 1.0, -1, cv2.LINE_AA)
    else:
        img[:] = paper
        alpha[:] = 1
        cv2.rectangle(
            img, (int(0.1 * n), int(0.1 * n)), (int(0.9 * n), int(0.9 * n)), ink, max(1, n // 60)
        )
    return img, alpha, size_m, kind


def _clear_of(centre: FloatArray, size_m: float, placed: list[tuple[float, float, float]]) -> bool:
    """Whether a decal of `size_m` at `centre` stays off every decal in `placed` (half
    diagonals: squares of any rotation never touch)."""
    return all(np.hypot(centre[0] - n, centre[1] - e) > 0.75 * (size_m + s) for n, e, s in placed)


def _paste(
    canvas: F32,
    gn: F32,
    ge: F32,
    ground: npt.NDArray[np.bool_],
    tex: U8,
    alpha: F32,
    centre_ne: tuple[float, float],
    extent_m: float,
    angle_rad: float = 0.0,
) -> F32:
    """Blends a ground-plane texture (north up, square `extent_m`) into the canvas; returns the
    per-pixel coverage."""
    n = tex.shape[0]
    ca, sa = np.cos(angle_rad), np.sin(angle_rad)
    dn, de = gn - centre_ne[0], ge - centre_ne[1]
    ln = ca * dn - sa * de
    le = sa * dn + ca * de
    u = ((le / extent_m + 0.5) * n - 0.5).astype(np.float32)
    v = ((-ln / extent_m + 0.5) * n - 0.5).astype(np.float32)
    col = cv2.remap(tex, u, v, cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT, borderValue=0)
    a = cv2.remap(alpha, u, v, cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT, borderValue=0)
    a = np.where(ground, a, 0.0).astype(np.float32)[..., None]
    canvas *= 1.0 - a
    canvas += a * col.astype(np.float32)
    return a[..., 0]


# --------------------------------------------------------------------------- image effects


def _wall(rng: np.random.Generator, h: int, w: int) -> F32:
    base = _random_color(rng, 60, 220).astype(np.float32)
    grad = np.linspace(rng.uniform(0.7, 1.0), rng.uniform(0.9, 1.2), h, dtype=np.float32)
    return np.asarray(
        base[None, None, :] * grad[:, None, None] * np.ones((h, w, 1), np.float32), np.float32
    )


def _clutter(rng: np.random.Generator, img: F32, keep_out: tuple[float, ...] | None) -> None:
    """Furniture-like shapes (bars, boxes, blobs) drawn in the image, away from the pad box."""
    h, w = img.shape[:2]
    for _ in range(int(rng.integers(0, 7))):
        col = _random_color(rng, 20, 230).tolist()
        kind = rng.integers(0, 3)
        for _try in range(5):
            x, y = rng.uniform(0, w), rng.uniform(0, h)
            s = rng.uniform(0.05, 0.35) * min(w, h)
            if keep_out is not None:
                x1, y1, x2, y2 = keep_out
                if x + s > x1 - 4 and x - s < x2 + 4 and y + s > y1 - 4 and y - s < y2 + 4:
                    continue
            if kind == 0:
                ang = rng.uniform(0, np.pi)
                p2 = (int(x + s * np.cos(ang)), int(y + s * np.sin(ang)))
                cv2.line(img, (int(x), int(y)), p2, col, int(rng.integers(3, 15)), cv2.LINE_AA)
            elif kind == 1:
                cv2.rectangle(
                    img, (int(x - s / 2), int(y - s / 3)), (int(x + s / 2), int(y + s / 3)), col, -1
                )
            else:
                cv2.ellipse(
                    img,
                    (int(x), int(y)),
                    (int(s / 2), int(s / 3)),
                    rng.uniform(0, 180),
                    0,
                    360,
                    col,
                    -1,
                    cv2.LINE_AA,
                )
            break


def _occlude(rng: np.random.Generator, img: F32, bbox: tuple[float, float, float, float]) -> None:
    """A small object over one edge of the pad (at most about a fifth of its box)."""
    x1, y1, x2, y2 = bbox
    bw, bh = x2 - x1, y2 - y1
    side = rng.integers(0, 4)
    s = rng.uniform(0.1, 0.3)
    if side == 0:
        x, y = x1, rng.uniform(y1, y2)
    elif side == 1:
        x, y = x2, rng.uniform(y1, y2)
    elif side == 2:
        x, y = rng.uniform(x1, x2), y1
    else:
        x, y = rng.uniform(x1, x2), y2
    col = _random_color(rng, 10, 230).tolist()
    axes = (max(1, int(s * bw)), max(1, int(s * bh)))
    cv2.ellipse(img, (int(x), int(y)), axes, rng.uniform(0, 180), 0, 360, col, -1, cv2.LINE_AA)


def _reflections(rng: np.random.Generator, img: F32, mask: F32) -> None:
    """Blurred bright window shapes on a glossy floor."""
    h, w = img.shape[:2]
    layer = np.zeros((h, w), np.float32)
    for _ in range(int(rng.integers(1, 4))):
        x, y = rng.uniform(0, w), rng.uniform(0, h * 0.6)
        bw, bh = rng.uniform(0.05, 0.3) * w, rng.uniform(0.05, 0.4) * h
        panes = int(rng.integers(1, 5))
        for i in range(panes):
            for j in range(panes):
                cv2.rectangle(
                    layer,
                    (int(x + i * bw / panes + 2), int(y + j * bh / panes + 2)),
                    (int(x + (i + 1) * bw / panes - 2), int(y + (j + 1) * bh / panes - 2)),
                    1.0,
                    -1,
                )
    k = int(rng.integers(1, 6)) * 2 + 1
    layer = np.asarray(cv2.GaussianBlur(layer, (k, k), 0), np.float32)
    img += (rng.uniform(20, 90) * layer * mask)[..., None]


def hidden_fraction(weight: F32, mask: F32) -> float:
    """How much of `mask` (a pad's pixels, 0..1) an occluder of per-pixel `weight` (0..1, its
    opacity) hides: 0 where none of it, 1 where all of it (0 for an empty mask)."""
    total = float(mask.sum())
    return float((weight * mask).sum()) / total if total > 0 else 0.0


def _lighting(rng: np.random.Generator, img: F32, pad_mask: F32 | None = None) -> F32:
    h, w = img.shape[:2]
    gain = (
        float(np.exp(rng.uniform(np.log(0.25), np.log(1.4))))
        if rng.random() < 0.4
        else float(rng.uniform(0.8, 1.3))
    )
    yy, xx = np.mgrid[0:h, 0:w].astype(np.float32)
    gx, gy = rng.normal(0, 0.4, 2)
    grad = 1.0 + gx * (xx / w - 0.5) + gy * (yy / h - 0.5)
    cx, cy = rng.uniform(0, w), rng.uniform(0, h)
    vig = 1.0 - rng.uniform(0, 0.5) * (((xx - cx) / w) ** 2 + ((yy - cy) / h) ** 2)
    tint = np.array(rng.normal(1.0, 0.06, 3), np.float32)
    out = img * (gain * grad * vig)[..., None] * tint
    if rng.random() < 0.25:
        # a soft shadow (the drone, a person)
        sh = np.zeros((h, w), np.float32)
        cv2.ellipse(
            sh,
            (int(rng.uniform(0, w)), int(rng.uniform(0, h))),
            (int(rng.uniform(0.1, 0.4) * w), int(rng.uniform(0.1, 0.4) * h)),
            rng.uniform(0, 180),
            0,
            360,
            1.0,
            -1,
        )
        sh = np.asarray(cv2.GaussianBlur(sh, (0, 0), rng.uniform(5, 30)), np.float32)
        out *= (1.0 - rng.uniform(0.2, 0.6) * sh)[..., None]
    if rng.random() < 0.15:
        # a finger or the frame over a corner of the lens, as in the flight recordings
        blob = np.zeros((h, w), np.float32)
        cx, cy = rng.choice([0, w]), rng.uniform(0.3, 1.0) * h
        cv2.ellipse(
            blob,
            (int(cx), int(cy)),
            (int(rng.uniform(0.2, 0.5) * w), int(rng.uniform(0.3, 0.6) * h)),
            rng.uniform(0, 180),
            0,
            360,
            1.0,
            -1,
        )
        blob = np.asarray(cv2.GaussianBlur(blob, (0, 0), rng.uniform(20, 60)), np.float32)
        dark = np.array([20, 25, 35], np.float32) + rng.normal(0, 5, 3).astype(np.float32)
        # It may cover an edge of the pad, never more: a pad hidden under it would be labelled
        # all the same (drawn or not, the draws are made, so every later one is unchanged).
        if pad_mask is None or hidden_fraction(blob, pad_mask) <= MAX_LENS_HIDDEN_FRACTION:
            out = out * (1 - blob[..., None]) + dark * blob[..., None]
    return np.asarray(out, np.float32)


def _camera_effects(rng: np.random.Generator, img: F32, dimness: float) -> U8:
    if rng.random() < 0.35:
        length = int(rng.integers(3, 12 + int(10 * dimness)))
        k = np.zeros((length, length), np.float32)
        k[length // 2, :] = 1.0
        rot = cv2.getRotationMatrix2D(
            (length / 2 - 0.5, length / 2 - 0.5), rng.uniform(0, 180), 1.0
        )
        k = np.asarray(cv2.warpAffine(k, rot, (length, length)), np.float32)
        k /= max(float(k.sum()), 1e-6)
        img = np.asarray(cv2.filter2D(img, -1, k), np.float32)
    if rng.random() < 0.3:
        img = np.asarray(cv2.GaussianBlur(img, (0, 0), rng.uniform(0.5, 2.5)), np.float32)
    sigma = rng.uniform(1.0, 4.0) + 8.0 * dimness * rng.random()
    noisy = img + rng.normal(0, sigma, img.shape).astype(np.float32)
    out = np.clip(noisy, 0, 255).astype(np.uint8)
    ok, buf = cv2.imencode(".jpg", out, [cv2.IMWRITE_JPEG_QUALITY, int(rng.integers(25, 96))])
    if ok:
        out = np.asarray(cv2.imdecode(buf, cv2.IMREAD_COLOR), np.uint8)
    return np.asarray(out, np.uint8)


# --------------------------------------------------------------------------- scenes


def random_camera(rng: np.random.Generator) -> CameraModel:
    """The paper's camera half the time, else a random pinhole of a common size and field of
    view (the phone-like frames of the real data sets), sometimes mildly distorted."""
    if rng.random() < 0.5:
        return PAPER_CAMERA
    w, h = [(640, 480), (640, 360), (600, 400), (640, 640), (480, 640)][int(rng.integers(0, 5))]
    hfov = np.radians(rng.uniform(45, 75))
    f = w / 2 / np.tan(hfov / 2)
    k1 = float(rng.normal(0, 0.05))
    return CameraModel(
        fx=float(f),
        fy=float(f * rng.uniform(0.97, 1.03)),
        cx=float(w / 2 + rng.normal(0, 5)),
        cy=float(h / 2 + rng.normal(0, 5)),
        width=w,
        height=h,
        dist=(k1, 0.0, 0.0, 0.0, 0.0),
    )


def _random_pose(
    rng: np.random.Generator,
    camera: CameraModel,
    design: str,
    diameter_m: float,
    partial: bool,
    max_tries: int = 200,
) -> tuple[Rotation, FloatArray, FloatArray]:
    boundary = pad_boundary_m(design, diameter_m)
    mounting = CameraMounting()
    short = min(camera.width, camera.height)
    for _ in range(max_tries):
        tilt_max = rng.choice([10.0, 30.0, 55.0])
        yaw = rng.uniform(-np.pi, np.pi)
        pitch, roll = np.radians(rng.uniform(-tilt_max, tilt_max, 2))
        cam_to_ned = mounting.cam_to_ned(rotation_from_euler_zyx(yaw, pitch, roll))
        size_px = float(np.exp(rng.uniform(np.log(16), np.log(0.8 * short))))
        if partial:
            size_px = float(rng.uniform(0.3, 1.2) * short)
            pixel = rng.uniform(
                (-0.1 * camera.width, -0.1 * camera.height),
                (1.1 * camera.width, 1.1 * camera.height),
            )
        else:
            pixel = rng.uniform((0, 0), (camera.width, camera.height))
        ray = cam_to_ned.apply(camera.pixel_to_ray(pixel[None])[0])
        if ray[2] < 0.3:
            continue
        dist = camera.fx * diameter_m / size_px
        p_ned = ray * dist
        try:
            outline = project_ground_points(camera, cam_to_ned, p_ned, boundary)
        except ProjectionError:
            continue
        inside = _kept_in_view(camera, outline)
        if not partial:
            if not np.all(inside):
                continue
        else:
            x1, y1, x2, y2 = bounding_box(outline)
            area = (x2 - x1) * (y2 - y1)
            cx1, cy1 = max(x1, 0.0), max(y1, 0.0)
            cx2, cy2 = min(x2, camera.width - 1.0), min(y2, camera.height - 1.0)
            vis = max(0.0, cx2 - cx1) * max(0.0, cy2 - cy1)
            if np.all(inside) or vis < 0.4 * area or min(cx2 - cx1, cy2 - cy1) < 12:
                continue
        return cam_to_ned, np.asarray(p_ned, np.float64), outline
    raise SceneError(f"no pose for a {design} pad after {max_tries} tries")


def _kept_in_view(camera: CameraModel, points_px: FloatArray) -> npt.NDArray[np.bool_]:
    """The pose sampler's test of a point in view: 1 px inside 0 .. width (and height). It
    decides only which random poses are kept, not a label, and is left as it was when
    `CameraModel.contains` measured from 0 and width (before it took the image's extent,
    -0.5 .. width - 0.5), so that every seeded frame, the held-out ones too, is drawn the same."""
    x, y = points_px[:, 0], points_px[:, 1]
    return np.asarray(
        (x >= 1.0) & (x <= camera.width - 1.0) & (y >= 1.0) & (y <= camera.height - 1.0)
    )


def render_random_scene(
    rng: np.random.Generator,
    camera: CameraModel | None = None,
    *,
    pad_free: bool = False,
    design: str | None = None,
    decal_kinds: tuple[str, ...] = DECAL_KINDS,
    decals_at_pad_scale: bool = False,
    partial: bool | None = None,
) -> RenderedScene:
    """A random frame of a pad (or, with `pad_free`, of pad-like distractors only).

    The camera defaults to `random_camera(rng)`; `design` to a random one of `DESIGNS`. About
    one frame in eight shows the pad partly out of the image (its box then clipped); with
    `partial` True every one does, with False none (None: by chance, as said).
    Distractor decals are drawn from `decal_kinds` (`CONFUSING_DECAL_KINDS` for hard
    negatives). With `decals_at_pad_scale` (pad-free frames only) each decal's extent (its
    texture's side; rings and discs fill 0.9 of it) is 0.6-1.4 times the absent pad's
    diameter and the first lies where the pad would have been, so that the distractors take
    the pixel sizes and places pads are seen at, up to filling the frame.
    """
    if decals_at_pad_scale and not pad_free:
        raise ValueError("decals_at_pad_scale is for pad-free frames")
    if partial is not None and pad_free:
        raise ValueError("partial is for frames with a pad")
    unknown = set(decal_kinds) - set(DECAL_KINDS)
    if not decal_kinds or unknown:
        raise ValueError(f"decal_kinds must be a non-empty subset of {DECAL_KINDS}")
    cam = camera if camera is not None else random_camera(rng)
    h, w = cam.height, cam.width
    if pad_free:
        des = "none"
        diameter = float(rng.uniform(0.2, 2.0))
        partial = False
        chosen = DESIGNS[int(rng.integers(0, 3))]
    else:
        if design is not None and design not in DESIGNS:
            raise ValueError(f"design must be one of {DESIGNS}, got {design!r}")
        des = design if design is not None else DESIGNS[int(rng.integers(0, 3))]
        chosen = des
        diameter = _DIAMETER_M[des] * (
            float(rng.uniform(0.6, 1.6)) if des == "h_in_circle" else 1.0
        )
        by_chance = rng.random() < 0.12  # drawn either way: the same draws after it
        partial = by_chance if partial is None else partial
    cam_to_ned, p_ned, outline = _random_pose(rng, cam, chosen, diameter, partial)
    gn, ge, ground, rng_m = _ground_coords(cam, cam_to_ned, p_ned)

    # floor, with a table top under paper pads half the time
    paper_design = chosen in ("octagon", "circle_h_sheet")
    if chosen == "h_in_circle":
        kind = str(rng.choice(["concrete", "asphalt", "grass", "gravel", "tiles"]))
    else:
        kind = str(
            rng.choice(["tiles", "tiles", "concrete", "table", "asphalt", "grass", "gravel"])
        )
    canvas, glossy = _floor(rng, gn, ge, rng_m, kind)
    if paper_design and kind != "table" and rng.random() < 0.35:
        tab, _ = _floor(rng, gn, ge, rng_m, "table")
        half = diameter * rng.uniform(1.5, 4.0, 2)
        off = rng.uniform(-0.5, 0.5, 2) * half
        ang = rng.uniform(0, np.pi)
        ca, sa = np.cos(ang), np.sin(ang)
        dn, de = gn - off[0], ge - off[1]
        inside = (np.abs(ca * dn - sa * de) < half[0]) & (np.abs(sa * dn + ca * de) < half[1])
        canvas = np.where(inside[..., None], tab, canvas)
    wall = _wall(rng, h, w)
    canvas = np.where(ground[..., None], canvas, wall).astype(np.float32)
    if glossy:
        _reflections(rng, canvas, ground.astype(np.float32) * (0.3 + 0.7 * (kind == "tiles")))

    # distractor decals on the ground
    n_decals = int(rng.integers(1, 4)) if pad_free else int(rng.random() < 0.3)
    placed: list[tuple[float, float, float]] = []
    kinds_placed: list[str] = []
    for _ in range(n_decals):
        dtex, dalpha, dsize, dkind = _decal_texture(rng, 256, decal_kinds)
        if decals_at_pad_scale:
            dsize = diameter * float(rng.uniform(*PAD_SCALE_DECAL_RANGE))
        for _try in range(10):
            centre = rng.uniform(-3.0, 3.0, 2) * max(diameter, dsize)
            if pad_free:
                # (short-circuit: frames without decals_at_pad_scale draw as they always did)
                if not placed and (decals_at_pad_scale or rng.random() < 0.5):
                    centre = rng.uniform(-0.3, 0.3, 2) * diameter  # one under the camera
                # Apart: an H decal inside a ring decal would be a helipad in a frame
                # labelled pad-free.
                if _clear_of(centre, dsize, placed):
                    break
            elif np.hypot(*centre) > 0.6 * (diameter + dsize) * 1.2:
                break
        else:
            continue
        placed.append((float(centre[0]), float(centre[1]), dsize))
        kinds_placed.append(dkind)
        _paste(
            canvas,
            gn,
            ge,
            ground,
            dtex,
            dalpha,
            (float(centre[0]), float(centre[1])),
            dsize,
            rng.uniform(0, np.pi),
        )

    bbox: tuple[float, float, float, float] | None = None
    if not pad_free:
        x1, y1, x2, y2 = bounding_box(outline)
        size_px = max(x2 - x1, y2 - y1)
        extent = diameter * 3.4 if chosen == "octagon" else diameter * 3.0
        n_tex = int(np.clip(2.5 * size_px * extent / diameter, 96, 1400))
        tex, alpha = _pad_texture(rng, des, n_tex, extent, diameter)
        _paste(canvas, gn, ge, ground, tex, alpha, (0.0, 0.0), extent)
        # clipped to the image's extent: its first pixel's centre is 0, so it spans -0.5 ..
        # w - 0.5 (as `read_yolo_labels` and the detector clip)
        bbox = (max(x1, -0.5), max(y1, -0.5), min(x2, w - 0.5), min(y2, h - 0.5))

    _clutter(rng, canvas, bbox)
    if bbox is not None and rng.random() < 0.15:
        _occlude(rng, canvas, bbox)
    pad_mask = None
    if not pad_free:
        pad_mask = np.zeros((h, w), np.float32)
        cv2.fillPoly(pad_mask, [np.round(outline).astype(np.int32)], 1.0)
    before = float(canvas.mean())
    canvas = _lighting(rng, canvas, pad_mask)
    dimness = float(np.clip(1.0 - canvas.mean() / max(before, 1.0), 0.0, 1.0))
    image = _camera_effects(rng, canvas, dimness)
    return RenderedScene(
        image_bgr=image,
        bbox=bbox,
        outline_px=None if pad_free else outline,
        pad_design=des,
        pad_diameter_m=diameter,
        camera=cam,
        cam_to_ned=cam_to_ned,
        p_ned=None if pad_free else p_ned,
        distractors_m=tuple(placed),
        distractor_kinds=tuple(kinds_placed),
    )
