"""Texel colours from the frames: the best unoccluded views of each texel, blended.

For every view (a frame with its camera in the mesh's world, its object mask): the
texel's surface point is projected with the camera model (distortion included,
pipeline/projection.py::project); it counts when it faces the camera (cos of the viewing
angle above ``min_cos``), lands inside the image and inside the object mask (eroded
``mask_erode_px``: silhouette pixels mix in the background), and the camera ray to it
hits the mesh first (open3d ray casting, depth test within ``visibility_tol_m``).

Its weight is ``sharpness x cos x (f / depth)^2``: the frame's relative sharpness
(variance of the Laplacian on the object, over the median frame's, at most 1) times
the area a unit of surface covers in the image, so close, frontal, sharp views win.
The ``blend_views`` heaviest views of each texel are kept while streaming through the
views (memory ~ texels x blend_views) and averaged with their weights.

Several videos (``balance_videos``): each video's best views are blended on their own,
then the videos' colours are averaged, each weighted by how many of its frames see the
texel. The object was turned over between the videos, so its faces meet the room's
light differently in each: the best views of one video alone give a face the colour
it had in that video only (the demo's upright frames lost 1.1 dB that way); the mean
over the placements is the colour closest to every frame that sees it.
"""

from __future__ import annotations

import sys
from collections.abc import Sequence
from dataclasses import dataclass

import cv2
import numpy as np
import open3d as o3d
from tqdm import tqdm

from pipeline.field.views import TrainView
from pipeline.geometry import signed_volume
from pipeline.projection import project
from pipeline.render.texels import lookup
from pipeline.texture.atlas import TexelSurface


@dataclass(frozen=True)
class FramesBakeConfig:
    blend_views: int = 3
    min_cos: float = 0.2
    mask_erode_px: int = 2
    visibility_tol_m: float = 0.001
    balance_videos: bool = True


@dataclass
class FramesBake:
    colors: np.ndarray  # [N, 3] float32 in [0, 1]; undefined where weight == 0
    weight: np.ndarray  # [N] summed weight of the blended views (0: no view saw the texel)
    n_views: np.ndarray  # [N] int, views blended (<= blend_views)
    seen_by: np.ndarray  # [N] int, views that saw the texel at all


def even_subset(items: Sequence, n: int) -> list:
    """At most ``n`` items, evenly spaced (the first and last included)."""
    if len(items) <= n:
        return list(items)
    return [items[i] for i in np.unique(np.linspace(0, len(items) - 1, n).round().astype(int))]


def frame_sharpness(image: np.ndarray, mask: np.ndarray | None) -> float:
    """Variance of the Laplacian of the grey image over the (dilated) object mask."""
    grey = cv2.cvtColor(np.asarray(image, np.uint8), cv2.COLOR_RGB2GRAY)
    lap = cv2.Laplacian(grey, cv2.CV_64F)
    if mask is not None and mask.any():
        region = cv2.dilate(mask.astype(np.uint8), np.ones((9, 9), np.uint8)) > 0
        return float(lap[region].var())
    return float(lap.var())


def camera_center(cam_from_world: np.ndarray) -> np.ndarray:
    r, t = cam_from_world[:3, :3], cam_from_world[:3, 3]
    return -r.T @ t


class Visibility:
    """Ray casting against the mesh: is a point the first hit of the camera's ray to it?"""

    def __init__(self, vertices: np.ndarray, faces: np.ndarray):
        self.scene = o3d.t.geometry.RaycastingScene()
        self.scene.add_triangles(np.asarray(vertices, np.float32), np.asarray(faces, np.uint32))

    def first_hit(self, origin: np.ndarray, points: np.ndarray, tol: float) -> np.ndarray:
        d = points - origin  # [M, 3]
        dist = np.linalg.norm(d, axis=1)
        rays = np.empty((len(points), 6), np.float32)
        rays[:, :3] = origin
        rays[:, 3:] = d / dist[:, None]
        t = self.scene.cast_rays(o3d.core.Tensor.from_numpy(rays))["t_hit"].numpy()
        return t >= dist - tol  # inf (no hit: grazing miss) counts as seen


