"""Decimation that keeps the mesh closed, metric and coloured.

fast-simplification (quadric edge collapse) reduces the face count to a target.
Quadric collapse can pinch the surface (non-manifold edges or vertices) when it is
aggressive, so the result is checked like ``pipeline/field/extract.py::mesh_stats``
(every edge on exactly two faces, every vertex one fan) and, when broken, redone
with a gentler ``agg``; then open3d's clean-up (degenerate / duplicate / non-manifold
removal) of that result; open3d's own quadric decimation is the last resort. A closed
result must also have no faces that cross (open3d's self-intersection test, block by
block: pipeline/mesh/check.py), or the next try runs: a collapse can fold the surface
through itself where it is flat (the demo's table cut: 2 crossing pairs once), and
open3d's ``is_watertight`` then says no. When every closed try has some, the one with
the fewest is kept. Every try is part of the result, so the stage's metrics say which.

Collapse moves vertices to quadric-optimal positions on the surface: nothing is
rescaled (metres in, metres out); the distance between the surfaces is measured.
Vertex colours come from the nearest original vertex.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import fast_simplification
import numpy as np
import open3d as o3d

from pipeline.errors import ReconstructionError
from pipeline.mesh.check import self_intersecting_pairs

AGG_SCHEDULE = (7.0, 3.0, 1.0)  # fast-simplification's default first, then gentler


@dataclass
class Decimated:
    vertices_m: np.ndarray  # [V, 3]
    faces: np.ndarray  # [F, 3] int64, winding kept
    colors: np.ndarray | None  # [V, 3] float in [0, 1]
    method: str  # "none" | "fast_simplification" | "fast_simplification+cleanup" | "open3d"
    agg: float | None = None
    attempts: list[dict] = field(default_factory=list)  # every try: agg, faces, closed
    # the input's and the kept result's checks (the stage reports them; not redone there)
    input_closed: bool = False
    closed: bool = False
    self_intersecting_pairs: int = 0


def target_face_count(n_faces: int, target_faces: int | None, ratio: float | None) -> int:
    """Faces to keep: ``ratio`` x the input when given, else ``target_faces``."""
    if ratio is not None:
        if not 0 < ratio <= 1:
            raise ValueError(f"ratio must be in (0, 1], got {ratio}")
        return max(4, int(round(n_faces * ratio)))
    if target_faces is None:
        raise ValueError("give target_faces or ratio")
    return max(4, int(target_faces))


def to_open3d(vertices: np.ndarray, faces: np.ndarray) -> o3d.geometry.TriangleMesh:
    return o3d.geometry.TriangleMesh(
        o3d.utility.Vector3dVector(np.asarray(vertices, np.float64)),
        o3d.utility.Vector3iVector(np.asarray(faces, np.int32)),
    )


def is_closed(vertices: np.ndarray, faces: np.ndarray) -> bool:
    """A closed 2-manifold: every edge on exactly two faces, every vertex one fan
    (the ``closed`` of pipeline/field/extract.py::mesh_stats)."""
    if len(faces) == 0:
        return False
    mesh = to_open3d(vertices, faces)
    return bool(mesh.is_edge_manifold(allow_boundary_edges=False) and mesh.is_vertex_manifold())


def clean(vertices: np.ndarray, faces: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """open3d's clean-up: degenerate, duplicated and non-manifold pieces removed."""
    mesh = to_open3d(vertices, faces)
    mesh.remove_duplicated_vertices()
    mesh.remove_degenerate_triangles()
    mesh.remove_duplicated_triangles()
    mesh.remove_non_manifold_edges()
    mesh.remove_unreferenced_vertices()
    return np.asarray(mesh.vertices), np.asarray(mesh.triangles, np.int64)


def nearest_colors(
    src_vertices: np.ndarray, src_colors: np.ndarray, query: np.ndarray
) -> np.ndarray:
    """Colour [Q, 3] of the nearest source vertex of every query point (open3d k-NN)."""
    nns = o3d.core.nns.NearestNeighborSearch(
        o3d.core.Tensor(np.ascontiguousarray(src_vertices, np.float64))
    )
    nns.knn_index()
    idx, _ = nns.knn_search(o3d.core.Tensor(np.ascontiguousarray(query, np.float64)), 1)
    return np.asarray(src_colors)[idx.numpy()[:, 0]]


