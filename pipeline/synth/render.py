"""Ray-cast renderer of the synthetic scene (open3d RaycastingScene, CPU).

One scene holds the table, the board paper, the object and any props (distractors,
merged after the object's triangles into one mesh). Per subsample ray: the hit
geometry, the shading of :mod:`pipeline.synth.light` (directional lights plus
ambient, the geometric normal turned towards the camera; optional cast shadows and
a specular term) times the bilinear texture colour; subsamples are box-filtered to
pixels (``supersample`` x ``supersample`` each).

Pixel convention: integer coordinates are pixel centres (OpenCV). Subsample
(a, b) of pixel (u, v) sits at ``(u + (b + 0.5) / ss - 0.5, v + (a + 0.5) / ss - 0.5)``.
With distortion the ray through a pixel is that of its undistorted normalised
coordinates (``pipeline.projection.normalized_coords``: ``cv2.undistortPoints`` iterated
to convergence, checked by
re-projection), so the image is rendered distorted.

Mask and depth are those of the ray through the pixel centre (one extra ray per
pixel where the object may be, for even ``supersample``): mask = that ray hits
the object first; depth = camera z of its hit in metres, inf when it hits
nothing. So the mask is exactly the pixel-centre silhouette of the mesh, with no
dependence on the supersampling (tested against an independent rasteriser).

Fast path: the table and board are planes, so every subsample is first
intersected with them analytically (a homography per plane, the paper only in
the image of its rectangle); only the rays in the image of the object's bounding
box go through the ray caster, and only its object hits are shaded, with
per-triangle texel maps and per-frame facing. ``render_linear(..., reference=True)``
casts every ray and shades every hit the obvious way; the two agree (tested).
Cast shadows on the planes are shadow rays from the plane hits inside the image of
the region the occluders can shade; object hits are shaded per hit when the light
has shadows or gloss, per triangle otherwise.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np
import open3d as o3d

from pipeline.cameras import Intrinsics
from pipeline.params import BoardParams
from pipeline.projection import subsample_grid
from pipeline.render.texels import lookup, rgba8, to_uint8
from pipeline.synth.grid import PlaneAtlas, RayGrid
from pipeline.synth.light import (
    AMBIENT,
    DIFFUSE,
    LIGHT_DIR,
    Lighting,
    Occluders,
    hull_edges,
    shadow_hull,
)
from pipeline.synth.props import merge_meshes, table_image
from pipeline.synth.scene import TABLE_SIDE_M, TABLE_Z_M, TexturedMesh, board_texture, paper_rect

__all__ = ["AMBIENT", "DIFFUSE", "LIGHT_DIR", "Renderer", "RenderResult"]
BG, TABLE, BOARD, OBJECT, PROP = 0, 1, 2, 3, 4  # hit kinds


@dataclass
class Hits:
    """Ray-caster hits of the object and props among a grid's rays."""

    flat: np.ndarray  # [M] flat grid indices
    prim: np.ndarray  # [M] triangle of the merged mesh
    bary: np.ndarray  # [M, 2] open3d primitive_uvs
    t: np.ndarray  # [M] ray parameter (camera z)
    dirs: np.ndarray  # [M, 3] world ray directions R (x, y, 1)


@dataclass
class RenderResult:
    rgb: np.ndarray  # [H, W, 3] uint8
    mask: np.ndarray  # [H, W] bool, object
    depth: np.ndarray | None  # [H, W] float32, camera z in metres, inf = no hit; None: not asked


