"""Method `geometric`: the object is the cluster of SfM points standing on the table.

The marker stage puts the SfM model in the board frame (metres, table z = 0), so the
points above the table are the object's (plus noise). DBSCAN (open3d) groups them; the
object is the biggest cluster near the point the cameras look at. SfM points are sparse
on an object (tens), so they only say where it is: the first 3D region is what the table
cue (plane.py) says is not table around them in every view, down to the table; without
the cue, their convex hull extended down to the table and grown by a margin.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import open3d as o3d
from scipy import ndimage

from pipeline.carve import carve_coarse_to_fine
from pipeline.errors import InputError
from pipeline.hull import VoxelGrid
from pipeline.mask.plane import TableCue
from pipeline.mask.propagate import min_views, parallel_map
from pipeline.mask.region import (
    FIRST_VOXEL_PX,
    Region,
    convex_occupancy,
    grid_around,
    stand_on_table,
    with_footprint,
)
from pipeline.mask.views import View
from pipeline.params import MaskParams
from pipeline.projection import project

RISE = 3  # an object's cluster rises this many min_height_m above the table ...
FLAT_SHARE = 0.5  # ... or, flat, holds this share of the points above it (noise is scattered)
FLAT_MIN_POINTS = 30  # ... and this many: a thin object's textured top, not a noise clump
GROW_ROUNDS = 3  # the first region's box grows at most this often ...
GROW_FRAC = 0.5  # ... by this share of its size, on each side the region touches
# The first region's carve (the plain table cue) loses the object's lowest centimetre
# (too little parallax there): fill that much under it. The masks' hulls fill less
# (region.stand_on_table).
FIRST_FILL_M = 0.01

NO_POINTS_HINT = (
    "draw the object's box in one frame (`neuralmeshing select-box <video>`, or set "
    "videos.<id>.mask_box by hand) and set mask.method: box"
)


@dataclass
class ScenePoints:
    """SfM points in the world frame with their quality."""

    xyz: np.ndarray  # [N, 3]
    error_px: np.ndarray  # [N] mean reprojection error
    track_length: np.ndarray  # [N] images that see the point

    @classmethod
    def empty(cls) -> ScenePoints:
        return cls(np.zeros((0, 3)), np.zeros(0), np.zeros(0, int))


def candidate_points(points: ScenePoints, centre: np.ndarray, p: MaskParams) -> np.ndarray:
    """[M, 3] reliable points above the table within ``max_radius_m`` of the centre."""
    xyz = points.xyz
    radial = np.linalg.norm(xyz[:, :2] - centre[:2], axis=1)
    keep = (
        np.all(np.isfinite(xyz), axis=1)
        & (points.error_px <= p.max_point_error_px)
        & (points.track_length >= p.min_track_length)
        & (xyz[:, 2] > p.min_height_m)
        & (radial <= p.max_radius_m)
    )
    return xyz[keep]


def clusters(points: np.ndarray, eps_m: float, min_points: int) -> list[np.ndarray]:
    """DBSCAN clusters (open3d) of the points, biggest first; noise dropped."""
    if len(points) < min_points:
        return []
    cloud = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(points))
    labels = np.asarray(cloud.cluster_dbscan(eps=eps_m, min_points=min_points))
    found = [points[labels == k] for k in range(labels.max() + 1)]
    return sorted(found, key=len, reverse=True)


def pick_object(
    found: list[np.ndarray], centre: np.ndarray, p: MaskParams, n_candidates: int
) -> np.ndarray | None:
    """The cluster nearest the scene centre (horizontally) among the substantial ones: at
    least a quarter of the biggest, and rising RISE x min_height_m above the table. Flat
    clusters just above it are table noise (e.g. on the board's repetitive pattern), unless
    one holds FLAT_SHARE of the ``n_candidates`` points and FLAT_MIN_POINTS: a thin
    object's top face."""
    flat_min = max(FLAT_SHARE * n_candidates, FLAT_MIN_POINTS)
    standing = [c for c in found if c[:, 2].max() >= RISE * p.min_height_m or len(c) >= flat_min]
    if not standing:
        return None
    biggest = max(len(c) for c in standing)
    big = [c for c in standing if len(c) >= max(p.cluster_min_points, biggest / 4)]
    dist = [np.linalg.norm(np.median(c[:, :2], 0) - centre[:2]) for c in big]
    return big[int(np.argmin(dist))]


def object_points(points: ScenePoints, centre: np.ndarray, p: MaskParams) -> np.ndarray:
    """[M, 3] SfM points on the object; InputError when nothing stands on the table."""
    cand = candidate_points(points, centre, p)
    found = clusters(cand, p.cluster_eps_m, p.cluster_min_points)
    obj = pick_object(found, centre, p, len(cand)) if found else None
    if obj is None:
        raise InputError(
            f"no cluster of SfM points stands above the table plane ({len(cand)} points higher "
            f"than mask.min_height_m = {p.min_height_m} m within mask.max_radius_m = "
            f"{p.max_radius_m} m of the scene centre, of {len(points.xyz)}; a cluster needs "
            f"mask.cluster_min_points = {p.cluster_min_points} rising {RISE} x min_height_m, or "
            f"holding {FLAT_SHARE:.0%} of those points and {FLAT_MIN_POINTS}): "
            f"is the object textured and in view? Otherwise {NO_POINTS_HINT}"
        )
    return obj


def object_box(obj: np.ndarray, p: MaskParams) -> tuple[np.ndarray, np.ndarray]:
    """(lo, hi) [3] around the object points, padded by ``search_margin_m`` plus 20 % of
    their extent: SfM finds few points on an object (a soup can: 5-20), on its textured
    parts only; the object may reach that far past them."""
    pts = with_footprint(obj)
    lo, hi = pts.min(0), pts.max(0)
    pad = p.search_margin_m + 0.2 * float(np.max(hi - lo))
    return lo - pad, hi + pad


def object_grid(box: tuple[np.ndarray, np.ndarray], p: MaskParams, views: list[View]):
    """Voxel grid from the table up over ``box``."""
    return grid_around(box[0], box[1], p.voxels, floor=True, views=views,
                       voxel_px=FIRST_VOXEL_PX)


def touching_sides(occ: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(low, high) bool [3]: does the occupancy reach the grid's low / high face on each
    axis (the low z face is the table: never)."""
    low = np.array([occ.take(0, axis=a).any() for a in range(3)])
    high = np.array([occ.take(-1, axis=a).any() for a in range(3)])
    low[2] = False
    return low, high


def geometric_region(
    obj: np.ndarray, views: list[View], p: MaskParams, cue: TableCue | None = None
) -> Region:
    """First region. Without the table cue: convex hull of the object points and their feet
    on the table, grown by ``margin_m``. With it: the grid carved by every view's
    not-table pixels (what stands on the table near the points), standing on the table."""
    box = object_box(obj, p)
    if cue is None:
        grid = object_grid(box, p, views)
        occ = convex_occupancy(grid, with_footprint(obj), p.margin_m)
        return Region(grid, occ, obj, table=True)
    for growth in range(GROW_ROUNDS + 1):
        grid, occ = _carve_not_table(obj, box, views, p, cue)
        low, high = touching_sides(occ)
        if growth == GROW_ROUNDS or not (low.any() or high.any()):
            break
        # What stands there reaches the box's side: SfM found points on part of the
        # object only (a bottle on its cap: none on its body above 6 cm). Grow that way.
        size = box[1] - box[0]
        box = (box[0] - low * GROW_FRAC * size, box[1] + high * GROW_FRAC * size)
    if not occ.any():
        raise InputError(
            "the table cue leaves nothing standing where the SfM points are: the points are "
            f"not on an object. Set mask.plane_cue: false, or {NO_POINTS_HINT}"
        )
    return Region(grid, stand_on_table(occ, grid, FIRST_FILL_M), obj, table=True)


def _carve_not_table(obj, box, views: list[View], p: MaskParams, cue: TableCue):
    """(grid over ``box``, its voxels that every view's table cue calls not table, in
    the component of the object points)."""
    grid = object_grid(box, p, views)
    boxes = [grid_box(grid, v) for v in views]

    def not_table_of(i: int, view: View) -> np.ndarray:
        crop = boxes[i]
        return ~cue.table(i, crop, sure=False) if crop else np.ones(view.shape, bool)

    not_table = parallel_map(not_table_of, views, p.n_jobs, "mask: table cue")
    cams = np.stack([v.cam_from_world for v in views])
    # Not-table is no evidence where few views look: over a tall object that the frames
    # cut off, a voxel is in view of a few frames only, against their backdrop. The Fuze
    # bottle's growing box kept 36 cm of that over the bottle, so the first masks had the
    # whole frame to decide in: the low views took the backdrop for object, the high ones
    # lost the bottle's grey base. Half the frames must see a voxel, as in the hulls.
    occ = carve_coarse_to_fine(grid, not_table, [v.intr for v in views], cams,
                               max_misses=math.floor(p.hull_miss_frac * len(views)),
                               min_views=min_views(len(views)))  # fmt: skip
    return grid, component_with(occ, grid, obj)


def grid_box(grid: VoxelGrid, view: View, pad_px: int = 8) -> tuple[slice, slice] | None:
    """Image crop (rows, cols) around the grid's projection, or None if it is not in view."""
    corners = np.stack(np.meshgrid(*[[grid.origin_m[a], grid.upper_m[a]] for a in range(3)],
                                   indexing="ij"), -1).reshape(-1, 3)  # fmt: skip
    uv, depth = project(corners, view.intr, view.cam_from_world)
    if np.any(depth <= 0):
        return (slice(0, view.shape[0]), slice(0, view.shape[1]))
    h, w = view.shape
    x0, y0 = np.floor(uv.min(0)).astype(int) - pad_px
    x1, y1 = np.ceil(uv.max(0)).astype(int) + pad_px
    x0, y0, x1, y1 = max(x0, 0), max(y0, 0), min(x1, w), min(y1, h)
    if x1 <= x0 or y1 <= y0:
        return None
    return (slice(y0, y1), slice(x0, x1))


def component_with(occupied: np.ndarray, grid: VoxelGrid, points: np.ndarray) -> np.ndarray:
    """The 26-connected component of the occupancy holding most of the points (else the
    largest)."""
    labels, n = ndimage.label(occupied, structure=np.ones((3, 3, 3), bool))
    if n == 0:
        return occupied
    ijk, inside = grid.index_of(points)
    hits = labels[tuple(ijk[inside].T)]
    hits = hits[hits > 0]
    if len(hits):
        return labels == int(np.bincount(hits).argmax())
    sizes = np.bincount(labels.ravel())
    sizes[0] = 0
    return labels == int(sizes.argmax())
