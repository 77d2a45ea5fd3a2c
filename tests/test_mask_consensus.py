"""The masks' consensus cut (pipeline/mask/consensus.py) on an analytic ball seen from a
ring of cameras: exact silhouettes (a pixel is object when its ray hits the ball) keep
their outlines, a leak painted into one frame is cut, and the fast path equals the slow
reference."""

from __future__ import annotations

import cv2
import numpy as np
import pytest

from pipeline.cameras import Intrinsics
from pipeline.hull import VoxelGrid
from pipeline.mask.consensus import (
    consensus_cut,
    consensus_cut_reference,
    outline_band,
    sample_bilinear,
    signed_distance_px,
)
from pipeline.mask.region import Region
from pipeline.mask.views import View
from tests.test_mask_units import K, ring_cameras

CENTRE = np.array([0.0, 0.0, 0.05])
RADIUS_M = 0.04


def ball_mask(intr: Intrinsics, cam_from_world: np.ndarray, balls=None) -> np.ndarray:
    """Bool [H, W]: the pixel centre's ray (through the distortion) hits a ball (default:
    the one ball)."""
    v, u = np.mgrid[0 : intr.height, 0 : intr.width].astype(np.float64)
    uv = np.stack([u.ravel(), v.ravel()], 1).reshape(-1, 1, 2)
    xy = cv2.undistortPoints(uv, intr.K, intr.dist).reshape(-1, 2)
    d = np.concatenate([xy, np.ones((len(xy), 1))], 1)
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    hit = np.zeros(len(d), bool)
    for centre, radius in balls or [(CENTRE, RADIUS_M)]:
        c = cam_from_world[:3, :3] @ centre + cam_from_world[:3, 3]  # [3] in the camera
        along = d @ c
        hit |= (c @ c - along**2 < radius**2) & (along > 0)
    return hit.reshape(intr.height, intr.width)


def ball_region(voxels: int = 40) -> Region:
    """A loose hull: the ball grown by two voxels."""
    grid = VoxelGrid.from_bounds(CENTRE - 0.06, CENTRE + 0.06, voxels)
    c = grid.centers().reshape(*grid.shape, 3)
    occ = np.linalg.norm(c - CENTRE, axis=-1) < RADIUS_M + 2 * grid.voxel_m
    return Region(grid, occ, np.zeros((0, 3)))


def views_of(intr: Intrinsics, n: int) -> list[View]:
    blank = np.zeros((intr.height, intr.width, 3), np.uint8)
    return [View(f"f{i}", blank, intr, m) for i, m in enumerate(ring_cameras(n, seed=3))]


@pytest.fixture(scope="module")
def ring():
    views = views_of(K, 24)
    return views, [ball_mask(v.intr, v.cam_from_world) for v in views], ball_region()


def leak(mask: np.ndarray, width_px: int, rows: slice) -> np.ndarray:
    """Bool [H, W]: ``width_px`` background pixels just right of the mask's outline over
    some rows (GrabCut taking a background blob for object)."""
    out = np.zeros_like(mask)
    for r in range(*rows.indices(mask.shape[0])):
        cols = np.flatnonzero(mask[r])
        if len(cols):
            out[r, cols[-1] + 1 : cols[-1] + 1 + width_px] = True
    return out


def test_signed_distance_is_zero_on_the_pixel_edge():
    mask = np.zeros((20, 30), bool)
    mask[:, :10] = True  # the edge lies between columns 9 and 10: x = 9.5
    sdf = signed_distance_px(mask)
    uv = np.array([[9.25, 7.0], [9.75, 7.0], [5.0, 7.0], [14.0, 7.0], [-3.0, 7.0]])
    got = sample_bilinear(sdf, uv)
    assert np.allclose(got[:4], [0.25, -0.25, 4.5, -4.5], atol=1e-5)
    assert got[4] > 1e5  # outside the image: no evidence


def test_exact_silhouettes_keep_their_outlines(ring):
    views, masks, region = ring
    cut = consensus_cut(views, masks, region, band_px=3, miss_frac=0.06, tol_px=0.5)
    band = sum(int(outline_band(m, 3).sum()) for m in masks)
    removed = sum(int(m.sum() - c.sum()) for m, c in zip(masks, cut, strict=True))
    assert all(np.array_equal(c, c & m) for m, c in zip(masks, cut, strict=True))  # only cuts
    assert band > 5000 and removed <= 0.002 * band


def test_a_leak_in_one_frame_is_cut(ring):
    """A 3 px leak beside one frame's outline: its pixels 2 px or more from the mask
    (>= 2.4 mm off the ball here) lie outside the other views' masks, and go; the nearer
    ones, within the tolerance and the 24 views' visual hull, may stay. Nothing else goes."""
    views, masks, region = ring
    extra = leak(masks[5], 3, slice(90, 150))
    outer = extra & (cv2.distanceTransform((~masks[5]).astype(np.uint8), cv2.DIST_L2, 5) >= 2)
    assert outer.sum() > 50
    leaky = [m | extra if i == 5 else m for i, m in enumerate(masks)]
    cut = consensus_cut(views, leaky, region, band_px=4, miss_frac=0.06, tol_px=0.5)
    assert not (cut[5] & outer).any()
    for i in (4, 5, 6):  # the right masks (the neighbours') keep their outlines
        assert (masks[i] & ~cut[i]).sum() <= 0.01 * outline_band(masks[i], 3).sum()


def test_a_bump_every_frame_sees_survives(ring):
    """The cut is a vote, not an erosion: a 5 mm bump on the ball that every silhouette
    shows is the object's, and stays."""
    views, masks, region = ring
    bump = (CENTRE + [0.0, 0.0, RADIUS_M], 0.005)
    grid = region.grid
    c = grid.centers().reshape(*grid.shape, 3)
    occ = region.occupied | (np.linalg.norm(c - bump[0], axis=-1) < bump[1] + 2 * grid.voxel_m)
    bumpy = [ball_mask(v.intr, v.cam_from_world, [(CENTRE, RADIUS_M), bump]) for v in views]
    cut = consensus_cut(views, bumpy, Region(grid, occ, np.zeros((0, 3))), band_px=3,
                        miss_frac=0.06, tol_px=0.5)  # fmt: skip
    extra = sum(int((b & ~m).sum()) for b, m in zip(bumpy, masks, strict=True))
    kept = sum(int((k & ~m).sum()) for k, m in zip(cut, masks, strict=True))
    assert extra > 150 and kept >= 0.99 * extra


def test_fast_path_equals_reference():
    small = K.scaled(0.25)
    views = views_of(small, 8)
    masks = [ball_mask(v.intr, v.cam_from_world) for v in views]
    masks[2] = masks[2] | leak(masks[2], 2, slice(15, 45))
    masks[6] = masks[6] | leak(masks[6], 1, slice(20, 40))
    region = ball_region(24)
    for miss_frac, tol_px in [(0.0, 0.0), (0.15, 0.5)]:
        fast = consensus_cut(views, masks, region, 3, miss_frac, tol_px, n_jobs=2)
        slow = consensus_cut_reference(views, masks, region, 3, miss_frac, tol_px)
        assert all(np.array_equal(a, b) for a, b in zip(fast, slow, strict=True))
    assert any(not np.array_equal(f, m) for f, m in zip(fast, masks, strict=True))
