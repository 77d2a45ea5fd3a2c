"""Camera projection and its inverse for the OpenCV pinhole + 5-coefficient model.

``project`` (float64, the reference of every fast path), ``project_f32`` (the
consensus cut's hot path) and ``project_opencv`` (cv2.projectPoints, the slow
reference) map world points to distorted pixels; ``normalized_coords`` maps distorted
pixels back to undistorted normalised coordinates (rays), and ``pixel_grid_coords``
caches that for every pixel centre of a camera. Pixel convention: integer
coordinates are pixel centres (OpenCV).
"""

from __future__ import annotations

import functools

import cv2
import numpy as np

from pipeline.cameras import Intrinsics
from pipeline.errors import ParamsError


def project(
    points_world: np.ndarray, intr: Intrinsics, cam_from_world: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """Pixel coordinates [N, 2] (OpenCV model, distortion applied) and depth [N].

    OpenCV's 5-coefficient distortion written out in numpy: ~5x faster than
    cv2.projectPoints (``project_opencv``) on many points. Points with depth <= 0 get
    meaningless pixel coordinates (test the depth); pixels are clipped to +-1e7.
    """
    pts = np.asarray(points_world, np.float64)  # [N, 3]
    cam = pts @ cam_from_world[:3, :3].T + cam_from_world[:3, 3]  # [N, 3]
    depth = cam[:, 2]
    z = np.where(depth > 1e-12, depth, 1e-12)
    x, y = _distorted(cam[:, 0] / z, cam[:, 1] / z, intr)
    return _finite(np.stack([intr.fx * x + intr.cx, intr.fy * y + intr.cy], 1)), depth


def _distorted(x: np.ndarray, y: np.ndarray, intr: Intrinsics) -> tuple[np.ndarray, np.ndarray]:
    """OpenCV's 5-coefficient distortion of normalised coordinates [N] (in their dtype)."""
    if not intr.has_distortion:
        return x, y
    r2 = x * x + y * y
    radial = 1 + r2 * (intr.k1 + r2 * (intr.k2 + r2 * intr.k3))
    xy2 = 2 * x * y
    return (x * radial + intr.p1 * xy2 + intr.p2 * (r2 + 2 * x * x),
            y * radial + intr.p1 * (r2 + 2 * y * y) + intr.p2 * xy2)  # fmt: skip


def project_f32(
    points_world: np.ndarray, intr: Intrinsics, cam_from_world: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """``project`` in float32, coordinates as rows ([3, N] products, no strided columns):
    ~5x faster on 100k points, within ~1e-4 px of it for points in view (the consensus
    cut projects every ray sample into every view, 40 x 40 times a video; ``project`` is
    the reference). Depth <= 0 gives meaningless but finite pixels, as there."""
    pts = np.asarray(points_world, np.float32)  # [N, 3]
    rot, t = cam_from_world[:3, :3].astype(np.float32), cam_from_world[:3, 3].astype(np.float32)
    cam = rot @ pts.T + t[:, None]  # [3, N]
    depth = cam[2]
    inv_z = 1.0 / np.maximum(depth, np.float32(1e-12))
    # bounded before the distortion polynomial so that r^6 stays finite in float32; a
    # point that far off the axis (> 89.9 deg) projects far outside any image either way
    x, y = _distorted(np.clip(cam[0] * inv_z, -1e3, 1e3), np.clip(cam[1] * inv_z, -1e3, 1e3),
                      intr)  # fmt: skip
    uv = np.stack([intr.fx * x + intr.cx, intr.fy * y + intr.cy], 1)
    return np.clip(uv, -1e7, 1e7).astype(np.float32, copy=False), depth


def project_opencv(
    points_world: np.ndarray, intr: Intrinsics, cam_from_world: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """Slow reference of ``project`` by cv2.projectPoints (tests check they agree);
    pixels of points behind the camera are meaningless here (and may be inf)."""
    pts = np.asarray(points_world, np.float64)  # [N, 3]
    cam = pts @ cam_from_world[:3, :3].T + cam_from_world[:3, 3]  # [N, 3]
    depth = cam[:, 2]
    if not intr.has_distortion:
        z = np.where(depth > 1e-12, depth, 1e-12)
        uv = np.stack([intr.fx * cam[:, 0] / z + intr.cx, intr.fy * cam[:, 1] / z + intr.cy], 1)
        return uv, depth
    uv, _ = cv2.projectPoints(cam.reshape(-1, 1, 3), np.zeros(3), np.zeros(3), intr.K, intr.dist)
    return uv.reshape(-1, 2), depth


def _finite(uv: np.ndarray) -> np.ndarray:
    """Pixel coordinates bounded far outside any image: points behind or beside the camera
    give huge or NaN values that would overflow integer pixel indices."""
    return np.clip(np.nan_to_num(uv, nan=-1e7), -1e7, 1e7)


def in_image(uv: np.ndarray, depth: np.ndarray, width: int, height: int) -> np.ndarray:
    """Pixel indices (col, row) and validity of projected points."""
    # Points behind a distorted camera can project to inf/NaN: park them off the image.
    uv = np.nan_to_num(uv, nan=-2.0, posinf=-2.0, neginf=-2.0)
    uv = np.clip(uv, -2.0, 2.0 * max(width, height))
    # Pixel centres are at integer coordinates: round to the nearest pixel.
    col = np.floor(uv[:, 0] + 0.5).astype(np.int64)
    row = np.floor(uv[:, 1] + 0.5).astype(np.int64)
    ok = (depth > 0) & (col >= 0) & (col < width) & (row >= 0) & (row < height)
    return np.stack([col, row], 1), ok


def subsample_grid(intr: Intrinsics, ss: int) -> tuple[np.ndarray, np.ndarray]:
    """Pixel coordinates (u, v) of every subsample, each [H*ss, W*ss] float64."""
    off = (np.arange(ss) + 0.5) / ss - 0.5
    u = (np.arange(intr.width)[:, None] + off[None, :]).reshape(-1)
    v = (np.arange(intr.height)[:, None] + off[None, :]).reshape(-1)
    return np.meshgrid(u, v)


def normalized_coords(intr: Intrinsics, u: np.ndarray, v: np.ndarray) -> np.ndarray:
    """Undistorted normalised image coordinates [.., 2] of distorted pixels (u, v)."""
    pts = np.stack([u, v], -1).reshape(-1, 1, 2).astype(np.float64)
    if not intr.has_distortion:
        return ((pts - [intr.cx, intr.cy]) / [intr.fx, intr.fy]).reshape(*np.shape(u), 2)
    crit = (cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, 100, 1e-12)
    out = cv2.undistortPoints(pts, intr.K, intr.dist, criteria=crit)
    back, _ = project(np.concatenate([out, np.ones_like(out[..., :1])], -1).reshape(-1, 3),
                      intr, np.eye(4))  # fmt: skip
    if not np.all(np.abs(back - pts.reshape(-1, 2)) < 1e-4):
        raise ParamsError(
            f"distortion k1={intr.k1}, k2={intr.k2} cannot be inverted over the whole image: "
            "use milder values"
        )
    return out.reshape(*np.shape(u), 2)


@functools.lru_cache(maxsize=8)
def pixel_grid_coords(intr: Intrinsics) -> np.ndarray:
    """normalized_coords of every pixel centre [H, W, 2] (read-only; cached per camera:
    renders of many frames of one camera undistort the grid once)."""
    u, v = np.meshgrid(np.arange(intr.width, dtype=float), np.arange(intr.height, dtype=float))
    out = normalized_coords(intr, u, v)
    out.setflags(write=False)
    return out
