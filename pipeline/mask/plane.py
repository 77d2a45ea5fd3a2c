"""Table pixels by plane parallax: a pixel that sees the table (z = 0) looks the same in a
neighbouring frame warped through the table plane; a pixel that sees anything standing on
the table does not (it moves by parallax). The object is what is not table.

For a pixel of view i, the ray meets the plane at X; view j's colour at X (cv2.remap)
is compared with view i's. The minimum over a few neighbours on both sides of i
(wide enough for parallax, close enough to see the same table) is small on the table,
also next to the object where one side hides it. Only textured pixels can tell:
textureless ones stay undecided (neither table nor object). Texture and differences are
judged relative to the crop's typical brightness where a pixel is darker (shade_gain): a
cast shadow dims the table's texture with the light but is still the table.

GrabCut's sure background (``table(sure=True)``) must never be the object, so there
the match through the table plane must also be *discriminative*: the same neighbours
warped through a plane DISCRIM_HEIGHT_M higher must match clearly worse. A smooth,
evenly coloured surface (a banana: grey-level std ~4.5 over 5 x 5 px, just above
``texture_min``) matches at every height, so it stays undecided instead of table.
Measured on the YCB banana's upright video: the object's pixels called table 11.2 %
-> 0.2 %; the table's own 52.9 % -> 50.4 %.
"""

from __future__ import annotations

import cv2
import numpy as np

from pipeline.mask.views import View, disc
from pipeline.projection import normalized_coords, project

NEAR_MIN_DEG = 5.0
ANGLE_RANGE_DEG = (8.0, 45.0)
ANGLE_BEST_DEG = 20.0
BLUR_SIGMA_PX = 1.0
WINDOW_PX = 5
OFF_TABLE_FACTOR = 3.0
DISCRIM_HEIGHT_M = 0.01  # the second plane of the discriminative test ...
DISCRIM_RATIO = 1.5  # ... must differ this many times more than the table plane
SHADE_WINDOW_PX = 15  # the brightness a pixel's texture is judged against: wider than WINDOW_PX
SHADE_GAIN_MAX = 4.0  # a shadow down to a quarter of the light: darker is noise, not texture


def neighbours(views: list[View], centre: np.ndarray) -> list[list[int]]:
    """For each view, on each side (about the vertical through ``centre``): the nearest
    view at least 5 degrees away (it sees the table right behind the object, which wider
    baselines lose behind it) and the one nearest 20 degrees (8-45: parallax)."""
    dirs = np.stack([v.center - centre for v in views])  # [V, 3]
    dirs /= np.linalg.norm(dirs, axis=1, keepdims=True)
    ang = np.degrees(np.arccos(np.clip(dirs @ dirs.T, -1, 1)))  # [V, V]
    side = np.sign(np.cross(dirs[:, None], dirs[None])[..., 2])  # [V, V] left / right
    out = []
    for i in range(len(views)):
        chosen: list[int] = []
        for s in (-1, 1):
            near = np.flatnonzero((side[i] == s) & (ang[i] >= NEAR_MIN_DEG))
            if len(near):
                chosen.append(int(near[np.argmin(ang[i, near])]))
            wide = np.flatnonzero((side[i] == s) & (ang[i] >= ANGLE_RANGE_DEG[0])
                                  & (ang[i] <= ANGLE_RANGE_DEG[1]))  # fmt: skip
            wide = [int(j) for j in wide[np.argsort(np.abs(ang[i, wide] - ANGLE_BEST_DEG))]]
            chosen += [j for j in wide if j not in chosen][:1]
        out.append(chosen)
    return out


GRID_STEP_PX = 4  # plane points on a coarse grid, upsampled: the mapping is smooth


def _grid(box: tuple[slice, slice]) -> tuple[np.ndarray, np.ndarray]:
    """Rows and columns of the coarse grid over a crop (its last row and column included)."""
    rows, cols = box
    r = np.unique(np.r_[np.arange(rows.start, rows.stop, GRID_STEP_PX), rows.stop - 1])
    c = np.unique(np.r_[np.arange(cols.start, cols.stop, GRID_STEP_PX), cols.stop - 1])
    return r, c


def _upsample(coarse: np.ndarray, box: tuple[slice, slice], nearest: bool = False) -> np.ndarray:
    """A map sampled on _grid(box) -> every pixel of the crop (bilinear, or nearest)."""
    r, c = _grid(box)
    rows, cols = box
    fy = np.interp(np.arange(rows.start, rows.stop), r, np.arange(len(r))).astype(np.float32)
    fx = np.interp(np.arange(cols.start, cols.stop), c, np.arange(len(c))).astype(np.float32)
    mx, my = np.meshgrid(fx, fy)
    mode = cv2.INTER_NEAREST if nearest else cv2.INTER_LINEAR
    return cv2.remap(coarse, mx, my, mode, borderMode=cv2.BORDER_REPLICATE)


