"""Validation of a registration: silhouettes of one video's mesh in the other's cameras
against that video's masks (IoU), and colour agreement of the overlapping surfaces."""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np
import open3d as o3d
from scipy.spatial import cKDTree

from pipeline.cameras import Intrinsics
from pipeline.projection import in_image, normalized_coords, project
from pipeline.register.cloud import PartialMesh

TABLE_TOL_M = 0.001  # hits this far under a view's table still count (its plane's error)


@dataclass
class ViewSet:
    """A few frames of one video, downscaled: cameras in its board frame and usable masks."""

    intrinsics: list[Intrinsics]  # one per view
    cam_from_world: np.ndarray  # [N, 4, 4]
    masks: list[np.ndarray]  # bool [h, w] per view
    images: list[np.ndarray] | None = None  # float32 [h, w] luminance in [0, 1] per view
    board_frame: bool = True  # its world has the table at z = 0, hiding what lies below

    @classmethod
    def build(cls, intrinsics: list[Intrinsics], cam_from_world: np.ndarray,
              masks: list[np.ndarray], n_views: int, max_side_px: int,
              images: list[np.ndarray] | None = None,
              board_frame: bool = True) -> ViewSet:  # fmt: skip
        """Every k-th of the views (``n_views`` evenly spread), masks (and grey ``images``,
        uint8 [H, W] or [H, W, 3] RGB) and cameras resized so the long side is at most
        ``max_side_px`` (area resampling, masks then > 0.5)."""
        pick = np.unique(np.linspace(0, len(masks) - 1, min(n_views, len(masks))).round())
        intr_out, masks_out, images_out = [], [], []
        for i in pick.astype(int):
            k = intrinsics[i]
            f = min(1.0, max_side_px / max(k.width, k.height))
            ks = k.scaled(f) if f < 1 else k
            m = np.asarray(masks[i], np.float32)
            if f < 1:
                m = cv2.resize(m, (ks.width, ks.height), interpolation=cv2.INTER_AREA)
            intr_out.append(ks)
            masks_out.append(m > 0.5)
            if images is not None:
                g = np.asarray(images[i])
                g = cv2.cvtColor(g, cv2.COLOR_RGB2GRAY) if g.ndim == 3 else g
                g = g.astype(np.float32) / 255.0
                if f < 1:
                    g = cv2.resize(g, (ks.width, ks.height), interpolation=cv2.INTER_AREA)
                images_out.append(g)
        return cls(intr_out, np.asarray(cam_from_world, float)[pick.astype(int)], masks_out,
                   images_out if images is not None else None, board_frame)  # fmt: skip


LUMA = np.array([0.299, 0.587, 0.114])  # Rec. 601 luminance of RGB
HIGH_PASS_K = 24  # neighbours of the photo-consistency's local mean (~4 mm on a 1.5 mm cloud)


class Silhouettes:
    """Ray-cast silhouettes of one mesh (open3d RaycastingScene), reused for every hypothesis."""

    def __init__(self, mesh: PartialMesh):
        self.scene = o3d.t.geometry.RaycastingScene()
        self.scene.add_triangles(
            o3d.core.Tensor(np.asarray(mesh.vertices, np.float32)),
            o3d.core.Tensor(np.asarray(mesh.faces, np.uint32)),
        )
        self._dirs: dict[Intrinsics, np.ndarray] = {}

    def _cam_dirs(self, k: Intrinsics) -> np.ndarray:  # [h*w, 3] camera-frame directions
        if k not in self._dirs:
            v, u = np.mgrid[0 : k.height, 0 : k.width].astype(np.float64)
            xy = normalized_coords(k, u, v).reshape(-1, 2)  # pixel centres (OpenCV)
            self._dirs[k] = np.concatenate([xy, np.ones((len(xy), 1))], 1)
        return self._dirs[k]

    def render(self, intr: Intrinsics, cam_from_mesh: np.ndarray,
               world_from_mesh: np.ndarray | None = None) -> np.ndarray:  # fmt: skip
        """bool [h, w]: pixels whose ray hits the mesh.

        With ``world_from_mesh`` (the viewing video's board frame: its table is z = 0, the
        camera above it), a first hit below the table does not count: the table hides it.
        A partial mesh is closed over what its own video never saw: a bulge over the face
        that stands on the other video's table (17 mm over a milk carton's bottom in one
        quick run). Seen from that video, the bulge lies under the table."""
        mesh_from_cam = np.linalg.inv(cam_from_mesh)
        d = self._cam_dirs(intr) @ mesh_from_cam[:3, :3].T  # [P, 3]
        o = np.broadcast_to(mesh_from_cam[:3, 3], d.shape)
        rays = o3d.core.Tensor(np.concatenate([o, d], 1).astype(np.float32))
        t = self.scene.cast_rays(rays)["t_hit"].numpy()  # [P], inf: no hit
        hit = np.isfinite(t)
        if world_from_mesh is not None:
            w = np.asarray(world_from_mesh, float)[2]  # world z of a mesh point: w[:3] . p + w[3]
            idx = np.flatnonzero(hit)
            z = (o[idx] + t[idx, None] * d[idx]) @ w[:3] + w[3]
            hit[idx[z < -TABLE_TOL_M]] = False
        return hit.reshape(intr.height, intr.width)


