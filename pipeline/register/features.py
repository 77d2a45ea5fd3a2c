"""Feature evidence for a registration: SIFT keypoints of each video's frames, lifted onto
its partial mesh, matched across the videos; a fit is supported by the matches it maps
onto each other.

The frames' own print at full resolution decides what the silhouettes cannot: a milk
carton whose four sides carry the same large logo fits itself turned 180 deg about the
vertical, and at the photo-consistency's 320 px the twin scored higher than the truth
(0.258 vs 0.205, one quick run). Its nutrition panel, the small print and the lid's
arrow have one place only; a match between two places that look alike (the logo on two
sides) is dropped by the ratio test against the nearest descriptor that lies elsewhere
on the object, so it supports neither fit.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np
import open3d as o3d
from scipy.spatial import cKDTree

from pipeline.cameras import Intrinsics
from pipeline.projection import normalized_coords
from pipeline.register.validate import Silhouettes, ViewSet


@dataclass
class FeatureCloud:
    """Keypoints of one video's frames on its partial mesh (its board frame, metres)."""

    points: np.ndarray  # [N, 3]
    descriptors: np.ndarray  # [N, 128] float32, RootSIFT (unit length)
    # each keypoint's ray, for the fine fit by rays (rays.py): camera centre, unit direction
    origins: np.ndarray | None = None  # [N, 3]
    directions: np.ndarray | None = None  # [N, 3]
    focal_px: np.ndarray | None = None  # [N] the frame's focal length at SIFT's scale

    def __len__(self) -> int:
        return len(self.points)

    @classmethod
    def empty(cls) -> FeatureCloud:
        return cls(np.zeros((0, 3)), np.zeros((0, 128), np.float32), np.zeros((0, 3)),
                   np.zeros((0, 3)), np.zeros(0))  # fmt: skip


def root_sift(desc: np.ndarray) -> np.ndarray:
    """Hellinger-normalised SIFT (Arandjelovic & Zisserman 2012): L2 then compares better."""
    d = np.asarray(desc, np.float32)
    d = d / np.maximum(np.abs(d).sum(1, keepdims=True), 1e-12)
    return np.sqrt(d)


def shading_free(luma: np.ndarray, sigma_px: float) -> np.ndarray:
    """uint8 [H, W] of luminance [H, W] in [0, 1] divided by its local mean (Gaussian of
    ``sigma_px``; 0: the luminance as it is): albedo times a shading that is smooth over a
    face keeps only the albedo's pattern. One lamp lights a box's front in one video and
    its back in the other; SIFT's fixed contrast threshold then finds other keypoints on
    the dim side, and a print repeated on both sides matched the twin that is lit alike
    (the HOPE cream cheese: 30 matches on the twin, none on the truth; 22 vs 30 places
    after this)."""
    if sigma_px <= 0:
        return np.clip(luma * 255.0 + 0.5, 0, 255).astype(np.uint8)
    mean = cv2.GaussianBlur(luma, (0, 0), sigma_px)
    ratio = luma / np.maximum(mean, 1.0 / 255.0)  # ~1 on average
    return np.clip(ratio * 96.0 + 0.5, 0, 255).astype(np.uint8)


def keypoint_rays(uv_px: np.ndarray, intr: Intrinsics,
                  cam_from_mesh: np.ndarray) -> tuple[np.ndarray, np.ndarray]:  # fmt: skip
    """Origins and unit directions [N, 3] of the rays through pixels ``uv_px`` [N, 2]."""
    xy = normalized_coords(intr, uv_px[:, 0], uv_px[:, 1])  # [N, 2], undistorted
    mesh_from_cam = np.linalg.inv(cam_from_mesh)
    d = np.concatenate([xy, np.ones((len(xy), 1))], 1) @ mesh_from_cam[:3, :3].T  # [N, 3]
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    return np.repeat(mesh_from_cam[None, :3, 3], len(d), 0), d


