"""The object's 3D region: a voxel grid (pipeline.hull) with an occupancy, plus the 3D points
known to be on the object, and the table plane when the board gave one."""

from __future__ import annotations

from dataclasses import dataclass, field

import cv2
import numpy as np
from scipy import ndimage
from scipy.spatial import ConvexHull, QhullError

from pipeline.hull import VoxelGrid, hull_bounds
from pipeline.mask.refine import fill_holes
from pipeline.mask.views import View, disc, project

VOXEL_PX = 1.5  # voxel side in pixels, at the views' median depth
FIRST_VOXEL_PX = 5.0  # the first region only needs to be roughly right (and is carved
# from noisy not-table masks: coarse voxels keep that cheap)


@dataclass
class Region:
    grid: VoxelGrid
    occupied: np.ndarray  # bool grid.shape
    points: np.ndarray  # [N, 3] world points on the object (may be empty)
    table: bool = False  # world z = 0 is the table the object stands on
    # [K, 3] centres of the occupied voxels only photo-consistent abstentions kept
    # (pipeline.mask.abstain); empty unless the last carve had them
    saved: np.ndarray = field(default_factory=lambda: np.zeros((0, 3)))
    _shell: np.ndarray | None = field(default=None, repr=False)  # [M, 3] cache

    def shell_points(self) -> np.ndarray:
        """[M, 3] centres of the occupied voxels on the surface (computed once)."""
        if self._shell is None:
            idx = np.argwhere(shell(self.occupied))  # [M, 3]
            self._shell = self.grid.centers_of(idx)
        return self._shell

    def silhouette(self, view: View) -> np.ndarray:
        """Bool [H, W] projection of the occupied voxels into a view, holes filled."""
        return splat_voxels(self.shell_points(), self.grid.voxel_m, view)

    def base_silhouette(self, view: View, height_m: float) -> np.ndarray:
        """Bool [H, W] projection of the occupied voxels lower than ``height_m``."""
        pts = self.shell_points()
        low = pts[pts[:, 2] < self.grid.origin_m[2] + height_m]
        if len(low) == 0:
            return np.zeros(view.shape, bool)
        # the cut face of the slab is not on the shell: fill the slab's outline
        return splat_voxels(low, self.grid.voxel_m, view)

    def with_occupied(self, occupied: np.ndarray, saved: np.ndarray | None = None) -> Region:
        return Region(self.grid, occupied, self.points, self.table,
                      np.zeros((0, 3)) if saved is None else saved)  # fmt: skip


def splat_voxels(centers: np.ndarray, voxel_m: float, view: View) -> np.ndarray:
    """Bool [H, W]: pixels the voxel centres [M, 3] project to, closed by the voxels'
    projected half size (as pipeline.hull.render_silhouette), holes filled. Splatting the
    shell gives the solid's silhouette: every line of sight through it crosses the shell
    (tests/test_mask_carve.py compares with render_silhouette of the solid)."""
    out = np.zeros(view.shape, np.uint8)
    if len(centers) == 0:
        return out.astype(bool)
    uv, depth = project(centers, view.intr, view.cam_from_world)
    h, w = view.shape
    col = np.floor(uv[:, 0] + 0.5).astype(np.int64)
    row = np.floor(uv[:, 1] + 0.5).astype(np.int64)
    ok = (depth > 0) & (col >= 0) & (col < w) & (row >= 0) & (row < h)
    out[row[ok], col[ok]] = 1
    if ok.any():
        radius = int(np.ceil(0.5 * view.intr.fx * voxel_m / max(np.median(depth[ok]), 1e-9)))
        if radius >= 1:
            out = cv2.dilate(out, disc(radius))
    return fill_holes(out.astype(bool))


def shell(occupied: np.ndarray) -> np.ndarray:
    """The occupied voxels with an empty 6-neighbour: same silhouette, far fewer to project."""
    inner = ndimage.binary_erosion(occupied, border_value=0)
    return occupied & ~inner


