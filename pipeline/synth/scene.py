"""The synthetic scene: a textured table, a printed checkerboard on it and the object.

World frame = board frame (see the project conventions): origin at the board's
first inner corner, x along ``squares_x``, y along ``squares_y``, z up, metres.
The board paper is the plane z = 0; the table top sits ``TABLE_Z_M`` below it so
the two never z-fight. Objects are built in their own frame (base at z = 0,
centred on the z axis) and placed with ``world_from_object``.

Texture convention of :class:`TexturedMesh` (the OBJ one): ``triangle_uvs`` have
u to the right and v *up* (v = 0 is the bottom row of ``texture``); the texel
at row r, column c has its centre at ``u = (c + 0.5) / W``, ``v = 1 - (r + 0.5) / H``.
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import lru_cache

import cv2
import numpy as np

from pipeline.geometry import make_transform, rotation_from_axis_angle, transform_points
from pipeline.params import BoardParams

TABLE_Z_M = -0.0003
TABLE_SIDE_M = 1.4  # square table top centred on the board
TABLE_TEXTURE_PX = 2048  # ~0.7 mm texels: about one pixel at the working distance
BOARD_TEXELS_PER_SQUARE = 40
CHARUCO_TEXELS_PER_SQUARE = 80  # marker cells of a few texels each
BOARD_MARGIN_SQUARES = 1.0  # white paper around the squares
PAPER_WHITE = 0.92
PRINT_BLACK = 0.06
OBJECT_GAP_M = 0.03  # paper edge to the object's footprint
LABEL_PX_PER_M = 4000.0  # procedural object textures: 0.25 mm texels


@dataclass
class TexturedMesh:
    """A triangle mesh with one texture (metres)."""

    vertices: np.ndarray  # [V, 3] float64
    triangles: np.ndarray  # [F, 3] int32
    triangle_uvs: np.ndarray  # [F, 3, 2] float32, OBJ convention (v up)
    texture: np.ndarray  # [H, W, 3] float32 in [0, 1], row 0 = top

    def transformed(self, target_from_self: np.ndarray) -> TexturedMesh:
        return TexturedMesh(
            transform_points(target_from_self, self.vertices),
            self.triangles,
            self.triangle_uvs,
            self.texture,
        )

    @property
    def bounds(self) -> tuple[np.ndarray, np.ndarray]:
        return self.vertices.min(0), self.vertices.max(0)


# --- board -------------------------------------------------------------------------
def paper_rect(board: BoardParams) -> tuple[float, float, float, float]:
    """(x0, y0, x1, y1) of the board paper in world metres (squares plus margin)."""
    s, m = board.square_m, BOARD_MARGIN_SQUARES * board.square_m
    return -s - m, -s - m, (board.squares_x - 1) * s + m, (board.squares_y - 1) * s + m


def board_square_is_black(board: BoardParams, x: np.ndarray, y: np.ndarray) -> np.ndarray:
    """Print colour at world (x, y): the square over [-s, 0] x [-s, 0] is black."""
    s = board.square_m
    a = np.floor(np.asarray(x) / s).astype(int) + 1  # square column, 0 .. squares_x - 1
    b = np.floor(np.asarray(y) / s).astype(int) + 1
    inside = (a >= 0) & (a < board.squares_x) & (b >= 0) & (b < board.squares_y)
    return inside & ((a + b) % 2 == 0)


def board_texture(board: BoardParams) -> tuple[np.ndarray, float]:
    """Paper texture [H, W, 3] (rows along world y, columns along x) and its texel size (m).

    Square edges fall on texel boundaries, so bilinear lookup puts the 50 % grey
    level exactly on each printed edge: antialiased edges without a shift.
    """
    if board.kind == "charuco":
        return _charuco_texture(board)
    texel = board.square_m / BOARD_TEXELS_PER_SQUARE
    x0, y0, x1, y1 = paper_rect(board)
    w, h = int(round((x1 - x0) / texel)), int(round((y1 - y0) / texel))
    xs = x0 + (np.arange(w) + 0.5) * texel
    ys = y0 + (np.arange(h) + 0.5) * texel
    black = board_square_is_black(board, xs[None, :], ys[:, None])
    tex = np.where(black, PRINT_BLACK, PAPER_WHITE).astype(np.float32)
    return np.repeat(tex[..., None], 3, axis=2), texel


def _charuco_texture(board: BoardParams) -> tuple[np.ndarray, float]:
    """OpenCV's ChArUco print (pipeline.board.render_board: same frame), flipped to rows
    along +y, finer texels so the marker cells stay sharp."""
    from pipeline.board import render_board  # the board module is heavier: load it on use

    px = CHARUCO_TEXELS_PER_SQUARE
    image, _ = render_board(board, px_per_square=px, margin_squares=BOARD_MARGIN_SQUARES)
    level = PRINT_BLACK + (PAPER_WHITE - PRINT_BLACK) * image[::-1].astype(np.float32) / 255
    return np.repeat(level[..., None], 3, axis=2), board.square_m / px


# --- procedural textures -----------------------------------------------------------
def _octave_noise(rng: np.random.Generator, size: int, cells: list[int]) -> np.ndarray:
    """Sum of upsampled random grids, one per scale: [size, size, 3] in ~[0, 1]."""
    out = np.zeros((size, size, 3), np.float32)
    for c in cells:
        grid = rng.random((c, c, 3), dtype=np.float32)
        out += cv2.resize(grid, (size, size), interpolation=cv2.INTER_CUBIC)
    return out / len(cells)


def _scatter_shapes(
    rng: np.random.Generator,
    img: np.ndarray,
    n: int,
    r_px: tuple,
    white: float = 1.0,
    mix: np.ndarray | None = None,
) -> None:
    """Random filled ellipses and strokes, log-uniform sizes (SIFT blobs and corners).
    ``mix``: pull the random colours half way to this colour (calmer palettes)."""
    h, w = img.shape[:2]
    for _ in range(n):
        c = rng.random(3)
        if mix is not None:
            c = 0.5 * c + 0.5 * rng.uniform(0.3, 1.6) * mix
        colour = tuple(white * float(v) for v in np.clip(c, 0, 1))
        centre = (int(rng.integers(0, w)), int(rng.integers(0, h)))
        r = float(np.exp(rng.uniform(np.log(r_px[0]), np.log(r_px[1]))))
        if rng.random() < 0.7:
            axes = (max(1, int(r)), max(1, int(r * rng.uniform(0.3, 1.0))))
            cv2.ellipse(img, centre, axes, float(rng.uniform(0, 180)), 0, 360, colour, -1)
        else:
            end = (int(centre[0] + r * rng.normal()), int(centre[1] + r * rng.normal()))
            cv2.line(img, centre, end, colour, max(1, int(r / 5)))


@lru_cache(maxsize=4)
def table_texture(seed: int, size: int = TABLE_TEXTURE_PX) -> np.ndarray:
    """Multi-scale table-top texture [size, size, 3] float32 (cached, read-only):
    terrazzo-like chips of every size from ~1 mm to ~2 cm on mottled colour, so
    SIFT finds blobs and corners at all scales and distances."""
    rng = np.random.default_rng([seed, 7])
    tint = np.array([0.55, 0.45, 0.35], np.float32)
    img = tint * (0.55 + 0.9 * _octave_noise(rng, size, [4, 16, 64, 256]))
    img = np.ascontiguousarray(img, np.float32)
    _scatter_shapes(rng, img, 14000, (1.5, size / 80), mix=tint)
    grain = _octave_noise(rng, size, [size // 4])  # ~3 mm mottling, below that smooth
    return _readonly(np.clip(img * (0.85 + 0.3 * grain), 0, 1))


def _readonly(a: np.ndarray) -> np.ndarray:
    a.setflags(write=False)
    return a


def _label(rng: np.random.Generator, w: int, h: int, words: list[str]) -> np.ndarray:
    """A product-label face: colourful pattern plus big words, [h, w, 3] float32."""
    bg = rng.uniform(0.2, 0.9, 3).astype(np.float32)
    noise = _octave_noise(rng, max(w, h), [8, 32, 128])[:h, :w]
    img = np.clip(255 * bg * (0.75 + 0.5 * noise), 0, 255).astype(np.uint8)  # putText: 8-bit
    for k in range(int(rng.integers(4, 9))):  # stripes
        y = int(rng.integers(0, h))
        cv2.line(
            img,
            (0, y),
            (w, y + int(rng.integers(-h // 4, h // 4))),
            tuple(255 * float(c) for c in rng.random(3)),
            int(rng.integers(2, 12 + k)),
        )
    _scatter_shapes(rng, img, 120, (2, min(w, h) / 8), 255.0)
    font, thick = cv2.FONT_HERSHEY_DUPLEX, max(2, w // 60)
    line_h = h / (len(words) + 1)
    for i, word in enumerate(words):
        (tw, th), _ = cv2.getTextSize(word, font, 1.0, thick)
        scale = min(0.9 * w / tw, 0.6 * line_h / th)
        (tw, th), _ = cv2.getTextSize(word, font, scale, thick)
        org = (int((w - tw) / 2), int(line_h * (i + 1) + th / 2))
        cv2.putText(img, word, org, font, scale, (255, 255, 255), thick * 3, cv2.LINE_AA)
        cv2.putText(img, word, org, font, scale, (12, 12, 25), thick, cv2.LINE_AA)
    return img.astype(np.float32) / 255.0


class _Atlas:
    """Packs face images left to right in rows; hands back each face's UV rectangle."""

    def __init__(self, width: int = 1024, height: int = 1024, pad: int = 6):
        self.width, self.height, self.pad = width, height, pad
        self.items: list[tuple[int, int, np.ndarray]] = []
        self.x = self.y = self.row_h = 0

    def add(self, img: np.ndarray) -> tuple[int, int]:
        h, w = img.shape[:2]
        if self.x + w + 2 * self.pad > self.width:
            self.x, self.y, self.row_h = 0, self.y + self.row_h, 0
        pos = (self.y + self.pad, self.x + self.pad)
        self.items.append((*pos, img))
        self.x += w + 2 * self.pad
        self.row_h = max(self.row_h, h + 2 * self.pad)
        if self.y + self.row_h > self.height:
            raise ValueError("texture atlas full")
        return pos

    def image(self) -> np.ndarray:
        out = np.zeros((self.height, self.width, 3), np.float32)
        p = self.pad
        for r, c, img in self.items:  # replicate edges into the padding: no bleeding
            h, w = img.shape[:2]
            out[r - p : r + h + p, c - p : c + w + p] = cv2.copyMakeBorder(
                img, p, p, p, p, cv2.BORDER_REPLICATE
            )
        return out

    def uv(self, pos: tuple[int, int], col: np.ndarray, row: np.ndarray) -> np.ndarray:
        """UVs of points at (col, row) pixel-edge coordinates inside a face image."""
        return np.stack([(pos[1] + col) / self.width, 1.0 - (pos[0] + row) / self.height], -1)


