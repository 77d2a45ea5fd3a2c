"""Coarse (FPFH + RANSAC, symmetric variants, point pairs) and fine (ICP) alignment.

All transforms are ``ref_from_video`` 4x4 (rigid unless said otherwise), metres. The video's
cloud is open3d's "source", the reference's the "target".
"""

from __future__ import annotations

import numpy as np
import open3d as o3d

from pipeline.errors import ParamsError
from pipeline.geometry import (
    make_transform,
    rotation_angle_deg,
    rotation_from_axis_angle,
    similarity_scale,
    transform_points,
    umeyama,
)
from pipeline.register.cloud import preprocess

reg = o3d.pipelines.registration


def ransac_hypotheses(
    video: o3d.geometry.PointCloud,
    ref: o3d.geometry.PointCloud,
    voxels_m: list[float],
    seeds: list[int],
    max_iterations: int,
) -> list[tuple[str, np.ndarray]]:
    """One RANSAC (feature matching) result per voxel size and seed: (label, ref_from_video).

    Several voxel sizes give different features; several seeds different samples: a flipped
    object needs large rotations, and one run can lock onto a wrong symmetric match.
    """
    out = []
    for voxel in voxels_m:
        src, src_f = preprocess(video, voxel)
        dst, dst_f = preprocess(ref, voxel)
        dist = 1.5 * voxel
        checkers = [reg.CorrespondenceCheckerBasedOnEdgeLength(0.9),
                    reg.CorrespondenceCheckerBasedOnDistance(dist)]  # fmt: skip
        for seed in seeds:
            o3d.utility.random.seed(int(seed))
            # quiet: a wrong object makes open3d warn about its few mutual matches each run
            with o3d.utility.VerbosityContextManager(o3d.utility.VerbosityLevel.Error):
                res = reg.registration_ransac_based_on_feature_matching(
                    src, dst, src_f, dst_f, True, dist,
                    reg.TransformationEstimationPointToPoint(False), 3, checkers,
                    reg.RANSACConvergenceCriteria(int(max_iterations), 0.999),
                )  # fmt: skip
            label = f"ransac voxel={1000 * voxel:.1f}mm seed={seed}"
            out.append((label, np.array(res.transformation)))
    return out


def symmetry_variants(
    ref_from_video: np.ndarray, video_pts: np.ndarray, ref_pts: np.ndarray
) -> list[tuple[str, np.ndarray]]:
    """The alignment turned 180 deg about each principal axis of the merged points.

    Boxes, cans and bottles look alike under these turns, so feature matching often lands on
    one of them; the colours and the silhouettes decide (see validate.py).
    """
    merged = np.concatenate([transform_points(ref_from_video, video_pts), ref_pts])  # [N, 3]
    centre = merged.mean(0)
    _, _, axes = np.linalg.svd(merged - centre, full_matrices=False)  # rows: principal axes
    out = []
    for k, axis in enumerate(axes):
        r = rotation_from_axis_angle(axis, np.pi)
        turn = make_transform(r, centre - r @ centre)
        out.append((f"turn180 axis{k}", turn @ ref_from_video))
    return out


def from_point_pairs(ref_pts: np.ndarray, video_pts: np.ndarray) -> tuple[np.ndarray, float]:
    """Rigid ref_from_video from >= 3 picked pairs (Umeyama, no scale) and its RMS residual."""
    ref_pts, video_pts = np.asarray(ref_pts, float), np.asarray(video_pts, float)
    if len(ref_pts) < 3 or ref_pts.shape != video_pts.shape:
        raise ParamsError("manual registration needs >= 3 point pairs {ref, video}")
    spread = np.linalg.svd(video_pts - video_pts.mean(0), compute_uv=False)
    if spread[1] < 1e-3 * max(spread[0], 1e-12) or spread[1] < 1e-4:
        raise ParamsError("the picked points are (nearly) on one line: pick >= 3 points spread "
                          "over the object, not in a row")  # fmt: skip
    t = umeyama(video_pts, ref_pts, with_scale=False)
    rms = float(np.sqrt(np.mean(np.sum((transform_points(t, video_pts) - ref_pts) ** 2, 1))))
    return t, rms


def icp(
    video: o3d.geometry.PointCloud,
    ref: o3d.geometry.PointCloud,
    init: np.ndarray,
    distances_m: list[float],
    max_iterations: int,
) -> tuple[np.ndarray, float, float]:
    """Point-to-plane ICP, coarse to fine distance thresholds -> (T, fitness, inlier_rmse_m)."""
    t = np.asarray(init, float)
    res = None
    for dist in distances_m:
        res = reg.registration_icp(
            video, ref, dist, t, reg.TransformationEstimationPointToPlane(),
            reg.ICPConvergenceCriteria(max_iteration=int(max_iterations)),
        )  # fmt: skip
        t = np.array(res.transformation)
    return t, float(res.fitness), float(res.inlier_rmse)


def table_contact(
    ref_from_video: np.ndarray, video_pts: np.ndarray, ref_pts: np.ndarray
) -> np.ndarray:
    """Shift a registration so that each object rests on the other video's table.

    In every video the object stands on the table z = 0, so the lowest observed point of the
    video's surface, brought into the reference frame, lies on the reference's table (the
    face that stood there is seen in the other video), and the other way round. ICP cannot
    see this: the cut faces are dropped and the walls that overlap slide freely along
    themselves (a flipped box's sides fit at any height).
    """
    r = ref_from_video[:3, :3]
    a = -transform_points(ref_from_video, video_pts)[:, 2].min()  # e_z . shift
    video_from_ref = np.linalg.inv(ref_from_video)
    b = transform_points(video_from_ref, ref_pts)[:, 2].min()  # (R e_z) . shift
    rows = np.stack([[0.0, 0.0, 1.0], r[:, 2]])
    # Nearly parallel up axes (upright vs flipped) make one constraint: rcond drops the other
    # singular direction instead of amplifying noise along it.
    shift, *_ = np.linalg.lstsq(rows, np.array([a, b]), rcond=0.2)
    out = ref_from_video.copy()
    out[:3, 3] += shift
    return out


def scale_icp(
    video: o3d.geometry.PointCloud,
    ref: o3d.geometry.PointCloud,
    init: np.ndarray,
    distance_m: float,
    max_iterations: int,
) -> float:
    """Relative scale ref/video: point-to-point ICP with a free scale, from the rigid fit.

    1 when both markers measured the same metre; a video whose mesh is 1 % too small
    gives 1.01.
    """
    res = reg.registration_icp(
        video, ref, distance_m, np.asarray(init, float),
        reg.TransformationEstimationPointToPoint(with_scaling=True),
        reg.ICPConvergenceCriteria(max_iteration=int(max_iterations), relative_fitness=1e-9,
                                   relative_rmse=1e-9),
    )  # fmt: skip
    return similarity_scale(np.array(res.transformation))


def same_transform(a: np.ndarray, b: np.ndarray, deg: float, metres: float) -> bool:
    return (rotation_angle_deg(a[:3, :3] @ b[:3, :3].T) < deg
            and float(np.linalg.norm(a[:3, 3] - b[:3, 3])) < metres)  # fmt: skip


def dedupe(items: list, key, deg: float = 3.0, metres: float = 0.003) -> list:
    """Keep the first of every group of (nearly) equal transforms (``key(item)`` -> 4x4)."""
    kept: list = []
    for it in items:
        if not any(same_transform(key(it), key(k), deg, metres) for k in kept):
            kept.append(it)
    return kept
