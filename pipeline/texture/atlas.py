"""UV atlas (xatlas) and the texel -> surface map that every colour method bakes through.

Texel convention (pipeline/synth/scene.py::TexturedMesh, the OBJ one): u right, v up;
texel (row r, column c) has its centre at u = (c + 0.5) / W, v = 1 - (r + 0.5) / H.
In texel coordinates x = u W - 0.5, y = (1 - v) H - 0.5 texel centres are integers.

Rasterisation: a texel belongs to the triangle whose UV triangle contains its centre
(barycentric edge test). Charts are then grown ``grow_px`` texels into the gutter
xatlas leaves between them: a grown texel takes the triangle of a covered neighbour
and that triangle's barycentrics of its centre, clamped onto the triangle, so it
gets a real surface point near the chart edge and bilinear lookups at chart borders
never blend in the background. ``rasterize_reference`` is the slow per-texel loop the
vectorised version is tested against.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import xatlas

from pipeline.geometry import triangle_areas

CHUNK_TEXELS = 1 << 22  # candidate texels per vectorised batch (memory bound)
INSIDE_EPS = 1e-7
UNWRAP_AREA = 100.0  # surface area the mesh is scaled to for xatlas (see unwrap)
NEIGHBOURS = ((-1, 0), (1, 0), (0, -1), (0, 1), (-1, -1), (-1, 1), (1, -1), (1, 1))


@dataclass
class Atlas:
    """xatlas' output: the mesh split along chart seams, one UV per split vertex."""

    vmapping: np.ndarray  # [V'] original vertex of each atlas vertex
    faces: np.ndarray  # [F, 3] int64 into the atlas vertices (same face order as the input)
    uvs: np.ndarray  # [V', 2] float32 in [0, 1], OBJ convention (v up)
    size: int  # texture width = height the charts were packed for

    def triangle_uvs(self) -> np.ndarray:  # [F, 3, 2]
        return self.uvs[self.faces]


def unwrap(
    vertices: np.ndarray, faces: np.ndarray, size: int, padding_px: int = 4,
    max_chart_frac: float = 0.02,
) -> Atlas:  # fmt: skip
    """Charts of the mesh packed into a ``size`` x ``size`` atlas, ``padding_px`` apart.

    The UVs do not depend on the mesh's scale, but xatlas' packing does: the mesh is
    scaled to a surface area of UNWRAP_AREA first. In metres (a 0.03 m² object) its
    estimate of texels per unit packed the demo's mesh into 33 % of a 2048² atlas (8 %
    of a 512² one); scaled, 48 % (40 %).
    ``max_chart_frac``: no chart larger than this share of the surface (0: no limit).
    Unlimited, xatlas grows charts it then fails to flatten and splits again: on a
    25k-face marching-cubes mesh 6-12 s instead of 2 s, for a fuller atlas (60-70 %)."""
    v = np.asarray(vertices, np.float64)
    f = np.asarray(faces, np.int64)
    area = float(triangle_areas(v, f).sum())
    scale = np.sqrt(UNWRAP_AREA / area) if area > 0 else 1.0
    atlas = xatlas.Atlas()
    atlas.add_mesh((v * scale).astype(np.float32), f.astype(np.uint32))
    charts = xatlas.ChartOptions()
    if max_chart_frac > 0:
        charts.max_chart_area = max_chart_frac * UNWRAP_AREA
    pack = xatlas.PackOptions()
    pack.resolution = int(size)
    pack.padding = int(padding_px)
    pack.bilinear = True
    pack.blockAlign = True  # charts on 4x4 blocks: packs ~1.5x faster, and tighter
    atlas.generate(charts, pack)
    if atlas.atlas_count != 1:  # texels_per_unit 0 + a resolution: xatlas fits one atlas
        raise RuntimeError(f"xatlas packed {atlas.atlas_count} atlases, expected one")
    vmapping, indices, uvs = atlas[0]
    return Atlas(vmapping.astype(np.int64), indices.astype(np.int64), uvs.astype(np.float32),
                 int(size))  # fmt: skip


def texel_coords(uv: np.ndarray, height: int, width: int) -> np.ndarray:
    """UVs [..., 2] -> texel coordinates (x = column, y = row; centres at integers)."""
    return np.stack([uv[..., 0] * width - 0.5, (1.0 - uv[..., 1]) * height - 0.5], -1)


