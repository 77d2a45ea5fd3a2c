"""Ray grids and the pre-shaded plane atlas of the synthetic renderer (pipeline.synth.render)."""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

from pipeline.cameras import Intrinsics
from pipeline.projection import normalized_coords
from pipeline.render.texels import rgba8

BACKGROUND = np.array([0.5, 0.5, 0.52], np.float32)
TILE = 16  # subsample tiles, for finding the rays that may hit the object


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
