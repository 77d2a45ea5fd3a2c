"""The geometric method's first region (pipeline/mask/geometric.py) on analytic renders: a
22 cm tall textured cylinder with a plain grey top on a textured table, an even grey
backdrop past the table, cameras on a low ring (below the top) and a high one. As on the
Fuze bottle standing on its cap, the "SfM points" lie on its lowest 5 cm only, so the
region's box must grow upward; what few views see (the space over the cylinder: the high
views frame it out, the low ones see the backdrop there) must not be kept, or the first
masks decide over the whole frame."""

from __future__ import annotations

import numpy as np
import pytest

from pipeline.cameras import Intrinsics
from pipeline.field.views import camera_rays
from pipeline.geometry import look_at_cam_from_world
from pipeline.mask import geometric
from pipeline.mask.plane import TableCue
from pipeline.mask.views import View, scene_centre
from pipeline.params import MaskParams
from pipeline.synth.scene import TABLE_SIDE_M as TABLE_M
from pipeline.synth.scene import table_texture

W, H, F = 320, 240, 400.0
RADIUS_M, HEIGHT_M = 0.035, 0.22
BACKDROP = 128.0


def side_colour(p: np.ndarray) -> np.ndarray:
    """[N, 3] a label: colour bands along the height, stripes around."""
    a = np.arctan2(p[:, 1], p[:, 0])[:, None]
    z = p[:, 2:3]
    return (128 + 70 * np.sin(a * 7 + z / 0.01) * np.array([1.0, 0.4, 0.2])
            + 60 * np.cos(z / 0.007) * np.array([0.2, 0.6, 1.0]))  # fmt: skip


def cylinder_hit(o: np.ndarray, d: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(distance along each ray to the cylinder, inf if missed [N]; hit on the top [N])."""
    a = d[:, 0] ** 2 + d[:, 1] ** 2
    b = 2 * (o[:, 0] * d[:, 0] + o[:, 1] * d[:, 1])
    c = o[:, 0] ** 2 + o[:, 1] ** 2 - RADIUS_M**2
    disc = b**2 - 4 * a * c
    with np.errstate(invalid="ignore", divide="ignore"):
        t_side = (-b - np.sqrt(disc)) / (2 * a)
        z = o[:, 2] + t_side * d[:, 2]
        t_side = np.where((disc > 0) & (t_side > 0) & (z >= 0) & (z <= HEIGHT_M), t_side, np.inf)
        t_top = (HEIGHT_M - o[:, 2]) / d[:, 2]
        p_top = o + t_top[:, None] * d
        top_ok = (t_top > 0) & ((p_top[:, :2] ** 2).sum(1) < RADIUS_M**2)
    t_top = np.where(top_ok, t_top, np.inf)
    return np.minimum(t_side, t_top), t_top < t_side


LOW, HIGH = (0.45, 0.12, 0.15), (0.3, 0.45, 0.05)  # ring radius, height, look-at height
# a third of the views low, looking up at the cylinder against the backdrop
RINGS = [LOW if i % 3 == 0 else HIGH for i in range(24)]


def render(rings=RINGS, top_grey: float = 120.0) -> list[View]:
    return render_with_masks(rings, top_grey)[0]


def render_with_masks(rings=RINGS, top_grey: float = 120.0):
    """Views on the given rings (radius, height, look-at height), evenly around, with
    the cylinder's exact masks and those of its top face (bool [H, W] per view)."""
    tex = 255.0 * table_texture(0).astype(np.float64)  # the synthetic captures' table
    size = len(tex)
    intr = Intrinsics(W, H, F, F, (W - 1) / 2, (H - 1) / 2)
    uu, vv = np.meshgrid(np.arange(W), np.arange(H))
    views, masks, tops = [], [], []
    for i, (r, z, target) in enumerate(rings):
        a = 2 * np.pi * i / len(rings)
        eye = np.array([r * np.cos(a), r * np.sin(a), z])
        cfw = look_at_cam_from_world(eye, np.array([0.0, 0.0, target]))
        o, d = camera_rays(intr, np.linalg.inv(cfw), uu.ravel(), vv.ravel())
        t_obj, on_top = cylinder_hit(o, d)
        with np.errstate(invalid="ignore", divide="ignore"):
            t_table = np.where(d[:, 2] < 0, -o[:, 2] / d[:, 2], np.inf)
        p_table = o + np.where(np.isfinite(t_table), t_table, 0)[:, None] * d
        on_table = np.isfinite(t_table) & np.all(np.abs(p_table[:, :2]) < TABLE_M / 2, axis=1)
        ij = np.clip(((p_table[:, :2] / TABLE_M + 0.5) * size).astype(int), 0, size - 1)
        img = np.where(on_table[:, None], tex[ij[:, 1], ij[:, 0]], BACKDROP)
        p_obj = o + np.where(np.isfinite(t_obj), t_obj, 0)[:, None] * d
        colour = np.where(on_top[:, None], top_grey, side_colour(p_obj))
        seen = np.isfinite(t_obj) & (t_obj < t_table)
        img = np.where(seen[:, None], colour, img)
        masks.append(seen.reshape(H, W))
        tops.append((seen & on_top).reshape(H, W))
        views.append(View(f"v{i:02d}", np.clip(img, 0, 255).reshape(H, W, 3).astype(np.uint8),
                          intr, cfw))  # fmt: skip
    return views, masks, tops


@pytest.fixture(scope="module")
def views():
    return render()


def low_points() -> np.ndarray:
    """[30, 3] points on the cylinder's side below 5 cm (where SfM found the Fuze's)."""
    rng = np.random.default_rng(0)
    a, z = rng.uniform(-np.pi, np.pi, 30), rng.uniform(0.005, 0.05, 30)
    return np.stack([RADIUS_M * np.cos(a), RADIUS_M * np.sin(a), z], 1)


def test_first_region_grows_to_a_tall_objects_top_and_no_higher(views):
    p = MaskParams(n_jobs=1)
    cue = TableCue(views, scene_centre(views), p.plane_diff_max, p.plane_texture_min)
    cue.prepare()
    region = geometric.geometric_region(low_points(), views, p, cue)
    xyz = region.grid.centers()[region.occupied.ravel()]
    top, half_width = xyz[:, 2].max(), np.abs(xyz[:, :2]).max()
    # 0.263 m and 0.101 m. Keeping what few views see, the region filled its grid to the
    # top (0.364 m) and 0.215 m out: the low views' backdrop over the cylinder, which
    # the high ones (framing the cylinder's top at their edge) do not see.
    assert HEIGHT_M - 0.01 < top < HEIGHT_M + 0.06, (top, region.grid.upper_m)
    assert half_width < 3 * RADIUS_M, half_width
