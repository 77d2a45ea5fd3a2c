"""Coarse-to-fine visual hull: the same occupancy as ``pipeline.hull.carve``, tested on a
fraction of the voxels (the slow, obvious reference; tests/test_mask_units.py checks that
they agree).

Voxels are tested in blocks of 2^L x 2^L x 2^L first. In a view, a block is *out* when
no mask pixel lies within its projected footprint (a disc around its centre's pixel,
radius from its size and depth, with margin) and *in* when only mask pixels do. A block
out in more than ``max_misses`` views holds no surviving voxel; a block in in all but
``max_misses`` views holds only surviving ones. Only the other blocks are split, so
the fine test runs near the hull's surface instead of over the whole grid.
"""

from __future__ import annotations

from collections.abc import Sequence

import cv2
import numpy as np

from pipeline.cameras import Intrinsics
from pipeline.hull import VoxelGrid
from pipeline.projection import project

# The voxel centres of a block of n^3 voxels of side s lie within sqrt(3)/2 (n - 1) s of
# its centre, so they project within that * f / depth of its centre's pixel; 1.5x covers
# lens distortion and the depth change across the block, +1.5 px the pixel rounding of both.
FOOTPRINT_MARGIN = 1.5
ROUNDING_PX = 1.5


def _distance_maps(
    mask: np.ndarray, dilate_px: int, abstain: np.ndarray | None = None
) -> tuple[np.ndarray, np.ndarray]:
    """(distance to the nearest mask or abstaining pixel, distance to the nearest non-mask
    pixel) [H, W]: a block is out only where neither lies within its footprint."""
    m = mask.astype(np.uint8)
    if dilate_px > 0:
        m = cv2.dilate(m, cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (2 * dilate_px + 1,) * 2))
    not_out = m if abstain is None else m | np.asarray(abstain, np.uint8)
    to_mask = cv2.distanceTransform(1 - not_out, cv2.DIST_L2, cv2.DIST_MASK_PRECISE)
    # The image's outside is not mask: pad so distances inside stop at the border.
    padded = cv2.copyMakeBorder(m, 1, 1, 1, 1, cv2.BORDER_CONSTANT, value=0)
    to_bg = cv2.distanceTransform(padded, cv2.DIST_L2, cv2.DIST_MASK_PRECISE)[1:-1, 1:-1]
    return to_mask, to_bg


UNDECIDED, IN, OUT = 0, 1, 2


def _test_blocks(centers, reach_m, views, decided) -> np.ndarray:
    """Decide the blocks' undecided views: ``decided`` [N, V] int8 is updated in place
    (IN: every voxel centre of the block projects into the image and the mask; OUT: into
    the image and outside the mask); returns how many views may see each block [N]."""
    n_near = np.zeros(len(centers), np.int32)
    for v, (intr, cam, mask, _, (to_mask, to_bg)) in enumerate(views):
        todo = np.flatnonzero(decided[:, v] == UNDECIDED)
        uv, depth = project(centers[todo], intr, cam)
        with np.errstate(divide="ignore", invalid="ignore"):
            r = FOOTPRINT_MARGIN * reach_m * max(intr.fx, intr.fy) / depth + ROUNDING_PX
        h, w = mask.shape
        front = depth > 0
        # fully inside the image with its footprint, or possibly partly seen
        inside = front & (uv[:, 0] >= r) & (uv[:, 0] <= w - 1 - r) & (uv[:, 1] >= r) & (
            uv[:, 1] <= h - 1 - r)  # fmt: skip
        near = front & (uv[:, 0] > -r - 1) & (uv[:, 0] < w + r) & (uv[:, 1] > -r - 1) & (
            uv[:, 1] < h + r)  # fmt: skip
        # a block behind or next to the camera may still reach in front of it
        near |= ~front & (depth > -reach_m)
        col = np.clip(np.floor(uv[:, 0] + 0.5), 0, w - 1).astype(np.int64)
        row = np.clip(np.floor(uv[:, 1] + 0.5), 0, h - 1).astype(np.int64)
        decided[todo[inside & (to_mask[row, col] > r)], v] = OUT
        decided[todo[inside & (to_bg[row, col] > r)], v] = IN
        n_near[todo] += near
    return n_near + np.count_nonzero(decided != UNDECIDED, axis=1)


def _fine_test(centers, views, decided, max_misses: int, min_views: int) -> np.ndarray:
    """hull.carve's rule on the given voxel centres [N, 3] -> survive [N], testing only
    the views their block left undecided. Voxels that missed more than ``max_misses``
    views are dropped as the views go by."""
    seen = np.count_nonzero(decided != UNDECIDED, axis=1).astype(np.int32)
    misses = np.count_nonzero(decided == OUT, axis=1).astype(np.int32)
    alive = misses <= max_misses
    for v, (intr, cam, mask, abstain, _) in enumerate(views):
        todo = np.flatnonzero(alive & (decided[:, v] == UNDECIDED))
        uv, depth = project(centers[todo], intr, cam)
        col = np.floor(uv[:, 0] + 0.5).astype(np.int64)
        row = np.floor(uv[:, 1] + 0.5).astype(np.int64)
        h, w = mask.shape
        ok = (depth > 0) & (col >= 0) & (col < w) & (row >= 0) & (row < h)
        hit = np.zeros(len(todo), bool)
        hit[ok] = mask[row[ok], col[ok]]
        if abstain is not None:  # outside the mask there, the view does not see the voxel
            away = np.zeros(len(todo), bool)
            away[ok] = abstain[row[ok], col[ok]]
            ok &= hit | ~away
        seen[todo] += ok
        misses[todo] += ok & ~hit
        alive[todo] &= misses[todo] <= max_misses
    return alive & (seen >= min_views)


