"""Method `box`: the user's box around the object in one frame (the paper's prompt).

GrabCut in the box gives that frame's mask; its viewing frustum, cut to a depth range,
is the first 3D region. The depth range comes from the SfM points seen inside the mask
when there are some, else from where the cameras look (the object is what a capture
circles). The other frames then follow as in the geometric method: project, GrabCut,
carve, repeat. No board is needed: without one the table cue is off, and the region is
in whatever frame and units the cameras are.
"""

from __future__ import annotations

import numpy as np

from pipeline.carve import carve_coarse_to_fine
from pipeline.errors import InputError
from pipeline.mask.geometric import ScenePoints, candidate_points, clusters
from pipeline.mask.plane import TableCue
from pipeline.mask.propagate import Refined, refine
from pipeline.mask.refine import Seeds, clean, grabcut, seeds_from_projection, trimap
from pipeline.mask.region import FIRST_VOXEL_PX, Region, grid_around
from pipeline.mask.views import View, dilate, erode, project, scene_centre, splat
from pipeline.params import MaskParams
from pipeline.projection import normalized_coords

DEPTH_HALF_RANGE = 3.0  # without points: +-3 object radii around the guessed depth
BOX_SLACK_PX = 2


def rect_mask(shape: tuple[int, int], box_px: tuple[int, int, int, int]) -> np.ndarray:
    """Bool [H, W] of the box (inclusive corners, clipped to the image)."""
    h, w = shape
    x0, y0, x1, y1 = box_px
    out = np.zeros(shape, bool)
    out[max(y0, 0):min(y1 + 1, h), max(x0, 0):min(x1 + 1, w)] = True
    return out


