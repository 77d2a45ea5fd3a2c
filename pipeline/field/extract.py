"""Triangle mesh of a neural SDF: marching cubes, largest component, vertex colours.

The SDF is sampled (batched, no grad) on a regular grid in unit coordinates over the
occupied region (the bounding box of ``occupancy`` plus a margin, else the unit cube),
with ``resolution`` samples along the longest side. Outside the unit sphere the field
is unconstrained by training, so the surface is intersected with it
(``max(sdf, |x| - 1)``), and the volume is padded with a positive value, so the mesh
is closed. scikit-image's marching cubes gives the surface, open3d's connected
components keep the largest piece (floaters go).

Vertex colour: the colour MLP at the vertex with the SDF gradient as normal and the
view direction (the direction a ray travels) either the *opposite of the normal*
(the paper's method: the ray that looks straight at the surface arrives along -n),
or one fixed world direction (NeuS2-style export, a baseline).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Literal

import numpy as np
import open3d as o3d
import torch
from scipy import ndimage
from skimage.measure import marching_cubes

from pipeline.errors import ReconstructionError
from pipeline.geometry import decompose_similarity, invert_similarity, transform_points
from pipeline.mesh.check import self_intersecting_pairs

ColorMethod = Literal["opposite_normal", "fixed_dir"]
DEFAULT_FIXED_DIR = (0.0, 0.0, -1.0)  # world: looking straight down (board frame, z up)
BATCH = 1 << 16
PAD_SDF = 1.0  # value outside the sampled box (unit coordinates): "outside"
# a hull clip cuts this many hull cells outside the hull: the true surface lies inside
# the hull's cells (masks dilated before carving), a voxel-centre test can miss a cell
# the surface just enters
HULL_CLIP_MARGIN_CELLS = 1.0
MIN_LEVEL_OFFSET = 0.01  # of a voxel: grid values kept this far off the level (surface())


@dataclass
class MeshResult:
    vertices_m: np.ndarray  # [V, 3] world (metres for metric cameras)
    faces: np.ndarray  # [F, 3] int64, counter-clockwise seen from outside
    colors: np.ndarray  # [V, 3] float32 in [0, 1]
    normals: np.ndarray  # [V, 3] unit outward normals (world), from the SDF gradient
    voxel_m: float = 0.0  # grid spacing in world units
    n_components: int = 1  # connected components before keeping the largest

    def to_open3d(self) -> o3d.geometry.TriangleMesh:
        mesh = o3d.geometry.TriangleMesh(
            o3d.utility.Vector3dVector(self.vertices_m), o3d.utility.Vector3iVector(self.faces)
        )
        mesh.vertex_colors = o3d.utility.Vector3dVector(self.colors.astype(np.float64))
        mesh.vertex_normals = o3d.utility.Vector3dVector(self.normals.astype(np.float64))
        return mesh


@dataclass(frozen=True)
class SampleGrid:
    """Sample points ``lo + (i, j, k) * step`` in unit coordinates."""

    lo: np.ndarray  # [3]
    step: float
    shape: tuple[int, int, int]

    def points(self) -> np.ndarray:  # [N, 3] float32, C order (x slowest)
        axes = [self.lo[a] + np.arange(n) * self.step for a, n in enumerate(self.shape)]
        x, y, z = np.meshgrid(*axes, indexing="ij")
        return np.stack([x, y, z], -1).reshape(-1, 3).astype(np.float32)


def occupied_box(occupancy: np.ndarray | None) -> tuple[np.ndarray, np.ndarray]:
    """(lo [3], hi [3]) unit-cube box of the occupied cells of a [R, R, R] grid over
    [-1, 1]^3 (cell i spans -1 + [i, i + 1] * 2 / R); the whole cube without one."""
    if occupancy is None or not np.any(occupancy):
        return -np.ones(3), np.ones(3)
    occ = np.asarray(occupancy, bool)
    cell = 2.0 / np.array(occ.shape)
    idx = np.argwhere(occ)
    return -1 + idx.min(0) * cell, -1 + (idx.max(0) + 1) * cell


def extraction_grid(
    resolution: int, occupancy: np.ndarray | None = None, margin_cells: int = 2
) -> SampleGrid:
    """``resolution`` samples along the longest side of the occupied box (+ margin)."""
    if resolution < 8:
        raise ValueError(f"resolution {resolution} is too small (>= 8)")
    lo, hi = occupied_box(occupancy)
    step = float(np.max(hi - lo)) / (resolution - 1 - 2 * margin_cells)
    lo = np.maximum(lo - margin_cells * step, -1.0)
    hi = np.minimum(hi + margin_cells * step, 1.0)
    shape = tuple(int(n) for n in np.floor((hi - lo) / step + 1e-6).astype(int) + 1)
    return SampleGrid(lo, step, shape)  # type: ignore[arg-type]


def model_device(model: torch.nn.Module) -> torch.device:
    for t in (*model.parameters(), *model.buffers()):
        return t.device
    return torch.device("cpu")


@torch.no_grad()
def sample_sdf(
    model: torch.nn.Module, grid: SampleGrid, batch: int = BATCH,
    keep_plane: np.ndarray | None = None,
) -> np.ndarray:
    """SDF [nx, ny, nz] float32 at the grid points, clipped to the unit sphere and to the
    half-spaces ``keep_plane`` [K, 4] or [4] (a, b, c, d: kept where a x + b y + c z + d
    >= 0 for every row)."""
    pts = grid.points()
    dev = model_device(model)
    out = np.empty(len(pts), np.float32)
    raw_lo, raw_hi = np.inf, -np.inf
    plane = None
    if keep_plane is not None:
        plane = torch.as_tensor(np.reshape(keep_plane, (-1, 4)), dtype=torch.float32)
        plane = (plane / plane[:, :3].norm(dim=1, keepdim=True)).to(dev)  # true distances
    for s in range(0, len(pts), batch):
        x = torch.from_numpy(pts[s : s + batch]).to(dev)
        d = model.sdf(x).float()  # [B]
        raw_lo, raw_hi = min(raw_lo, float(d.min())), max(raw_hi, float(d.max()))
        d = torch.maximum(d, torch.linalg.norm(x, dim=-1) - 1.0)
        if plane is not None:  # outside any of the half-spaces is outside the object
            d = torch.maximum(d, -(x @ plane[:, :3].T + plane[:, 3]).min(dim=1).values)
        out[s : s + batch] = d.cpu().numpy()
    if not np.all(np.isfinite(out)):
        raise ReconstructionError("the field's SDF is not finite on the extraction grid: "
                                  "training diverged, retrain the field")  # fmt: skip
    if not raw_lo < 0 < raw_hi:  # else the only "surface" would be the clipping sphere
        raise ReconstructionError(
            f"the field has no surface in the object's region (SDF from {raw_lo:.3g} to "
            f"{raw_hi:.3g}, never changes sign): check masks and cameras, or train longer"
        )
    return out.reshape(grid.shape)


def hull_distance(hull: np.ndarray, grid: SampleGrid,
                  margin_cells: float = HULL_CLIP_MARGIN_CELLS) -> np.ndarray:  # fmt: skip
    """Signed distance [nx, ny, nz] (unit coordinates, > 0 outside) from the grid's points
    to a bool [C, C, C] hull over the unit cube (cell centres ``-1 + (i + 0.5) 2 / C``),
    less ``margin_cells`` cells; outside the cube's cells counts as outside. Between the
    centres beside a face it runs linearly from -1 to +1 cell, so a margin up to one cell
    puts the zero level ``margin_cells / 2`` cells past the hull cells' faces."""
    cell = 2.0 / np.array(hull.shape)
    pad = np.pad(hull, 1)  # the cube's outside is outside the hull
    dist = ndimage.distance_transform_edt(~pad, sampling=cell) - ndimage.distance_transform_edt(
        pad, sampling=cell
    )
    axes = [((grid.lo[a] + np.arange(n) * grid.step + 1.0) / cell[a] + 0.5).astype(np.float32)
            for a, n in enumerate(grid.shape)]  # fmt: skip  # index in the padded grid
    ii, jj, kk = np.meshgrid(*axes, indexing="ij")
    out = ndimage.map_coordinates(dist.astype(np.float32), [ii, jj, kk], order=1, mode="nearest")
    return out - margin_cells * float(cell.max())


