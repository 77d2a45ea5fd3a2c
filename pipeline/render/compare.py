"""Comparing a reconstructed mesh with a ground-truth mesh: visibility, Chamfer, colours.

- ``surface_samples``: area-uniform points on a triangle mesh (seeded, deterministic).
- ``visible_from_cameras``: which points some camera sees (inside its image, in front,
  facing it, and the first hit of the ray towards the point is the point itself:
  open3d ray cast).
- ``distances_to_mesh``: unsigned point-to-surface distances (open3d, exact triangles).
- ``chamfer``: accuracy (reconstruction -> ground truth) and completeness (visible
  ground truth -> reconstruction), their means and the mean of both.
- ``surface_colors``: the ground truth's colour at the closest surface point of each
  query point (texture at the interpolated UV), optionally with the synthetic
  renderer's Lambert shading, i.e. what the frames show there.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np
import open3d as o3d

from pipeline.cameras import Intrinsics
from pipeline.geometry import signed_volume, triangle_areas
from pipeline.projection import project
from pipeline.render.texels import lookup, rgba8
from pipeline.synth.render import AMBIENT, DIFFUSE, LIGHT_DIR
from pipeline.synth.scene import TexturedMesh


def _scene(vertices: np.ndarray, faces: np.ndarray) -> o3d.t.geometry.RaycastingScene:
    scene = o3d.t.geometry.RaycastingScene()
    scene.add_triangles(np.asarray(vertices, np.float32), np.asarray(faces, np.uint32))
    return scene


def face_normals(vertices: np.ndarray, faces: np.ndarray) -> np.ndarray:  # [F, 3] unit
    v = np.asarray(vertices, float)
    n = np.cross(v[faces[:, 1]] - v[faces[:, 0]], v[faces[:, 2]] - v[faces[:, 0]])
    return n / np.maximum(np.linalg.norm(n, axis=1, keepdims=True), 1e-30)


def winding_sign(mesh: TexturedMesh) -> float:
    """+1 when the faces wind counter-clockwise seen from outside (positive volume)."""
    return 1.0 if signed_volume(mesh.vertices, mesh.triangles) >= 0 else -1.0


def surface_samples(
    vertices: np.ndarray, faces: np.ndarray, n: int, seed: int = 0
) -> tuple[np.ndarray, np.ndarray]:
    """(points [n, 3], face index [n]) uniformly by area."""
    v, f = np.asarray(vertices, float), np.asarray(faces, np.int64)
    area = triangle_areas(v, f)
    rng = np.random.default_rng(seed)
    tri = rng.choice(len(f), size=n, p=area / area.sum())
    r1, r2 = rng.random(n), rng.random(n)
    s = np.sqrt(r1)
    w = np.stack([1 - s, s * (1 - r2), s * r2], 1)  # [n, 3] uniform barycentrics
    return np.einsum("nk,nkc->nc", w, v[f[tri]]), tri


def visible_from_cameras(
    points: np.ndarray,  # [N, 3]
    normals: np.ndarray,  # [N, 3] outward
    vertices: np.ndarray,
    faces: np.ndarray,
    intrinsics: Sequence[Intrinsics],  # one shared or one per camera
    cam_from_world: np.ndarray,  # [C, 4, 4]
    offset: float = 1e-4,
) -> np.ndarray:
    """bool [N]: seen (unoccluded, inside the image) from at least one camera."""
    return view_counts(points, normals, vertices, faces, intrinsics, cam_from_world, offset,
                       cap=1) > 0  # fmt: skip


def view_counts(
    points: np.ndarray,  # [N, 3]
    normals: np.ndarray,  # [N, 3] outward
    vertices: np.ndarray,
    faces: np.ndarray,
    intrinsics: Sequence[Intrinsics],
    cam_from_world: np.ndarray,  # [C, 4, 4]
    offset: float = 1e-4,
    cap: int | None = None,
) -> np.ndarray:
    """int [N]: how many cameras see each point (unoccluded by the mesh, in the image,
    facing it); counting stops at ``cap`` per point (cheaper when only "seen?" matters)."""
    scene = _scene(vertices, faces)
    p = np.asarray(points, float) + offset * np.asarray(normals, float)  # off the surface
    count = np.zeros(len(p), np.int32)
    for c, cfw in enumerate(np.asarray(cam_from_world, float).reshape(-1, 4, 4)):
        intr = intrinsics[0 if len(intrinsics) == 1 else c]
        uv, depth = project(p, intr, cfw)
        inside = (depth > 0) & np.all((uv > -0.5) & (uv < [intr.width - 0.5,
                                                           intr.height - 0.5]), axis=1)  # fmt: skip
        eye = -cfw[:3, :3].T @ cfw[:3, 3]
        # facing the camera (closed surfaces are never seen from behind; this also
        # covers rays that slip through an edge of the ray caster's mesh)
        facing = np.einsum("ij,ij->i", eye - p, normals) > 0
        todo = inside & facing
        if cap is not None:
            todo &= count < cap
        idx = np.flatnonzero(todo)
        if len(idx) == 0:
            continue
        d = p[idx] - eye  # [M, 3]: t = 1 at the point
        rays = np.concatenate([np.broadcast_to(eye, d.shape), d], 1).astype(np.float32)
        t = scene.cast_rays(o3d.core.Tensor(rays))["t_hit"].numpy()
        count[idx[t >= 1.0 - 1e-4]] += 1  # nothing in between (inf: no hit at all)
    return count


def distances_to_mesh(points: np.ndarray, vertices: np.ndarray, faces: np.ndarray) -> np.ndarray:
    """Unsigned distance [N] of each point to the mesh surface."""
    scene = _scene(vertices, faces)
    q = o3d.core.Tensor(np.asarray(points, np.float32))
    return scene.compute_distance(q).numpy().astype(np.float64)


def outward_distances(points: np.ndarray, vertices: np.ndarray, faces: np.ndarray) -> np.ndarray:
    """Signed distance [N] of each point to the mesh surface: + outside, along the closest
    triangle's outward normal (outward: the winding that gives the mesh a positive volume;
    needs no closed mesh, unlike a parity test)."""
    v, f = np.asarray(vertices, np.float64), np.asarray(faces)
    scene = _scene(v, f)
    q = o3d.core.Tensor(np.asarray(points, np.float32))
    hit = scene.compute_closest_points(q)
    closest = hit["points"].numpy().astype(np.float64)  # [N, 3]
    tri = hit["primitive_ids"].numpy()
    n = face_normals(v, f)[tri] * (1.0 if signed_volume(v, f) >= 0 else -1.0)  # [N, 3]
    diff = np.asarray(points, np.float64) - closest
    return np.linalg.norm(diff, axis=1) * np.where(np.einsum("ij,ij->i", diff, n) < 0, -1.0, 1.0)


def outward_summary_mm(signed_m: np.ndarray) -> dict:
    """median / p95 / p99 / max in mm of ``outward_distances`` (metres): a box's extents
    exceed the truth by about the largest bump on each side; a biased median is a scale
    error."""
    d = np.asarray(signed_m, float) * 1e3
    return {"median": float(np.median(d)), "p95": float(np.percentile(d, 95)),
            "p99": float(np.percentile(d, 99)), "max": float(d.max())}  # fmt: skip


def chamfer(
    rec_points: np.ndarray,  # [N, 3] samples of the reconstruction
    rec_vertices: np.ndarray,
    rec_faces: np.ndarray,
    gt_points: np.ndarray,  # [M, 3] samples of the (visible) ground-truth surface
    gt_vertices: np.ndarray,
    gt_faces: np.ndarray,
) -> dict:
    """Distances in the meshes' units: accuracy, completeness, Chamfer = their mean."""
    acc = distances_to_mesh(rec_points, gt_vertices, gt_faces)
    comp = distances_to_mesh(gt_points, rec_vertices, rec_faces)

    def stats(d: np.ndarray) -> dict:
        return {"mean": float(d.mean()), "median": float(np.median(d)),
                "p90": float(np.percentile(d, 90)), "max": float(d.max())}  # fmt: skip

    return {"accuracy": stats(acc), "completeness": stats(comp),
            "chamfer": float((acc.mean() + comp.mean()) / 2)}  # fmt: skip