def _quad_face(atlas, img, centre, normal, up, w_m, h_m):
    """Two outward-facing triangles [2, 3, 3] and their UVs [2, 3, 2] for a flat face."""
    n, u = np.asarray(normal, float), np.asarray(up, float)
    r = np.cross(u, n)  # viewed from outside: r right, u up, r x u = n
    c = np.asarray(centre, float)
    bl, br = c - r * w_m / 2 - u * h_m / 2, c + r * w_m / 2 - u * h_m / 2
    tr, tl = c + r * w_m / 2 + u * h_m / 2, c - r * w_m / 2 + u * h_m / 2
    pos = atlas.add(img)
    h, w = img.shape[:2]
    uv = {
        k: atlas.uv(pos, np.array(cr[0]), np.array(cr[1]))
        for k, cr in {"bl": (0, h), "br": (w, h), "tr": (w, 0), "tl": (0, 0)}.items()
    }
    tris = np.array([[bl, br, tr], [bl, tr, tl]])
    uvs = np.array([[uv["bl"], uv["br"], uv["tr"]], [uv["bl"], uv["tr"], uv["tl"]]])
    return tris, uvs


def _from_triangle_soup(tris: np.ndarray, uvs: np.ndarray, texture: np.ndarray) -> TexturedMesh:
    verts, inv = np.unique(tris.reshape(-1, 3).round(12), axis=0, return_inverse=True)
    texture = np.round(np.clip(texture, 0, 1) * 255) / 255  # 8-bit levels: the PNG is exact
    return TexturedMesh(
        verts, inv.reshape(-1, 3).astype(np.int32), uvs.astype(np.float32),
        texture.astype(np.float32),
    )  # fmt: skip