def surface(volume: np.ndarray, grid: SampleGrid) -> tuple[np.ndarray, np.ndarray]:
    """Marching cubes of the zero level: (vertices [V, 3] unit, faces [F, 3] outward)."""
    if not (volume.min() < 0 < volume.max()):
        raise ReconstructionError(
            "the field has no surface in the object's region (SDF never changes sign): "
            "check masks and cameras, or train longer"
        )
    # Values at the level (or within a hair of it) put marching-cubes vertices on or
    # next to grid corners: zero-area slivers and faces from neighbouring cells that
    # touch, which open3d's self-intersection test reports (the demo's 448k-face mesh:
    # 116 faces under 1e-6 mm^2, 18 crossing pairs) and which can even pinch the surface
    # (tested). Keeping every value at least MIN_LEVEL_OFFSET of a voxel off the level
    # (its sign kept; 0 counts as outside) moves the surface by at most that much.
    eps = MIN_LEVEL_OFFSET * grid.step
    volume = np.where(volume >= 0, np.maximum(volume, eps), np.minimum(volume, -eps))
    padded = np.pad(volume, 1, constant_values=PAD_SDF)
    # 'descent' (skimage's default) winds faces counter-clockwise seen from where the
    # values grow: outside for an SDF (tested)
    verts, faces, _, _ = marching_cubes(
        padded,
        level=0.0,
        spacing=(grid.step,) * 3,
        gradient_direction="descent",
        allow_degenerate=False,
    )
    verts = verts - grid.step + grid.lo  # undo the padding, move to the grid's corner
    return verts.astype(np.float64), faces.astype(np.int64)


