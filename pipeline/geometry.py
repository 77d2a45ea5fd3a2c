"""Rigid and similarity transforms (4x4 matrices, ``target_from_source``)."""

from __future__ import annotations

import numpy as np


def make_transform(rotation: np.ndarray, translation: np.ndarray, scale: float = 1.0) -> np.ndarray:
    """4x4 ``x -> scale * R x + t``."""
    out = np.eye(4)
    out[:3, :3] = scale * np.asarray(rotation, dtype=float)
    out[:3, 3] = np.asarray(translation, dtype=float)
    return out


def transform_points(target_from_source: np.ndarray, points: np.ndarray) -> np.ndarray:
    """Apply a 4x4 transform to points [N, 3]."""
    points = np.asarray(points, dtype=float)
    return points @ target_from_source[:3, :3].T + target_from_source[:3, 3]


def similarity_scale(transform: np.ndarray) -> float:
    """Scale factor of a similarity (cube root of the determinant of its 3x3 part)."""
    return float(np.cbrt(np.linalg.det(transform[:3, :3])))


def decompose_similarity(transform: np.ndarray) -> tuple[float, np.ndarray, np.ndarray]:
    """-> (scale, R [3, 3], t [3])."""
    s = similarity_scale(transform)
    return s, transform[:3, :3] / s, transform[:3, 3].copy()


def invert_similarity(transform: np.ndarray) -> np.ndarray:
    s, r, t = decompose_similarity(transform)
    return make_transform(r.T, -(r.T @ t) / s, 1.0 / s)


def cam_from_ref(cam_from_video: np.ndarray, ref_from_video: np.ndarray) -> np.ndarray:
    """Rigid cameras [..., 4, 4] in the reference frame from cameras in a video's frame and
    the similarity ``ref_from_video`` (x_ref = s R x_video + t): [Rc R^T | s tc - Rc R^T t].
    The camera frame is scaled by s with the world, which changes no pixel."""
    cfv = np.asarray(cam_from_video, float)
    s, r, t = decompose_similarity(np.asarray(ref_from_video, float))
    rot = cfv[..., :3, :3] @ r.T
    out = np.zeros_like(cfv)
    out[..., :3, :3] = rot
    out[..., :3, 3] = s * cfv[..., :3, 3] - rot @ t
    out[..., 3, 3] = 1.0
    return out


def umeyama(source: np.ndarray, target: np.ndarray, with_scale: bool = True) -> np.ndarray:
    """Least-squares similarity ``target_from_source`` (Umeyama 1991). Points [N, 3]."""
    src = np.asarray(source, dtype=float)
    dst = np.asarray(target, dtype=float)
    if src.shape != dst.shape or src.shape[0] < 3:
        raise ValueError("umeyama needs >= 3 matching points")
    mu_s, mu_d = src.mean(0), dst.mean(0)
    xs, xd = src - mu_s, dst - mu_d
    cov = xd.T @ xs / len(src)
    u, d, vt = np.linalg.svd(cov)
    sign = np.eye(3)
    if np.linalg.det(u) * np.linalg.det(vt) < 0:
        sign[2, 2] = -1
    r = u @ sign @ vt
    scale = float(np.trace(np.diag(d) @ sign) / xs.var(0).sum()) if with_scale else 1.0
    return make_transform(r, mu_d - scale * r @ mu_s, scale)


def rotation_angle_deg(r: np.ndarray) -> float:
    """Angle of a rotation matrix, degrees (numerically safe near 0 and 180)."""
    cos = np.clip((np.trace(r) - 1.0) / 2.0, -1.0, 1.0)
    sin = np.linalg.norm([r[2, 1] - r[1, 2], r[0, 2] - r[2, 0], r[1, 0] - r[0, 1]]) / 2.0
    return float(np.degrees(np.arctan2(sin, cos)))


