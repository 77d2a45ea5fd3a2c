"""Scene variants around the object: other table tops and distractor objects on the table.

Distractors are procedural boxes and cans with their own labels, standing on the table
near the board, clear of the paper and of the object. They are rendered (and cast
shadows) but are not part of the ground-truth mesh or masks.
"""

from __future__ import annotations

from functools import lru_cache

import numpy as np

from pipeline.geometry import make_transform, rotation_from_axis_angle
from pipeline.params import BoardParams
from pipeline.synth.scene import (
    TABLE_SIDE_M,
    TABLE_TEXTURE_PX,
    TexturedMesh,
    _octave_noise,
    make_box,
    make_can,
    paper_rect,
    table_texture,
)

CLOTH_CHECK_M = 0.025  # gingham check size
PROP_GAP_M = 0.015  # paper edge and other footprints to a prop's footprint
PROP_WORDS = [["OAT", "MILK"], ["TEA", "BAGS"], ["RICE", "1kg"], ["SALT"], ["JAM", "FIG"],
              ["SOAP"], ["COCOA"], ["PASTA", "N.5"]]  # fmt: skip


def plain_table(seed: int, size: int, side_m: float) -> np.ndarray:
    """A low-texture laminate [size, size, 3]: one colour, faint broad mottling."""
    rng = np.random.default_rng([seed, 17])
    tint = np.array([0.62, 0.58, 0.52], np.float32)
    return np.clip(tint * (0.94 + 0.12 * _octave_noise(rng, size, [3, 9])), 0, 1)


def cloth_table(seed: int, size: int, side_m: float) -> np.ndarray:
    """A red gingham tablecloth [size, size, 3] with a fine weave and soft folds."""
    rng = np.random.default_rng([seed, 19])
    xy = (np.arange(size) + 0.5) * side_m / size
    band = (np.floor(xy / CLOTH_CHECK_M) % 2).astype(np.float32)  # [size]
    red = np.array([0.72, 0.12, 0.14], np.float32)
    white = np.array([0.9, 0.88, 0.84], np.float32)
    mix = 0.5 * (band[:, None] + band[None, :])  # 0 white, 0.5 pink, 1 red
    img = white + mix[..., None] * (red - white)
    weave = (np.arange(size) % 2).astype(np.float32)
    img *= 0.93 + 0.07 * (weave[:, None] + weave[None, :])[..., None] / 2
    folds = _octave_noise(rng, size, [2, 5])[..., :1]
    return np.clip(img * (0.85 + 0.3 * folds), 0, 1).astype(np.float32)


def _footprint(mesh: TexturedMesh) -> tuple[np.ndarray, float]:
    lo, hi = mesh.bounds
    c = (lo[:2] + hi[:2]) / 2
    return c, float(np.max(np.linalg.norm(mesh.vertices[:, :2] - c, axis=1)))


def _prop_mesh(rng: np.random.Generator, k: int) -> TexturedMesh:
    words = PROP_WORDS[k % len(PROP_WORDS)]
    seed = int(rng.integers(1, 10**6))
    if rng.random() < 0.5:
        size = (rng.uniform(0.04, 0.08), rng.uniform(0.03, 0.06), rng.uniform(0.05, 0.13))
        return make_box(size, seed=seed, words=words)
    return make_can(rng.uniform(0.02, 0.04), rng.uniform(0.05, 0.12), 48, seed, words=words)


def place_props(
    n: int, board: BoardParams, object_world: TexturedMesh, rng: np.random.Generator
) -> list[TexturedMesh]:
    """``n`` props in world coordinates around the paper, not touching it, the object or
    each other (fewer when no free spot is found)."""
    x0, y0, x1, y1 = paper_rect(board)
    centre = np.array([(x0 + x1) / 2, (y0 + y1) / 2])
    taken = [_footprint(object_world)]
    out: list[TexturedMesh] = []
    for k in range(n):
        mesh = _prop_mesh(rng, k)
        _, r = _footprint(mesh)
        for _ in range(200):
            a = rng.uniform(-np.pi, np.pi)
            d = np.array([np.cos(a), np.sin(a)])
            # distance to the paper's edge along d, then a gap of 1.5 to 8 cm
            edge = min(abs((x1 - x0) / 2 / d[0]) if d[0] else np.inf,
                       abs((y1 - y0) / 2 / d[1]) if d[1] else np.inf)  # fmt: skip
            p = centre + d * (edge + r + rng.uniform(PROP_GAP_M, 0.08))
            clear = all(np.linalg.norm(p - c) > r + rc + PROP_GAP_M for c, rc in taken)
            if clear and not _over_paper(p, r, (x0, y0, x1, y1)):
                break
        else:
            continue
        rot = rotation_from_axis_angle([0, 0, 1], rng.uniform(-np.pi, np.pi))
        out.append(mesh.transformed(make_transform(rot, np.array([*p, 0.0]))))
        taken.append((p, r))
    return out


def _over_paper(p: np.ndarray, r: float, rect) -> bool:
    x0, y0, x1, y1 = rect
    return bool(x0 - r - PROP_GAP_M < p[0] < x1 + r + PROP_GAP_M
                and y0 - r - PROP_GAP_M < p[1] < y1 + r + PROP_GAP_M)  # fmt: skip


def merge_meshes(meshes: list[TexturedMesh]) -> TexturedMesh:
    """One mesh, triangles in the given order, textures stacked in one image."""
    if len(meshes) == 1:
        return meshes[0]
    width = max(m.texture.shape[1] for m in meshes)
    height = sum(m.texture.shape[0] for m in meshes)
    texture = np.zeros((height, width, 3), np.float32)
    verts, tris, uvs, row, base = [], [], [], 0, 0
    for m in meshes:
        h, w = m.texture.shape[:2]
        texture[row : row + h, :w] = m.texture
        if w < width:  # replicate the last column: bilinear lookups never see black
            texture[row : row + h, w:] = m.texture[:, -1:]
        uv = m.triangle_uvs.astype(np.float64)
        u = uv[..., 0] * w / width
        v = 1 - (row + (1 - uv[..., 1]) * h) / height
        uvs.append(np.stack([u, v], -1).astype(np.float32))
        verts.append(m.vertices)
        tris.append(m.triangles + base)
        row, base = row + h, base + len(m.vertices)
    return TexturedMesh(np.concatenate(verts), np.concatenate(tris).astype(np.int32),
                        np.concatenate(uvs), texture)  # fmt: skip


@lru_cache(maxsize=4)
def table_image(kind: str, seed: int) -> np.ndarray:
    """Table-top texture [S, S, 3] float32 of a ``synth.table`` kind (cached, read-only)."""
    if kind == "textured":
        return table_texture(seed)
    img = {"plain": plain_table, "cloth": cloth_table}[kind](seed, TABLE_TEXTURE_PX, TABLE_SIDE_M)
    img.setflags(write=False)
    return img
