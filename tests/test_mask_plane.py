"""The table cue's discriminative test (pipeline/mask/plane.py) on analytic renders: a
textured table and, 15 mm above it, a smooth disc whose grey-level texture (std ~6 over
5 x 5 px) passes ``plane_texture_min`` like a banana's skin. Warped through the table
plane the disc's pixels match their neighbours' (a smooth surface matches at any
height); warped through a higher plane they match as well, so they are not table."""

from __future__ import annotations

import cv2
import numpy as np
import pytest

from pipeline.cameras import Intrinsics
from pipeline.field.views import camera_rays
from pipeline.geometry import look_at_cam_from_world
from pipeline.mask import plane
from pipeline.mask.views import View, dilate, scene_centre

W, H, F = 320, 240, 300.0
RAISED_M, DISC_R_M = 0.015, 0.05
TABLE_M, TABLE_PX = 0.8, 1600  # the table's texture image: 0.5 mm per pixel


def table_texture() -> np.ndarray:
    """[TABLE_PX, TABLE_PX, 3] random coloured blobs (4-12 mm) on grey."""
    rng = np.random.default_rng(0)
    img = np.full((TABLE_PX, TABLE_PX, 3), 128, np.uint8)
    for _ in range(900):
        c = rng.integers(0, TABLE_PX, 2)
        r = int(rng.uniform(4e-3, 12e-3) / TABLE_M * TABLE_PX)
        cv2.circle(img, (int(c[0]), int(c[1])), r, rng.uniform(40, 220, 3).tolist(), -1)
    return img


def disc_colour(xy: np.ndarray) -> np.ndarray:
    return (150 + 20 * np.sin(xy[:, :1] / 0.006) * np.array([1.0, 0.9, 0.3])
            + 20 * np.cos(xy[:, 1:] / 0.008) * np.array([0.3, 0.5, 1.0]))  # fmt: skip


def render(n: int = 16, tex: np.ndarray | None = None,
           disc_r_m: float = DISC_R_M) -> tuple[list[View], list[np.ndarray]]:  # fmt: skip
    """Views on a ring around the disc (35 cm out, 25 cm up) and the disc's masks."""
    tex = table_texture() if tex is None else tex
    intr = Intrinsics(W, H, F, F, (W - 1) / 2, (H - 1) / 2)
    uu, vv = np.meshgrid(np.arange(W), np.arange(H))
    views, truth = [], []
    for i in range(n):
        a = 2 * np.pi * i / n
        cfw = look_at_cam_from_world(np.array([0.35 * np.cos(a), 0.35 * np.sin(a), 0.25]),
                                     np.zeros(3))  # fmt: skip
        o, d = camera_rays(intr, np.linalg.inv(cfw), uu.ravel(), vv.ravel())
        p_disc = o + ((RAISED_M - o[:, 2]) / d[:, 2])[:, None] * d
        on_disc = (p_disc[:, :2] ** 2).sum(1) < disc_r_m**2
        p_table = o + (-o[:, 2] / d[:, 2])[:, None] * d
        ij = np.clip(((p_table[:, :2] / TABLE_M + 0.5) * TABLE_PX).astype(int), 0, TABLE_PX - 1)
        img = np.where(on_disc[:, None], disc_colour(p_disc[:, :2]), tex[ij[:, 1], ij[:, 0]])
        views.append(View(f"v{i:02d}", np.clip(img, 0, 255).reshape(H, W, 3).astype(np.uint8),
                          intr, cfw))  # fmt: skip
        truth.append(on_disc.reshape(H, W))
    return views, truth


@pytest.fixture(scope="module")
def scene():
    return render()


def table_shares(scene) -> tuple[float, float, float]:
    """(disc pixels called table, table pixels around it called table, disc texture)."""
    views, truth = scene
    cue = plane.TableCue(views, scene_centre(views), 5.0, 4.0)
    box = (slice(0, H), slice(0, W))
    on, ring, tex = [], [], []
    for i in (0, 5, 10):
        table, g = cue.table(i, box), truth[i]
        on.append(table[g].mean())
        ring.append(table[dilate(g, 20) & ~g].mean())
        tex.append(np.median(cue.maps(i, box)[1][g]))
    return float(np.mean(on)), float(np.mean(ring)), float(np.mean(tex))


def test_a_smooth_raised_surface_is_not_table(scene, monkeypatch):
    on, ring, tex = table_shares(scene)
    assert tex > 4.0  # textured enough for the plain test ...
    assert on < 0.005 and ring > 0.25, (on, ring)
    monkeypatch.setattr(plane, "DISCRIM_RATIO", 0.0)  # ... which calls it table
    on_plain, ring_plain, _ = table_shares(scene)
    assert on_plain > 0.03 and ring_plain < ring + 0.03, (on_plain, ring_plain)


SHADOW_XY_M = ((0.04, 0.16), (-0.06, 0.06))  # a lamp's shadow on the table, x and y ranges


def shadowed_table() -> np.ndarray:
    """The table texture with a hard shadow: a quarter of the light (texture and all)."""
    tex = table_texture().astype(np.float32)
    (x0, x1), (y0, y1) = ((np.array(r) / TABLE_M + 0.5) * TABLE_PX for r in SHADOW_XY_M)
    tex[int(y0) : int(y1), int(x0) : int(x1)] *= 0.25
    return tex.astype(np.uint8)


def shadow_share(views: list[View]) -> tuple[float, float]:
    """(shadow pixels called table, lit table pixels called table) in a few views."""
    cue = plane.TableCue(views, np.zeros(3), 5.0, 4.0)
    box = (slice(0, H), slice(0, W))
    uu, vv = np.meshgrid(np.arange(W), np.arange(H))
    shadow, lit = [], []
    for i in range(0, len(views), 2):
        o, d = camera_rays(views[i].intr, np.linalg.inv(views[i].cam_from_world),
                           uu.ravel(), vv.ravel())  # fmt: skip
        p = (o + (-o[:, 2] / d[:, 2])[:, None] * d).reshape(H, W, 3)
        (x0, x1), (y0, y1) = SHADOW_XY_M
        inside = (p[..., 0] > x0 + 0.01) & (p[..., 0] < x1 - 0.01) & (p[..., 1] > y0 + 0.01) & (
            p[..., 1] < y1 - 0.01)  # fmt: skip
        table = cue.table(i, box)
        shadow.append(table[inside].mean())
        lit.append(table[~dilate(inside, 10)].mean())
    return float(np.mean(shadow)), float(np.mean(lit))


def test_a_cast_shadow_on_the_table_is_still_table(monkeypatch):
    """Shadowed, the table's texture falls under ``plane_texture_min``: judged relative to
    the frame's brightness (shade_gain) it is table about as often as the lit table."""
    views, _ = render(16, shadowed_table(), disc_r_m=0.0)
    shadow, lit = shadow_share(views)
    assert shadow > 0.6 * lit and lit > 0.25, (shadow, lit)
    monkeypatch.setattr(plane, "SHADE_GAIN_MAX", 1.0)  # absolute grey levels
    shadow_abs, lit_abs = shadow_share(views)
    assert shadow_abs < 0.3 * shadow and lit_abs == pytest.approx(lit, abs=0.05)
