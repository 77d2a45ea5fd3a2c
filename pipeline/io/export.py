"""The textured exports: ``mesh.obj`` + ``mesh.mtl`` + ``mesh.png`` and ``mesh.glb``.

Metres, in the output frame, as given. The OBJ keeps the mesh's own vertices (one
``vt`` per triangle corner, pipeline/io/mesh.py::write_obj); the GLB (glTF 2.0
binary, texture embedded) is written by trimesh: open3d 0.20 writes no textures
or UVs to glTF. glTF needs one UV per vertex, so it gets the atlas' split vertices
(``Atlas.vmapping``); trimesh flips v to glTF's top-left origin on export.
The material is plain diffuse (metallic 0, roughness 1).

With a ``SurfaceSupport`` (pipeline/texture/support.py) the folder also holds
``unsupported.ply``, the mesh coloured red where neither texture nor silhouettes pin it
(blue: seen by no frame either), grey elsewhere, and ``unsupported.json``, its summary
(the report reads it).
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import trimesh
from PIL import Image

from pipeline.io.atomic import atomic_dir, write_json
from pipeline.io.field import write_ply
from pipeline.io.mesh import write_obj
from pipeline.synth.scene import TexturedMesh
from pipeline.texture.atlas import Atlas
from pipeline.texture.support import SurfaceSupport

OBJ, MTL, PNG, GLB = "mesh.obj", "mesh.mtl", "mesh.png", "mesh.glb"
SUPPORT_PLY, SUPPORT_JSON = "unsupported.ply", "unsupported.json"


def textured_mesh(vertices: np.ndarray, faces: np.ndarray, atlas: Atlas,
                  texture: np.ndarray) -> TexturedMesh:  # fmt: skip
    uvs = atlas.triangle_uvs().astype(np.float32)  # [F, 3, 2]
    return TexturedMesh(np.asarray(vertices, np.float64), np.asarray(faces, np.int32), uvs,
                        np.asarray(texture, np.float32))  # fmt: skip


def texture_uint8(texture: np.ndarray) -> np.ndarray:
    return np.clip(np.asarray(texture) * 255.0 + 0.5, 0, 255).astype(np.uint8)


def glb_bytes(vertices: np.ndarray, atlas: Atlas, texture: np.ndarray) -> bytes:
    """A GLB of the atlas-split mesh with the texture embedded (PNG)."""
    material = trimesh.visual.material.PBRMaterial(
        baseColorTexture=Image.fromarray(texture_uint8(texture)),
        metallicFactor=0.0, roughnessFactor=1.0, doubleSided=False,
    )  # fmt: skip
    visual = trimesh.visual.TextureVisuals(uv=atlas.uvs.astype(np.float64), material=material)
    mesh = trimesh.Trimesh(np.asarray(vertices, np.float64)[atlas.vmapping], atlas.faces,
                           visual=visual, process=False)  # fmt: skip
    return mesh.export(file_type="glb")


def write_support(out_dir: Path, vertices: np.ndarray, faces: np.ndarray,
                  support: SurfaceSupport) -> None:  # fmt: skip
    """``unsupported.ply`` (flagged vertices coloured) and ``unsupported.json`` (summary)."""
    write_ply(out_dir / SUPPORT_PLY, vertices, faces, support.vertex_colors(), comments=[
        "red: neither textured in any frame that sees it nor on any silhouette's rim",
        "blue: the same, and seen by no frame", "grey: supported"])  # fmt: skip
    write_json(out_dir / SUPPORT_JSON, support.summary())


def write_textured(out_dir: str | Path, vertices: np.ndarray, faces: np.ndarray, atlas: Atlas,
                   texture: np.ndarray, support: SurfaceSupport | None = None,
                   ) -> dict[str, Path]:  # fmt: skip
    """OBJ + MTL + PNG + GLB (+ the unsupported surface's PLY and JSON) in ``out_dir``,
    all or nothing."""
    out_dir = Path(out_dir)
    glb = glb_bytes(vertices, atlas, texture)
    with atomic_dir(out_dir) as tmp:
        write_obj(textured_mesh(vertices, faces, atlas, texture), tmp / OBJ)
        (tmp / GLB).write_bytes(glb)
        if support is not None:
            write_support(tmp, vertices, faces, support)
    names = (OBJ, MTL, PNG, GLB) + (() if support is None else (SUPPORT_PLY, SUPPORT_JSON))
    return {name: out_dir / name for name in names}
