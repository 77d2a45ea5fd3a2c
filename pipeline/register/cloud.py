"""Point clouds of partial meshes for registration (open3d)."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import open3d as o3d

from pipeline.errors import InputError

MIN_POINTS = 50


@dataclass
class PartialMesh:
    """A video's partial mesh in its board frame (metres), as read from data/partial/<v>.ply."""

    vertices: np.ndarray  # [V, 3]
    faces: np.ndarray  # [F, 3]
    colors: np.ndarray | None = None  # [V, 3] in [0, 1]

    def o3d(self) -> o3d.geometry.TriangleMesh:
        mesh = o3d.geometry.TriangleMesh(
            o3d.utility.Vector3dVector(np.asarray(self.vertices, np.float64)),
            o3d.utility.Vector3iVector(np.asarray(self.faces, np.int32)),
        )
        if self.colors is not None:
            mesh.vertex_colors = o3d.utility.Vector3dVector(np.asarray(self.colors, np.float64))
        return mesh

    def diagonal_m(self) -> float:
        return float(np.linalg.norm(np.ptp(np.asarray(self.vertices), axis=0)))


def sample_surface(
    mesh: PartialMesh, n_points: int, table_cut_m: float, seed: int = 0
) -> o3d.geometry.PointCloud:
    """Points on the observed surface: uniform samples (colours interpolated, triangle normals)
    minus the flat cut at the table (z < table_cut_m), which no camera saw."""
    o3d.utility.random.seed(seed)
    pcd = mesh.o3d().sample_points_uniformly(int(n_points), use_triangle_normal=True)
    z = np.asarray(pcd.points)[:, 2]
    pcd = pcd.select_by_index(np.flatnonzero(z >= table_cut_m).tolist())
    if len(pcd.points) < MIN_POINTS:
        raise InputError(
            f"the partial mesh has only {len(pcd.points)} sample points above the table cut "
            f"(z >= {1000 * table_cut_m:.1f} mm): it is empty or flat; check the partial_mesh "
            "stage's output"
        )
    return pcd


def preprocess(
    pcd: o3d.geometry.PointCloud, voxel_m: float
) -> tuple[o3d.geometry.PointCloud, o3d.pipelines.registration.Feature]:
    """Voxel-downsampled cloud with normals and its FPFH features (radii from the voxel)."""
    down = pcd.voxel_down_sample(voxel_m)
    if not down.has_normals():
        down.estimate_normals(o3d.geometry.KDTreeSearchParamHybrid(radius=2 * voxel_m, max_nn=30))
    else:
        down.normalize_normals()
    fpfh = o3d.pipelines.registration.compute_fpfh_feature(
        down, o3d.geometry.KDTreeSearchParamHybrid(radius=5 * voxel_m, max_nn=100)
    )
    return down, fpfh
