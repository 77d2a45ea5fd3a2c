"""The object's region for a neural field: masks + cameras -> unit sphere + occupancy.

1. Search box. Board-frame captures (metric, z up, table z = 0): the region above the
   table around the point the cameras look at (least-squares convergence of their
   optical axes), ``max_object_m`` to each side and up. Without a board (e.g. DTU with
   its own cameras, units unknown): a cube around that point whose half size is
   ``search_scale`` x the median camera distance. Either way the carve keeps only
   voxels that ``min_view_fraction`` of the views see (the frustum intersection: a
   usable frame has the object in view) and that at most ``max_misses`` put outside
   their mask.
2. Coarse visual hull of the masks in the search box (``pipeline.hull.carve``), its
   largest component, then a finer hull over that component's box.
3. ``unit_from_world`` = translate the hull box centre to the origin and scale its half
   diagonal x (1 + margin) to 1 (no rotation), and the occupancy grid [R, R, R] over
   the unit cube [-1, 1]^3 (cell i spans -1 + [i, i + 1] 2 / R): the cells no mask
   contradicts (seen by any view; not only the frustum intersection, so parts of the
   object that leave the frame stay possible), dilated by one cell.
4. Board frame (``clip_table``): the object stands on the table, so nothing of it is
   below z = 0. Seen from above, the masks cannot tell (the space under the object is
   inside every silhouette), so the occupancy ends at the table and ``keep_plane_unit``
   tells extraction to close the mesh there (a flat bottom, what the flipped video's
   field supplies for real in the fan-in). The joint field adds the other videos'
   tables (``other_tables``, world planes): the object also ends where it stood in
   them, e.g. at the rim of a can's top, which the upright video's masks leave open as
   a dome above it.
"""

from __future__ import annotations

import logging
from collections.abc import Sequence
from dataclasses import dataclass, replace

import numpy as np
from scipy import ndimage

from pipeline.cameras import Intrinsics
from pipeline.carve import carve_coarse_to_fine
from pipeline.errors import InputError, ReconstructionError
from pipeline.geometry import camera_centers, look_at_point, make_transform
from pipeline.hull import VoxelGrid, hull_bounds, largest_component
from pipeline.params import BoundsParams

log = logging.getLogger(__name__)
MIN_VIEWS = 3
OWN_TABLE = np.array([0.0, 0.0, 1.0, 0.0])  # the board frame's table as a plane: z >= 0


@dataclass
class ObjectBounds:
    unit_from_world: np.ndarray  # [4, 4] similarity: unit = (world - center) / radius
    center: np.ndarray  # [3] world
    radius: float  # world units
    hull_lo: np.ndarray  # [3] world, visual hull box
    hull_hi: np.ndarray  # [3]
    occupancy: np.ndarray  # [R, R, R] bool over the unit cube [-1, 1]^3
    search_lo: np.ndarray  # [3] the box that was searched
    search_hi: np.ndarray  # [3]
    n_views: int
    # [K, 4] rows (a, b, c, d) in unit coordinates: the object is where a x + b y + c z + d
    # >= 0 for every row (the tables it stood on)
    keep_plane_unit: np.ndarray | None = None
    # bool [C, C, C] over the unit cube (as ``occupancy``, finer, not dilated): the visual
    # hull with what the masks do not contradict (parts out of frame stay), which the
    # partial mesh is clipped to; None when ``clip_resolution`` is 0
    hull_unit: np.ndarray | None = None

    def to_dict(self) -> dict:
        return {
            "unit_from_world": self.unit_from_world.tolist(),
            "center": self.center.tolist(),
            "radius": self.radius,
            "hull_lo": self.hull_lo.tolist(),
            "hull_hi": self.hull_hi.tolist(),
            "search_lo": self.search_lo.tolist(),
            "search_hi": self.search_hi.tolist(),
            "occupancy_resolution": int(self.occupancy.shape[0]),
            "occupancy_fraction": float(self.occupancy.mean()),
            "n_views": self.n_views,
            "keep_plane_unit": None if self.keep_plane_unit is None
            else np.asarray(self.keep_plane_unit, float).tolist(),
        }


def search_box(
    cam_from_world: np.ndarray, params: BoundsParams, board_frame: bool
) -> tuple[np.ndarray, np.ndarray]:
    """(lo [3], hi [3]) world box that holds the object (see module doc)."""
    p = look_at_point(cam_from_world)
    if board_frame:
        m = params.max_object_m
        lo = np.array([p[0] - m, p[1] - m, -params.table_margin_m])
        hi = np.array([p[0] + m, p[1] + m, m])
        return lo, hi
    half = params.search_scale * float(
        np.median(np.linalg.norm(camera_centers(cam_from_world) - p, axis=1))
    )
    return p - half, p + half


