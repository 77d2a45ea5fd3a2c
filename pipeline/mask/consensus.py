"""Consensus cut of the masks' outlines: an image-based visual hull at sub-pixel resolution.

GrabCut's masks leak 1-2 px over some rows where a background blob of the object's colour
touches the outline (the demo's outline offsets from the exact masks: p99 +2.0 to +2.6
px, the HOPE soup's up to +4 px), and the fields follow their masks. The voxel hulls
(propagate.py) cannot see such leaks: their voxels are ~1.5 px and the carve dilates the
masks by a pixel. With this cut the p99 is +1.24 px on the demo, +2.0 to +2.6 on the
soup (docs/benchmarks.md, "The masks' consensus cut"). A pixel in a mask's outline band stays object
only if its ray passes through a point that the other views' masks hold, all but a few
(``max_misses``), each to within ``tol_px`` of its edge (bilinear in a signed distance
map, so the test is sub-pixel). A leak in one frame is a region beside the object; the
views that see that region beside their own outline rule it out.

The rays are sampled only inside the loose hull (its voxels grown by one), the object's
possible region, so a pixel's consensus is the object's and not something far away. The
cut only removes pixels; ``consensus_cut_reference`` is the slow, obvious version (every
sample tested against every view) that the fast path (views in turn, samples dropped as
soon as they have too many misses) must equal.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import cv2
import numpy as np
from scipy import ndimage

from pipeline.hull import VoxelGrid, hull_bounds
from pipeline.mask.propagate import carving_views, parallel_map
from pipeline.mask.region import Region
from pipeline.mask.views import View
from pipeline.projection import project_f32

REMAP_WIDTH = 4096  # cv2.remap's maps must be narrower than SHRT_MAX: sample in rows
OUT_OF_VIEW = 1e6  # signed distance outside an image: no evidence, never a miss
RAYS_PER_CHUNK = 4096


def signed_distance_px(mask: np.ndarray) -> np.ndarray:
    """float32 [H, W]: + inside, - outside; zero on the pixel edges between object and
    background pixels (+-0.5 at their centres), so bilinear samples are sub-pixel."""
    m = np.asarray(mask, bool)
    pad = ((1, 1), (1, 1))  # the image border is background for the inside distance
    d_in = cv2.distanceTransform(np.pad(m, pad).astype(np.uint8), cv2.DIST_L2,
                                 cv2.DIST_MASK_PRECISE)[1:-1, 1:-1]  # fmt: skip
    d_out = cv2.distanceTransform((~m).astype(np.uint8), cv2.DIST_L2, cv2.DIST_MASK_PRECISE)
    return np.where(m, d_in - 0.5, 0.5 - d_out).astype(np.float32)


def sample_bilinear(image: np.ndarray, uv: np.ndarray) -> np.ndarray:
    """[N] bilinear samples of a float32 [H, W] image at pixel coordinates uv [N, 2]
    (pixel centres at integers); OUT_OF_VIEW outside it."""
    n = len(uv)
    rows = max(-(-n // REMAP_WIDTH), 1)
    grid = np.full((rows * REMAP_WIDTH, 2), -1e4, np.float32)
    grid[:n] = np.clip(uv, -1e4, 1e4)
    grid = grid.reshape(rows, REMAP_WIDTH, 2)
    out = cv2.remap(image, grid[..., 0], grid[..., 1], cv2.INTER_LINEAR,
                    borderMode=cv2.BORDER_CONSTANT, borderValue=OUT_OF_VIEW)  # fmt: skip
    return out.ravel()[:n]


def outline_band(mask: np.ndarray, band_px: int) -> np.ndarray:
    """Bool [H, W]: the mask's pixels within ``band_px`` (4-neighbour steps) of its edge."""
    cross = cv2.getStructuringElement(cv2.MORPH_CROSS, (3, 3))
    inner = cv2.erode(mask.astype(np.uint8), cross, iterations=band_px,
                      borderType=cv2.BORDER_CONSTANT, borderValue=0)  # fmt: skip
    return mask & ~inner.astype(bool)