def plane_points(view: View, box: tuple[slice, slice],
                 height_m: float = 0.0) -> tuple[np.ndarray, np.ndarray]:  # fmt: skip
    """World points [h', w', 3] where the rays of the crop's coarse grid (_grid) meet
    z = height_m (the table: 0), and which rays do (in front of the camera)."""
    r, c = _grid(box)
    v, u = np.meshgrid(r.astype(np.float64), c.astype(np.float64), indexing="ij")
    xy = normalized_coords(view.intr, u, v)  # [h', w', 2]
    d_cam = np.concatenate([xy, np.ones_like(xy[..., :1])], -1)
    d_world = d_cam @ view.cam_from_world[:3, :3]  # R^T d for row vectors
    centre = view.center
    with np.errstate(divide="ignore", invalid="ignore"):
        t = (height_m - centre[2]) / d_world[..., 2]
    valid = np.isfinite(t) & (t > 0)
    pts = centre + np.where(valid, t, 0.0)[..., None] * d_world
    return pts, valid


def smoothed(image: np.ndarray) -> np.ndarray:
    """float32 image blurred a little: comparisons robust to resampling and codec noise."""
    return cv2.GaussianBlur(image.astype(np.float32), (0, 0), BLUR_SIGMA_PX)


def plane_difference(
    view: View,
    others: list[View],
    box: tuple[slice, slice],
    smooth: dict[str, np.ndarray],
    plane: tuple[np.ndarray, np.ndarray] | None = None,
) -> np.ndarray:
    """float [h, w]: min over the others of the mean colour difference (grey levels, local
    window) between the crop and the other view warped through the table plane; inf where
    no other view sees the plane point. ``smooth``: name -> smoothed(image), filled lazily;
    ``plane``: plane_points(view, box) if already computed."""
    rows, cols = box
    h, w = rows.stop - rows.start, cols.stop - cols.start
    pts, valid = plane_points(view, box) if plane is None else plane
    gh, gw = valid.shape
    for v in (view, *others):
        if v.name not in smooth:
            smooth[v.name] = smoothed(v.image)
    mine = smooth[view.name][box]  # [h, w, 3]
    # a grid cell is valid only if its corners are: erode by one coarse step
    valid_full = _upsample(cv2.erode(valid.astype(np.uint8), np.ones((3, 3))), box, True) > 0
    best = np.full((h, w), np.inf, np.float32)
    for other in others:
        uv, depth = project(pts.reshape(-1, 3), other.intr, other.cam_from_world)
        uv = np.where((depth > 0)[:, None], uv, -1e6).reshape(gh, gw, 2).astype(np.float32)
        uv = _upsample(uv, box)  # linear interpolation of a smooth map
        oh, ow = other.shape
        seen = valid_full & (uv[..., 0] >= 0) & (uv[..., 0] <= ow - 1) & (uv[..., 1] >= 0) & (
            uv[..., 1] <= oh - 1)  # fmt: skip
        if not seen.any():
            continue
        warped = cv2.remap(smooth[other.name], uv[..., 0], uv[..., 1], cv2.INTER_LINEAR)
        # exposure may change between frames: match the mean brightness over the overlap
        gain = float(mine[seen].mean()) / max(float(warped[seen].mean()), 1e-3)
        diff = cv2.blur(np.abs(mine - gain * warped).mean(-1), (WINDOW_PX, WINDOW_PX))
        best = np.where(seen, np.minimum(best, diff), best)
    return best


def texture(view: View, box: tuple[slice, slice]) -> np.ndarray:
    """float [h, w]: local standard deviation of the grey image (what makes a match mean
    something)."""
    grey = cv2.cvtColor(view.image[box], cv2.COLOR_BGR2GRAY).astype(np.float32)
    mean = cv2.blur(grey, (WINDOW_PX, WINDOW_PX))
    sq = cv2.blur(grey * grey, (WINDOW_PX, WINDOW_PX))
    return np.sqrt(np.maximum(sq - mean * mean, 0))


def shade_gain(view: View, box: tuple[slice, slice]) -> np.ndarray:
    """float [h, w] >= 1: how much darker than the crop's typical brightness each pixel's
    neighbourhood is. A cast shadow scales the table's texture and its warped differences
    down with the light; multiplied by this gain, both are judged as if lit, so a shadow
    is still table. Capped: in the dark, noise is all that is left to amplify."""
    grey = cv2.cvtColor(view.image[box], cv2.COLOR_BGR2GRAY).astype(np.float32)
    mean = cv2.blur(grey, (SHADE_WINDOW_PX, SHADE_WINDOW_PX))
    typical = float(np.median(mean))
    return np.clip(typical / np.maximum(mean, 1.0), 1.0, SHADE_GAIN_MAX)


def _contains(outer: tuple[slice, slice], inner: tuple[slice, slice]) -> bool:
    return all(o.start <= i.start and i.stop <= o.stop for o, i in zip(outer, inner, strict=True))


def _union(a: tuple[slice, slice], b: tuple[slice, slice]) -> tuple[slice, slice]:
    (r0, c0), (r1, c1) = a, b
    return slice(min(r0.start, r1.start), max(r0.stop, r1.stop)), slice(
        min(c0.start, c1.start), max(c0.stop, c1.stop))  # fmt: skip