def view_samples(
    surface: TexelSurface, view: TrainView, vis: Visibility, cfg: FramesBakeConfig,
    mask: np.ndarray | None, outward: float = 1.0,
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(texel indices [M], colours [M, 3], weights-before-sharpness [M]) this view sees."""
    cfw = np.asarray(view.cam_from_world, float)
    centre = camera_center(cfw)
    d = surface.points - centre
    dist = np.linalg.norm(d, axis=1)
    cos = -outward * np.einsum("ij,ij->i", surface.normals, d) / np.maximum(dist, 1e-12)
    idx = np.nonzero(cos > cfg.min_cos)[0]
    intr = view.intrinsics
    uv, depth = project(surface.points[idx], intr, cfw)
    ok = (depth > 0) & (uv[:, 0] >= 0) & (uv[:, 0] <= intr.width - 1)
    ok &= (uv[:, 1] >= 0) & (uv[:, 1] <= intr.height - 1)
    idx, uv, depth = idx[ok], uv[ok], depth[ok]
    if mask is not None:
        col = np.floor(uv[:, 0] + 0.5).astype(np.int64)
        row = np.floor(uv[:, 1] + 0.5).astype(np.int64)
        ok = mask[row, col]
        idx, uv, depth = idx[ok], uv[ok], depth[ok]
    ok = vis.first_hit(centre, surface.points[idx], cfg.visibility_tol_m)
    idx, uv, depth = idx[ok], uv[ok], depth[ok]
    rgb = lookup(np.ascontiguousarray(view.image), uv[:, 0], uv[:, 1]).astype(np.float32) / 255
    f = 0.5 * (intr.fx + intr.fy)
    weight = cos[idx] * (f / depth) ** 2
    return idx, rgb, weight


def bake_frames(
    surface: TexelSurface,
    vertices: np.ndarray,  # [V, 3] the mesh the texels lie on (visibility)
    faces: np.ndarray,  # [F, 3]
    views: Sequence[TrainView],
    cfg: FramesBakeConfig = FramesBakeConfig(),
    progress: bool = True,
) -> FramesBake:
    vis = Visibility(vertices, faces)
    # outward normals: face normals of a CCW mesh; flip them for an inward-wound one
    outward = 1.0 if signed_volume(vertices, faces) >= 0 else -1.0
    sharp = np.array([frame_sharpness(v.image, v.mask) for v in views])
    rel = np.clip(sharp / max(float(np.median(sharp)), 1e-12), 0.05, 1.0) if len(views) else sharp
    videos = sorted({v.video for v in views}) if cfg.balance_videos else [None]
    bar = tqdm(total=len(views), desc="texture: frames", disable=None if progress else True,
               file=sys.stderr)  # fmt: skip
    parts = []
    for video in videos:
        group = [(v, s) for v, s in zip(views, rel, strict=True) if video in (None, v.video)]
        parts.append(_best_views(surface, group, vis, cfg, outward, bar))
    bar.close()
    return combine_videos(parts)


def combine_videos(parts: list[FramesBake]) -> FramesBake:
    """Per-video bakes -> one: colours weighted by the views that saw the texel."""
    if len(parts) == 1:
        return parts[0]
    w = np.stack([np.where(p.weight > 0, p.seen_by, 0) for p in parts]).astype(np.float64)
    colors = np.einsum("vn,vnc->nc", w, np.stack([p.colors for p in parts]))
    colors /= np.maximum(w.sum(0), 1e-300)[:, None]
    return FramesBake(colors.astype(np.float32), sum(p.weight for p in parts),
                      sum(p.n_views for p in parts), sum(p.seen_by for p in parts))  # fmt: skip


def _best_views(
    surface: TexelSurface, views: list[tuple[TrainView, float]], vis: Visibility,
    cfg: FramesBakeConfig, outward: float, bar,
) -> FramesBake:  # fmt: skip
    """The ``blend_views`` heaviest views of each texel among (view, sharpness), blended."""
    n, k = len(surface.points), cfg.blend_views
    best_w = np.zeros((k, n), np.float64)
    best_c = np.zeros((k, n, 3), np.float32)
    seen = np.zeros(n, np.int64)
    kernel = np.ones((2 * cfg.mask_erode_px + 1,) * 2, np.uint8)
    for view, s in views:
        mask = view.mask
        if mask is not None and cfg.mask_erode_px:
            mask = cv2.erode(mask.astype(np.uint8), kernel) > 0
        idx, rgb, w = view_samples(surface, view, vis, cfg, mask, outward)
        w = w * s
        seen[idx] += 1
        cur = best_w[:, idx]  # [k, M]
        slot = np.argmin(cur, axis=0)
        better = w > cur[slot, np.arange(len(idx))]
        best_w[slot[better], idx[better]] = w[better]
        best_c[slot[better], idx[better]] = rgb[better]
        bar.update(1)
    wsum = best_w.sum(0)
    colors = np.einsum("kn,knc->nc", best_w, best_c) / np.maximum(wsum, 1e-300)[:, None]
    return FramesBake(colors.astype(np.float32), wsum, (best_w > 0).sum(0), seen)
