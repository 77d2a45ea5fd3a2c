"""Rerender a triangle mesh (vertex colours or one texture) into a camera.

Used to score reconstructions against video frames (the paper's MAE / RMSE / PSNR
of rerendered meshes) and to compare meshes with the synthetic ground truth.

One ray per pixel centre (integer pixel coordinates, OpenCV convention); with lens
distortion the ray of a pixel is that of its undistorted normalised coordinates
(``pipeline.projection.normalized_coords``), so the image comes out distorted like
the frames. Colours are unlit: vertex colours interpolated barycentrically, or the
bilinear texel at the interpolated UV (``TexturedMesh`` convention, v up). Depth is
the camera z of the hit in the mesh's units, ``inf`` where the ray hits nothing.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import open3d as o3d

from pipeline.cameras import Intrinsics
from pipeline.projection import pixel_grid_coords
from pipeline.render.texels import lookup, rgba8
from pipeline.synth.scene import TexturedMesh

NO_HIT = -1


@dataclass
class MeshRender:
    rgb: np.ndarray  # [H, W, 3] float32 in [0, 1]; background colour where mask is False
    mask: np.ndarray  # [H, W] bool, the ray through the pixel centre hits the mesh
    depth: np.ndarray  # [H, W] float32 camera z of the hit, inf = no hit
    triangle: np.ndarray  # [H, W] int64 triangle index, NO_HIT (-1) = none
    bary: np.ndarray  # [H, W, 2] float32 open3d (a, b): hit = (1-a-b) v0 + a v1 + b v2


class MeshRenderer:
    """A mesh in a ray-casting scene, rendered into any number of cameras.

    Give ``vertex_colors`` [V, 3] in [0, 1], or ``triangle_uvs`` [F, 3, 2] with a
    ``texture`` [H, W, 3] float in [0, 1] (row 0 = top, v up), or neither (white).
    """

    def __init__(
        self,
        vertices: np.ndarray,  # [V, 3]
        faces: np.ndarray,  # [F, 3] int
        vertex_colors: np.ndarray | None = None,  # [V, 3]
        *,
        triangle_uvs: np.ndarray | None = None,  # [F, 3, 2]
        texture: np.ndarray | None = None,  # [Ht, Wt, 3]
        background: tuple[float, float, float] = (0.0, 0.0, 0.0),
    ):
        self.vertices = np.asarray(vertices, dtype=np.float64)
        self.faces = np.asarray(faces, dtype=np.int64).reshape(-1, 3)
        if len(self.faces) == 0:
            raise ValueError("mesh has no faces")
        if (triangle_uvs is None) != (texture is None):
            raise ValueError("give triangle_uvs and texture together")
        if vertex_colors is not None and texture is not None:
            raise ValueError("give vertex colours or a texture, not both")
        self.vertex_colors = None
        if vertex_colors is not None:
            self.vertex_colors = np.asarray(vertex_colors, dtype=np.float32).reshape(-1, 3)
            if len(self.vertex_colors) != len(self.vertices):
                raise ValueError("one colour per vertex")
        self.triangle_uvs = None if triangle_uvs is None else np.asarray(triangle_uvs, np.float32)
        self.texture = None if texture is None else rgba8(np.asarray(texture, np.float32))
        self.background = np.asarray(background, np.float32)
        self.scene = o3d.t.geometry.RaycastingScene()
        self.scene.add_triangles(self.vertices.astype(np.float32), self.faces.astype(np.uint32))

    @classmethod
    def from_textured(cls, mesh: TexturedMesh, **kw) -> MeshRenderer:
        return cls(mesh.vertices, mesh.triangles, triangle_uvs=mesh.triangle_uvs,
                   texture=mesh.texture, **kw)  # fmt: skip

    def rays(self, intr: Intrinsics, cam_from_world: np.ndarray) -> np.ndarray:
        """Rays [H*W, 6] (origin, direction with camera z = 1) through every pixel centre."""
        xy = pixel_grid_coords(intr).reshape(-1, 2)  # [H*W, 2]
        rot = np.asarray(cam_from_world, float)[:3, :3].T  # world_from_cam rotation
        origin = -rot @ np.asarray(cam_from_world, float)[:3, 3]
        rays = np.empty((len(xy), 6), np.float32)
        rays[:, :3] = origin
        rays[:, 3:] = np.c_[xy, np.ones(len(xy))] @ rot.T  # t_hit is then the camera z
        return rays

    def render(self, intr: Intrinsics, cam_from_world: np.ndarray) -> MeshRender:
        rays = self.rays(intr, cam_from_world)
        ans = self.scene.cast_rays(o3d.core.Tensor.from_numpy(rays))
        t = ans["t_hit"].numpy()  # [N]
        hit = np.isfinite(t)
        tri = np.where(hit, ans["primitive_ids"].numpy().astype(np.int64), NO_HIT)
        bary = ans["primitive_uvs"].numpy()  # [N, 2]
        rgb = np.empty((len(t), 3), np.float32)
        rgb[:] = self.background
        rgb[hit] = self.shade(tri[hit], bary[hit])
        shape = (intr.height, intr.width)
        return MeshRender(
            rgb.reshape(*shape, 3), hit.reshape(shape), t.reshape(shape).astype(np.float32),
            tri.reshape(shape), np.where(hit[:, None], bary, 0).reshape(*shape, 2),
        )  # fmt: skip

    def shade(self, tri: np.ndarray, bary: np.ndarray) -> np.ndarray:
        """Colours [M, 3] at hits on triangles ``tri`` [M] with barycentrics [M, 2]."""
        a, b = bary[:, :1].astype(np.float32), bary[:, 1:].astype(np.float32)
        w = np.concatenate([1 - a - b, a, b], axis=1)  # [M, 3] weights of v0, v1, v2
        if self.vertex_colors is not None:
            c = self.vertex_colors[self.faces[tri]]  # [M, 3 vertices, 3]
            return np.clip(np.einsum("mk,mkc->mc", w, c), 0, 1)
        if self.texture is not None:
            uv = np.einsum("mk,mkc->mc", w, self.triangle_uvs[tri])  # [M, 2]
            th, tw = self.texture.shape[:2]
            texel = lookup(self.texture, uv[:, 0] * tw - 0.5, (1 - uv[:, 1]) * th - 0.5)
            return texel[:, :3].astype(np.float32) / np.float32(255)
        return np.ones((len(tri), 3), np.float32)


def render_mesh(
    vertices: np.ndarray,
    faces: np.ndarray,
    vertex_colors: np.ndarray | None,
    intr: Intrinsics,
    cam_from_world: np.ndarray,
    background: tuple[float, float, float] = (0.0, 0.0, 0.0),
) -> MeshRender:
    """One-off render of a vertex-coloured mesh (build a MeshRenderer for many views)."""
    return MeshRenderer(vertices, faces, vertex_colors, background=background).render(
        intr, cam_from_world
    )