def carve_coarse_to_fine(
    grid: VoxelGrid,
    masks: Sequence[np.ndarray],
    intrinsics: Sequence[Intrinsics],
    cam_from_world: np.ndarray,
    max_misses: int = 0,
    dilate_px: int = 0,
    min_views: int = 1,
    levels: int = 3,
    within: np.ndarray | None = None,
    abstain: Sequence[np.ndarray] | None = None,
) -> np.ndarray:
    """Occupancy bool grid.shape, equal to ``pipeline.hull.carve`` with the same arguments
    (and ``& within`` if given: only those voxels are candidates, e.g. a looser hull)."""
    n = len(masks)
    if n == 0 or len(intrinsics) not in (1, n) or len(cam_from_world) != n:
        raise ValueError("one camera (and one intrinsics, or a shared one) per mask")
    if abstain is not None and len(abstain) != n:
        raise ValueError("one abstain map per mask")
    kernel = cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (2 * dilate_px + 1,) * 2)
    views = []
    for v, mask in enumerate(masks):
        intr = intrinsics[v if len(intrinsics) > 1 else 0]
        m = np.asarray(mask, bool)
        if m.shape != (intr.height, intr.width):
            raise ValueError(f"mask {v} is {m.shape[::-1]}, camera is {intr.width}x{intr.height}")
        fine = cv2.dilate(m.astype(np.uint8), kernel).astype(bool) if dilate_px > 0 else m
        away = None if abstain is None else np.asarray(abstain[v], bool)
        views.append((intr, cam_from_world[v], fine, away, _distance_maps(m, dilate_px, away)))
    shape = np.array(grid.shape)
    out = np.zeros(grid.shape, bool)
    step = 2**levels
    pyramid = _any_pyramid(within, levels) if within is not None else None
    # blocks: integer corner indices [N, 3] of step^3 voxel blocks at the current level,
    # with what each view already decided about them [N, V] (children inherit it)
    blocks = np.stack(np.meshgrid(*[np.arange(0, s, step) for s in shape], indexing="ij"),
                      -1).reshape(-1, 3)  # fmt: skip
    decided = np.zeros((len(blocks), n), np.int8)
    offsets = np.stack(np.meshgrid(*[[0, 1]] * 3, indexing="ij"), -1).reshape(-1, 3)
    while step > 1:
        if pyramid is not None:
            keep = pyramid[int(np.log2(step))][tuple((blocks // step).T)]
            blocks, decided = blocks[keep], decided[keep]
        centers = grid.origin_m + (blocks + step / 2) * grid.voxel_m
        reach = 0.5 * np.sqrt(3) * (step - 1) * grid.voxel_m
        n_maybe = _test_blocks(centers, reach, views, decided)
        n_in = np.count_nonzero(decided == IN, axis=1)
        dead = np.count_nonzero(decided == OUT, axis=1) > max_misses
        full = (n_maybe - n_in <= max_misses) & (n_in >= min_views) & ~dead
        for b in blocks[full]:
            out[b[0]:b[0] + step, b[1]:b[1] + step, b[2]:b[2] + step] = True
        mixed = ~dead & ~full
        step //= 2
        blocks = (blocks[mixed][:, None, :] + step * offsets[None]).reshape(-1, 3)
        decided = np.repeat(decided[mixed], len(offsets), axis=0)
        in_grid = np.all(blocks < shape, axis=1)
        blocks, decided = blocks[in_grid], decided[in_grid]
    if within is not None:
        keep = within[tuple(blocks.T)]
        blocks, decided = blocks[keep], decided[keep]
    centers = grid.centers_of(blocks)
    survive = _fine_test(centers, views, decided, max_misses, min_views)
    out[tuple(blocks[survive].T)] = True
    return out if within is None else out & within


def _any_pyramid(occupied: np.ndarray, levels: int) -> list[np.ndarray]:
    """[level k]: bool array, True where the 2^k block at (index * 2^k) holds a voxel."""
    out = [np.asarray(occupied, bool)]
    for _ in range(levels):
        a = out[-1]
        pad = [(0, s % 2) for s in a.shape]
        a = np.pad(a, pad)
        nx, ny, nz = (s // 2 for s in a.shape)
        out.append(a.reshape(nx, 2, ny, 2, nz, 2).any(axis=(1, 3, 5)))
    return out