def pixel_rays(view: View, pix: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(camera centre [3], unit directions [N, 3]) in the world of pixels (col, row) [N, 2]."""
    k = view.intr
    xy = cv2.undistortPoints(pix.astype(np.float64).reshape(-1, 1, 2), k.K, k.dist).reshape(-1, 2)
    d_cam = np.concatenate([xy, np.ones((len(xy), 1))], 1)  # [N, 3]
    d = d_cam @ view.cam_from_world[:3, :3]  # world_from_cam rotation = R^T
    return view.center, d / np.linalg.norm(d, axis=1, keepdims=True)


@dataclass(frozen=True)
class SampleSpace:
    """Where rays are sampled: the region's occupied voxels grown by one, and their box."""

    grid: VoxelGrid
    grown: np.ndarray  # bool grid.shape
    lo: np.ndarray  # [3]
    hi: np.ndarray  # [3]
    step_m: float  # half a voxel (~0.75 px at the views' depth; a grazing ray stays near the
    # outline for many steps, so a 0.5 px tolerance window is not stepped over)

    @classmethod
    def of(cls, region: Region) -> SampleSpace:
        grid = region.grid
        lo, hi = hull_bounds(region.occupied, grid)
        grown = ndimage.binary_dilation(region.occupied, np.ones((3, 3, 3), bool))
        return cls(grid, grown, lo - grid.voxel_m, hi + grid.voxel_m, grid.voxel_m / 2.0)


def ray_samples(
    origin: np.ndarray, dirs: np.ndarray, space: SampleSpace
) -> tuple[np.ndarray, np.ndarray]:
    """(ray index [S], points [S, 3]): points every ``step_m`` along each ray where it is
    inside the sample space."""
    inv = 1.0 / np.where(np.abs(dirs) < 1e-12, 1e-12, dirs)
    t0, t1 = (space.lo - origin) * inv, (space.hi - origin) * inv  # [N, 3] each
    near = np.maximum(np.minimum(t0, t1).max(1), 0.0)
    far = np.maximum(t0, t1).min(1)
    step = space.step_m
    count = np.where(far > near, np.ceil((far - near) / step), 0).astype(np.int64)
    ray = np.repeat(np.arange(len(dirs)), count)
    k = np.arange(int(count.sum())) - np.repeat(np.cumsum(count) - count, count)
    pts = origin + (near[ray] + (k + 0.5) * step)[:, None] * dirs[ray]  # [S, 3]
    ijk, inside = space.grid.index_of(pts)
    inside[inside] = space.grown[tuple(ijk[inside].T)]
    return ray[inside], pts[inside].astype(np.float32)  # float32: project_f32's input


def _misses(points: np.ndarray, view: View, sdf: np.ndarray, tol_px: float) -> np.ndarray:
    """Bool [S]: the points project outside the view's mask by more than ``tol_px``."""
    uv, depth = project_f32(points, view.intr, view.cam_from_world)
    return (sample_bilinear(sdf, uv) < -tol_px) & (depth > 0)


def consistent_rays(
    ray: np.ndarray, points: np.ndarray, n_rays: int, others: list[tuple[View, np.ndarray]],
    max_misses: int, tol_px: float,
) -> np.ndarray:  # fmt: skip
    """Bool [n_rays]: some sample of the ray lies in all but ``max_misses`` of the other
    views' masks. Views in turn; a sample out of more than max_misses is dropped at once
    (most of a grazing ray's samples are, after a few views)."""
    misses = np.zeros(len(points), np.int32)
    for view, sdf in others:
        if not len(points):
            break
        misses += _misses(points, view, sdf, tol_px)
        keep = misses <= max_misses
        if np.count_nonzero(keep) < 0.8 * len(keep):  # compact when it pays
            points, ray, misses = points[keep], ray[keep], misses[keep]
    ok = np.zeros(n_rays, bool)
    ok[ray[misses <= max_misses]] = True
    return ok


def cut_view(
    i: int, views: list[View], masks: list[np.ndarray], sdfs: list[np.ndarray | None],
    space: SampleSpace, max_misses: int, tol_px: float, band_px: int,
) -> np.ndarray:  # fmt: skip
    """View i's mask without the outline-band pixels no consensus supports."""
    mask = masks[i]
    rc = np.argwhere(outline_band(mask, band_px))  # [N, 2] (row, col)
    # the nearest views first: they see the same outline, so they drop most of a grazing
    # ray's samples at once (the result does not depend on the order)
    order = np.argsort([-float(v.axis @ views[i].axis) for v in views], kind="stable")
    others = [(views[j], sdfs[j]) for j in order if j != i and sdfs[j] is not None]
    if not len(rc) or not others:
        return mask.copy()
    keep = np.zeros(len(rc), bool)
    for s in range(0, len(rc), RAYS_PER_CHUNK):
        chunk = rc[s : s + RAYS_PER_CHUNK]
        origin, dirs = pixel_rays(views[i], chunk[:, ::-1])
        ray, pts = ray_samples(origin, dirs, space)
        keep[s : s + len(chunk)] = consistent_rays(ray, pts, len(chunk), others, max_misses,
                                                   tol_px)  # fmt: skip
    out = mask.copy()
    out[rc[~keep, 0], rc[~keep, 1]] = False
    return out


def allowed_misses(n_voting: int, miss_frac: float) -> int:
    """Other voting views (all but the pixel's own) that may disagree with a point."""
    return math.floor(miss_frac * max(n_voting - 1, 0))


def consensus_cut_reference(
    views: list[View], masks: list[np.ndarray], region: Region, band_px: int,
    miss_frac: float, tol_px: float,
) -> list[np.ndarray]:  # fmt: skip
    """Slow reference of ``consensus_cut``: pixel by pixel, every sample counted against
    every other voting view in full. Both must give the same masks."""
    voting = carving_views(masks)
    space = SampleSpace.of(region)
    sdfs = [signed_distance_px(m) for m in masks]
    max_misses = allowed_misses(len(voting), miss_frac)
    out = []
    for i, (view, mask) in enumerate(zip(views, masks, strict=True)):
        cut = mask.copy()
        for r, c in np.argwhere(outline_band(mask, band_px)):
            origin, dirs = pixel_rays(view, np.array([[c, r]]))
            _, pts = ray_samples(origin, dirs, space)
            count = np.zeros(len(pts), int)
            for j in voting:
                if j != i:
                    count += _misses(pts, views[j], sdfs[j], tol_px)
            if not (count <= max_misses).any():
                cut[r, c] = False
        out.append(cut)
    return out


def consensus_cut(
    views: list[View], masks: list[np.ndarray], region: Region, band_px: int,
    miss_frac: float, tol_px: float, n_jobs: int = 1,
) -> list[np.ndarray]:  # fmt: skip
    """Every view's mask cut to what the others' masks agree on near its outline (the
    module's docstring). Only the views whose masks may carve vote (not the ones far
    smaller than the rest, propagate.carving_views); ``miss_frac`` of the other voting
    views may disagree with a point."""
    if band_px <= 0 or len(views) < 2:
        return [m.copy() for m in masks]
    voting = set(carving_views(masks))
    sdfs = [signed_distance_px(m) if j in voting else None for j, m in enumerate(masks)]
    max_misses = allowed_misses(len(voting), miss_frac)
    space = SampleSpace.of(region)

    def work(i: int, _view: View) -> np.ndarray:
        return cut_view(i, views, masks, sdfs, space, max_misses, tol_px, band_px)

    return parallel_map(work, views, n_jobs, "mask: consensus cut")