def lift_rays(sil: Silhouettes, o: np.ndarray, d: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Mesh points [M, 3] where rays (o, d) [N, 3] first hit the mesh, and which of the N
    hit [N] bool."""
    rays = o3d.core.Tensor(np.concatenate([o, d], 1).astype(np.float32))
    t = sil.scene.cast_rays(rays)["t_hit"].numpy()
    hit = np.isfinite(t)
    return o[hit] + t[hit, None] * d[hit], hit


def feature_cloud(sil: Silhouettes, views: ViewSet, shading_px: float = 8.0,
                  max_per_view: int = 1500, erode_px: int = 3) -> FeatureCloud:  # fmt: skip
    """SIFT on the grey images of ``views`` (luminance in [0, 1]; ``shading_free`` at
    ``shading_px``), inside each mask eroded by ``erode_px`` (a keypoint on the outline
    sees the backdrop), lifted onto the mesh of ``sil`` (in the views' world)."""
    if not views.images:
        return FeatureCloud.empty()
    # precise upscale: without it OpenCV's keypoints sit +0.25 px off in x and y (the doubled
    # first octave's pixel centres), measured on Gaussian blobs; the rays (rays.py) then
    # place the flipped video 0.4 mm low on the rendered test box
    sift = cv2.SIFT_create(nfeatures=max_per_view, enable_precise_upscale=True)
    kernel = np.ones((2 * erode_px + 1, 2 * erode_px + 1), np.uint8)
    pts, descs, origins, dirs, focal = [], [], [], [], []
    for img, k, cfw, mask in zip(views.images, views.intrinsics, views.cam_from_world,
                                 views.masks, strict=True):  # fmt: skip
        inside = cv2.erode(np.asarray(mask, np.uint8) * 255, kernel)
        grey = shading_free(np.asarray(img, np.float32), shading_px)
        kps, desc = sift.detectAndCompute(grey, inside)
        if desc is None or not len(kps):
            continue
        uv = np.array([kp.pt for kp in kps], np.float64)  # [N, 2], pixel centres at integers
        o, d = keypoint_rays(uv, k, cfw)
        p, hit = lift_rays(sil, o, d)
        pts.append(p)
        descs.append(root_sift(desc[hit]))
        origins.append(o[hit])
        dirs.append(d[hit])
        focal.append(np.full(int(hit.sum()), 0.5 * (k.fx + k.fy)))
    if not pts:
        return FeatureCloud.empty()
    return FeatureCloud(*(np.concatenate(x) for x in (pts, descs, origins, dirs, focal)))


def distinct_nearest(query: np.ndarray, base: FeatureCloud, separation_m: float,
                     chunk: int = 512) -> tuple[np.ndarray, np.ndarray]:  # fmt: skip
    """For each query descriptor [Q, 128]: the nearest of ``base`` and the ratio of its
    distance to that of the nearest one whose point lies ``separation_m`` or more away
    from it (the same place seen in several frames is one place, not a rival); ratio 0
    where no descriptor lies elsewhere. ``chunk`` queries at a time: [chunk, B] float32
    matrices, not [Q, B] ones (16 frames of 1500 keypoints would take 2.3 GB)."""
    q = np.asarray(query, np.float32)
    d, pts = base.descriptors, np.asarray(base.points, np.float32)
    d_sq, p_sq = (d**2).sum(1), (pts**2).sum(1)
    best = np.empty(len(q), np.int64)
    ratio = np.empty(len(q), np.float32)
    for s in range(0, len(q), chunk):
        qc = q[s : s + chunk]
        d2 = (qc**2).sum(1)[:, None] + d_sq[None] - 2.0 * qc @ d.T  # [c, B]
        nearest = d2.argmin(1)
        at = pts[nearest]  # [c, 3]
        g2 = (at**2).sum(1)[:, None] + p_sq[None] - 2.0 * at @ pts.T  # [c, B] squared metres
        rival = np.where(g2 < separation_m**2, np.inf, d2).min(1)
        d1 = np.sqrt(np.maximum(d2[np.arange(len(qc)), nearest], 0.0))
        r = d1 / np.maximum(np.sqrt(np.maximum(rival, 0.0)), 1e-12)
        best[s : s + chunk], ratio[s : s + chunk] = nearest, np.where(np.isfinite(rival), r, 0.0)
    return best, ratio


def match_features(ref: FeatureCloud, video: FeatureCloud, ratio: float = 0.8,
                   separation_m: float = 0.01) -> np.ndarray:  # fmt: skip
    """Index pairs [M, 2] (ref, video): mutual nearest descriptors that pass the ratio test
    against the nearest descriptor elsewhere on the object, both ways."""
    if len(ref) < 2 or len(video) < 2:
        return np.zeros((0, 2), int)
    to_vid, r_ab = distinct_nearest(ref.descriptors, video, separation_m)
    to_ref, r_ba = distinct_nearest(video.descriptors, ref, separation_m)
    a = np.arange(len(ref))
    ok = (to_ref[to_vid] == a) & (r_ab < ratio) & (r_ba[to_vid] < ratio)
    return np.stack([a[ok], to_vid[ok]], 1)


def supported_places(ref: FeatureCloud, video: FeatureCloud, pairs: np.ndarray,
                     ref_from_video: np.ndarray, tol_m: float) -> int:  # fmt: skip
    """How many places on the reference (``tol_m`` apart) hold a matched pair that the fit
    maps within ``tol_m`` of each other: a place seen in many frames counts once, so the
    counts of two fits compare like independent votes."""
    if not len(pairs):
        return 0
    t = np.asarray(ref_from_video, float)
    moved = video.points[pairs[:, 1]] @ t[:3, :3].T + t[:3, 3]
    near = ref.points[pairs[:, 0]]
    ok = np.linalg.norm(moved - near, axis=1) < tol_m
    return count_places(near[ok], tol_m)


def count_places(points: np.ndarray, radius_m: float) -> int:
    """Greedy clusters of points [N, 3]: each unclaimed point claims those within radius."""
    if not len(points):
        return 0
    tree, claimed, n = cKDTree(points), np.zeros(len(points), bool), 0
    for i in range(len(points)):
        if not claimed[i]:
            claimed[tree.query_ball_point(points[i], radius_m)] = True
            n += 1
    return n
