"""Synthetic views of a printed board, made without the renderer: the exact printed board
(pipeline.board.render_board) is mapped into known, lens-distorted cameras by ray casting
onto the board plane (cv2.remap, 2x supersampled), then blurred and noised. The SfM frame
is a known similarity of the true one plus pose noise. (tests/test_marker.py's scenes)"""

from __future__ import annotations

import functools

import cv2
import numpy as np

from pipeline.board import board_center, board_points, detect_board, render_board
from pipeline.cameras import CameraSet, Intrinsics
from pipeline.geometry import (
    camera_centers,
    look_at_cam_from_world,
    make_transform,
    rotation_from_axis_angle,
)
from pipeline.params import BoardParams

K_DIST = Intrinsics(640, 480, 520.0, 520.0, 319.5, 239.5, k1=-0.08, k2=0.02)
SFM_SCALE = 3.7  # sfm_from_world scale: the true world_from_sfm scale is 1 / 3.7
CHARUCO = BoardParams(kind="charuco", squares_x=7, squares_y=5, square_m=0.025, marker_m=0.018)


# --- synthetic views ------------------------------------------------------------------


@functools.lru_cache(maxsize=2)
def _ideal_xy(k: Intrinsics, ss: int) -> np.ndarray:
    """Undistorted normalised coords [H*ss, W*ss, 3] of supersampled pixel centres."""
    us, vs = np.meshgrid(np.arange(k.width * ss), np.arange(k.height * ss))
    px = np.stack([(us.ravel() + 0.5) / ss - 0.5, (vs.ravel() + 0.5) / ss - 0.5], 1)
    crit = (cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, 30, 1e-10)
    xy = cv2.undistortPoints(px[:, None], k.K, k.dist, None, None, None, crit)
    return xy.reshape(k.height * ss, k.width * ss, 2).astype(np.float32)


def render_view(board: BoardParams, k: Intrinsics, cam_from_world: np.ndarray, seed: int):
    """Grey image of the board on a grey table seen by the camera: each (supersampled,
    lens-distorted) pixel's ray meets the board plane z = 0 at a point of the print."""
    image, pixel_from_world = _board_image(board)
    ss = 2
    xy = _ideal_xy(k, ss)
    # plane z=0: (x, y, 1) ~ [r1 r2 t] (X, Y, 1), so the print pixel is M (x, y, 1)
    world_from_xy = np.linalg.inv(cam_from_world[:3][:, [0, 1, 3]])
    maps = cv2.perspectiveTransform(xy, pixel_from_world @ world_from_xy)
    depth_inv = xy[..., 0] * world_from_xy[2, 0] + xy[..., 1] * world_from_xy[2, 1]
    maps[depth_inv + world_from_xy[2, 2] <= 0] = -1e6  # ray misses the plane: table colour
    out = cv2.remap(image, maps, None, cv2.INTER_LINEAR, borderValue=110)
    out = cv2.resize(out, (k.width, k.height), interpolation=cv2.INTER_AREA).astype(np.float32)
    out = cv2.GaussianBlur(out, (0, 0), 0.6) + np.random.default_rng(seed).normal(0, 2, out.shape)
    return np.clip(out, 0, 255).round().astype(np.uint8)


@functools.lru_cache(maxsize=4)
def _board_image(board: BoardParams):
    return render_board(board, px_per_square=80)


def orbit(board: BoardParams, n: int, seed: int = 0) -> np.ndarray:
    """cam_from_world [n, 4, 4] all around the board (azimuth 0..360), 35-65 deg up."""
    rng = np.random.default_rng(seed)
    centre = board_center(board)
    out = []
    for a in range(n):
        az = 2 * np.pi * a / n + rng.normal(0, 0.05)
        el, radius = np.radians(rng.uniform(35, 65)), rng.uniform(0.35, 0.45)
        eye = centre + radius * np.array(
            [np.cos(el) * np.cos(az), np.cos(el) * np.sin(az), np.sin(el)]
        )
        out.append(look_at_cam_from_world(eye, centre + [*rng.normal(0, 0.01, 2), 0]))
    return np.array(out)


def sfm_cameras(true: CameraSet, seed: int, rot_deg: float = 0.02, centre_m: float = 2e-4):
    """The true cameras in a random SfM frame (scale SFM_SCALE), plus pose noise.
    Returns (noisy CameraSet, noise-free CameraSet, sfm_from_world)."""
    rng = np.random.default_rng(seed)
    r = rotation_from_axis_angle(rng.normal(size=3), rng.uniform(0.5, 3.0))
    sfm_from_world = make_transform(r, rng.normal(size=3), SFM_SCALE)
    exact = true.transformed(sfm_from_world, units="sfm")
    noisy = exact.cam_from_world.copy()
    for pose in noisy:
        dr = rotation_from_axis_angle(rng.normal(size=3), np.radians(rot_deg))
        c = camera_centers(pose[None])[0] + rng.normal(0, centre_m * SFM_SCALE, 3)
        pose[:3, :3] = dr @ pose[:3, :3]
        pose[:3, 3] = -pose[:3, :3] @ c
    return CameraSet(true.intrinsics, true.names, noisy, units="sfm"), exact, sfm_from_world


class Scene:
    """Views of one board from known cameras, detected once per test session."""

    def __init__(self, board: BoardParams, n_views: int, seed: int = 0):
        self.board = board
        cams = orbit(board, n_views, seed)
        self.names = [f"frame_{i:06d}.png" for i in range(n_views)]
        self.true = CameraSet([K_DIST], self.names, cams, units="m")
        self.images = [render_view(board, K_DIST, c, seed + i) for i, c in enumerate(cams)]
        self.detections = {
            n: d
            for n, im in zip(self.names, self.images, strict=True)
            if (d := detect_board(im, board))
        }

    def projected(self, i: int, ids: np.ndarray) -> np.ndarray:
        pose = self.true.cam_from_world[i]
        rvec = cv2.Rodrigues(pose[:3, :3])[0]
        px, _ = cv2.projectPoints(board_points(self.board)[ids], rvec, pose[:3, 3], K_DIST.K,
                                  K_DIST.dist)  # fmt: skip
        return px.reshape(-1, 2)