def _even_subset(n: int, k: int) -> np.ndarray:
    return np.arange(n) if n <= k else np.unique(np.linspace(0, n - 1, k).round().astype(int))


def _hull(grid, masks, intrinsics, cfw, params: BoundsParams, frustums: bool = True) -> np.ndarray:
    views = max(1, int(np.ceil(params.min_view_fraction * len(masks)))) if frustums else 1
    # coarse to fine: hull.carve's result, testing the voxels near the hull's surface only
    occ = carve_coarse_to_fine(grid, masks, intrinsics, cfw, max_misses=params.max_misses,
                               dilate_px=params.dilate_px, min_views=views)  # fmt: skip
    return largest_component(occ)


def object_bounds(
    masks: Sequence[np.ndarray],
    intrinsics: Sequence[Intrinsics],
    cam_from_world: np.ndarray,
    params: BoundsParams,
    board_frame: bool,
    occupancy_resolution: int = 64,
    unit_from_world: np.ndarray | None = None,
    other_tables: np.ndarray | None = None,
) -> ObjectBounds:
    """Unit sphere and occupancy grid of the object seen in ``masks`` (bool [H, W] each).

    ``intrinsics``: one per view or one shared; ``cam_from_world`` [V, 4, 4] in the
    output world (metres, board frame when ``board_frame``). ``unit_from_world``: use this
    normalisation (scale + translation) instead of the hull's (a warm start's).
    ``other_tables``: [K, 4] world planes (``table_of``) the object also lies above, with
    ``clip_table``.
    """
    cfw = np.asarray(cam_from_world, float).reshape(-1, 4, 4)
    if len(masks) < MIN_VIEWS:
        raise InputError(f"{len(masks)} usable masks: the object's region needs at least "
                         f"{MIN_VIEWS} views with masks")  # fmt: skip
    if not any(np.any(m) for m in masks):
        raise InputError("every mask is empty: no object to reconstruct")
    sel = _even_subset(len(masks), params.max_views)
    masks = [np.asarray(masks[i], bool) for i in sel]
    intr = list(intrinsics) if len(intrinsics) == 1 else [intrinsics[i] for i in sel]
    cfw = cfw[sel]

    lo, hi = search_box(cfw, params, board_frame)
    coarse = VoxelGrid.from_bounds(lo, hi, params.coarse_resolution)
    occ = _hull(coarse, masks, intr, cfw, params)
    if not occ.any():
        raise ReconstructionError(
            "the visual hull of the masks is empty in the search box: the masks do not "
            "agree with the cameras (wrong cameras, or masks of another object), or the "
            "object is outside the search box (bounds.max_object_m / bounds.search_scale)"
        )
    c_lo, c_hi = hull_bounds(occ, coarse)
    _warn_at_border(occ, board_frame)
    pad = 2 * coarse.voxel_m
    f_lo, f_hi = np.maximum(c_lo - pad, lo), np.minimum(c_hi + pad, hi)
    fine = VoxelGrid.from_bounds(f_lo, f_hi, params.hull_resolution)
    occ_fine = _hull(fine, masks, intr, cfw, params)
    if not occ_fine.any():  # a hull thinner than the fine voxels' centres: keep the coarse one
        occ_fine, fine = occ, coarse
    h_lo, h_hi = hull_bounds(occ_fine, fine)

    if unit_from_world is None:
        center = (h_lo + h_hi) / 2
        radius = (1 + params.margin) * float(np.linalg.norm(h_hi - h_lo)) / 2
        unit_from_world = make_transform(np.eye(3), -center / radius, 1.0 / radius)
    else:  # given (a warm start's normalisation): its sphere, this hull's occupancy
        unit_from_world = np.asarray(unit_from_world, float)
        scale = float(np.cbrt(np.linalg.det(unit_from_world[:3, :3])))
        if not np.allclose(unit_from_world[:3, :3], scale * np.eye(3), atol=1e-9 * scale):
            raise ValueError("unit_from_world must be a scale and a translation (no rotation)")
        radius, center = 1.0 / scale, -unit_from_world[:3, 3] / scale
    cells = VoxelGrid.from_bounds(center - radius, center + radius, occupancy_resolution)
    # Occupancy: only what the masks contradict goes; parts of the object that leave the
    # frame in many views (seen by fewer than min_view_fraction) stay possible.
    unit_occ = _hull(cells, masks, intr, cfw, params, frustums=False)
    unit_occ = ndimage.binary_dilation(unit_occ, np.ones((3, 3, 3), bool))
    hull_unit = None
    if params.clip_resolution:
        clip = VoxelGrid.from_bounds(center - radius, center + radius, params.clip_resolution)
        hull_unit = _hull(clip, masks, intr, cfw, params, frustums=False)
    plane = None
    if board_frame and params.clip_table:
        plane = table_planes_unit(other_tables, center, radius)
        unit_occ &= cells_above(plane, occupancy_resolution)
    return ObjectBounds(unit_from_world, center, radius, h_lo, h_hi, unit_occ, lo, hi, len(masks),
                        plane, hull_unit)  # fmt: skip