def rotation_from_axis_angle(axis: np.ndarray, angle_rad: float) -> np.ndarray:
    axis = np.asarray(axis, dtype=float)
    axis = axis / np.linalg.norm(axis)
    k = np.array([[0, -axis[2], axis[1]], [axis[2], 0, -axis[0]], [-axis[1], axis[0], 0]])
    return np.eye(3) + np.sin(angle_rad) * k + (1 - np.cos(angle_rad)) * k @ k


def look_at_cam_from_world(
    eye: np.ndarray, target: np.ndarray, up: np.ndarray = (0, 0, 1)
) -> np.ndarray:
    """OpenCV camera (x right, y down, z forward) at ``eye`` looking at ``target``."""
    eye, target, up = (np.asarray(v, dtype=float) for v in (eye, target, up))
    z = target - eye
    z /= np.linalg.norm(z)
    x = np.cross(z, up)
    if np.linalg.norm(x) < 1e-9:  # looking straight along up: pick any x
        x = np.cross(z, [1.0, 0.0, 0.0])
    x /= np.linalg.norm(x)
    y = np.cross(z, x)
    r = np.stack([x, y, z])  # rows: camera axes in world
    return make_transform(r, -r @ eye)


def pose_errors(
    cam_from_world_est: np.ndarray, cam_from_world_ref: np.ndarray
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Align estimated cameras to reference ones by a similarity of the centres.

    Both [N, 4, 4]. Returns (rotation errors deg [N], centre errors [N] in reference
    units, ref_from_est similarity 4x4). Used to score SfM against ground truth.
    """
    c_est = camera_centers(cam_from_world_est)
    c_ref = camera_centers(cam_from_world_ref)
    ref_from_est = umeyama(c_est, c_ref)
    s, r, _ = decompose_similarity(ref_from_est)
    c_aligned = transform_points(ref_from_est, c_est)
    rot_err = np.array(
        [
            rotation_angle_deg(e[:3, :3] @ r.T @ g[:3, :3].T)
            for e, g in zip(cam_from_world_est, cam_from_world_ref, strict=True)
        ]
    )
    return rot_err, np.linalg.norm(c_aligned - c_ref, axis=1), ref_from_est


def camera_centers(cam_from_world: np.ndarray) -> np.ndarray:
    """Camera centres in world [N, 3] from cam_from_world [N, 4, 4]."""
    r = cam_from_world[:, :3, :3]
    t = cam_from_world[:, :3, 3]
    return -np.einsum("nji,nj->ni", r, t)


def look_at_point(cam_from_world: np.ndarray) -> np.ndarray:
    """The point [3] closest (least squares) to every camera's optical axis [V, 4, 4]."""
    centers = camera_centers(cam_from_world)  # [V, 3]
    axes = cam_from_world[:, 2, :3]  # [V, 3] camera z in world (rows of R)
    proj = np.eye(3)[None] - axes[:, :, None] * axes[:, None, :]  # [V, 3, 3]
    a = proj.sum(0)
    b = np.einsum("vij,vj->i", proj, centers)
    if np.linalg.cond(a) > 1e6:  # (near) parallel axes: no convergence point
        depth = np.median(np.linalg.norm(centers - centers.mean(0), axis=1)) + 1.0
        return centers.mean(0) + depth * axes.mean(0)
    return np.linalg.solve(a, b)


def triangle_areas(vertices: np.ndarray, faces: np.ndarray) -> np.ndarray:
    """Area of each triangle [F] of a mesh (vertices [V, 3], faces [F, 3])."""
    v, f = np.asarray(vertices, float), np.asarray(faces, np.int64)
    return 0.5 * np.linalg.norm(np.cross(v[f[:, 1]] - v[f[:, 0]], v[f[:, 2]] - v[f[:, 0]]),
                                axis=1)  # fmt: skip


def signed_volume(vertices: np.ndarray, faces: np.ndarray) -> float:
    """Enclosed volume (positive for outward winding)."""
    v = np.asarray(vertices, np.float64)[np.asarray(faces)]  # [F, 3, 3]
    return float(np.einsum("ij,ij->i", v[:, 0], np.cross(v[:, 1], v[:, 2])).sum() / 6.0)
