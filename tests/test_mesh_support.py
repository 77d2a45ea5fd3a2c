"""Surface that neither texture nor silhouettes pin (pipeline/texture/support.py): known
answers.

The scene: a can with a recessed lid (a surface of revolution: bottom disc, side wall, top
annulus, the recess's wall and floor), rendered unlit by the project's mesh renderer from
a ring of 24 cameras at 30-60 deg elevation (none below: the bottom is never seen). Plain
colour: the recess floor, concave and textureless, is flagged; the side wall lies on the
rims of the views that see it edge-on and is not; the bottom's middle is flagged and
unseen. Random colours on the recess floor: nothing is flagged there.
"""

from __future__ import annotations

import numpy as np
import pytest

from pipeline.cameras import Intrinsics
from pipeline.field.views import TrainView
from pipeline.geometry import look_at_cam_from_world, signed_volume
from pipeline.render.mesh_render import MeshRenderer
from pipeline.render.texels import to_uint8
from pipeline.texture.support import (
    MIN_CONTRAST,
    RIM_TOL_PX,
    local_contrast,
    silhouette_distance_px,
    surface_support,
)

R_M, H_M, R_IN_M, DEPTH_M = 0.04, 0.08, 0.03, 0.015  # can radius, height; recess radius, depth
SEGMENTS = 48
INTR = Intrinsics(400, 300, 400.0, 400.0, 199.5, 149.5)
PLAIN = (0.6, 0.5, 0.4)


def _segment(a, b, n: int) -> list[tuple[float, float, str]]:
    """n points from (r, z) ``a`` towards ``b`` (b itself excluded)."""
    return [(a[0] + (b[0] - a[0]) * t, a[1] + (b[1] - a[1]) * t, "") for t in np.arange(n) / n]