def _simplify(vertices, faces, target: int, agg: float) -> tuple[np.ndarray, np.ndarray]:
    v, f = fast_simplification.simplify(
        np.asarray(vertices, np.float64), np.asarray(faces, np.int32),
        target_count=target, agg=agg,
    )  # fmt: skip
    return np.asarray(v, np.float64), np.asarray(f, np.int64)


def decimate(
    vertices: np.ndarray,  # [V, 3] metres
    faces: np.ndarray,  # [F, 3]
    colors: np.ndarray | None,  # [V, 3] in [0, 1]
    target_faces: int,
) -> Decimated:
    """``target_faces`` faces, closed when the input is (see module doc)."""
    vertices, faces = np.asarray(vertices, np.float64), np.asarray(faces, np.int64)
    if target_faces >= len(faces):
        closed = is_closed(vertices, faces)
        return Decimated(vertices, faces, colors, "none", input_closed=closed, closed=closed,
                         self_intersecting_pairs=len(self_intersecting_pairs(vertices, faces)))
    must_close = is_closed(vertices, faces)
    attempts: list[dict] = []
    candidates: list[tuple] = []  # closed results (any, for an open input), in try order

    def consider(v, f, method: str, agg: float | None, cleanup: bool) -> bool:
        """Record the try; True when it is closed and no faces cross (stop trying)."""
        ok = is_closed(v, f)
        pairs = len(self_intersecting_pairs(v, f)) if ok else None
        attempts.append({"agg": agg, "faces": len(f), "closed": ok, "cleanup": cleanup,
                         "self_intersecting_pairs": pairs,
                         **({"method": method} if method == "open3d" else {})})  # fmt: skip
        if ok or not must_close:
            candidates.append((v, f, method, agg, pairs, ok))
        return not must_close or (ok and pairs == 0)

    done = False
    for agg in AGG_SCHEDULE:
        v, f = _simplify(vertices, faces, target_faces, agg)
        if done := consider(v, f, "fast_simplification", agg, False):
            break
        if not attempts[-1]["closed"]:  # pinched: open3d's clean-up may mend it
            v, f = clean(v, f)
            if done := consider(v, f, "fast_simplification+cleanup", agg, True):
                break
    if not done:
        mesh = to_open3d(vertices, faces).simplify_quadric_decimation(target_faces)
        consider(np.asarray(mesh.vertices), np.asarray(mesh.triangles, np.int64), "open3d",
                 None, False)  # fmt: skip
    if not candidates:
        raise ReconstructionError(
            f"decimation to {target_faces} faces breaks the closed surface with every "
            f"method tried ({attempts}): raise decimate.target_faces (or decimate.ratio)"
        )
    # the first without crossing faces, else (none was: reported) the one with the fewest
    v, f, method, agg, pairs, ok = min(candidates, key=lambda c: c[4] or 0)
    if pairs is None:  # an open result (open input): its crossings were not tested yet
        pairs = len(self_intersecting_pairs(v, f))
    out_colors = None if colors is None else nearest_colors(vertices, colors, v)
    return Decimated(v, f, out_colors, method, agg, attempts, must_close, ok, pairs)


def surface_distances_m(
    vertices_a: np.ndarray, faces_a: np.ndarray, vertices_b: np.ndarray, faces_b: np.ndarray
) -> dict:
    """Vertex-to-surface distances both ways (metres): mean and max of each side."""
    out = {}
    for name, (pts, v, f) in {"a_to_b": (vertices_a, vertices_b, faces_b),
                              "b_to_a": (vertices_b, vertices_a, faces_a)}.items():  # fmt: skip
        scene = o3d.t.geometry.RaycastingScene()
        scene.add_triangles(np.asarray(v, np.float32), np.asarray(f, np.uint32))
        d = scene.compute_distance(np.asarray(pts, np.float32)).numpy()
        out[name] = {"mean": float(d.mean()), "max": float(d.max())}
    return out

