"""Is a triangle mesh watertight in open3d's sense: closed, and no two faces cross?

open3d's ``TriangleMesh.is_self_intersecting`` (what ``is_watertight`` adds to the
closedness test) compares every pair of faces: 1.1 s for 20k faces, 596 s for the
demo's 448k-face mesh on this 2-core machine. ``self_intersecting_pairs`` runs the same
open3d test block by block: the faces are split into spatial blocks (quantiles of the
face centres), each block takes every face whose bounding box overlaps it, so two faces
that cross do so inside some block where both are present; open3d's own test runs on
each block (7 s for the 448k faces, alone). ``self_intersecting_pairs_reference`` is the
one-call open3d test, the slow reference it is tested against.
"""

from __future__ import annotations

import numpy as np
import open3d as o3d

FACES_PER_BLOCK = 4000  # open3d's test is quadratic in a block's faces


def _open3d_pairs(vertices: np.ndarray, faces: np.ndarray) -> np.ndarray:
    mesh = o3d.geometry.TriangleMesh(
        o3d.utility.Vector3dVector(np.asarray(vertices, np.float64)),
        o3d.utility.Vector3iVector(np.asarray(faces, np.int32)),
    )
    return np.asarray(mesh.get_self_intersecting_triangles(), np.int64).reshape(-1, 2)


def _sorted_unique(pairs: np.ndarray) -> np.ndarray:
    """Pairs [P, 2] as (i < j) rows, each once, in order."""
    pairs = np.sort(pairs, 1)
    return np.unique(pairs, axis=0) if len(pairs) else pairs


def self_intersecting_pairs_reference(vertices: np.ndarray, faces: np.ndarray) -> np.ndarray:
    """Pairs [P, 2] (i < j, sorted) of faces that cross: open3d's test in one call."""
    return _sorted_unique(_open3d_pairs(vertices, faces))


def self_intersecting_pairs(
    vertices: np.ndarray,  # [V, 3]
    faces: np.ndarray,  # [F, 3]
    faces_per_block: int = FACES_PER_BLOCK,
) -> np.ndarray:
    """Pairs [P, 2] (i < j, sorted) of faces that cross: open3d's test per block."""
    v, f = np.asarray(vertices, np.float64), np.asarray(faces, np.int64)
    if len(f) <= faces_per_block:
        return self_intersecting_pairs_reference(v, f)
    tri = v[f]  # [F, 3, 3]
    lo, hi = tri.min(1), tri.max(1)  # [F, 3] face bounding boxes
    k = int(np.ceil((len(f) / faces_per_block) ** (1 / 3)))
    cuts = [np.quantile(tri[:, :, a].mean(1), np.linspace(0, 1, k + 1)) for a in range(3)]
    for a in range(3):  # the outer blocks reach the mesh's bounds, not just the centres'
        cuts[a][0], cuts[a][-1] = lo[:, a].min(), hi[:, a].max()
    found = []
    for i in range(k):
        for j in range(k):
            for m in range(k):
                b0 = np.array([cuts[0][i], cuts[1][j], cuts[2][m]])  # [3]
                b1 = np.array([cuts[0][i + 1], cuts[1][j + 1], cuts[2][m + 1]])
                sel = np.nonzero(np.all((hi >= b0) & (lo <= b1), 1))[0]
                if len(sel) < 2:
                    continue
                # the block's own vertex list: open3d's cost grows with it too
                used, local = np.unique(f[sel], return_inverse=True)
                pairs = _open3d_pairs(v[used], local.reshape(-1, 3))
                found.append(sel[pairs])
    return _sorted_unique(np.concatenate(found)) if found else np.zeros((0, 2), np.int64)