def _px(m: float) -> int:
    return max(8, int(round(m * LABEL_PX_PER_M)))


BOX_WORDS = [["CHOCO", "FLAKES", "500g"], ["NUTRI", "FACTS", "BACK"], ["NEURAL", "MESH"],
             ["CRISP", "OATS"], ["TOP", "OPEN"], ["BASE", "07x05"]]  # fmt: skip


def make_box(size_m=(0.07, 0.05, 0.11), seed: int = 0, words=None) -> TexturedMesh:
    """A product carton: every face a different label with big words (``words``: the
    same words on every face instead)."""
    rng = np.random.default_rng([seed, 11])
    a, b, h = size_m
    w = BOX_WORDS if words is None else [words] * 6
    faces = [  # normal, up, width, height, words
        ((0, -1, 0), (0, 0, 1), a, h, w[0]),
        ((0, 1, 0), (0, 0, 1), a, h, w[1]),
        ((1, 0, 0), (0, 0, 1), b, h, w[2]),
        ((-1, 0, 0), (0, 0, 1), b, h, w[3]),
        ((0, 0, 1), (0, 1, 0), a, b, w[4]),
        ((0, 0, -1), (0, 1, 0), a, b, w[5]),
    ]
    atlas = _Atlas()
    tris, uvs = [], []
    for n, up, w, hh, words in faces:
        centre = np.array([0, 0, h / 2]) + np.array(n) * np.array([a, b, h]) / 2
        t, uv = _quad_face(atlas, _label(rng, _px(w), _px(hh), words), centre, n, up, w, hh)
        tris.append(t)
        uvs.append(uv)
    return _from_triangle_soup(np.concatenate(tris), np.concatenate(uvs), atlas.image())


