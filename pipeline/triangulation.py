"""Multi-view triangulation of observed 2-D points with known cameras.

Linear DLT on undistorted normalised coordinates, then Gauss-Newton on the
reprojection error; used for the board corners (marker stage).
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

from pipeline.board import BoardDetection
from pipeline.cameras import CameraSet, Intrinsics
from pipeline.geometry import camera_centers, make_transform, transform_points


@dataclass
class Observations:
    """Every corner seen in every frame, flattened (O observations of P corners in F frames)."""

    frames: list[str]  # [F]
    cam_from_sfm: np.ndarray  # [F, 4, 4]
    intrinsics: list[Intrinsics]  # [F]
    point_ids: np.ndarray  # [P] board corner ids
    obs_point: np.ndarray  # [O] index into point_ids
    obs_frame: np.ndarray  # [O] index into frames
    obs_px: np.ndarray  # [O, 2] detected (distorted) pixels
    obs_xy: np.ndarray  # [O, 2] undistorted normalised image coords


def build_observations(detections: dict[str, BoardDetection], cameras: CameraSet) -> Observations:
    frames = [n for n in cameras.names if n in detections]
    idx = [cameras.index(n) for n in frames]
    intr = [cameras.intrinsics_of(i) for i in idx]
    ids = [detections[n].ids for n in frames]
    px = [detections[n].corners_px for n in frames]
    xy = [undistort_normalised(p, k) for p, k in zip(px, intr, strict=True)]
    all_ids = np.concatenate(ids) if ids else np.zeros(0, int)
    point_ids, obs_point = np.unique(all_ids, return_inverse=True)
    return Observations(
        frames=frames,
        cam_from_sfm=cameras.cam_from_world[idx].reshape(-1, 4, 4),
        intrinsics=intr,
        point_ids=point_ids,
        obs_point=obs_point.ravel(),
        obs_frame=np.concatenate([np.full(len(i), f) for f, i in enumerate(ids)]).astype(int)
        if ids
        else np.zeros(0, int),
        obs_px=np.concatenate(px) if px else np.zeros((0, 2)),
        obs_xy=np.concatenate(xy) if xy else np.zeros((0, 2)),
    )


def undistort_normalised(px: np.ndarray, k: Intrinsics) -> np.ndarray:
    """Distorted pixels [N, 2] -> ideal normalised image coords [N, 2]. OpenCV's default
    stops after 5 iterations, visibly short with strong distortion: iterate to convergence."""
    crit = (cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, 100, 1e-8)
    pts = np.asarray(px, np.float64).reshape(-1, 1, 2)
    return cv2.undistortPoints(pts, k.K, k.dist, None, None, None, crit).reshape(-1, 2)


# --- triangulation -----------------------------------------------------------------


def _conditioned_projections(cam_from_sfm: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """-> (P [F, 3, 4] acting on conditioned points, sfm_from_cond 4x4).

    DLT is algebraic: working around the camera centroid at unit spread keeps it
    well conditioned whatever the SfM's arbitrary offset and scale.
    """
    c = camera_centers(cam_from_sfm)
    c0 = c.mean(0)
    d0 = float(np.sqrt(((c - c0) ** 2).sum(1).mean())) or 1.0
    sfm_from_cond = make_transform(np.eye(3), c0, d0)
    p = (cam_from_sfm @ sfm_from_cond)[:, :3, :]
    return p / d0, sfm_from_cond  # a projection matrix is defined up to scale


def triangulate(
    obs: Observations,
    obs_weights: np.ndarray | None = None,
    min_views: int = 2,
    iterations: int = 8,
) -> tuple[np.ndarray, np.ndarray]:
    """Triangulate every corner; ``obs_weights`` [O] (bootstrap counts, 0 = unused).

    Returns (points_sfm [P, 3], valid [P]): valid = seen in >= min_views
    observations of positive weight, in front of those cameras.
    """
    n_pts = len(obs.point_ids)
    w = np.ones(len(obs.obs_point)) if obs_weights is None else np.asarray(obs_weights, float)
    n_views = np.bincount(obs.obs_point, weights=(w > 0).astype(float), minlength=n_pts)
    p_all, sfm_from_cond = _conditioned_projections(obs.cam_from_sfm)
    p = p_all[obs.obs_frame]  # [O, 3, 4]
    x, y = obs.obs_xy[:, 0:1], obs.obs_xy[:, 1:2]
    rows = np.stack([x * p[:, 2] - p[:, 0], y * p[:, 2] - p[:, 1]], 1)  # [O, 2, 4]
    rows /= np.linalg.norm(rows, axis=2, keepdims=True)
    outer = (rows[:, :, :, None] * rows[:, :, None, :]).sum(1)  # [O, 4, 4]
    ata = _sum_by(obs.obs_point, w[:, None, None] * outer, n_pts)
    valid = n_views >= min_views
    ata[~valid] = np.eye(4)
    _, vecs = np.linalg.eigh(ata)
    h = vecs[:, :, 0]  # smallest eigenvalue's eigenvector [P, 4]
    with np.errstate(divide="ignore", invalid="ignore"):
        pts = h[:, :3] / h[:, 3:4]
    valid &= np.isfinite(pts).all(1)
    pts[~valid] = 0.0
    pts = _gauss_newton(p, obs, pts, w, valid, iterations)
    depth = np.einsum("oj,oj->o", p[:, 2, :3], pts[obs.obs_point]) + p[:, 2, 3]
    behind = np.bincount(obs.obs_point, weights=((depth <= 0) & (w > 0)), minlength=n_pts)
    valid &= behind == 0
    return transform_points(sfm_from_cond, pts), valid


def _gauss_newton(
    p: np.ndarray, obs: Observations, pts: np.ndarray, w: np.ndarray, valid: np.ndarray, iters: int
) -> np.ndarray:
    """Minimise squared normalised reprojection error per point, all points at once."""
    n_pts = len(pts)
    for _ in range(iters):
        xc = np.einsum("oij,oj->oi", p[:, :, :3], pts[obs.obs_point]) + p[:, :, 3]  # [O, 3]
        z = xc[:, 2:3]
        z = np.where(np.abs(z) < 1e-12, 1e-12, z)
        r = xc[:, :2] / z - obs.obs_xy  # [O, 2]
        dpi = np.zeros((len(z), 2, 3))
        dpi[:, 0, 0] = dpi[:, 1, 1] = 1 / z[:, 0]
        dpi[:, :, 2] = -xc[:, :2] / z**2
        jac = dpi @ p[:, :, :3]  # [O, 2, 3]
        jtj_o = (jac[..., None] * jac[:, :, None]).sum(1)  # [O, 3, 3]
        jtj = _sum_by(obs.obs_point, w[:, None, None] * jtj_o, n_pts)
        jtr = _sum_by(obs.obs_point, w[:, None] * (jac * r[..., None]).sum(1), n_pts)
        jtj[~valid] = np.eye(3)
        jtr[~valid] = 0.0
        jtj += 1e-9 * np.trace(jtj, axis1=1, axis2=2)[:, None, None] * np.eye(3)  # LM damping
        step = np.linalg.solve(jtj, -jtr[..., None])[..., 0]
        pts = pts + step
        if np.abs(step).max() < 1e-10:  # conditioned coords: unit spread
            break
    return pts


def _sum_by(index: np.ndarray, values: np.ndarray, n: int) -> np.ndarray:
    """Sum ``values`` [O, ...] into ``n`` bins by ``index`` [O] (bincount: faster than add.at)."""
    flat = values.reshape(len(values), -1)
    out = np.stack([np.bincount(index, flat[:, c], minlength=n) for c in range(flat.shape[1])], 1)
    return out.reshape((n,) + values.shape[1:])


def reprojection_errors_px(obs: Observations, points_sfm: np.ndarray) -> np.ndarray:
    """Pixel distance of each observation from its triangulated corner's projection (with
    the lens distortion). [O]"""
    err = np.zeros(len(obs.obs_point))
    for f, k in enumerate(obs.intrinsics):
        sel = obs.obs_frame == f
        if not sel.any():
            continue
        rvec = cv2.Rodrigues(obs.cam_from_sfm[f, :3, :3])[0]
        proj, _ = cv2.projectPoints(
            points_sfm[obs.obs_point[sel]], rvec, obs.cam_from_sfm[f, :3, 3], k.K, k.dist
        )
        err[sel] = np.linalg.norm(proj.reshape(-1, 2) - obs.obs_px[sel], axis=1)
    return err