class Renderer:
    """Renders one placement (object already in world coordinates) from any camera."""

    def __init__(
        self,
        intrinsics: Intrinsics,
        board: BoardParams,
        object_world: TexturedMesh,
        table_seed: int = 0,
        supersample: int = 2,
        lighting: Lighting | None = None,
        props: list[TexturedMesh] | tuple = (),
        table: str = "textured",
    ):
        self.intr, self.ss = intrinsics, supersample
        self.light = Lighting.make() if lighting is None else lighting
        paper = paper_rect(board)
        board_tex, board_texel = board_texture(board)
        table_tex = table_image(table, table_seed)
        centre = np.array([(paper[0] + paper[2]) / 2, (paper[1] + paper[3]) / 2])
        tx0, ty0 = centre - TABLE_SIDE_M / 2
        self.table = (tx0, ty0, tx0 + TABLE_SIDE_M, ty0 + TABLE_SIDE_M)
        self.atlas = PlaneAtlas.build(
            {TABLE: (table_tex, (tx0, ty0), TABLE_SIDE_M / table_tex.shape[0]),
             BOARD: (board_tex, paper[:2], board_texel)},
            shade=self.light.plane_shade,
        )  # fmt: skip
        self.plane_z = {TABLE: TABLE_Z_M, BOARD: 0.0}
        self.paper_corners = np.array([[x, y, 0.0] for x in paper[::2] for y in paper[1::2]])

        mesh = merge_meshes([object_world, *props])
        self.n_object_tris = len(object_world.triangles)
        v, f = mesh.vertices, mesh.triangles
        n = np.cross(v[f[:, 1]] - v[f[:, 0]], v[f[:, 2]] - v[f[:, 0]])
        self.tri_normals = n / np.maximum(np.linalg.norm(n, axis=1, keepdims=True), 1e-30)
        self.tri_offset = np.einsum("ij,ij->i", self.tri_normals, v[f[:, 0]])  # n . p on the plane
        self.tri_shade = np.stack([self.light.lambert(self.tri_normals),
                                   self.light.lambert(-self.tri_normals)]).astype(
            np.float32
        )  # [2, F]: front, back
        self.tri_uvs = mesh.triangle_uvs.astype(np.float32)
        self.obj_tex = rgba8(mesh.texture)
        th, tw = self.obj_tex.shape[:2]
        tex = np.stack([self.tri_uvs[..., 0] * tw - 0.5, (1 - self.tri_uvs[..., 1]) * th - 0.5], -1)
        self.tri_texel = np.concatenate(
            [tex[:, 0], tex[:, 1] - tex[:, 0], tex[:, 2] - tex[:, 0]], -1
        ).astype(np.float32)  # [F, 6]: t0, t1 - t0, t2 - t0
        corners = np.array([[a, b, c] for a in (0, 1) for b in (0, 1) for c in (0, 1)])
        self.boxes = [lo + corners * (hi - lo) for lo, hi in
                      (m.bounds for m in (object_world, *props))]  # [8, 3] each  # fmt: skip
        self.occluders = Occluders(v, f) if self.light.shadows else None
        if self.occluders is not None:
            self.shadow_hulls = [[(h, hull_edges(h[:, :2])) for h in
                                  (shadow_hull(box, d, (0.0, TABLE_Z_M)) for box in self.boxes)]
                                 for d in self.light.directions]  # per light, per item

        self.scene = o3d.t.geometry.RaycastingScene()
        kinds = {}
        for rect, z, kind in ((self.table, TABLE_Z_M, TABLE), (paper, 0.0, BOARD)):
            a, b, c, d = rect
            quad = np.array([[a, b, z], [c, b, z], [c, d, z], [a, d, z]], np.float32)
            kinds[self.scene.add_triangles(quad, np.array([[0, 1, 2], [0, 2, 3]], np.uint32))] = (
                kind
            )
        kinds[self.scene.add_triangles(v.astype(np.float32), f.astype(np.uint32))] = OBJECT
        self.kind_of_gid = np.zeros(max(kinds) + 2, np.uint8)  # last entry: no hit (BG)
        for g, k in kinds.items():
            self.kind_of_gid[g] = k

        self.sub = RayGrid.build(intrinsics, *subsample_grid(intrinsics, supersample))
        # mask and depth come from the ray through each pixel centre
        self.px = self.sub if supersample == 1 else RayGrid.build(
            intrinsics, *subsample_grid(intrinsics, 1)
        )  # fmt: skip

    # --- hits --------------------------------------------------------------------------
    def _plane_map(self, origin, rot, kind, xy) -> np.ndarray:
        """Atlas coordinates [.., 2] where the rays through xy meet the plane of ``kind``."""
        z0 = self.plane_z[kind]
        # the hit of ray d with plane z0 is (o * d_z + (z0 - o_z) * d) / d_z: a homography
        m = np.array([[z0 - origin[2], 0, origin[0]], [0, z0 - origin[2], origin[1]], [0, 0, 1]])
        return cv2.perspectiveTransform(xy, self.atlas.from_world[kind] @ m @ rot)

    def _cone_inside_table(self, origin, rot, grid: RayGrid) -> bool:
        """Do all rays of ``grid`` (all pointing down) meet the table inside its edges?
        They lie in the cone over ``grid.corners``, whose trace on the plane is the convex
        quadrilateral of the corner rays' hits: inside the rectangle iff those are."""
        d = np.c_[grid.corners, np.ones(4)] @ rot.T  # [4, 3]
        p = origin[:2] + ((TABLE_Z_M - origin[2]) / d[:, 2])[:, None] * d[:, :2]
        x0, y0, x1, y1 = self.table
        return bool(np.all((p[:, 0] > x0) & (p[:, 0] < x1) & (p[:, 1] > y0) & (p[:, 1] < y1)))

    def _plane_hits(self, origin, rot, cam_from_world, grid: RayGrid, with_t: bool):
        """Analytic table and paper hits of every ray of ``grid``:
        (atlas coordinates [h, w, 2], kind [h, w] uint8, t [h, w] float32 or None)."""
        all_down = bool(np.all(grid.corners @ rot[2, :2] + rot[2, 2] < 0))
        dz = cv2.transform(grid.xy, rot[2:3]) if with_t or not all_down else None
        coords = self._plane_map(origin, rot, TABLE, grid.xy)
        if all_down and self._cone_inside_table(origin, rot, grid):
            on_table = None  # every ray meets the table plane inside the table
        else:
            on_table = self.atlas.inside(TABLE, coords)
        on_board = np.zeros(grid.xy.shape[:2], bool)
        crop = grid.crop(self.paper_corners, cam_from_world)
        if crop is not None:
            mb = self._plane_map(origin, rot, BOARD, np.ascontiguousarray(grid.xy[crop]))
            ob = self.atlas.inside(BOARD, mb)
            sub = np.ascontiguousarray(coords[crop])
            cv2.copyTo(mb, ob.view(np.uint8), sub)
            coords[crop], on_board[crop] = sub, ob
        if dz is not None:  # rays at or above the horizon hit nothing
            on_board &= dz < 0
            on_table = (dz < 0) if on_table is None else on_table & (dz < 0)
        if on_table is None:
            on_table = ~on_board
        else:
            on_table &= ~on_board
            coords[~(on_board | on_table)] = self.atlas.bg
        kind = on_board.view(np.uint8) * np.uint8(BOARD) + on_table.view(np.uint8) * np.uint8(TABLE)
        if not with_t:
            return coords, kind, None
        height = np.where(on_board, np.float32(origin[2]), np.float32(origin[2] - TABLE_Z_M))
        with np.errstate(divide="ignore"):
            t = np.where(on_board | on_table, height / -dz, np.float32(np.inf))
        return coords, kind, t.astype(np.float32)

    def _cast(self, origin, rot, xy) -> dict[str, np.ndarray]:
        """Ray-caster hits for normalised coordinates xy [N, 2] (all geometry)."""
        rays = np.empty((len(xy), 6), np.float32)
        rays[:, :3] = origin
        rays[:, 3:] = cv2.transform(xy.reshape(-1, 1, 2), rot).reshape(-1, 3)  # R (x, y, 1)
        ans = self.scene.cast_rays(o3d.core.Tensor.from_numpy(rays))
        gid = ans["geometry_ids"].numpy()
        kind = self.kind_of_gid[np.minimum(gid, len(self.kind_of_gid) - 1)]
        prim = ans["primitive_ids"].numpy()
        if self.n_object_tris < len(self.tri_normals):  # props follow the object's triangles
            kind = np.where((kind == OBJECT) & (prim >= self.n_object_tris), np.uint8(PROP), kind)
        return {
            "kind": kind,
            "t": ans["t_hit"].numpy(),
            "rays": rays,
            "prim": prim,
            "bary": ans["primitive_uvs"].numpy(),
        }

    # --- shading -------------------------------------------------------------------------
    def _shade_reference(self, origin, h: dict[str, np.ndarray]) -> np.ndarray:
        """Colours [N, 4] uint8 of ray-caster hits, the obvious way (reference path)."""
        kind, t, rays = h["kind"], h["t"], h["rays"]
        p = rays[:, :3].astype(float) + np.where(np.isfinite(t), t, 0)[:, None] * rays[:, 3:]
        coords = np.empty((len(t), 2))
        coords[:] = self.atlas.bg
        for k in (TABLE, BOARD):
            sel = kind == k
            coords[sel] = (
                p[sel, :2] @ self.atlas.from_world[k][:2, :2].T + self.atlas.from_world[k][:2, 2]
            )
        out = lookup(self.atlas.image, coords[:, 0], coords[:, 1])
        if self.occluders is not None:
            sel = np.flatnonzero((kind == TABLE) | (kind == BOARD))
            out[sel] = self._darken(out[sel], self._plane_factor(origin, p[sel]))
        sel = np.flatnonzero(kind >= OBJECT)
        prim, bary, d = h["prim"][sel], h["bary"][sel].astype(float), rays[sel, 3:]
        # open3d primitive_uvs (a, b): hit = (1 - a - b) v0 + a v1 + b v2 (tested)
        uv = self.tri_uvs[prim]  # [M, 3, 2]
        a, b = bary[:, :1], bary[:, 1:]
        tuv = (1 - a - b) * uv[:, 0] + a * uv[:, 1] + b * uv[:, 2]
        th, tw = self.obj_tex.shape[:2]
        albedo = lookup(self.obj_tex, tuv[:, 0] * tw - 0.5, (1 - tuv[:, 1]) * th - 0.5)
        n = (
            self.tri_normals[prim]
            * -np.sign(np.einsum("ij,ij->i", self.tri_normals[prim], d))[:, None]
        )
        shade, spec = self.light.shade(p[sel], n, origin, self.occluders)
        out[sel] = self._lit(albedo, shade, spec)
        return out

    def _albedo(self, prim, bary) -> np.ndarray:
        """Texture colours [M, 4] uint8 of object and prop hits (fast path)."""
        g = self.tri_texel[prim]  # [M, 6]
        a, b = bary[:, 0], bary[:, 1]
        return lookup(self.obj_tex, g[:, 0] + a * g[:, 2] + b * g[:, 4],
                      g[:, 1] + a * g[:, 3] + b * g[:, 5])  # fmt: skip

    def _shade_object(self, origin, hit: Hits, front: np.ndarray) -> np.ndarray:
        """Colours [M, 4] uint8 of object hits (fast path; same result as the reference)."""
        albedo = self._albedo(hit.prim, hit.bary)
        if self.light.simple:
            tri_shade = np.where(front, self.tri_shade[0], self.tri_shade[1])
            shade = tri_shade[hit.prim][:, None]
            return np.minimum(albedo * shade + np.float32(0.5), 255).astype(np.uint8)
        n = self.tri_normals[hit.prim] * np.where(front[hit.prim], 1.0, -1.0)[:, None]
        p = origin + hit.t[:, None].astype(float) * hit.dirs
        return self._lit(albedo, *self.light.shade(p, n, origin, self.occluders))

    @staticmethod
    def _lit(albedo, shade, spec) -> np.ndarray:
        """albedo [M, 4] uint8 x shade [M] + white specular [M] -> [M, 4] uint8."""
        out = albedo.astype(np.float32)
        out[:, :3] = out[:, :3] * shade[:, None] + 255 * spec[:, None] + 0.5
        return np.minimum(out, 255).astype(np.uint8)

    def _plane_factor(self, origin, points, lights=None) -> np.ndarray:
        """Shadowed over lit shade [N] of table / paper points [N, 3]; ``lights`` [N, K]:
        the lights whose shadow rays are cast (None: all)."""
        up = np.broadcast_to(np.array([0.0, 0.0, 1.0]), points.shape)
        shade = self.light.shade(points, up, origin, self.occluders, lights, specular=False)[0]
        return shade / self.light.plane_shade

    @staticmethod
    def _darken(colour, factor) -> np.ndarray:
        out = colour.astype(np.float32)
        out[:, :3] = out[:, :3] * factor[:, None].astype(np.float32) + 0.5
        return np.minimum(out, 255).astype(np.uint8)

    def _shadow_planes(self, cam_from_world, origin, colour, kind, coords) -> None:
        """Darken, in place, the plane subsamples that the occluders shade: shadow rays
        towards a light only where the plane hit lies in the hull of an item's shadow."""
        cand = []  # (flat indices, light)
        for k, hulls in enumerate(self.shadow_hulls):
            for pts, edges in hulls:
                crop = self.sub.crop(pts, cam_from_world)
                if crop is not None:
                    cand.append((self._in_hull(crop, kind, coords, edges), k))
        if not cand:
            return
        lights = np.zeros((kind.size, len(self.shadow_hulls)), bool)  # [H * W, K]
        for f, k in cand:
            lights[f, k] = True
        flat = np.flatnonzero(lights.any(1))
        lights = lights[flat]
        k = kind.reshape(-1)[flat]
        xy = self._world_xy(k, coords.reshape(-1, 2)[flat]).astype(float)
        points = np.c_[xy, np.where(k == BOARD, 0.0, TABLE_Z_M)]
        block = colour.reshape(-1, 4)
        block[flat] = self._darken(block[flat], self._plane_factor(origin, points, lights))

    def _world_xy(self, kind, coords) -> np.ndarray:
        """World xy [N, 2] float32 of plane hits from their atlas coordinates [N, 2]."""
        xy = np.empty((len(kind), 2), np.float32)
        for kd in (TABLE, BOARD):
            m = kind == kd
            a = self.atlas.from_world[kd]  # diagonal affine: world -> atlas
            xy[m] = (coords[m] - a[:2, 2]) / np.diag(a)[:2]
        return xy

    def _in_hull(self, crop, kind, coords, edges) -> np.ndarray:
        """Flat indices of the plane subsamples in ``crop`` whose hit lies in the hull."""
        rs, cs = crop
        k, c = kind[rs, cs].reshape(-1), coords[rs, cs].reshape(-1, 2)
        idx = np.flatnonzero((k == TABLE) | (k == BOARD))
        xy = self._world_xy(k[idx], c[idx])
        idx = idx[np.all(xy @ edges[:, :2].T + edges[:, 2] >= 0, axis=1)]
        width = cs.stop - cs.start
        return (rs.start + idx // width) * kind.shape[1] + cs.start + idx % width

    # --- frames ----------------------------------------------------------------------------
    def render_linear(
        self, cam_from_world: np.ndarray, reference: bool = False, depth: bool = True
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray | None]:
        """-> (linear rgb [H, W, 3] float32, mask [H, W] bool, depth [H, W] float32 or None).

        rgb: box filter of the subsamples; mask and depth: the ray through the pixel centre.
        """
        rot = cam_from_world[:3, :3].T  # world_from_cam rotation
        origin = -rot @ cam_from_world[:3, 3]
        if reference:
            colour, kind, t = self._reference(origin, rot, self.sub)
            if self.px is not self.sub:
                _, kind, t = self._reference(origin, rot, self.px, shade=False)
            return self._box(colour), kind == OBJECT, t if depth else None
        same = self.px is self.sub
        coords, sub_kind, t = self._plane_hits(
            origin, rot, cam_from_world, self.sub, depth and same
        )
        colour = cv2.remap(self.atlas.image, coords, None, cv2.INTER_LINEAR,
                           borderMode=cv2.BORDER_REPLICATE)  # fmt: skip
        if self.occluders is not None:
            self._shadow_planes(cam_from_world, origin, colour, sub_kind, coords)
        kind = sub_kind
        if not same:
            kind = np.zeros(self.px.xy.shape[:2], np.uint8)
            if depth:
                _, kind, t = self._plane_hits(origin, rot, cam_from_world, self.px, True)
        # the object over the planes, where the ray caster hits it
        front = self.tri_normals @ origin > self.tri_offset  # eye on the normal's side
        hit = self._cast_object(origin, rot, cam_from_world, self.sub, sub_kind)
        if hit is not None:
            colour.reshape(-1, 4)[hit.flat] = self._shade_object(origin, hit, front)
        if not same:
            hit = self._cast_object(origin, rot, cam_from_world, self.px, kind)
        if depth and hit is not None:
            t.reshape(-1)[hit.flat] = hit.t
        return self._box(colour), kind == OBJECT, t

    def _cast_object(self, origin, rot, cam_from_world, grid: RayGrid, kind: np.ndarray):
        """Cast the rays of ``grid`` that may hit the object or a prop (one crop each); mark
        their hits in ``kind``. -> Hits, or None."""
        parts = []
        for box in self.boxes:
            crop = grid.crop(box, cam_from_world)
            if crop is None:
                continue
            rs, cs = crop
            xy = grid.xy[rs, cs]
            h = self._cast(origin, rot, xy.reshape(-1, 2))
            i = np.flatnonzero(h["kind"] >= OBJECT)
            flat = (rs.start + i // xy.shape[1]) * grid.xy.shape[1] + cs.start + i % xy.shape[1]
            parts.append((flat, h["kind"][i], h["prim"][i], h["bary"][i], h["t"][i],
                          h["rays"][i, 3:]))  # fmt: skip
        if not parts:
            return None
        cols = parts[0]
        if len(parts) > 1:  # overlapping crops cast some rays twice, with equal answers
            cols = [np.concatenate(c) for c in zip(*parts, strict=True)]
            _, first = np.unique(cols[0], return_index=True)
            cols = [c[first] for c in cols]
        kind.reshape(-1)[cols[0]] = cols[1]
        return Hits(cols[0], cols[2], cols[3], cols[4], cols[5])

    def _reference(self, origin, rot, grid: RayGrid, shade: bool = True):
        """Every ray of ``grid`` through the ray caster: (colour | None, kind, t)."""
        h = self._cast(origin, rot, grid.xy.reshape(-1, 2))
        shape = grid.xy.shape[:2]
        colour = self._shade_reference(origin, h).reshape(*shape, 4) if shade else None
        return colour, h["kind"].reshape(shape), h["t"].reshape(shape)

    def _box(self, colour: np.ndarray) -> np.ndarray:
        """Subsamples [hs, ws, 4] uint8 -> pixels [H, W, 3] float32 (exact block means)."""
        if self.ss > 1:
            colour = cv2.resize(colour, (self.intr.width, self.intr.height),
                                interpolation=cv2.INTER_AREA)  # fmt: skip
        return colour[..., :3].astype(np.float32) / np.float32(255)

    def render(
        self, cam_from_world: np.ndarray, gain: float = 1.0, depth: bool = True
    ) -> RenderResult:
        rgb, mask, depth = self.render_linear(cam_from_world, depth=depth)
        return RenderResult(to_uint8(rgb * gain), mask, depth)