def surface_colors(
    mesh: TexturedMesh, points: np.ndarray, shaded: bool = True
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(colour [N, 3] in [0, 1], distance [N], triangle [N]) at the closest surface point.

    ``shaded``: times the synthetic renderer's Lambert factor of that triangle seen from
    outside (ambient + diffuse * max(0, n . light)), which is what its frames show.
    """
    scene = _scene(mesh.vertices, mesh.triangles)
    q = o3d.core.Tensor(np.asarray(points, np.float32))
    ans = scene.compute_closest_points(q)
    tri = ans["primitive_ids"].numpy().astype(np.int64)
    ab = ans["primitive_uvs"].numpy().astype(np.float64)  # (a, b): (1-a-b) v0 + a v1 + b v2
    w = np.stack([1 - ab[:, 0] - ab[:, 1], ab[:, 0], ab[:, 1]], 1)
    uv = np.einsum("nk,nkc->nc", w, mesh.triangle_uvs[tri].astype(np.float64))
    tex = rgba8(mesh.texture)
    th, tw = tex.shape[:2]
    rgb = lookup(tex, uv[:, 0] * tw - 0.5, (1 - uv[:, 1]) * th - 0.5)[:, :3] / 255.0
    if shaded:
        n = face_normals(mesh.vertices, mesh.triangles)[tri] * winding_sign(mesh)
        rgb = rgb * (AMBIENT + DIFFUSE * np.maximum(0, n @ LIGHT_DIR))[:, None]
    dist = np.linalg.norm(ans["points"].numpy() - np.asarray(points, np.float32), axis=1)
    return rgb.astype(np.float32), dist.astype(np.float64), tri