def convex_occupancy(grid: VoxelGrid, points: np.ndarray, margin_m: float) -> np.ndarray:
    """Bool grid.shape: voxel centres within ``margin_m`` of the convex hull of the points
    (its faces pushed out by the margin). Degenerate point sets (flat, < 4) are joggled."""
    pts = np.asarray(points, float)
    centers = grid.centers()  # [N, 3]
    try:
        hull = ConvexHull(pts) if len(pts) >= 4 else None
    except QhullError:
        hull = None
    if hull is None:
        try:
            hull = ConvexHull(pts + np.random.default_rng(0).normal(0, 1e-6, pts.shape),
                              qhull_options="QJ")  # fmt: skip
        except (QhullError, ValueError):
            lo, hi = pts.min(0) - margin_m, pts.max(0) + margin_m  # a box, then
            return np.all((centers >= lo) & (centers <= hi), axis=1).reshape(grid.shape)
    eq = hull.equations  # [F, 4]: unit normal . x + offset <= 0 inside
    inside = np.ones(len(centers), bool)
    for f in eq:  # chunked by face: [N] per face instead of an [N, F] matrix
        inside &= centers @ f[:3] + f[3] <= margin_m
    return inside.reshape(grid.shape)


def grid_around(
    lo: np.ndarray,
    hi: np.ndarray,
    max_voxels: int,
    floor: bool,
    views: list[View] | None = None,
    voxel_px: float = VOXEL_PX,
) -> VoxelGrid:
    """A voxel grid over [lo, hi]; with ``floor`` the grid starts at the table (z = 0).
    Voxels are sized to cover ``voxel_px`` pixels in the views (finer is wasted, coarser
    blurs the silhouettes), at most ``max_voxels`` along the longest side."""
    lo, hi = np.array(lo, float), np.array(hi, float)
    if floor:
        lo[2] = 0.0
        hi[2] = max(hi[2], 1e-3)
    resolution = max_voxels
    if views:
        mid = 0.5 * (lo + hi)
        depth = np.median([(mid - v.center) @ v.axis for v in views])
        fx = np.median([v.intr.fx for v in views])
        if depth > 0:
            voxel = voxel_px * depth / fx
            resolution = int(np.clip(np.ceil(np.max(hi - lo) / voxel), 16, max_voxels))
    return VoxelGrid.from_bounds(lo, hi, resolution)


def with_footprint(points: np.ndarray) -> np.ndarray:
    """Points plus their feet on the table (z = 0): the object stands on it, so its region
    reaches down to the table under every point seen on it."""
    feet = np.asarray(points, float).copy()
    feet[:, 2] = 0.0
    return np.concatenate([points, feet])


def stand_on_table(occupied: np.ndarray, grid: VoxelGrid, fill_m: float = 0.003) -> np.ndarray:
    """Columns whose lowest occupied voxel is within ``fill_m`` of the table are filled down
    to it: the object stands on the table, and its lowest millimetres are the ones the
    table cue (no parallax there) and the masks (table colours alike) may have cut.
    The masks' hulls fill only a few millimetres: under an object that lies on its side
    (a banana, 38 mm tall) a 10 mm fill made a skirt of table round its foot that every
    mask then kept. The first region (geometric.py) fills more."""
    nz = grid.shape[2]
    k = min(nz, int(np.ceil(fill_m / grid.voxel_m)))
    any_low = occupied[:, :, :k].any(axis=2)
    lowest = np.argmax(occupied[:, :, :k], axis=2)  # first occupied index (where any)
    fill = any_low[..., None] & (np.arange(nz)[None, None, :] < lowest[..., None])
    return occupied | fill


def regrid(
    region: Region, max_voxels: int, views: list[View] | None = None, pad_frac: float = 0.1
) -> Region:
    """The region in a grid fitted to its occupied voxels (padded by ``pad_frac`` of their
    extent and 2 old voxels, so masks may still grow, but not past the old grid), sized
    by grid_around; occupancy resampled at the new voxel centres."""
    old = region.grid
    lo, hi = hull_bounds(region.occupied, old)
    pad = pad_frac * float(np.max(hi - lo)) + 2 * old.voxel_m
    lo = np.maximum(lo - pad, old.origin_m)
    hi = np.minimum(hi + pad, old.upper_m)
    grid = grid_around(lo, hi, max_voxels, floor=region.table, views=views)
    # separable: the old index of each new centre, axis by axis (no [N, 3] centres)
    index, valid = [], []
    for a, centres in enumerate(grid.axes()):
        i = np.floor((centres - old.origin_m[a]) / old.voxel_m).astype(np.int64)
        valid.append((i >= 0) & (i < old.shape[a]))
        index.append(np.clip(i, 0, old.shape[a] - 1))
    vx, vy, vz = valid
    occ = region.occupied[np.ix_(*index)] & (vx[:, None, None] & vy[None, :, None]
                                            & vz[None, None, :])  # fmt: skip
    return Region(grid, occ, region.points, region.table)
