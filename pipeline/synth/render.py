"""Ray-cast renderer of the synthetic scene (open3d RaycastingScene, CPU).

One scene holds the table, the board paper and the object. Per subsample ray:
the hit geometry, Lambert shading (fixed directional light plus ambient, the
geometric normal turned towards the camera) times the bilinear texture colour;
subsamples are box-filtered to pixels (``supersample`` x ``supersample`` each).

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
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np
import open3d as o3d

from pipeline.cameras import Intrinsics
from pipeline.params import BoardParams
from pipeline.projection import normalized_coords, subsample_grid
from pipeline.render.texels import lookup, rgba8, to_uint8
from pipeline.synth.scene import (
    TABLE_SIDE_M,
    TABLE_Z_M,
    TexturedMesh,
    board_texture,
    paper_rect,
    table_texture,
)

LIGHT_DIR = np.array([0.35, -0.45, 0.82]) / np.linalg.norm([0.35, -0.45, 0.82])  # to the light
AMBIENT, DIFFUSE = 0.35, 0.65
BACKGROUND = np.array([0.5, 0.5, 0.52], np.float32)
BG, TABLE, BOARD, OBJECT = 0, 1, 2, 3  # hit kinds
TILE = 16  # subsample tiles, for finding the rays that may hit the object


@dataclass
class RenderResult:
    rgb: np.ndarray  # [H, W, 3] uint8
    mask: np.ndarray  # [H, W] bool, object
    depth: np.ndarray | None  # [H, W] float32, camera z in metres, inf = no hit; None: not asked


@dataclass
class PlaneAtlas:
    """Table and paper textures side by side, pre-shaded, plus a background patch, so
    every plane subsample comes out of one ``cv2.remap``."""

    image: np.ndarray  # [H, W, 4] uint8 (rgba8)
    from_world: dict[int, np.ndarray]  # kind -> 3x3 affine world (x, y, 1) -> atlas (col, row, 1)
    rect: dict[int, tuple[float, float, float, float]]  # kind -> atlas (c0, r0, c1, r1)
    bg: tuple[float, float]  # atlas (col, row) of the background patch

    @classmethod
    def build(cls, parts: dict[int, tuple[np.ndarray, tuple, float]], shade: float) -> PlaneAtlas:
        """parts: kind -> (texture, world xy of its first texel's corner, texel size m).
        Rows run along world y, columns along x."""
        pad, col = 2, 0
        tiles, from_world, rect = [], {}, {}
        for kind, (tex, origin, texel) in parts.items():
            h, w = tex.shape[:2]
            c0 = col + pad
            tiles.append((col, cv2.copyMakeBorder(shade * tex, pad, pad, pad, pad,
                                                  cv2.BORDER_REPLICATE)))  # fmt: skip
            s = 1.0 / texel
            from_world[kind] = np.array(
                [[s, 0, c0 - origin[0] * s - 0.5], [0, s, pad - origin[1] * s - 0.5], [0, 0, 1]]
            )
            rect[kind] = (c0 - 0.5, pad - 0.5, c0 + w - 0.5, pad + h - 0.5)
            col += w + 2 * pad
        image = np.empty((max(t.shape[0] for _, t in tiles), col + 8, 3), np.float32)
        image[:] = BACKGROUND
        for c, t in tiles:
            image[: t.shape[0], c : c + t.shape[1]] = t
        return cls(rgba8(image), from_world, rect, (col + 4.0, 4.0))

    def inside(self, kind: int, maps: np.ndarray) -> np.ndarray:
        c0, r0, c1, r1 = self.rect[kind]
        return cv2.inRange(maps, (c0, r0), (c1, r1)) > 0


@dataclass
class RayGrid:
    """Normalised coordinates of a grid of rays plus the tile bounds used to find the
    rays that can reach a given box."""

    xy: np.ndarray  # [h, w, 2] float32
    tile_lo: np.ndarray  # [th, tw, 2]
    tile_hi: np.ndarray  # [th, tw, 2]
    corners: np.ndarray  # [4, 2]: every ray lies in the cone over this rectangle

    @classmethod
    def build(cls, intr: Intrinsics, u: np.ndarray, v: np.ndarray) -> RayGrid:
        xy = np.ascontiguousarray(normalized_coords(intr, u, v), np.float32)
        h, w = xy.shape[:2]
        th, tw = -(-h // TILE), -(-w // TILE)
        padded = np.pad(xy, ((0, th * TILE - h), (0, tw * TILE - w), (0, 0)), mode="edge")
        tiles = padded.reshape(th, TILE, tw, TILE, 2)
        lo, hi = xy.reshape(-1, 2).min(0), xy.reshape(-1, 2).max(0)
        corners = np.array([[lo[0], lo[1]], [hi[0], lo[1]], [lo[0], hi[1]], [hi[0], hi[1]]])
        return cls(xy, tiles.min(axis=(1, 3)), tiles.max(axis=(1, 3)), corners)

    def crop(self, points: np.ndarray, cam_from_world) -> tuple[slice, slice] | None:
        """Rectangle of the grid holding every ray that can hit the convex hull of world
        ``points`` [K, 3] (None: no ray can; everything when some point is behind)."""
        pc = points @ cam_from_world[:3, :3].T + cam_from_world[:3, 3]
        h, w = self.xy.shape[:2]
        if np.any(pc[:, 2] <= 1e-6):
            return slice(0, h), slice(0, w)
        n = pc[:, :2] / pc[:, 2:]
        hit = np.all(self.tile_hi >= n.min(0), axis=-1) & np.all(self.tile_lo <= n.max(0), axis=-1)
        if not hit.any():
            return None
        rows, cols = np.flatnonzero(hit.any(1)), np.flatnonzero(hit.any(0))
        return (slice(rows[0] * TILE, min(h, (rows[-1] + 1) * TILE)),
                slice(cols[0] * TILE, min(w, (cols[-1] + 1) * TILE)))  # fmt: skip


class Renderer:
    """Renders one placement (object already in world coordinates) from any camera."""

    def __init__(
        self,
        intrinsics: Intrinsics,
        board: BoardParams,
        object_world: TexturedMesh,
        table_seed: int = 0,
        supersample: int = 2,
    ):
        self.intr, self.ss = intrinsics, supersample
        paper = paper_rect(board)
        board_tex, board_texel = board_texture(board)
        table_tex = table_texture(table_seed)
        centre = np.array([(paper[0] + paper[2]) / 2, (paper[1] + paper[3]) / 2])
        tx0, ty0 = centre - TABLE_SIDE_M / 2
        table = (tx0, ty0, tx0 + TABLE_SIDE_M, ty0 + TABLE_SIDE_M)
        self.atlas = PlaneAtlas.build(
            {TABLE: (table_tex, (tx0, ty0), TABLE_SIDE_M / table_tex.shape[0]),
             BOARD: (board_tex, paper[:2], board_texel)},
            shade=AMBIENT + DIFFUSE * max(0.0, LIGHT_DIR[2]),
        )  # fmt: skip
        self.plane_z = {TABLE: TABLE_Z_M, BOARD: 0.0}
        self.paper_corners = np.array([[x, y, 0.0] for x in paper[::2] for y in paper[1::2]])
        self.table = table

        v, f = object_world.vertices, object_world.triangles
        n = np.cross(v[f[:, 1]] - v[f[:, 0]], v[f[:, 2]] - v[f[:, 0]])
        self.tri_normals = n / np.maximum(np.linalg.norm(n, axis=1, keepdims=True), 1e-30)
        self.tri_offset = np.einsum("ij,ij->i", self.tri_normals, v[f[:, 0]])  # n . p on the plane
        light = self.tri_normals @ LIGHT_DIR
        self.tri_shade = (AMBIENT + DIFFUSE * np.maximum(0, np.stack([light, -light]))).astype(
            np.float32
        )  # [2, F]: front, back
        self.tri_uvs = object_world.triangle_uvs.astype(np.float32)
        self.obj_tex = rgba8(object_world.texture)
        th, tw = self.obj_tex.shape[:2]
        tex = np.stack([self.tri_uvs[..., 0] * tw - 0.5, (1 - self.tri_uvs[..., 1]) * th - 0.5], -1)
        self.tri_texel = np.concatenate(
            [tex[:, 0], tex[:, 1] - tex[:, 0], tex[:, 2] - tex[:, 0]], -1
        ).astype(np.float32)  # [F, 6]: t0, t1 - t0, t2 - t0
        lo, hi = object_world.bounds
        corners = np.array([[a, b, c] for a in (0, 1) for b in (0, 1) for c in (0, 1)])
        self.obj_box = lo + corners * (hi - lo)  # [8, 3]

        self.scene = o3d.t.geometry.RaycastingScene()
        kinds = {}
        for rect, z, kind in ((table, TABLE_Z_M, TABLE), (paper, 0.0, BOARD)):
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
        return {
            "kind": kind,
            "t": ans["t_hit"].numpy(),
            "rays": rays,
            "prim": ans["primitive_ids"].numpy(),
            "bary": ans["primitive_uvs"].numpy(),
        }

    # --- shading -------------------------------------------------------------------------
    def _shade_reference(self, h: dict[str, np.ndarray]) -> np.ndarray:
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
        sel = np.flatnonzero(kind == OBJECT)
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
        shade = AMBIENT + DIFFUSE * np.maximum(0, n @ LIGHT_DIR)
        out[sel] = np.minimum(albedo * shade[:, None] + 0.5, 255).astype(np.uint8)
        return out

    def _shade_object(self, prim, bary, tri_shade) -> np.ndarray:
        """Colours [M, 4] uint8 of object hits (fast path; same result as the reference)."""
        g = self.tri_texel[prim]  # [M, 6]
        a, b = bary[:, 0], bary[:, 1]
        albedo = lookup(self.obj_tex, g[:, 0] + a * g[:, 2] + b * g[:, 4],
                        g[:, 1] + a * g[:, 3] + b * g[:, 5])  # fmt: skip
        shade = tri_shade[prim][:, None]
        return np.minimum(albedo * shade + np.float32(0.5), 255).astype(np.uint8)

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
        kind = sub_kind
        if not same:
            kind = np.zeros(self.px.xy.shape[:2], np.uint8)
            if depth:
                _, kind, t = self._plane_hits(origin, rot, cam_from_world, self.px, True)
        # the object over the planes, where the ray caster hits it
        front = self.tri_normals @ origin > self.tri_offset  # eye on the normal's side
        tri_shade = np.where(front, self.tri_shade[0], self.tri_shade[1])
        hit = self._cast_object(origin, rot, cam_from_world, self.sub, sub_kind)
        if hit is not None:
            flat, prim, bary, _ = hit
            colour.reshape(-1, 4)[flat] = self._shade_object(prim, bary, tri_shade)
        if not same:
            hit = self._cast_object(origin, rot, cam_from_world, self.px, kind)
        if depth and hit is not None:
            t.reshape(-1)[hit[0]] = hit[3]
        return self._box(colour), kind == OBJECT, t

    def _cast_object(self, origin, rot, cam_from_world, grid: RayGrid, kind: np.ndarray):
        """Cast the rays of ``grid`` that may hit the object; mark its hits in ``kind``.
        -> (flat indices, triangles, barycentrics, t) of the object hits, or None."""
        crop = grid.crop(self.obj_box, cam_from_world)
        if crop is None:
            return None
        rs, cs = crop
        xy = grid.xy[rs, cs]
        h = self._cast(origin, rot, xy.reshape(-1, 2))
        i = np.flatnonzero(h["kind"] == OBJECT)
        flat = (rs.start + i // xy.shape[1]) * grid.xy.shape[1] + cs.start + i % xy.shape[1]
        kind.reshape(-1)[flat] = OBJECT
        return flat, h["prim"][i], h["bary"][i], h["t"][i]

    def _reference(self, origin, rot, grid: RayGrid, shade: bool = True):
        """Every ray of ``grid`` through the ray caster: (colour | None, kind, t)."""
        h = self._cast(origin, rot, grid.xy.reshape(-1, 2))
        shape = grid.xy.shape[:2]
        colour = self._shade_reference(h).reshape(*shape, 4) if shade else None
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