def largest_component(verts: np.ndarray, faces: np.ndarray) -> tuple[np.ndarray, np.ndarray, int]:
    """The largest connected component (by triangle count): (verts, faces, n_components)."""
    mesh = o3d.geometry.TriangleMesh(
        o3d.utility.Vector3dVector(verts), o3d.utility.Vector3iVector(faces.astype(np.int32))
    )
    clusters, n_tri, _ = mesh.cluster_connected_triangles()
    clusters, n_tri = np.asarray(clusters), np.asarray(n_tri)
    if len(n_tri) <= 1:
        return verts, faces, len(n_tri)
    keep = faces[clusters == int(np.argmax(n_tri))]
    used, inverse = np.unique(keep, return_inverse=True)
    return verts[used], inverse.reshape(-1, 3).astype(np.int64), len(n_tri)


@torch.no_grad()
def vertex_colors(
    model: torch.nn.Module,
    verts_unit: np.ndarray,  # [V, 3]
    method: ColorMethod = "opposite_normal",
    fixed_dir_unit: np.ndarray | None = None,  # [3] direction in unit coordinates
    batch: int = BATCH,
) -> tuple[np.ndarray, np.ndarray]:
    """(colours [V, 3] in [0, 1], unit normals [V, 3] in unit coordinates)."""
    if method not in ("opposite_normal", "fixed_dir"):
        raise ValueError(f"unknown colour method {method!r}")
    dev = model_device(model)
    fixed = None
    if method == "fixed_dir":
        d = np.asarray(DEFAULT_FIXED_DIR if fixed_dir_unit is None else fixed_dir_unit, float)
        fixed = torch.tensor(d / np.linalg.norm(d), dtype=torch.float32, device=dev)
    colors = np.empty((len(verts_unit), 3), np.float32)
    normals = np.empty((len(verts_unit), 3), np.float32)
    for s in range(0, len(verts_unit), batch):
        x = torch.from_numpy(verts_unit[s : s + batch].astype(np.float32)).to(dev)
        _, grad, feat = model.sdf_grad(x)
        n = torch.nn.functional.normalize(grad.float(), dim=-1)  # [B, 3]
        view = -n if fixed is None else fixed.expand_as(n)
        rgb = model.color(x, n, view, feat)
        colors[s : s + batch] = rgb.float().clamp(0, 1).cpu().numpy()
        normals[s : s + batch] = n.cpu().numpy()
    return colors, normals


