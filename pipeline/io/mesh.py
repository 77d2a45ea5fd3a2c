"""Textured meshes on disk: Wavefront OBJ + MTL + texture image.

Reading uses open3d (``enable_post_processing=False`` keeps the file's vertices and
per-corner UVs). Writing is a few lines of our own: open3d writes coordinates
with 6 significant digits, too coarse for a ground-truth mesh (micrometres).
"""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np
import open3d as o3d

from pipeline.errors import InputError
from pipeline.synth.scene import TexturedMesh


def read_obj(path: str | Path, scale: float = 1.0) -> TexturedMesh:
    """OBJ with at most one texture; ``scale`` converts file units to metres."""
    path = Path(path)
    if not path.is_file():
        raise InputError(f"mesh {path} not found: give an existing .obj file")
    mesh = o3d.io.read_triangle_mesh(str(path), enable_post_processing=False)
    tris = np.asarray(mesh.triangles, np.int32)
    if len(tris) == 0:
        raise InputError(f"mesh {path} has no triangles (is it a valid OBJ?)")
    uvs = np.asarray(mesh.triangle_uvs, np.float32)
    textures = [np.asarray(t) for t in mesh.textures if not t.is_empty()]
    if len(textures) > 1:
        raise InputError(
            f"mesh {path} uses {len(textures)} textures; bake them into one image first"
        )
    if textures and len(uvs) == 3 * len(tris):
        tex = textures[0][::-1]  # open3d stores textures bottom row first; ours: top first
        tex = tex[..., :3] if tex.ndim == 3 else np.repeat(tex[..., None], 3, axis=2)
        scale_px = 65535.0 if tex.dtype == np.uint16 else 255.0
        texture = tex.astype(np.float32) / scale_px
        uvs = uvs.reshape(-1, 3, 2)
    else:  # untextured: plain light grey
        texture = np.full((4, 4, 3), 0.7, np.float32)
        uvs = np.full((len(tris), 3, 2), 0.5, np.float32)
    # open3d splits vertices per (v, vt) pair; UVs live per triangle corner here, so
    # merging equal positions back is lossless and restores the file's connectivity
    verts, inverse = np.unique(np.asarray(mesh.vertices, np.float64), axis=0, return_inverse=True)
    tris = inverse.reshape(-1)[tris].astype(np.int32)
    return TexturedMesh(verts * scale, tris, uvs, texture)


def write_obj(mesh: TexturedMesh, path: str | Path) -> Path:
    """Write ``path`` (.obj) plus ``<stem>.mtl`` and ``<stem>.png`` beside it."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    stem = path.stem
    tex = np.clip(mesh.texture * 255.0 + 0.5, 0, 255).astype(np.uint8)
    if not cv2.imwrite(str(path.with_suffix(".png")), tex[..., ::-1]):
        raise InputError(f"could not write {path.with_suffix('.png')}")
    path.with_suffix(".mtl").write_text(
        f"newmtl {stem}\nKa 1 1 1\nKd 1 1 1\nKs 0 0 0\nmap_Kd {stem}.png\n"
    )
    n = len(mesh.triangles)
    faces = np.arange(1, 3 * n + 1).reshape(n, 3)  # one vt per triangle corner
    f = np.stack([mesh.triangles + 1, faces], -1).reshape(n, 6)
    with open(path, "w") as out:
        out.write(f"# NeuralMeshing mesh, metres\nmtllib {stem}.mtl\n")
        np.savetxt(out, mesh.vertices, fmt="v %.9g %.9g %.9g")
        np.savetxt(out, mesh.triangle_uvs.reshape(-1, 2), fmt="vt %.9g %.9g")
        out.write(f"usemtl {stem}\n")
        np.savetxt(out, f, fmt="f %d/%d %d/%d %d/%d")
    return path
