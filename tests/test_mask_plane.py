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


def render(n: int = 16) -> tuple[list[View], list[np.ndarray]]:
    """Views on a ring around the disc (35 cm out, 25 cm up) and the disc's masks."""
    tex = table_texture()
    intr = Intrinsics(W, H, F, F, (W - 1) / 2, (H - 1) / 2)
    uu, vv = np.meshgrid(np.arange(W), np.arange(H))
    views, truth = [], []
    for i in range(n):
        a = 2 * np.pi * i / n
        cfw = look_at_cam_from_world(np.array([0.35 * np.cos(a), 0.35 * np.sin(a), 0.25]),
                                     np.zeros(3))  # fmt: skip
        o, d = camera_rays(intr, np.linalg.inv(cfw), uu.ravel(), vv.ravel())
        p_disc = o + ((RAISED_M - o[:, 2]) / d[:, 2])[:, None] * d
        on_disc = (p_disc[:, :2] ** 2).sum(1) < DISC_R_M**2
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
