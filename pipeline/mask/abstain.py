"""Where a frame's "not object" is no evidence: smooth pixels, and the voxels they would
carve that the other frames' colours confirm.

GrabCut labels every pixel, also where it cannot tell: a plain face seen against an even
backdrop (the Fuze bottle's grey base, standing on its cap, from half-way up) is lost in
a third of the frames, and their misses carve it out of the hulls although every frame
that sees it against the table keeps it. So a smooth pixel outside a mask abstains
(``abstaining``), but only for the voxels whose colour there matches the colour the
frames that keep them see (``photo_consistent``): the empty space above a carton's top
also projects onto the backdrop in the low frames, and onto the top face in the high
ones, and those colours differ, so the low frames still carve it. Only the frames on the
abstaining frames' side are asked when those look from one side: a thin part (the milk
carton's sealed fin, lost against the backdrop in the low frames of one side) shows its
other, shaded face to the frames across.
"""

from __future__ import annotations

import warnings

import numpy as np

from pipeline.carve import carve_coarse_to_fine
from pipeline.hull import VoxelGrid
from pipeline.mask.plane import TableCue
from pipeline.mask.refine import Seeds, work_box
from pipeline.mask.region import Region
from pipeline.mask.views import View, project_to_pixels

PHOTO_TOL = 12.0  # grey levels (per channel) for "the same colour"
MIN_HIT_VIEWS = 3  # views that keep a voxel and agree with the abstaining ones' colour ...
AGREE_FRAC = 1 / 3  # ... and at least this share of the views that keep it: in the others
# something in front of it hides it (the side, for a voxel just under a top face)
# The abstaining views look from one side when their unit directions to the voxel have a
# mean resultant length of at least this (1: all from one direction; 0.8: spread evenly
# over ~130 deg); then only the keeping views in the half-space of their mean direction
# vote. Spread all round, every keeping view does.
SIDE_MIN_R = 0.8
CHUNK = 50_000  # voxels per photo-consistency pass ([chunk, views, 3] floats)


def abstaining(
    carve: np.ndarray, seeds: Seeds, i: int, cue: TableCue | None, region: Region
) -> np.ndarray | None:
    """bool [H, W]: the pixels of the possible region, outside the carve mask, too smooth
    for any cue (``TableCue.textureless``); None without the table cue."""
    if cue is None or not region.table:
        return None
    box = work_box(seeds.possible)
    if box is None:
        return np.zeros_like(carve)
    return cue.textureless(i, box) & seeds.possible & ~carve


def photo_consistent(
    centers: np.ndarray, views: list[View], masks: list[np.ndarray], abstain: list[np.ndarray]
) -> np.ndarray:
    """bool [N]: voxels (centres [N, 3]) whose median colour in the views that abstain on
    them is within PHOTO_TOL of their colour in at least MIN_HIT_VIEWS, and AGREE_FRAC, of
    the views that keep them (inside the mask) and may see the same face (``same_side``)."""
    out = np.zeros(len(centers), bool)
    for s in range(0, len(centers), CHUNK):
        out[s : s + CHUNK] = _consistent_chunk(centers[s : s + CHUNK], views, masks, abstain)
    return out


def _consistent_chunk(centers, views, masks, abstain) -> np.ndarray:
    hit = np.full((len(centers), len(views), 3), np.nan, np.float32)  # [N, V, 3]
    away = np.full_like(hit, np.nan)
    for v, (view, mask, ab) in enumerate(zip(views, masks, abstain, strict=True)):
        pix, ok = project_to_pixels(centers, view)
        idx = np.flatnonzero(ok)
        colour = view.image[pix[:, 1], pix[:, 0]].astype(np.float32)  # [M, 3]
        inside = mask[pix[:, 1], pix[:, 0]]
        outside = ab[pix[:, 1], pix[:, 0]] & ~inside
        hit[idx[inside], v] = colour[inside]
        away[idx[outside], v] = colour[outside]
    hit[~same_side(centers, views, ~np.isnan(away[..., 0]))] = np.nan
    n_hit = np.count_nonzero(~np.isnan(hit[..., 0]), axis=1)
    with warnings.catch_warnings():  # all-NaN rows: no abstaining view
        warnings.simplefilter("ignore", RuntimeWarning)
        away_colour = np.nanmedian(away, 1)  # [N, 3]
    # NaN compares False: views that do not keep the voxel never agree
    agree = np.count_nonzero(np.abs(hit - away_colour[:, None]).max(-1) <= PHOTO_TOL, axis=1)
    return (agree >= MIN_HIT_VIEWS) & (agree >= AGREE_FRAC * n_hit)


def same_side(centers: np.ndarray, views: list[View], away: np.ndarray) -> np.ndarray:
    """bool [N, V]: the views that may see the face the abstaining ones (``away`` [N, V])
    see of each voxel (centres [N, 3]): those in the half-space of the abstaining views'
    mean direction when these look from one side (SIDE_MIN_R), else all."""
    eyes = np.stack([v.center for v in views])  # [V, 3]
    to_eye = (eyes[None] - centers[:, None]).astype(np.float32)  # [N, V, 3]
    to_eye /= np.linalg.norm(to_eye, axis=2, keepdims=True).clip(1e-9)
    mean_dir = np.einsum("nvc,nv->nc", to_eye, away.astype(np.float32))  # [N, 3]
    one_side = np.linalg.norm(mean_dir, axis=1) >= SIDE_MIN_R * away.sum(1).clip(1)  # [N]
    return (np.einsum("nvc,nc->nv", to_eye, mean_dir) > 0) | ~one_side[:, None]


def saved_by_abstention(
    grid: VoxelGrid,
    views: list[View],
    masks: list[np.ndarray],
    abstain: list[np.ndarray],
    carved: np.ndarray,
    **carve_args,
) -> np.ndarray:
    """bool grid.shape: the voxels that survive the carve only where the smooth pixels
    abstain (``carved``: the same carve without) and that are photo-consistent."""
    cams = np.stack([v.cam_from_world for v in views])
    loose = carve_coarse_to_fine(grid, masks, [v.intr for v in views], cams,
                                 abstain=abstain, **carve_args)  # fmt: skip
    idx = np.argwhere(loose & ~carved)  # [N, 3]
    out = np.zeros(grid.shape, bool)
    if len(idx):
        keep = photo_consistent(grid.centers_of(idx), views, masks, abstain)
        out[tuple(idx[keep].T)] = True
    return out