def make_can(
    radius_m: float = 0.033, height_m: float = 0.12, segments: int = 96, seed: int = 0,
    words=None,
) -> TexturedMesh:
    """A food can: wrapped label (text + pattern) and printed caps."""
    rng = np.random.default_rng([seed, 13])
    atlas = _Atlas()
    side = _label(
        rng,
        _px(2 * np.pi * radius_m),
        _px(height_m),
        ["ALPHA  SOUP  ALPHA", "TOMATO  400g", "NEURAL  MESH"] if words is None else words,
    )
    cap_px = _px(2 * radius_m)
    side_pos = atlas.add(side)
    top_pos = atlas.add(_label(rng, cap_px, cap_px, ["TOP"]))
    bot_pos = atlas.add(_label(rng, cap_px, cap_px, ["BASE"]))
    k = np.arange(segments + 1)
    th = 2 * np.pi * k / segments
    ring = np.stack([radius_m * np.cos(th), radius_m * np.sin(th), np.zeros_like(th)], -1)
    z = np.array([0, 0, height_m])
    us = atlas.uv(side_pos, k / segments * side.shape[1], np.zeros_like(th))[:, 0]
    v_top = atlas.uv(side_pos, np.zeros(1), np.zeros(1))[0, 1]
    v_bot = atlas.uv(side_pos, np.zeros(1), np.full(1, side.shape[0]))[0, 1]
    tris, uvs = [], []
    for i in range(segments):  # counter-clockwise in theta: outward normals
        b0, b1, t0, t1 = ring[i], ring[i + 1], ring[i] + z, ring[i + 1] + z
        tris += [[b0, b1, t1], [b0, t1, t0]]
        uvs += [
            [(us[i], v_bot), (us[i + 1], v_bot), (us[i + 1], v_top)],
            [(us[i], v_bot), (us[i + 1], v_top), (us[i], v_top)],
        ]

    def cap_uv(pos, p, sign):  # viewed from outside with +y up: right = +x on top, -x below
        col = (sign * p[0] / (2 * radius_m) + 0.5) * cap_px
        row = (0.5 - p[1] / (2 * radius_m)) * cap_px
        return atlas.uv(pos, np.array(col), np.array(row))

    centre_b, centre_t = np.zeros(3), z.astype(float)
    for i in range(segments):
        p0, p1 = ring[i], ring[i + 1]
        tris += [[centre_t, p0 + z, p1 + z], [centre_b, p1, p0]]
        uvs += [
            [cap_uv(top_pos, q, 1) for q in (centre_t, p0, p1)],
            [cap_uv(bot_pos, q, -1) for q in (centre_b, p1, p0)],
        ]
    return _from_triangle_soup(np.array(tris), np.array(uvs), atlas.image())


