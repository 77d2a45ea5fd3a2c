"""Visual hull carving against an analytic sphere seen by known cameras."""

from __future__ import annotations

import cv2
import numpy as np
import pytest

from pipeline.cameras import Intrinsics
from pipeline.geometry import look_at_cam_from_world
from pipeline.hull import VoxelGrid, carve, hull_bounds, largest_component, render_silhouette
from pipeline.projection import project, project_f32

CENTER = np.array([0.02, -0.01, 0.05])
RADIUS = 0.04
INTR = Intrinsics(160, 120, 150.0, 150.0, 79.5, 59.5)


def _cameras(n: int = 12) -> np.ndarray:
    poses = []
    for i in range(n):
        az = 2 * np.pi * i / n
        el = np.deg2rad(25 + 30 * (i % 2))
        ray = np.array([np.cos(az) * np.cos(el), np.sin(az) * np.cos(el), np.sin(el)])
        eye = CENTER + 0.3 * ray
        poses.append(look_at_cam_from_world(eye, CENTER, up=np.array([0, 0, 1.0])))
    return np.array(poses)


def _sphere_mask(intr: Intrinsics, cam_from_world: np.ndarray) -> np.ndarray:
    """Exact silhouette of the sphere: pixels whose ray passes within RADIUS of the centre."""
    u, v = np.meshgrid(np.arange(intr.width), np.arange(intr.height))
    rays = np.stack([(u - intr.cx) / intr.fx, (v - intr.cy) / intr.fy, np.ones_like(u, float)], -1)
    rays /= np.linalg.norm(rays, axis=-1, keepdims=True)
    c = cam_from_world[:3, :3] @ CENTER + cam_from_world[:3, 3]  # centre in camera
    along = rays @ c
    dist2 = c @ c - along**2
    return dist2 <= RADIUS**2


@pytest.fixture(scope="module")
def scene():
    poses = _cameras()
    masks = [_sphere_mask(INTR, p) for p in poses]
    grid = VoxelGrid.from_bounds(CENTER - 0.08, CENTER + 0.08, 48)
    return poses, masks, grid


def test_project_matches_opencv_with_distortion():
    intr = Intrinsics(640, 480, 500.0, 510.0, 320.0, 240.0, k1=-0.1, k2=0.02, p1=1e-3, p2=-1e-3)
    pose = look_at_cam_from_world(np.array([0.3, 0.1, 0.2]), np.zeros(3), up=np.array([0, 0, 1.0]))
    pts = np.random.default_rng(0).uniform(-0.05, 0.05, (50, 3))
    uv, depth = project(pts, intr, pose)
    rvec, _ = cv2.Rodrigues(pose[:3, :3])
    ref, _ = cv2.projectPoints(pts, rvec, pose[:3, 3], intr.K, intr.dist)
    np.testing.assert_allclose(uv, ref.reshape(-1, 2), atol=1e-6)
    np.testing.assert_allclose(depth, (pts @ pose[:3, :3].T + pose[:3, 3])[:, 2])
    plain = Intrinsics(640, 480, 500.0, 510.0, 320.0, 240.0)
    ref, _ = cv2.projectPoints(pts, rvec, pose[:3, 3], plain.K, plain.dist)
    np.testing.assert_allclose(project(pts, plain, pose)[0], ref.reshape(-1, 2), atol=1e-6)


def test_project_f32_matches_project():
    """The float32 fast path (the consensus cut's) agrees with ``project`` in view, and
    stays finite behind and beside the camera."""
    intr = Intrinsics(640, 480, 500.0, 510.0, 320.0, 240.0, k1=-0.1, k2=0.02, p1=1e-3, p2=-1e-3)
    pose = look_at_cam_from_world(np.array([0.3, 0.1, 0.2]), np.zeros(3), up=np.array([0, 0, 1.0]))
    pts = np.random.default_rng(1).uniform(-0.05, 0.05, (20000, 3))
    for k in (intr, Intrinsics(640, 480, 500.0, 510.0, 320.0, 240.0)):
        uv, depth = project(pts, k, pose)
        uv32, depth32 = project_f32(pts, k, pose)
        assert uv32.dtype == np.float32 and uv32.shape == uv.shape
        np.testing.assert_allclose(uv32, uv, atol=2e-3)
        np.testing.assert_allclose(depth32, depth, atol=1e-6)
    centre = np.linalg.inv(pose)[:3, 3]
    behind = centre + np.array([[0.0, 0.0, 0.0], [1e-9, 0.0, 0.0], [0.5, 0.5, 0.5]])
    uv32, depth32 = project_f32(np.concatenate([behind, -behind]), intr, pose)
    assert np.isfinite(uv32).all() and np.isfinite(depth32).all()


def test_carve_contains_sphere_and_is_tight(scene):
    poses, masks, grid = scene
    occ = carve(grid, masks, [INTR], poses, dilate_px=1)
    centers = grid.centers().reshape(*grid.shape, 3)
    d = np.linalg.norm(centers - CENTER, axis=-1)
    # Every voxel whose centre is inside the sphere survives (conservative hull).
    assert occ[d < RADIUS - grid.voxel_m].all()
    # 12 views of a sphere: the hull is a little larger than the sphere, not much.
    volume = occ.sum() * grid.voxel_m**3
    sphere = 4 / 3 * np.pi * RADIUS**3
    assert sphere < volume < 1.5 * sphere
    lo, hi = hull_bounds(occ, grid)
    assert np.all(lo < CENTER - RADIUS + 1e-9) and np.all(hi > CENTER + RADIUS - 1e-9)
    assert np.all(lo > CENTER - RADIUS - 0.012) and np.all(hi < CENTER + RADIUS + 0.012)


def test_carve_tolerates_one_bad_mask(scene):
    poses, masks, grid = scene
    bad = list(masks)
    bad[3] = np.zeros_like(bad[3])  # an empty mask would carve everything away
    assert not carve(grid, bad, [INTR], poses).any()
    occ = carve(grid, bad, [INTR], poses, max_misses=1)
    ref = carve(grid, masks, [INTR], poses)
    assert (occ >= ref).all() and occ.sum() < 1.3 * ref.sum()


def test_silhouette_of_hull_matches_masks(scene):
    poses, masks, grid = scene
    occ = largest_component(carve(grid, masks, [INTR], poses))
    for pose, mask in zip(poses[:4], masks[:4], strict=True):
        sil = render_silhouette(occ, grid, INTR, pose)
        iou = (sil & mask).sum() / (sil | mask).sum()
        assert iou > 0.85, iou
        assert (sil | ~mask).mean() > 0.99  # the silhouette covers the mask


def test_largest_component():
    occ = np.zeros((10, 10, 10), bool)
    occ[1:4, 1:4, 1:4] = True
    occ[6:9, 6:9, 6:10] = True
    big = largest_component(occ)
    assert big.sum() == 36 and not big[2, 2, 2]
