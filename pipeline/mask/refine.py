"""Per-frame segmentation: seeds (trimap) -> OpenCV GrabCut -> largest component, holes filled.

The trimap says what the 3D prior is sure of: sure background outside the (dilated)
projection of the object's region, sure object where object points or the eroded
projection of a trusted hull fall, and "probable" in between, where GrabCut decides
from colour and edges. GrabCut runs on a crop around the uncertain pixels, with a
ring of sure background around it so its background colour model is the local one.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

from pipeline.mask.views import dilate, erode

BGD, FGD, PR_BGD, PR_FGD = cv2.GC_BGD, cv2.GC_FGD, cv2.GC_PR_BGD, cv2.GC_PR_FGD
# GrabCut works on at most this many pixels (a 640x480 frame's object crop is smaller)
MAX_WORK_PX = 64_000


@dataclass(frozen=True)
class Seeds:
    """Where the object may be, is probably, and surely is (bool [H, W] each)."""

    possible: np.ndarray  # outside: sure background
    probable: np.ndarray  # initial object label (subset of possible)
    sure: np.ndarray  # sure object (subset of probable)
    sure_bg: np.ndarray | None = None  # extra sure background inside ``possible`` (table cue)


def trimap(seeds: Seeds) -> np.ndarray:
    """uint8 [H, W] GrabCut mask (GC_BGD / GC_PR_BGD / GC_PR_FGD / GC_FGD)."""
    out = np.full(seeds.possible.shape, BGD, np.uint8)
    out[seeds.possible] = PR_BGD
    out[seeds.probable & seeds.possible] = PR_FGD
    if seeds.sure_bg is not None:
        out[seeds.sure_bg & ~seeds.sure] = BGD
    out[seeds.sure] = FGD
    return out


def seeds_from_projection(
    region: np.ndarray,
    band_px: int,
    sure: np.ndarray | None = None,
    sure_erode_px: int | None = None,
    sure_bg: np.ndarray | None = None,
) -> Seeds:
    """Seeds around a projected region (bool [H, W]): probable object inside it, possible
    within ``band_px`` of it; sure object = ``sure`` and/or the region eroded."""
    possible = dilate(region, band_px)
    sure_fg = np.zeros_like(region) if sure is None else sure & region
    if sure_erode_px is not None:
        sure_fg = sure_fg | erode(region, sure_erode_px)
    return Seeds(possible=possible, probable=region, sure=sure_fg, sure_bg=sure_bg)


def crop_box(possible: np.ndarray, pad_px: int) -> tuple[slice, slice] | None:
    """Rows, cols slices of the bounding box of ``possible`` grown by ``pad_px``."""
    rows = np.flatnonzero(possible.any(axis=1))
    cols = np.flatnonzero(possible.any(axis=0))
    if len(rows) == 0:
        return None
    h, w = possible.shape
    return (slice(max(rows[0] - pad_px, 0), min(rows[-1] + pad_px + 1, h)),
            slice(max(cols[0] - pad_px, 0), min(cols[-1] + pad_px + 1, w)))  # fmt: skip


def work_box(possible: np.ndarray, pad_px: int | None = None) -> tuple[slice, slice] | None:
    """The crop GrabCut works on: ``possible``'s box grown by ``pad_px`` (default a quarter
    of the box's size, at least 12 px), so a ring of sure background surrounds it."""
    rows = np.flatnonzero(possible.any(axis=1))
    cols = np.flatnonzero(possible.any(axis=0))
    if len(rows) == 0:
        return None
    if pad_px is None:
        pad_px = max(12, (max(rows[-1] - rows[0], cols[-1] - cols[0]) + 1) // 4)
    return crop_box(possible, pad_px)


def grabcut(
    image: np.ndarray, gc_mask: np.ndarray, iters: int, pad_px: int | None = None,
    max_work_px: int = MAX_WORK_PX,
) -> np.ndarray:  # fmt: skip
    """Bool [H, W] object mask by GrabCut initialised with ``gc_mask`` (uint8 trimap), run on
    the crop around the non-background pixels (work_box). A crop larger than
    ``max_work_px`` pixels is segmented downscaled (GrabCut's cost grows with the pixels,
    its colour models do not need them all), the result upscaled, the sure labels kept."""
    out = np.zeros(gc_mask.shape, bool)
    box = work_box(gc_mask != BGD, pad_px)
    if box is None:
        return out
    sub = np.ascontiguousarray(gc_mask[box])
    crop = np.ascontiguousarray(image[box])
    fg = (sub == FGD) | (sub == PR_FGD)
    bg = (sub == BGD) | (sub == PR_BGD)
    if not fg.any():
        return out
    if not bg.any() or not (sub != FGD).any():
        out[box] = fg  # nothing to decide (or no background to learn from)
        return out
    scale = min(1.0, float(np.sqrt(max_work_px / sub.size)))
    if scale < 1.0:
        size = (max(1, round(sub.shape[1] * scale)), max(1, round(sub.shape[0] * scale)))
        work_img = cv2.resize(crop, size, interpolation=cv2.INTER_AREA)
        work = cv2.resize(sub, size, interpolation=cv2.INTER_NEAREST)
    else:
        work_img, work = crop, sub.copy()
    bgd_model, fgd_model = np.zeros((1, 65)), np.zeros((1, 65))
    # GrabCut seeds its colour models by k-means from OpenCV's per-thread RNG: seed it, or
    # a frame's mask would depend on which thread ran which frame before it.
    cv2.setRNGSeed(0)
    try:
        cv2.grabCut(work_img, work, None, bgd_model, fgd_model, iters, cv2.GC_INIT_WITH_MASK)
    except cv2.error:
        # GrabCut refuses a GMM with too few distinct samples (tiny regions); keep the prior.
        out[box] = fg
        return out
    result = (work == FGD) | (work == PR_FGD)
    if scale < 1.0:
        up = cv2.resize(result.astype(np.float32), (sub.shape[1], sub.shape[0]),
                        interpolation=cv2.INTER_LINEAR) > 0.5  # fmt: skip
        result = snap_to_edges(crop, up, int(np.ceil(1.0 / scale)) + 1)
        result = (result | (sub == FGD)) & (sub != BGD)
    out[box] = result
    return out


def snap_to_edges(image: np.ndarray, mask: np.ndarray, band_px: int) -> np.ndarray:
    """A coarse mask's boundary moved to the image's edges within ``band_px`` of it, at full
    resolution (OpenCV's marker watershed, seeded inside and outside the band)."""
    if not mask.any() or mask.all():
        return mask
    markers = np.zeros(mask.shape, np.int32)
    markers[~dilate(mask, band_px)] = 1
    markers[erode(mask, band_px)] = 2
    if not (markers == 2).any():
        return mask
    cv2.watershed(np.ascontiguousarray(image), markers)
    return (markers == 2) | ((markers == -1) & mask)  # watershed lines: keep the coarse side


def largest_component(mask: np.ndarray, keep: np.ndarray | None = None) -> np.ndarray:
    """The largest 8-connected component (the one holding most ``keep`` pixels if given)."""
    n, labels, stats, _ = cv2.connectedComponentsWithStats(mask.astype(np.uint8), connectivity=8)
    if n <= 2:
        return mask.astype(bool)
    if keep is not None and keep.any():
        score = np.bincount(labels[keep], minlength=n).astype(float)
        score[0] = -1
        if score.max() > 0:
            return labels == int(np.argmax(score))
    areas = stats[:, cv2.CC_STAT_AREA].astype(float)
    areas[0] = -1
    return labels == int(np.argmax(areas))


def fill_holes(mask: np.ndarray) -> np.ndarray:
    """Background pixels not 4-connected to the image border become object (flood fill:
    scipy.ndimage.binary_fill_holes, the reference, is ~50x slower on a frame)."""
    h, w = mask.shape
    canvas = np.zeros((h + 2, w + 2), np.uint8)
    canvas[1:-1, 1:-1] = mask
    cv2.floodFill(canvas, None, (0, 0), 2)  # the outside, from the padded corner
    return canvas[1:-1, 1:-1] != 2


def clean(mask: np.ndarray, keep: np.ndarray | None = None, open_px: int = 1) -> np.ndarray:
    """Largest component, holes filled; a small opening first drops one-pixel bridges."""
    if open_px > 0 and mask.any():
        opened = cv2.morphologyEx(mask.astype(np.uint8), cv2.MORPH_OPEN,
                                  cv2.getStructuringElement(cv2.MORPH_ELLIPSE,
                                                            (2 * open_px + 1,) * 2)).astype(bool)
        mask = opened if opened.any() else mask  # fmt: skip
    return fill_holes(largest_component(mask, keep))


def segment(image: np.ndarray, seeds: Seeds, iters: int) -> np.ndarray:
    """GrabCut from the seeds, then cleaned; the sure object always stays object."""
    mask = grabcut(image, trimap(seeds), iters)
    return clean(mask | seeds.sure, keep=seeds.sure)