def table_of(ref_from_video: np.ndarray) -> np.ndarray:
    """[4] world plane (unit normal, offset) of the table z_video = 0 of a video whose
    board frame maps into the world by ``ref_from_video`` [4, 4] (rigid, metres): the
    object is where n . x + d >= 0."""
    row = np.linalg.inv(np.asarray(ref_from_video, float))[2]  # z_video as a function of x
    return row / np.linalg.norm(row[:3])


def other_tables(ref_from_video: dict, reference: str) -> np.ndarray | None:
    """[K, 4] world planes (``table_of``) of every video's table but the reference's, from
    each video's ref_from_video [4, 4]; None when there is no other video."""
    rows = [table_of(t) for v, t in ref_from_video.items() if v != reference]
    return np.array(rows) if rows else None


def table_planes_unit(other_tables: np.ndarray | None, center: np.ndarray,
                      radius: float) -> np.ndarray:  # fmt: skip
    """[1 + K, 4] unit-coordinate half-spaces: the board frame's own table, then the other
    videos' tables (world planes [K, 4], ``table_of``)."""
    world = OWN_TABLE[None]
    if other_tables is not None:
        world = np.vstack([world, np.asarray(other_tables, float).reshape(-1, 4)])
    return planes_to_unit(world, center, radius)


def with_other_tables(bounds: ObjectBounds, other_tables: np.ndarray | None) -> ObjectBounds:
    """``bounds`` cut at these other tables instead (when it is cut at tables at all); the
    occupancy is left as it is. The joint field's pose refinement moves the other videos,
    and their tables with them."""
    if bounds.keep_plane_unit is None:
        return bounds
    return replace(bounds, keep_plane_unit=table_planes_unit(other_tables, bounds.center,
                                                             bounds.radius))  # fmt: skip


def planes_to_unit(planes_world: np.ndarray, center: np.ndarray, radius: float) -> np.ndarray:
    """World planes [K, 4] in unit coordinates (unit = (world - center) / radius)."""
    p = np.asarray(planes_world, float).reshape(-1, 4)
    return np.c_[p[:, :3], (p[:, :3] @ np.asarray(center, float) + p[:, 3]) / radius]


def cells_above(planes: np.ndarray, resolution: int) -> np.ndarray:
    """bool [R, R, R]: unit-cube cells with any part on the kept side of every plane
    (rows of ``planes`` [K, 4])."""
    axis = -1 + (np.arange(resolution) + 0.5) * (2.0 / resolution)
    x, y, z = np.meshgrid(axis, axis, axis, indexing="ij")
    keep = np.ones(x.shape, bool)
    for a, b, c, d in np.asarray(planes, float).reshape(-1, 4):
        reach = (abs(a) + abs(b) + abs(c)) / resolution  # half a cell along the normal
        keep &= a * x + b * y + c * z + d >= -reach
    return keep


def _warn_at_border(occ: np.ndarray, board_frame: bool) -> None:
    """Log when the coarse hull touches a side of the search box other than the table."""
    faces = {"x-": occ[0], "x+": occ[-1], "y-": occ[:, 0], "y+": occ[:, -1],
             "z+": occ[:, :, -1]}  # fmt: skip
    if not board_frame:
        faces["z-"] = occ[:, :, 0]
    touching = [k for k, f in faces.items() if f.any()]
    if touching:
        log.warning(
            "bounds: the visual hull reaches the search box (%s): the object may be "
            "cut off; raise bounds.max_object_m / search_scale",
            ", ".join(touching),
        )