def mask_in_box(view: View, box_px: tuple[int, int, int, int], iters: int) -> np.ndarray:
    """GrabCut of the object in the box (everything outside it is background)."""
    rect = rect_mask(view.shape, box_px)
    if not rect.any():
        raise InputError(f"mask box {list(box_px)} lies outside frame {view.name} "
                         f"({view.shape[1]}x{view.shape[0]} px)")  # fmt: skip
    inner = erode(rect, max(2, min(rect.sum(0).max(), rect.sum(1).max()) // 8))
    seeds = Seeds(possible=rect, probable=rect, sure=np.zeros_like(rect))
    gc = trimap(seeds)
    mask = clean(grabcut(view.image, gc, iters), keep=inner)
    if not mask.any():
        raise InputError(f"GrabCut found nothing in the box {list(box_px)} of {view.name}: "
                         "draw the box tightly around the object")  # fmt: skip
    return mask


def ray(view: View, u: float, v: float) -> np.ndarray:
    """Unit direction [3] (world) of the ray through pixel (u, v)."""
    xy = normalized_coords(view.intr, np.array([u]), np.array([v]))[0]
    d = view.cam_from_world[:3, :3].T @ np.array([xy[0], xy[1], 1.0])
    return d / np.linalg.norm(d)


def depth_range(
    views: list[View], b: int, mask_b: np.ndarray, points: np.ndarray | None
) -> tuple[float, float]:
    """(near, far) depth of the object along view b's axis."""
    view = views[b]
    if points is not None and len(points):
        depth = (points - view.center) @ view.axis
        lo, hi = np.percentile(depth, [2, 98])
        pad = 0.5 * (hi - lo) + 0.05 * float(np.median(depth))
        return max(lo - pad, 1e-3 * hi), hi + pad
    ys, xs = np.nonzero(mask_b)
    d = ray(view, float(xs.mean()), float(ys.mean()))
    c = scene_centre(views)
    t = float((c - view.center) @ d)
    if t <= 0:
        raise InputError(
            f"the cameras do not look at the box drawn in {view.name} (the point they look "
            "at is behind that camera): check the box's frame name and the cameras"
        )
    depth = t * float(d @ view.axis)
    radius = 0.5 * max(np.ptp(xs), np.ptp(ys)) * depth / view.intr.fx
    return max(depth - DEPTH_HALF_RANGE * radius, 0.05 * depth), depth + DEPTH_HALF_RANGE * radius


def frustum_region(
    views: list[View], b: int, mask_b: np.ndarray, near: float, far: float, p: MaskParams,
    table: bool, points: np.ndarray,
) -> Region:  # fmt: skip
    """Voxels seen inside view b's mask (a little dilated) between the two depths."""
    view = views[b]
    ys, xs = np.nonzero(mask_b)
    corners = []
    for u in (xs.min() - 2, xs.max() + 2):
        for v in (ys.min() - 2, ys.max() + 2):
            d = ray(view, float(u), float(v))
            for depth in (near, far):
                corners.append(view.center + d * depth / float(d @ view.axis))
    corners = np.array(corners)
    grid = grid_around(corners.min(0), corners.max(0), p.voxels, floor=table, views=views,
                       voxel_px=FIRST_VOXEL_PX)
    seen = carve_coarse_to_fine(grid, [dilate(mask_b, BOX_SLACK_PX)], [view.intr],
                                view.cam_from_world[None])  # fmt: skip
    # depth along view b's axis is linear in x, y, z: summed per axis, no [N, 3] centres
    x, y, z = grid.axes()
    a, c = view.axis, view.center
    depth = ((x - c[0]) * a[0])[:, None, None] + ((y - c[1]) * a[1])[None, :, None] + (
        (z - c[2]) * a[2])[None, None, :]  # fmt: skip
    return Region(grid, seen & (depth >= near) & (depth <= far), points, table)


def object_points_in_mask(
    points: ScenePoints, view: View, mask_b: np.ndarray, p: MaskParams, table: bool
) -> np.ndarray:
    """[M, 3] SfM points seen inside view b's mask: its biggest depth cluster (DBSCAN,
    neighbour distance relative to the object's size: no metric scale is needed)."""
    xyz = points.xyz
    if table:  # metric board frame: the geometric method's filters apply
        xyz = candidate_points(points, view.center, p.model_copy(update={"max_radius_m": 1e9}))
    elif len(xyz):
        good = (points.error_px <= p.max_point_error_px) & (
            points.track_length >= p.min_track_length)  # fmt: skip
        xyz = xyz[good]
    if len(xyz) == 0:
        return xyz
    uv, depth = project(xyz, view.intr, view.cam_from_world)
    col = np.floor(uv[:, 0] + 0.5).astype(np.int64)
    row = np.floor(uv[:, 1] + 0.5).astype(np.int64)
    h, w = view.shape
    ok = (depth > 0) & (col >= 0) & (col < w) & (row >= 0) & (row < h)
    ok[ok] = erode(mask_b, 2)[row[ok], col[ok]]
    seen = xyz[ok]
    if len(seen) < p.cluster_min_points:
        return np.zeros((0, 3))
    ys, xs = np.nonzero(mask_b)
    size = max(np.ptp(xs), np.ptp(ys)) * float(np.median(depth[ok])) / view.intr.fx
    found = clusters(seen, 0.15 * size, p.cluster_min_points)
    return found[0] if found else np.zeros((0, 3))


def segment_box(
    views: list[View],
    frame: str,
    box_px: tuple[int, int, int, int],
    p: MaskParams,
    points: ScenePoints | None = None,
    table: bool = False,
    cue: TableCue | None = None,
) -> Refined:
    """Masks of every view from a box in the named frame."""
    names = [v.name for v in views]
    if frame not in names:
        raise InputError(
            f"the mask box's frame {frame!r} is not one of the video's {len(names)} registered "
            f"frames ({names[0]} ... {names[-1]}): set videos.<id>.mask_box.frame to one of them"
        )
    b = names.index(frame)
    mask_b = mask_in_box(views[b], box_px, p.grabcut_iters)
    obj = object_points_in_mask(points, views[b], mask_b, p, table) if points else None
    near, far = depth_range(views, b, mask_b, obj)
    region = frustum_region(views, b, mask_b, near, far, p, table,
                            obj if obj is not None else np.zeros((0, 3)))  # fmt: skip
    allowed = {b: dilate(rect_mask(views[b].shape, box_px), BOX_SLACK_PX)}

    def first_seeds(i: int, sil: np.ndarray) -> Seeds:
        if i == b:
            return seeds_from_projection(mask_b, p.band_px, sure_erode_px=p.fg_erode_px)
        sure = splat(region.points, views[i], 1) if len(region.points) else None
        return seeds_from_projection(sil, p.band_px, sure=sure)

    extra = 0 if region.points.size else 1  # a frustum alone is loose: one more round
    return refine(views, region, p, first_seeds=first_seeds, allowed=allowed, cue=cue,
                  extra_rounds=extra)  # fmt: skip