def iou(a: np.ndarray, b: np.ndarray) -> float:
    union = np.count_nonzero(a | b)
    return float(np.count_nonzero(a & b) / union) if union else 0.0


def silhouette_ious(sil: Silhouettes, views: ViewSet, views_from_mesh: np.ndarray) -> np.ndarray:
    """IoU [N] of the mesh rendered in each view (mesh frame -> views' world by the 4x4)."""
    hides = views_from_mesh if views.board_frame else None  # no board: no table to hide behind
    return np.array([
        iou(sil.render(k, c @ views_from_mesh, hides), m)
        for k, c, m in zip(views.intrinsics, views.cam_from_world, views.masks, strict=True)
    ])  # fmt: skip


def color_agreement(
    video_pts: np.ndarray, video_rgb: np.ndarray | None,
    ref_pts: np.ndarray, ref_rgb: np.ndarray | None, distance_m: float,
) -> float | None:
    """Pearson correlation of the luminance of overlapping points (video points already in the
    reference frame, pairs closer than ``distance_m``): 1 = same pattern, ~0 = unrelated.
    Invariant to the two videos' exposure (gain and offset). None without colours/overlap."""
    if video_rgb is None or ref_rgb is None or len(video_rgb) == 0 or len(ref_rgb) == 0:
        return None
    dist, idx = cKDTree(ref_pts).query(video_pts, distance_upper_bound=distance_m)
    ok = np.isfinite(dist)
    if ok.sum() < 20:
        return None
    a, b = video_rgb[ok] @ LUMA, ref_rgb[idx[ok]] @ LUMA
    if a.std() < 1e-6 or b.std() < 1e-6:
        return None  # uniform colour: nothing to compare
    return float(np.corrcoef(a, b)[0, 1])


def seen_luminance(
    sil: Silhouettes, points: np.ndarray, normals: np.ndarray, views: ViewSet,
    views_from_mesh: np.ndarray, offset_m: float,
) -> tuple[np.ndarray, np.ndarray]:
    """Mean image luminance [N] of mesh points [N, 3] (outward normals [N, 3], mesh frame)
    over the views that see them (in the image and the mask, facing the camera, not
    occluded by the mesh), and how many views do [N]."""
    total, count = np.zeros(len(points)), np.zeros(len(points), int)
    lifted = points + offset_m * normals  # off the surface, so it does not hide itself
    for k, cfw, mask, img in zip(views.intrinsics, views.cam_from_world, views.masks,
                                 views.images or [], strict=False):  # fmt: skip
        cam_from_mesh = cfw @ views_from_mesh
        uv, depth = project(lifted, k, cam_from_mesh)
        pix, ok = in_image(uv, depth, k.width, k.height)  # [N, 2] (col, row), [N]
        col, row = pix[:, 0], pix[:, 1]
        eye = np.linalg.inv(cam_from_mesh)[:3, 3]
        ok &= np.einsum("ij,ij->i", eye - lifted, normals) > 0
        idx = np.flatnonzero(ok)
        idx = idx[mask[row[idx], col[idx]]]
        if not len(idx):
            continue
        d = lifted[idx] - eye  # t = 1 at the point
        rays = np.concatenate([np.broadcast_to(eye, d.shape), d], 1).astype(np.float32)
        t = sil.scene.cast_rays(o3d.core.Tensor(rays))["t_hit"].numpy()
        idx = idx[t >= 1.0 - 1e-4]
        total[idx] += img[row[idx], col[idx]]
        count[idx] += 1
    return total / np.maximum(count, 1), count