def recessed_can() -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(vertices [V, 3], faces [F, 3] outward, part [V] str) of the can. Parts: bottom,
    side, top, wall, floor for the points strictly inside each, "edge" on the corners."""
    corners = [(0.0, 0.0), (R_M, 0.0), (R_M, H_M), (R_IN_M, H_M), (R_IN_M, H_M - DEPTH_M),
               (0.0, H_M - DEPTH_M)]  # fmt: skip
    names, counts = ["bottom", "side", "top", "wall", "floor"], [8, 16, 4, 5, 10]
    profile = []
    for a, b, name, n in zip(corners[:-1], corners[1:], names, counts, strict=True):
        pts = _segment(a, b, n)
        profile += [(r, z, "edge" if i == 0 else name) for i, (r, z, _) in enumerate(pts)]
    profile.append((*corners[-1], "floor"))
    profile[0] = (0.0, 0.0, "bottom")  # the poles belong to their discs
    theta = 2 * np.pi * np.arange(SEGMENTS) / SEGMENTS
    verts, parts, rings = [], [], []
    for r, z, name in profile:
        start = len(verts)
        if r == 0:
            verts.append((0.0, 0.0, z))
        else:
            verts += [(r * np.cos(t), r * np.sin(t), z) for t in theta]
        parts += [name] * (len(verts) - start)
        rings.append(np.arange(start, len(verts)))
    faces = []
    for a, b in zip(rings[:-1], rings[1:], strict=True):
        for j in range(SEGMENTS):
            k = (j + 1) % SEGMENTS
            if len(a) == 1:
                faces.append((a[0], b[j], b[k]))
            elif len(b) == 1:
                faces.append((a[j], b[0], a[k]))
            else:
                faces += [(a[j], b[j], b[k]), (a[j], b[k], a[k])]
    v, f = np.array(verts), np.array(faces, np.int64)
    if signed_volume(v, f) < 0:
        f = f[:, ::-1].copy()
    return v, f, np.array(parts)


def ring_views(vertices, faces, colors, n: int = 24) -> list[TrainView]:
    renderer = MeshRenderer(vertices, faces, colors)
    views = []
    for i in range(n):
        az, el = np.radians(360.0 * i / n), np.radians([30.0, 45.0, 60.0][i % 3])
        eye = 0.35 * np.array([np.cos(el) * np.cos(az), np.cos(el) * np.sin(az), np.sin(el)])
        cfw = look_at_cam_from_world(eye + [0, 0, H_M / 2], [0, 0, H_M / 2])
        r = renderer.render(INTR, cfw)
        views.append(TrainView(f"{i:03d}", to_uint8(r.rgb), r.mask, INTR, cfw))
    return views


@pytest.fixture(scope="module")
def can():
    return recessed_can()


@pytest.fixture(scope="module")
def plain(can):
    v, f, _ = can
    return surface_support(v, f, ring_views(v, f, np.tile(PLAIN, (len(v), 1))))


def test_plain_recess_floor_is_flagged_side_wall_is_not(can, plain):
    _, _, part = can
    floor, side, top = part == "floor", part == "side", part == "top"
    assert plain.unsupported[floor].all()
    assert (plain.rim_px[floor] > 3 * RIM_TOL_PX).all()  # concave: far from every rim
    assert (plain.n_seen[floor] > 0).all()  # seen (from above), but plain
    assert not plain.unsupported[side].any()
    assert (plain.rim_px[side] < RIM_TOL_PX).all()
    assert (plain.contrast < MIN_CONTRAST).all()  # unlit, one colour, background masked off
    s = plain.summary()
    area = plain.vertex_area_m2
    # at least the recess (floor and wall) and the bottom's middle, never the side wall
    assert area[floor | (part == "wall")].sum() < s["area_m2"] < area.sum() - area[side].sum()
    assert 0 < s["area_frac"] < 1 and s["views"] == 24
    assert plain.unsupported[top].any()  # the lid's annulus between the two rims
    # two patches: the lid's recess with its annulus, and the bottom's middle
    assert s["patches"] == 2 and s["largest_patch_m2"] > area[floor].sum()


def test_vertex_no_view_sees_is_unsupported_and_counted_apart(can, plain):
    _, _, part = can
    bottom_pole = np.flatnonzero(part == "bottom")[0]  # the bottom disc's centre
    assert plain.n_seen[bottom_pole] == 0
    assert plain.unsupported[bottom_pole] and plain.unseen[bottom_pole]
    assert not plain.unseen[part != "bottom"].any()  # every other unsupported one is seen
    s = plain.summary()
    assert 0 < s["unseen_area_m2"] < plain.vertex_area_m2[part == "bottom"].sum() + 1e-12
    colors = plain.vertex_colors()
    assert colors[bottom_pole, 2] > colors[bottom_pole, 0]  # blue: unseen
    floor = np.flatnonzero(part == "floor")[0]
    assert colors[floor, 0] > colors[floor, 2]  # red: unsupported
    side = np.flatnonzero(part == "side")[0]
    assert np.ptp(colors[side]) == 0  # grey: supported


def test_textured_recess_floor_is_not_flagged(can, plain):
    v, f, part = can
    floor = part == "floor"
    colors = np.tile(PLAIN, (len(v), 1))
    colors[floor] = np.random.default_rng(0).random((floor.sum(), 3))
    support = surface_support(v, f, ring_views(v, f, colors))
    assert (support.contrast[floor] > 3 * MIN_CONTRAST).all()
    assert not support.unsupported[floor].any()
    assert support.summary()["area_m2"] < plain.summary()["area_m2"]
    side = part == "side"
    assert not support.unsupported[side].any()


def test_silhouette_distance_is_zero_on_the_outline_and_signed():
    mask = np.zeros((40, 60), bool)
    mask[:, :20] = True  # the outline runs at x = 19.5; the image's border is no outline
    d = silhouette_distance_px(mask)
    np.testing.assert_allclose(d[10, :20], 19.5 - np.arange(20))  # + inside
    np.testing.assert_allclose(d[10, 20:], 19.5 - np.arange(20, 60))  # - outside
    assert silhouette_distance_px(np.ones((5, 5), bool)).min() > 5  # no outline: far


def test_local_contrast_counts_only_the_object():
    checker = (np.indices((30, 30)).sum(0) % 2 * 100).astype(np.uint8)
    img = np.repeat(checker[..., None], 3, -1)
    c = local_contrast(img, None)
    np.testing.assert_allclose(c[15, 15], 100 * np.sqrt(25 / 49 * 24 / 49), rtol=1e-3)
    plain = np.zeros((30, 30, 3), np.uint8)
    mask = np.zeros((30, 30), bool)
    mask[5:25, 5:25] = True
    plain[mask] = 150  # a plain object on a black background
    assert local_contrast(plain, None)[5, 15] > 50  # the outline looks like texture
    assert np.abs(local_contrast(plain, mask)).max() < 0.05  # the object alone has none
