"""Visual hull: carve a voxel grid with object masks seen from known cameras.

Used by the masking stage (tighten masks where SfM points are sparse) and by the
neural field (the object's region and the occupancy grid's initial state).
A voxel is tested at its centre; ``dilate_px`` makes the test conservative for
voxels whose footprint is larger than a pixel.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import cv2
import numpy as np
from scipy import ndimage

from pipeline.cameras import Intrinsics
from pipeline.projection import in_image, project


@dataclass(frozen=True)
class VoxelGrid:
    """An axis-aligned grid of cubic voxels; voxel (i, j, k) has its centre at
    ``origin_m + (i + 0.5, j + 0.5, k + 0.5) * voxel_m``."""

    origin_m: np.ndarray  # [3] corner of voxel (0, 0, 0)
    voxel_m: float
    shape: tuple[int, int, int]

    @classmethod
    def from_bounds(cls, lo: np.ndarray, hi: np.ndarray, resolution: int) -> VoxelGrid:
        """Grid covering [lo, hi] with ``resolution`` voxels along the longest side."""
        lo, hi = np.asarray(lo, float), np.asarray(hi, float)
        if np.any(hi <= lo):
            raise ValueError(f"empty bounds {lo} .. {hi}")
        voxel = float(np.max(hi - lo)) / resolution
        shape = tuple(int(n) for n in np.maximum(np.ceil((hi - lo) / voxel - 1e-9), 1))
        return cls(origin_m=lo, voxel_m=voxel, shape=shape)  # type: ignore[arg-type]

    @property
    def size(self) -> int:
        return int(np.prod(self.shape))

    @property
    def upper_m(self) -> np.ndarray:  # [3]
        return self.origin_m + np.array(self.shape) * self.voxel_m

    def axes(self) -> list[np.ndarray]:
        """Centre coordinates along x, y, z."""
        return [self.origin_m[a] + (np.arange(n) + 0.5) * self.voxel_m
                for a, n in enumerate(self.shape)]  # fmt: skip

    def centers(self) -> np.ndarray:  # [N, 3], C order (x slowest)
        x, y, z = np.meshgrid(*self.axes(), indexing="ij")
        return np.stack([x, y, z], -1).reshape(-1, 3)

    def centers_of(self, idx: np.ndarray) -> np.ndarray:
        """Centres [N, 3] of the voxels with integer indices idx [N, 3]."""
        return self.origin_m + (np.asarray(idx) + 0.5) * self.voxel_m

    def index_of(self, points: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Voxel index [N, 3] of each point and whether it lies inside the grid [N]."""
        ijk = np.floor((np.asarray(points) - self.origin_m) / self.voxel_m).astype(np.int64)
        inside = np.all((ijk >= 0) & (ijk < np.array(self.shape)), axis=1)
        return ijk, inside


def carve(
    grid: VoxelGrid,
    masks: Sequence[np.ndarray],
    intrinsics: Sequence[Intrinsics],
    cam_from_world: np.ndarray,
    max_misses: int = 0,
    dilate_px: int = 0,
    min_views: int = 1,
    abstain: Sequence[np.ndarray] | None = None,
) -> np.ndarray:
    """Occupancy bool [nx, ny, nz] of the visual hull.

    masks: one bool [H, W] per view; intrinsics: one per view (or one shared);
    cam_from_world: [V, 4, 4]. A voxel survives when at least ``min_views`` views
    see it (its centre projects inside the image, in front of the camera) and at
    most ``max_misses`` of those views put it outside their (dilated) mask. A
    voxel no view sees cannot be confirmed and is removed: bound the grid by what
    the cameras see. ``max_misses`` > 0 tolerates a few bad masks. ``abstain``: per
    view, bool [H, W] pixels whose "outside the mask" does not count: a voxel that
    projects there, outside the (dilated) mask, is neither seen nor missed by that view.
    """
    n_views = len(masks)
    if n_views == 0:
        raise ValueError("carve needs at least one mask")
    if len(intrinsics) not in (1, n_views) or len(cam_from_world) != n_views:
        raise ValueError("one camera (and one intrinsics, or a shared one) per mask")
    centers = grid.centers()  # [N, 3]
    seen = np.zeros(len(centers), np.int32)
    misses = np.zeros(len(centers), np.int32)
    kernel = None
    if dilate_px > 0:
        kernel = cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (2 * dilate_px + 1,) * 2)
    for v in range(n_views):
        intr = intrinsics[v if len(intrinsics) > 1 else 0]
        mask = np.asarray(masks[v], bool)
        if mask.shape != (intr.height, intr.width):
            size = f"{intr.width}x{intr.height}"
            raise ValueError(f"mask {v} is {mask.shape[::-1]}, its camera is {size}")
        if kernel is not None:
            mask = cv2.dilate(mask.astype(np.uint8), kernel).astype(bool)
        uv, depth = project(centers, intr, cam_from_world[v])
        pix, ok = in_image(uv, depth, intr.width, intr.height)
        inside = np.zeros(len(centers), bool)
        inside[ok] = mask[pix[ok, 1], pix[ok, 0]]
        if abstain is not None:
            away = np.zeros(len(centers), bool)
            away[ok] = abstain[v][pix[ok, 1], pix[ok, 0]]
            ok &= inside | ~away
        seen += ok
        misses += ok & ~inside
    return ((seen >= min_views) & (misses <= max_misses)).reshape(grid.shape)


def largest_component(occupied: np.ndarray) -> np.ndarray:
    """The largest 26-connected component of a bool voxel grid (empty stays empty)."""
    labels, n = ndimage.label(occupied, structure=np.ones((3, 3, 3), bool))
    if n <= 1:
        return occupied.copy()
    sizes = np.bincount(labels.ravel())
    sizes[0] = 0
    return labels == int(np.argmax(sizes))


def hull_bounds(occupied: np.ndarray, grid: VoxelGrid) -> tuple[np.ndarray, np.ndarray]:
    """Axis-aligned bounds (lo [3], hi [3]) of the occupied voxels, voxel faces included."""
    idx = np.argwhere(occupied)
    if len(idx) == 0:
        raise ValueError("the visual hull is empty")
    lo = grid.origin_m + idx.min(0) * grid.voxel_m
    hi = grid.origin_m + (idx.max(0) + 1) * grid.voxel_m
    return lo, hi


def render_silhouette(
    occupied: np.ndarray, grid: VoxelGrid, intr: Intrinsics, cam_from_world: np.ndarray
) -> np.ndarray:
    """Bool [H, W]: pixels onto which an occupied voxel centre projects, closed by
    the voxel's projected size so a solid hull gives a solid silhouette."""
    centers = grid.centers()[occupied.ravel()]  # [M, 3]
    out = np.zeros((intr.height, intr.width), np.uint8)
    if len(centers) == 0:
        return out.astype(bool)
    uv, depth = project(centers, intr, cam_from_world)
    pix, ok = in_image(uv, depth, intr.width, intr.height)
    out[pix[ok, 1], pix[ok, 0]] = 1
    # A voxel covers about fx * voxel / depth pixels around its centre: dilating by
    # half of that fills the gaps between centres and reaches the voxels' faces.
    if ok.any():
        radius = int(np.ceil(0.5 * intr.fx * grid.voxel_m / max(np.median(depth[ok]), 1e-9)))
        if radius >= 1:
            disk = cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (2 * radius + 1,) * 2)
            out = cv2.dilate(out, disk)
    return out.astype(bool)