PROCEDURAL = {"procedural:box": make_box, "procedural:can": make_can}


# --- object frame and placements ---------------------------------------------------
AXES = {"+x": (1, 0, 0), "-x": (-1, 0, 0), "+y": (0, 1, 0), "-y": (0, -1, 0),
        "+z": (0, 0, 1), "-z": (0, 0, -1)}  # fmt: skip


def object_from_mesh_transform(vertices: np.ndarray, scale: float, up: str = "+z") -> np.ndarray:
    """Similarity mesh -> object frame: scale to metres, ``up`` axis to +z, base at z = 0,
    bounding-box centre on the z axis."""
    a = np.asarray(AXES[up], float)
    if abs(a[2]) > 0.5:
        rot = np.eye(3) if a[2] > 0 else rotation_from_axis_angle([1, 0, 0], np.pi)
    else:  # rotate the up axis onto +z about the axis perpendicular to both
        rot = rotation_from_axis_angle(np.cross(a, [0, 0, 1]), np.pi / 2)
    p = (scale * np.asarray(vertices, float)) @ rot.T
    lo, hi = p.min(0), p.max(0)
    t = -np.array([(lo[0] + hi[0]) / 2, (lo[1] + hi[1]) / 2, lo[2]])
    return make_transform(rot, t, scale)


REST_ROTATIONS = {
    "upright": np.eye(3),
    "flipped": rotation_from_axis_angle([1, 0, 0], np.pi),  # upside down, on its top
    "side": rotation_from_axis_angle([1, 0, 0], np.pi / 2),  # on its side
}


def place_object(
    mesh: TexturedMesh, placement: str, board: BoardParams, rng: np.random.Generator,
    xy_m: tuple[float, float] | None = None,
) -> np.ndarray:
    """world_from_object: resting pose beside the board (+x side), random yaw and shift,
    exactly on the table (min z of the placed mesh = 0); ``xy_m``: footprint centre there."""
    yaw = rng.uniform(-np.pi, np.pi)
    rot = rotation_from_axis_angle([0, 0, 1], yaw) @ REST_ROTATIONS[placement]
    p = mesh.vertices @ rot.T
    lo, hi = p.min(0), p.max(0)
    footprint_r = np.max(np.linalg.norm(p[:, :2] - (lo[:2] + hi[:2]) / 2, axis=1))
    _, y0, x1, y1 = paper_rect(board)
    target = np.array([
        x1 + OBJECT_GAP_M + footprint_r + rng.uniform(0, 0.015),
        (y0 + y1) / 2 + rng.uniform(-0.02, 0.02),
    ])  # fmt: skip
    if xy_m is not None:
        target = np.asarray(xy_m, float)
    t = np.array([*(target - (lo[:2] + hi[:2]) / 2), -lo[2]])
    return make_transform(rot, t)


def scene_center(board: BoardParams, placed: TexturedMesh) -> np.ndarray:
    """Orbit centre: middle of the union of paper and object footprint, a little up."""
    x0, y0, x1, y1 = paper_rect(board)
    lo, hi = placed.bounds
    lo_xy = np.minimum([x0, y0], lo[:2])
    hi_xy = np.maximum([x1, y1], hi[:2])
    return np.array([*(lo_xy + hi_xy) / 2, 0.25 * hi[2]])