def barycentric(tri_xy: np.ndarray, p: np.ndarray) -> np.ndarray:
    """Barycentrics [N, 3] of points ``p`` [N, 2] in triangles ``tri_xy`` [N, 3, 2]."""
    a, b, c = tri_xy[:, 0], tri_xy[:, 1], tri_xy[:, 2]
    e1, e2, d = b - a, c - a, p - a
    den = e1[:, 0] * e2[:, 1] - e1[:, 1] * e2[:, 0]
    den = np.where(np.abs(den) > 1e-20, den, np.inf)  # degenerate: weights 0 -> never inside
    w1 = (d[:, 0] * e2[:, 1] - d[:, 1] * e2[:, 0]) / den
    w2 = (e1[:, 0] * d[:, 1] - e1[:, 1] * d[:, 0]) / den
    w0 = np.where(np.isfinite(den), 1.0 - w1 - w2, -1.0)
    return np.stack([w0, w1, w2], -1)


def rasterize(
    tri_xy: np.ndarray, height: int, width: int, chunk_texels: int = CHUNK_TEXELS
) -> tuple[np.ndarray, np.ndarray]:
    """(triangle id [H, W] int64, -1 = none; barycentrics [H, W, 3] float64) of texel centres.

    ``tri_xy`` [F, 3, 2]: triangles in texel coordinates. Vectorised over all candidate
    texels of each triangle's bounding box, in chunks.
    """
    tri_xy = np.asarray(tri_xy, np.float64)
    lo = np.ceil(tri_xy.min(1) - INSIDE_EPS).astype(np.int64)  # [F, 2]
    hi = np.floor(tri_xy.max(1) + INSIDE_EPS).astype(np.int64)
    lo, hi = np.maximum(lo, 0), np.minimum(hi, [width - 1, height - 1])
    n = np.maximum(hi - lo + 1, 0)  # [F, 2]
    counts = n[:, 0] * n[:, 1]
    tri_id = np.full((height, width), -1, np.int64)
    bary = np.zeros((height, width, 3), np.float64)
    ends = np.cumsum(counts)
    begins = ends - counts  # first candidate of each triangle in the global numbering
    start = 0
    while start < len(counts):
        stop = int(np.searchsorted(ends, begins[start] + chunk_texels, "right"))
        stop = max(stop, start + 1)
        t = np.repeat(np.arange(start, stop), counts[start:stop])  # [M]
        # candidate index within its triangle's bounding box
        k = np.arange(len(t)) + begins[start] - np.repeat(begins[start:stop], counts[start:stop])
        x = lo[t, 0] + k % np.maximum(n[t, 0], 1)
        y = lo[t, 1] + k // np.maximum(n[t, 0], 1)
        w = barycentric(tri_xy[t], np.stack([x, y], 1).astype(np.float64))
        inside = np.all(w >= -INSIDE_EPS, axis=1)
        tri_id[y[inside], x[inside]] = t[inside]
        bary[y[inside], x[inside]] = w[inside]
        start = stop
    return tri_id, bary


def rasterize_reference(tri_xy: np.ndarray, height: int, width: int):
    """The obvious per-triangle, per-texel loop (slow; tests compare it with ``rasterize``)."""
    tri_id = np.full((height, width), -1, np.int64)
    bary = np.zeros((height, width, 3), np.float64)
    for f, tri in enumerate(np.asarray(tri_xy, np.float64)):
        x0, y0 = np.maximum(np.ceil(tri.min(0) - INSIDE_EPS).astype(int), 0)
        x1, y1 = np.floor(tri.max(0) + INSIDE_EPS).astype(int)
        for y in range(y0, min(y1, height - 1) + 1):
            for x in range(x0, min(x1, width - 1) + 1):
                w = barycentric(tri[None], np.array([[x, y]], float))[0]
                if np.all(w >= -INSIDE_EPS):
                    tri_id[y, x], bary[y, x] = f, w
    return tri_id, bary


def clamp_barycentric(w: np.ndarray) -> np.ndarray:
    """Barycentrics [N, 3] pulled onto the triangle (negative weights dropped, renormalised)."""
    w = np.clip(w, 0.0, None)
    s = w.sum(1, keepdims=True)
    return np.where(s > 0, w / np.where(s > 0, s, 1), 1.0 / 3.0)


