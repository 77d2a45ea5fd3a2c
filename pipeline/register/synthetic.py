"""Partial meshes and validation views from synthetic ground truth (tests, benchmarks)."""

from __future__ import annotations

import numpy as np

from pipeline.register.cloud import PartialMesh
from pipeline.register.validate import ViewSet
from pipeline.synth.scene import TexturedMesh


def _grid(n: int) -> tuple[np.ndarray, np.ndarray]:
    """Barycentric grid of a triangle cut into n^2: weights [P, 3] and faces [n^2, 3]."""
    ij = [(i, j) for i in range(n + 1) for j in range(n + 1 - i)]
    index = {p: k for k, p in enumerate(ij)}
    w = np.array([(1 - (i + j) / n, i / n, j / n) for i, j in ij])
    faces = []
    for i in range(n):
        for j in range(n - i):
            faces.append((index[i, j], index[i + 1, j], index[i, j + 1]))
            if i + j < n - 1:
                faces.append((index[i + 1, j], index[i + 1, j + 1], index[i, j + 1]))
    return w, np.array(faces)


def texture_lookup(texture: np.ndarray, uv: np.ndarray) -> np.ndarray:
    """Nearest texel colours [N, 3] at OBJ uv [N, 2] (v up; row 0 of the image = top)."""
    h, w = texture.shape[:2]
    col = np.clip(np.floor(uv[:, 0] * w), 0, w - 1).astype(int)
    row = np.clip(np.floor((1.0 - uv[:, 1]) * h), 0, h - 1).astype(int)
    return np.asarray(texture[row, col, :3], float)


def dense_colored(mesh: TexturedMesh, max_edge_m: float) -> PartialMesh:
    """The textured mesh as a fine vertex-coloured one (edges <= max_edge_m), like the
    partial meshes of the field. Triangles are split independently (edges not shared)."""
    verts, faces, colors = [], [], []
    offset = 0
    tris = mesh.vertices[mesh.triangles]  # [F, 3, 3]
    for f in range(len(tris)):
        edge = max(np.linalg.norm(tris[f, a] - tris[f, b]) for a, b in ((0, 1), (1, 2), (2, 0)))
        w, sub = _grid(max(1, int(np.ceil(edge / max_edge_m))))
        verts.append(w @ tris[f])
        colors.append(texture_lookup(mesh.texture, w @ mesh.triangle_uvs[f].astype(float)))
        faces.append(sub + offset)
        offset += len(w)
    return PartialMesh(np.concatenate(verts), np.concatenate(faces), np.concatenate(colors))


def gt_views(gt, video: str, n_views: int, max_side_px: int) -> ViewSet:
    """ViewSet of a synthetic capture's video from its ground-truth cameras and masks."""
    v = gt.videos[video]
    pick = np.unique(np.linspace(0, len(v.frame_index) - 1, n_views).round().astype(int))
    masks = [v.mask(int(v.frame_index[i])) for i in pick]
    cams = v.cam_from_world[pick]
    return ViewSet.build([gt.intrinsics] * len(pick), cams, masks, n_views, max_side_px)