def photo_consistency(
    sil_ref: Silhouettes, points: np.ndarray, normals: np.ndarray,
    ref_views: ViewSet, video_views: ViewSet, ref_from_video: np.ndarray, offset_m: float,
) -> float | None:
    """Pearson correlation between what the reference's frames and the other video's frames
    show at the same points of the reference mesh [N, 3] (normals [N, 3]), the other
    video's cameras placed by ``ref_from_video``: the frames' own texture, sharp where the
    partial meshes' colours are blurry, so a symmetric shape turned the wrong way scores ~0.
    Invariant to exposure (gain and offset). None without images or common points."""
    if not ref_views.images or not video_views.images:
        return None
    a, na = seen_luminance(sil_ref, points, normals, ref_views, np.eye(4), offset_m)
    b, nb = seen_luminance(sil_ref, points, normals, video_views,
                           np.linalg.inv(ref_from_video), offset_m)  # fmt: skip
    both = np.flatnonzero((na > 0) & (nb > 0))
    if len(both) < 50:
        return None
    a, b = high_pass(points[both], a[both]), high_pass(points[both], b[both])
    if a.std() < 1e-6 or b.std() < 1e-6:
        return None
    return float(np.corrcoef(a, b)[0, 1])


def high_pass(points: np.ndarray, values: np.ndarray, k: int = HIGH_PASS_K) -> np.ndarray:
    """values [N] minus their mean over each point's k nearest neighbours: the print, not
    the shading (each video lights the object from another side, the flipped one upside
    down) nor the exposure."""
    _, idx = cKDTree(points).query(points, k=min(k, len(points)))
    return values - values[idx].mean(1)


def pair_ious(sil_ref: Silhouettes, sil_vid: Silhouettes, ref_views: ViewSet,
              video_views: ViewSet, ref_from_video: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Silhouette IoUs of the reference mesh in the video's frames [Nv] and of the video's
    mesh in the reference's frames [Nr]."""
    a = silhouette_ious(sil_ref, video_views, np.linalg.inv(ref_from_video))
    return a, silhouette_ious(sil_vid, ref_views, ref_from_video)


def mean_iou(sil_ref: Silhouettes, sil_vid: Silhouettes, ref_views: ViewSet,
             video_views: ViewSet, ref_from_video: np.ndarray) -> float:
    """Mean silhouette IoU of both meshes in the other video's frames."""
    return float(np.concatenate(pair_ious(sil_ref, sil_vid, ref_views, video_views,
                                          ref_from_video)).mean())  # fmt: skip


def refine_translation(
    sil_ref: Silhouettes, sil_vid: Silhouettes, ref_views: ViewSet, video_views: ViewSet,
    ref_from_video: np.ndarray, steps_m: tuple[float, ...] = (0.002, 0.001, 0.0005),
    max_rounds: int = 6,
) -> tuple[np.ndarray, float]:
    """``ref_from_video`` shifted (reference-frame x, y, z; coordinate ascent, coarse to
    fine) to the best mean silhouette IoU, and that IoU. The masks are exact where the
    partial meshes are not: a field that bulges a few mm at its top misplaces ICP and
    the table contact by as much, the silhouettes of both meshes in both videos do not."""
    t = np.array(ref_from_video, float)
    best = mean_iou(sil_ref, sil_vid, ref_views, video_views, t)
    for step in steps_m:
        for _ in range(max_rounds):
            moved = False
            for axis in range(3):
                for sign in (1.0, -1.0):
                    cand = t.copy()
                    cand[axis, 3] += sign * step
                    score = mean_iou(sil_ref, sil_vid, ref_views, video_views, cand)
                    if score > best + 1e-6:
                        t, best, moved = cand, score, True
                        break
            if not moved:
                break
    return t, best