def extract_mesh(
    model: torch.nn.Module,
    unit_from_world: np.ndarray,
    resolution: int,
    occupancy: np.ndarray | None = None,
    color: ColorMethod = "opposite_normal",
    fixed_dir: np.ndarray | None = None,
    keep_largest: bool = True,
    keep_plane: np.ndarray | None = None,
    hull: np.ndarray | None = None,
    sampled: np.ndarray | None = None,
) -> MeshResult:
    """The field's surface in world coordinates with vertex colours (see module doc).

    ``occupancy``: bool [R, R, R] over the unit cube [-1, 1]^3 bounding the region to
    mesh; ``fixed_dir``: world view direction for ``color="fixed_dir"`` (default
    straight down); ``keep_plane``: unit-coordinate half-spaces [K, 4] the mesh is cut to
    and closed at (ObjectBounds.keep_plane_unit: the tables); ``hull``: bool [C, C, C]
    over the unit cube (ObjectBounds.hull_unit), the surface is cut half a cell past its
    cells' faces and closed there: what the masks contradict is not the object; ``sampled``:
    bool [C, C, C] over the unit cube, the cells training sampled (OccupancyGrid.base),
    the surface is cut a quarter cell outside their faces and closed there: the field is
    never trained outside them, as outside the unit sphere (a sheet grown there stood
    2 mm out of the demo box).
    """
    grid = extraction_grid(resolution, occupancy)
    volume = sample_sdf(model, grid, keep_plane=keep_plane)
    if hull is not None and np.any(hull):  # (an empty hull: nothing to cut to, none kept)
        volume = np.maximum(volume, hull_distance(np.asarray(hull, bool), grid))
    if sampled is not None and np.any(sampled):
        # hull_distance is +-1 cell at the centres beside a face, so a margin of half a
        # cell puts the cut a quarter cell past the faces (measured on the demo; no margin
        # cuts at the faces)
        volume = np.maximum(volume, hull_distance(np.asarray(sampled, bool), grid, 0.5))
    verts, faces = surface(volume, grid)
    n_comp = 1
    if keep_largest:
        verts, faces, n_comp = largest_component(verts, faces)
    _, rot, _ = decompose_similarity(unit_from_world)
    fixed_unit = None
    if color == "fixed_dir":
        fixed_unit = rot @ np.asarray(DEFAULT_FIXED_DIR if fixed_dir is None else fixed_dir, float)
    colors, normals_unit = vertex_colors(model, verts, color, fixed_unit)
    world_from_unit = invert_similarity(unit_from_world)
    scale = decompose_similarity(world_from_unit)[0]
    return MeshResult(
        vertices_m=transform_points(world_from_unit, verts),
        faces=faces,
        colors=colors,
        normals=(normals_unit.astype(np.float64) @ rot).astype(np.float32),  # R^T n, row-wise
        voxel_m=grid.step * scale,
        n_components=n_comp,
    )


def mesh_stats(mesh: MeshResult, self_intersection: bool = False) -> dict:
    """Vertex/face counts, closedness and watertightness and extents in mm.

    ``closed``: every edge has exactly two faces and every vertex one fan (a closed
    2-manifold surface, what marching cubes of a clipped field gives). With
    ``self_intersection``, ``self_intersecting_pairs`` (open3d's test, block by block:
    pipeline/mesh/check.py; ~7 s for 450k faces) and ``watertight``: closed and none,
    what open3d's ``is_watertight`` says.
    """
    o3 = mesh.to_open3d()
    lo, hi = mesh.vertices_m.min(0), mesh.vertices_m.max(0)
    closed = bool(o3.is_edge_manifold(allow_boundary_edges=False) and o3.is_vertex_manifold())
    stats: dict = {"closed": closed}
    if self_intersection:
        n_pairs = len(self_intersecting_pairs(mesh.vertices_m, mesh.faces))
        stats.update(self_intersecting_pairs=n_pairs, watertight=closed and n_pairs == 0)
    return {
        "vertices": len(mesh.vertices_m),
        "faces": len(mesh.faces),
        **stats,
        "components_before": mesh.n_components,
        "extents_mm": [round(float(e) * 1000, 3) for e in hi - lo],
        "voxel_mm": round(mesh.voxel_m * 1000, 4),
    }