class TableCue:
    """Table and off-table evidence of every view of a video (world z = 0 is the table).

    The difference and texture maps of a view are computed once per crop and reused
    (a larger crop is computed when a later one does not fit in it)."""

    def __init__(self, views: list[View], centre: np.ndarray, diff_max: float, texture_min: float):
        self.views = views
        self.neighbours = neighbours(views, centre)
        self.diff_max = diff_max
        self.texture_min = texture_min
        self._smooth: dict[str, np.ndarray] = {}
        self._maps: dict[int, dict] = {}  # view -> its crop and maps (_crop)

    def prepare(self, n_jobs: int = 1) -> None:
        """Smooth every image up front (threads), not lazily inside the per-view work."""
        from joblib import Parallel, delayed

        done = Parallel(n_jobs=n_jobs, prefer="threads")(
            delayed(smoothed)(v.image) for v in self.views
        )
        self._smooth.update({v.name: d for v, d in zip(self.views, done, strict=True)})

    def maps(self, i: int, box: tuple[slice, slice]) -> tuple[np.ndarray, np.ndarray]:
        """(difference, texture) float [H, W] over at least ``box`` (inf / 0 elsewhere)."""
        m = self._crop(i, box)
        return m["diff"], m["tex"]

    def above(self, i: int, box: tuple[slice, slice]) -> np.ndarray:
        """float [H, W]: the difference through the plane DISCRIM_HEIGHT_M up (inf outside
        ``box``), computed only when asked (the first region's carve does not)."""
        m = self._crop(i, box)
        if m["above"] is None:
            view, crop = self.views[i], m["box"]
            m["above"] = np.full(view.shape, np.inf, np.float32)
            others = [self.views[j] for j in self.neighbours[i]]
            if others:
                up = plane_points(view, crop, DISCRIM_HEIGHT_M)
                m["above"][crop] = m["gain"] * plane_difference(view, others, crop,
                                                                 self._smooth, up)  # fmt: skip
        return m["above"]

    def _crop(self, i: int, box: tuple[slice, slice]) -> dict:
        cached = self._maps.get(i)
        if cached is not None and _contains(cached["box"], box):
            return cached
        if cached is not None:
            box = _union(cached["box"], box)
        view = self.views[i]
        diff = np.full(view.shape, np.inf, np.float32)
        tex = np.zeros(view.shape, np.float32)
        others = [self.views[j] for j in self.neighbours[i]]
        gain = shade_gain(view, box)
        if others:
            diff[box] = gain * plane_difference(view, others, box, self._smooth)
            tex[box] = gain * texture(view, box)
        self._maps[i] = {"box": box, "diff": diff, "tex": tex, "above": None, "gain": gain}
        return self._maps[i]

    def table(self, i: int, box: tuple[slice, slice], keep_out: np.ndarray | None = None,
              sure: bool = True) -> np.ndarray:  # fmt: skip
        """bool [H, W]: textured pixels of the crop whose colour the neighbours confirm
        through the table plane, less ``keep_out`` (bool [H, W]: where the object's lowest
        part may be, which has too little parallax to tell from the table). ``sure``: and
        the match is discriminative (module doc), as GrabCut's sure background must be;
        the first region's carve takes the plain test (it needs the table's wide areas,
        and a smooth object's patches it loses there, the masks' rounds put back)."""
        diff, tex = self.maps(i, box)
        out = np.zeros(diff.shape, bool)
        table = (diff[box] < self.diff_max) & (tex[box] > self.texture_min)
        if sure:
            with np.errstate(invalid="ignore"):  # inf x 0 where no neighbour sees the plane
                table &= self.above(i, box)[box] > DISCRIM_RATIO * diff[box]
        # the object's false "table" pixels are specks (a texture patch that happens to
        # match); the table's are areas: an opening keeps those
        out[box] = cv2.morphologyEx(table.astype(np.uint8), cv2.MORPH_OPEN, disc(2)) > 0
        if keep_out is not None:
            out &= ~keep_out
        return out

    def textureless(self, i: int, box: tuple[slice, slice]) -> np.ndarray:
        """bool [H, W]: areas of the crop too smooth for the plane test (texture at most
        ``texture_min``; an opening keeps areas, not the specks of a textured surface)."""
        _, tex = self.maps(i, box)
        out = np.zeros(tex.shape, bool)
        smooth = (tex[box] <= self.texture_min).astype(np.uint8)
        out[box] = cv2.morphologyEx(smooth, cv2.MORPH_OPEN, disc(2)) > 0
        return out

    def off_table(self, i: int, box: tuple[slice, slice]) -> np.ndarray:
        """bool [H, W]: textured pixels no neighbour confirms as table by far (difference
        above OFF_TABLE_FACTOR x diff_max): something stands there, or the table there is
        hidden from every neighbour (rare: they look from both sides)."""
        diff, tex = self.maps(i, box)
        out = np.zeros(diff.shape, bool)
        off = np.isfinite(diff[box]) & (diff[box] > OFF_TABLE_FACTOR * self.diff_max) & (
            tex[box] > self.texture_min)  # fmt: skip
        out[box] = cv2.morphologyEx(off.astype(np.uint8), cv2.MORPH_OPEN, disc(1)) > 0
        return out