def grow(tri_id: np.ndarray, tri_xy: np.ndarray, steps: int) -> tuple[np.ndarray, np.ndarray]:
    """Texels within ``steps`` of a chart take a neighbour's triangle: (tri_id [H, W],
    grown bool [H, W]). Their barycentrics come from ``surface_of``."""
    tri_id = tri_id.copy()
    grown = np.zeros(tri_id.shape, bool)
    for _ in range(steps):
        empty = tri_id < 0
        new = np.full(tri_id.shape, -1, np.int64)
        for dy, dx in NEIGHBOURS:  # first covered neighbour in this order wins
            src = np.roll(tri_id, (dy, dx), axis=(0, 1))
            if dy:
                src[0 if dy > 0 else -1, :] = -1  # no wrap-around
            if dx:
                src[:, 0 if dx > 0 else -1] = -1
            take = empty & (new < 0) & (src >= 0)
            new[take] = src[take]
        fill = new >= 0
        tri_id[fill], grown[fill] = new[fill], True
    return tri_id, grown


@dataclass
class TexelSurface:
    """The covered texels and their surface points (the same for every colour method)."""

    size: int
    rows: np.ndarray  # [N] texel row
    cols: np.ndarray  # [N] texel column
    tri: np.ndarray  # [N] face index
    bary: np.ndarray  # [N, 3]
    points: np.ndarray  # [N, 3] surface point (mesh units, metres)
    normals: np.ndarray  # [N, 3] unit face normal (outward for CCW faces)
    grown: np.ndarray  # [N] bool, texel outside its chart (gutter fill)

    def image(self, colors: np.ndarray, fill: np.ndarray | None = None) -> np.ndarray:
        """Texture [size, size, 3] float32 with ``colors`` [N, 3] at the texels; the rest the
        mean colour (or ``fill``) so that mip-mapping and compression see no hard edges."""
        colors = np.asarray(colors, np.float32)
        base = fill if fill is not None else (colors.mean(0) if len(colors) else 0.5)
        img = np.empty((self.size, self.size, 3), np.float32)
        img[:] = base
        img[self.rows, self.cols] = colors
        return img


def face_normals(vertices: np.ndarray, faces: np.ndarray) -> np.ndarray:
    v = np.asarray(vertices, np.float64)[faces]
    n = np.cross(v[:, 1] - v[:, 0], v[:, 2] - v[:, 0])
    return n / np.maximum(np.linalg.norm(n, axis=1, keepdims=True), 1e-30)


def texel_surface(
    vertices: np.ndarray, faces: np.ndarray, atlas: Atlas, grow_px: int = 2
) -> TexelSurface:
    """Rasterise the atlas' charts (faces index ``vertices`` [V, 3], the unsplit mesh)."""
    size = atlas.size
    tri_xy = texel_coords(atlas.triangle_uvs().astype(np.float64), size, size)  # [F, 3, 2]
    tri_id, bary = rasterize(tri_xy, size, size)
    tri_id, grown = grow(tri_id, tri_xy, grow_px)
    rows, cols = np.nonzero(tri_id >= 0)
    tri = tri_id[rows, cols]
    w = bary[rows, cols]
    g = grown[rows, cols]
    if g.any():
        p = np.stack([cols[g], rows[g]], 1).astype(np.float64)
        w[g] = clamp_barycentric(barycentric(tri_xy[tri[g]], p))
    corners = np.asarray(vertices, np.float64)[np.asarray(faces)[tri]]  # [N, 3, 3]
    points = np.einsum("nk,nkc->nc", w, corners)
    normals = face_normals(vertices, faces)[tri]
    return TexelSurface(size, rows, cols, tri, w, points, normals, g)


def interpolate_vertex_colors(
    surface: TexelSurface, faces: np.ndarray, colors: np.ndarray
) -> np.ndarray:
    """Texel colours [N, 3] from vertex colours [V, 3] (the vertex-colour baseline)."""
    c = np.asarray(colors, np.float64)[np.asarray(faces)[surface.tri]]  # [N, 3, 3]
    return np.einsum("nk,nkc->nc", surface.bary, c).astype(np.float32)
