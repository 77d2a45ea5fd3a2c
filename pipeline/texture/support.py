"""Where the mesh's shape rests on neither texture nor silhouettes: a trust map.

A neural field's surface is pinned in two ways: by photo-consistency where the frames
show texture there (the colour loss can only place a surface that looks unlike its
neighbours), and by the masks where the surface lies on a silhouette's rim (the visual
hull touches it there). Surface that is concave, so never on a rim (a can's recessed
lid), or flat and off every rim (the middle of a broad plain face), and textureless in
every view that sees it, takes its shape from the field's smoothness alone: it can bulge
by millimetres without any frame or mask disagreeing.

Per vertex of the mesh, with the views' cameras in the mesh's frame (metres):

- ``rim_px``: over the views it projects into (in front, inside the image), the smallest
  distance in pixels from its projection to the mask's outline (cv2.distanceTransform of
  the mask and of its complement, signed, sampled bilinearly): how far the surface there
  may move across the rays before some silhouette disagrees. Pixels, not metres: the
  masks err by pixels, and an unscaled capture has no metres. Occlusion does not matter:
  a mask is the whole object's.
- ``contrast``: over the views that see it (in front, inside the image, facing the
  camera, and the first hit of the camera's ray to it: the texture stage's ray-cast depth
  test), the largest standard deviation of grey levels in a CONTRAST_WINDOW_PX window
  around its projection, over the mask's pixels only (the background beside a
  silhouette is not the object's texture).
- ``unsupported``: ``rim_px`` above RIM_TOL_PX and ``contrast`` below MIN_CONTRAST. A vertex
  no view sees has no texture anywhere: it is unsupported unless it lies on a rim, and
  counted apart too (``unseen``).

Areas are per vertex, a third of each adjacent triangle's; patches are the connected
components of the flagged vertices (mesh edges between two flagged vertices).
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import cv2
import numpy as np
from scipy.sparse import coo_matrix
from scipy.sparse.csgraph import connected_components

from pipeline.dimensions import outward_normals
from pipeline.field.views import TrainView
from pipeline.geometry import triangle_areas
from pipeline.projection import in_image, project
from pipeline.render.texels import lookup
from pipeline.texture.frames import Visibility, camera_center

# the masks' outlines and the mesh's each err by about a pixel, so a rim vertex may
# project that far from its mask's outline
RIM_TOL_PX = 2.0
# grey levels (standard deviation, 0-255): above the level or two of noise of 8-bit video,
# so that noise alone never counts as texture
MIN_CONTRAST = 4.0
# the size of the patches that photo-consistency compares
CONTRAST_WINDOW_PX = 7

COLOR_SUPPORTED = (0.7, 0.7, 0.7)  # grey
COLOR_UNSUPPORTED = (0.9, 0.1, 0.1)  # red: seen, but only textureless, and off every rim
COLOR_UNSEEN = (0.2, 0.3, 0.9)  # blue: unsupported and seen by no view


@dataclass
class SurfaceSupport:
    rim_px: np.ndarray  # [V] smallest distance to a view's silhouette rim, px (inf: no view)
    contrast: np.ndarray  # [V] largest local grey std over the views that see it (0: none)
    n_seen: np.ndarray  # [V] int, views that see the vertex
    unsupported: np.ndarray  # [V] bool, off every rim and textureless wherever seen
    vertex_area_m2: np.ndarray  # [V] a third of the adjacent triangles' areas
    patch: np.ndarray  # [V] int, connected patch of a flagged vertex, -1 = not flagged
    n_views: int
    rim_tol_px: float = RIM_TOL_PX
    min_contrast: float = MIN_CONTRAST

    @property
    def unseen(self) -> np.ndarray:  # [V] bool, unsupported and seen by no view
        return self.unsupported & (self.n_seen == 0)

    def vertex_colors(self) -> np.ndarray:
        """[V, 3] in [0, 1]: grey supported, red unsupported, blue unsupported and unseen."""
        out = np.empty((len(self.unsupported), 3))
        out[:] = COLOR_SUPPORTED
        out[self.unsupported] = COLOR_UNSUPPORTED
        out[self.unseen] = COLOR_UNSEEN
        return out

    def summary(self) -> dict:
        """Shares of the surface area and areas (m^2) flagged, patches, thresholds."""
        area = self.vertex_area_m2
        total = max(float(area.sum()), 1e-300)
        flagged = self.patch >= 0
        patch_m2 = np.bincount(self.patch[flagged], weights=area[flagged])
        return {
            "area_frac": round(float(area[self.unsupported].sum()) / total, 5),
            "area_m2": float(area[self.unsupported].sum()),
            "unseen_area_frac": round(float(area[self.unseen].sum()) / total, 5),
            "unseen_area_m2": float(area[self.unseen].sum()),
            "vertices": int(self.unsupported.sum()),
            "patches": int(len(patch_m2)),
            "largest_patch_m2": float(patch_m2.max()) if len(patch_m2) else 0.0,
            "views": int(self.n_views),
            "rim_tol_px": float(self.rim_tol_px),
            "min_contrast": float(self.min_contrast),
        }


def silhouette_distance_px(mask: np.ndarray) -> np.ndarray:
    """Signed distance [H, W] float32 of each pixel centre to the outline of ``mask``
    (bool [H, W]), px: + inside, - outside. The outline runs half-way between an inside and
    an outside pixel (+-0.5 there), so bilinear samples are 0 on it; the image's border is
    no outline."""
    m = np.asarray(mask, bool)
    cap = 2.0 * max(m.shape)  # an all-inside or all-outside image has no outline
    inside = cv2.distanceTransform(m.astype(np.uint8), cv2.DIST_L2, cv2.DIST_MASK_PRECISE)
    outside = cv2.distanceTransform((~m).astype(np.uint8), cv2.DIST_L2, cv2.DIST_MASK_PRECISE)
    return np.where(m, np.minimum(inside, cap) - 0.5,
                    0.5 - np.minimum(outside, cap)).astype(np.float32)  # fmt: skip


def local_contrast(image: np.ndarray, mask: np.ndarray | None,
                   window_px: int = CONTRAST_WINDOW_PX) -> np.ndarray:  # fmt: skip
    """Standard deviation [H, W] float32 of the grey levels (0-255) of ``image`` (uint8
    [H, W, 3] RGB) in a ``window_px`` square around each pixel, over the pixels of ``mask``
    only (every pixel when None); 0 where the window holds none."""
    grey = cv2.cvtColor(np.asarray(image, np.uint8), cv2.COLOR_RGB2GRAY).astype(np.float32)
    w = np.ones_like(grey) if mask is None else np.asarray(mask, np.float32)
    k = (window_px, window_px)
    n = cv2.blur(w, k)  # share of the window inside the mask
    has = n > 0.5 / window_px**2
    nz = np.where(has, n, 1.0)
    mean = cv2.blur(grey * w, k) / nz
    var = cv2.blur(grey * grey * w, k) / nz - mean * mean
    return np.where(has, np.sqrt(np.maximum(var, 0)), 0).astype(np.float32)


def vertex_areas(vertices: np.ndarray, faces: np.ndarray) -> np.ndarray:
    """[V]: a third of the area of each triangle around a vertex."""
    f = np.asarray(faces, np.int64)
    return np.bincount(f.reshape(-1), weights=np.repeat(triangle_areas(vertices, f) / 3, 3),
                       minlength=len(vertices))  # fmt: skip


def flagged_patches(faces: np.ndarray, flagged: np.ndarray) -> np.ndarray:
    """[V] int: connected patch 0, 1, ... of each flagged vertex (joined by mesh edges
    between two flagged vertices), -1 for the others."""
    f = np.asarray(faces, np.int64)
    n = len(flagged)
    edges = np.concatenate([f[:, [0, 1]], f[:, [1, 2]], f[:, [2, 0]]])  # [3F, 2]
    edges = edges[flagged[edges[:, 0]] & flagged[edges[:, 1]]]
    graph = coo_matrix((np.ones(len(edges)), (edges[:, 0], edges[:, 1])), shape=(n, n))
    _, label = connected_components(graph, directed=False)
    out = np.full(n, -1, np.int64)
    out[flagged] = np.unique(label[flagged], return_inverse=True)[1]
    return out


def view_support(
    vertices: np.ndarray,  # [V, 3]
    normals: np.ndarray,  # [V, 3] outward
    view: TrainView,
    vis: Visibility,
    visibility_tol_m: float,
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """(indices [M] of the vertices inside the view's image, their rim distance [M] in
    px (far from any without a mask), seen [M] bool, contrast [M]) in one view."""
    intr, cfw = view.intrinsics, np.asarray(view.cam_from_world, float)
    uv, depth = project(vertices, intr, cfw)
    idx = np.flatnonzero(in_image(uv, depth, intr.width, intr.height)[1])
    mask = np.ones(view.image.shape[:2], bool) if view.mask is None else view.mask
    maps = np.dstack([silhouette_distance_px(mask), local_contrast(view.image, view.mask)])
    sample = lookup(maps, uv[idx, 0], uv[idx, 1])  # [M, 2]
    centre = camera_center(cfw)
    seen = np.einsum("ij,ij->i", normals[idx], centre - vertices[idx]) > 0  # facing
    seen[seen] = vis.first_hit(centre, vertices[idx[seen]], visibility_tol_m)
    return idx, np.abs(sample[:, 0]), seen, sample[:, 1]


def surface_support(
    vertices: np.ndarray,  # [V, 3] metres, the views' world
    faces: np.ndarray,  # [F, 3]
    views: Sequence[TrainView],
    *,
    rim_tol_px: float = RIM_TOL_PX,
    min_contrast: float = MIN_CONTRAST,
    visibility_tol_m: float = 0.001,
) -> SurfaceSupport:
    """Per-vertex rim distance, contrast and the unsupported flag over ``views``."""
    v, f = np.asarray(vertices, np.float64), np.asarray(faces, np.int64)
    normals = outward_normals(v, f)
    vis = Visibility(v, f)
    rim_px = np.full(len(v), np.inf)
    contrast = np.zeros(len(v))
    n_seen = np.zeros(len(v), np.int64)
    for view in views:
        idx, rim, seen, con = view_support(v, normals, view, vis, visibility_tol_m)
        rim_px[idx] = np.minimum(rim_px[idx], rim)
        idx, con = idx[seen], con[seen]
        contrast[idx] = np.maximum(contrast[idx], con)
        n_seen[idx] += 1
    unsupported = (rim_px > rim_tol_px) & (contrast < min_contrast)
    return SurfaceSupport(rim_px, contrast, n_seen, unsupported, vertex_areas(v, f),
                          flagged_patches(f, unsupported), len(views), rim_tol_px,
                          min_contrast)  # fmt: skip
