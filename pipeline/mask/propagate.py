"""Seeds from a 3D region -> GrabCut in every frame -> visual hull of the masks -> new seeds.

Round 0 projects the first region (geometric.py, box.py) into every frame: GrabCut
decides within a band around its silhouette. Each later round carves the region's grid
(refitted, finer) with the last masks twice: a *loose* hull (a few views may disagree,
pipeline.hull.carve's rule, coarse-to-fine in carve.py) bounds where the object may be,
a *strict* one (inside every mask) eroded is surely object. With the board, the table
cue (plane.py) adds sure table pixels and, near the strict hull, sure off-table ones,
and the hull is carved with the masks plus the clear off-table pixels (GrabCut may drop
object parts coloured like the table; the hull keeps them when all views agree). Smooth
pixels outside a mask abstain for the voxels whose colours agree (abstain.py): there
GrabCut's "not object" is a guess, and their voxels are sure object in the next round.
Frames are segmented in threads (OpenCV releases the GIL).

The hull is the consistency check along the video: a leak or a miss in one frame does
not survive the others. A last hull of the final masks cuts each mask to what the views
agree on and scores it (``agreement``); frames below ``consistency_min`` are segmented
again from tight seeds, and flagged later if they still disagree.
"""

from __future__ import annotations

import math
import sys
import time
from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np
from joblib import Parallel, delayed
from tqdm import tqdm

from pipeline.carve import carve_coarse_to_fine
from pipeline.errors import InputError
from pipeline.hull import largest_component
from pipeline.mask.abstain import abstaining, saved_by_abstention
from pipeline.mask.plane import TableCue
from pipeline.mask.refine import Seeds, clean, seeds_from_projection, segment, work_box
from pipeline.mask.region import Region, regrid, splat_voxels, stand_on_table
from pipeline.mask.views import View, dilate, erode, splat
from pipeline.params import MaskParams

# The lowest 15 mm of the object show too little parallax for the table cue (plane.py)
# from the nearest neighbours.
BASE_M = 0.015

OFF_TABLE_REACH_PX = 3  # sure off-table pixels: at most this far outside the strict hull
MIN_VIEW_FRAC = 0.5  # a hull voxel must be in view of half the frames (see hull_of)
OUTLIER_AREA = 0.3  # masks smaller than this x the median do not carve (carving_views)

SeedFn = Callable[[int, np.ndarray], Seeds]  # (view index, region silhouette) -> seeds


@dataclass
class Refined:
    masks: list[np.ndarray]  # bool [H, W] per view
    region: Region  # the final visual hull
    agreement: np.ndarray  # [V] of each mask with the final hull (propagate.agreement)
    retried: list[int] = field(default_factory=list)
    rounds: list[dict] = field(default_factory=list)


def parallel_map(fn: Callable, items: list, n_jobs: int, desc: str) -> list:
    """``fn`` over items in threads, in order, with a progress bar."""
    jobs = (delayed(fn)(i, item) for i, item in enumerate(items))
    results = Parallel(n_jobs=n_jobs, prefer="threads", return_as="generator")(jobs)
    bar = tqdm(results, total=len(items), desc=desc, unit="frame", disable=None, file=sys.stderr)
    return list(bar)


def limit(seeds: Seeds, allowed: np.ndarray | None) -> Seeds:
    """Seeds restricted to the allowed pixels (e.g. the user's box)."""
    if allowed is None:
        return seeds
    sure_bg = None if seeds.sure_bg is None else seeds.sure_bg & allowed
    return Seeds(seeds.possible & allowed, seeds.probable & allowed, seeds.sure & allowed, sure_bg)


def hull_of(
    region: Region,
    views: list[View],
    masks: list[np.ndarray],
    miss_frac: float,
    dilate_px: int = 1,
    inside: bool = False,
    abstain: list[np.ndarray] | None = None,
) -> Region:
    """The region's grid carved by the masks (largest 26-connected part): it may grow
    past the previous occupancy, up to the grid's bounds (``inside``: it may not).
    ``abstain``: per view, the smooth pixels where being outside the mask is no evidence
    for photo-consistent voxels (pipeline.mask.abstain)."""
    keep = carving_views(masks)
    views, masks = [views[i] for i in keep], [masks[i] for i in keep]
    abstain = None if abstain is None else [abstain[i] for i in keep]
    cams = np.stack([v.cam_from_world for v in views])
    # A voxel few views see is unconfirmed: it may lie far behind the object from a low
    # view, outside the others' images (the object itself is what a capture looks at).
    args = dict(max_misses=math.floor(miss_frac * len(views)), dilate_px=dilate_px,
                min_views=min_views(len(views)),
                within=region.occupied if inside else None)  # fmt: skip
    occ = carve_coarse_to_fine(region.grid, masks, [v.intr for v in views], cams, **args)
    saved = np.zeros_like(occ)
    if abstain is not None:
        saved = saved_by_abstention(region.grid, views, masks, abstain, occ, **args)
        occ |= saved
    occ = largest_component(occ)
    if region.table and occ.any():
        occ = stand_on_table(occ, region.grid)
    if not occ.any():
        raise InputError(
            "the frames' masks have no 3D region in common (visual hull empty): the cameras "
            "do not fit the images, or the object is not where the seeds put it"
        )
    return region.with_occupied(occ, region.grid.centers_of(np.argwhere(saved & occ)))


def min_views(n_views: int) -> int:
    """The views a hull voxel must be in view of (MIN_VIEW_FRAC of them)."""
    return max(1, math.ceil(MIN_VIEW_FRAC * n_views))


def carving_views(masks: list[np.ndarray]) -> list[int]:
    """The views whose masks may carve: not empty, and not far smaller than the others'
    (OUTLIER_AREA x the median): a frame whose GrabCut lost the object would carve it
    away for all; it is segmented again from the others' hull instead."""
    areas = np.array([np.count_nonzero(m) for m in masks], float)
    ok = areas > OUTLIER_AREA * np.median(areas[areas > 0]) if (areas > 0).any() else areas > 0
    return [int(i) for i in np.flatnonzero(ok)] or list(range(len(masks)))


def hull_seeds(
    view: View, loose: Region, strict: Region, band_px: int, erode_px: int,
    abstained: np.ndarray | None = None,
) -> Seeds:  # fmt: skip
    """Seeds from two hulls of the last masks: the loose one (a few views may disagree)
    bounds the object, the strict one (inside every mask) eroded is surely object, and so
    are the smooth pixels the last mask left out (``abstained``) where the loose hull's
    voxels that only the other views' colours kept project (pipeline.mask.abstain)."""
    sil = loose.silhouette(view)
    sure = erode(strict.silhouette(view), erode_px)
    if abstained is not None and len(loose.saved):
        sure |= erode(splat_voxels(loose.saved, loose.grid.voxel_m, view), 1) & abstained
    if len(loose.points):
        sure |= splat(loose.points, view, 1)
    return seeds_from_projection(sil, band_px, sure=sure)


def refine(
    views: list[View],
    region: Region,
    p: MaskParams,
    first_seeds: SeedFn | None = None,
    allowed: dict[int, np.ndarray] | None = None,
    cue: TableCue | None = None,
    extra_rounds: int = 0,
) -> Refined:
    """Masks of every view from the region: ``1 + hull_iterations + extra_rounds`` rounds,
    then the consistency check. ``first_seeds`` overrides the first round's seeds; ``allowed``
    limits some views' masks (a user box); ``cue`` adds sure-table pixels."""
    allowed = allowed or {}
    rounds: list[dict] = []
    masks: list[np.ndarray] = []
    carve_masks: list[np.ndarray] = []
    abstain: list[np.ndarray] | None = None
    strict = region
    n_rounds = 1 + p.hull_iterations + extra_rounds
    for r in range(n_rounds):
        t0 = time.perf_counter()
        if r > 0:
            # a grid fitted to the region: finer voxels, silhouettes closer to the masks
            region = regrid(region, p.voxels, views)
            region = hull_of(region, views, carve_masks, p.hull_miss_frac, abstain=abstain)
            strict = hull_of(region, views, carve_masks, 0.0, dilate_px=0, inside=True,
                             abstain=abstain)  # fmt: skip

        def seeds_of(i: int, view: View, r=r, region=region, strict=strict, ab=abstain) -> Seeds:
            if r == 0:
                sil = region.silhouette(view)
                if first_seeds is not None:
                    s = first_seeds(i, sil)
                else:
                    sure = splat(region.points, view, 1) if len(region.points) else None
                    s = seeds_from_projection(sil, p.band_px, sure=sure)
            else:
                s = hull_seeds(view, region, strict, max(2, p.band_px // 2), p.fg_erode_px,
                               None if ab is None else ab[i])  # fmt: skip
                s = with_off_table_sure(s, i, cue, region, strict.silhouette(view))
            return limit(with_table(s, i, cue, region), allowed.get(i))

        def work(i: int, view: View, seeds_of=seeds_of, region=region) -> tuple[np.ndarray, ...]:
            seeds = seeds_of(i, view)
            mask = segment(view.image, seeds, p.grabcut_iters)
            carve = with_off_table(mask, seeds, i, cue, region)
            return mask, carve, abstaining(carve, seeds, i, cue, region)

        out = parallel_map(work, views, p.n_jobs, f"mask: round {r + 1}/{n_rounds}")
        masks = [m for m, _, _ in out]
        carve_masks = [c for _, c, _ in out]
        abstain = [a for _, _, a in out]  # None each without the table cue (abstaining)
        abstain = None if any(a is None for a in abstain) else abstain
        rounds.append({"round": r, "voxels": int(region.occupied.sum()),
                       "voxel_m": region.grid.voxel_m,
                       "mean_area_px": float(np.mean([m.sum() for m in masks])),
                       "wall_s": round(time.perf_counter() - t0, 3)})  # fmt: skip
    return check_consistency(views, region, masks, p, allowed, rounds, cue, abstain)


def with_table(seeds: Seeds, i: int, cue: TableCue | None, region: Region) -> Seeds:
    """Seeds plus the table cue's sure-table pixels of view i (not where the region's base
    projects)."""
    if cue is None or not region.table:
        return seeds
    box = work_box(seeds.possible)
    if box is None:
        return seeds
    table = cue.table(i, box, keep_out=region.base_silhouette(cue.views[i], BASE_M))
    return Seeds(seeds.possible, seeds.probable, seeds.sure, table)


def with_off_table_sure(
    seeds: Seeds, i: int, cue: TableCue | None, region: Region, strict_sil: np.ndarray
) -> Seeds:
    """Seeds whose sure object also holds the clearly off-table pixels near the strict
    hull's silhouette (within OFF_TABLE_REACH_PX) and inside the loose one (shrunk by a
    pixel): the hulls, carved by every view, rule out what stands elsewhere, or the
    table the neighbours do not see alike (hidden, or far and grazing)."""
    if cue is None or not region.table:
        return seeds
    box = work_box(seeds.possible)
    if box is None:
        return seeds
    near = dilate(strict_sil, OFF_TABLE_REACH_PX) & erode(seeds.probable, 1)
    sure = seeds.sure | (cue.off_table(i, box) & near)
    return Seeds(seeds.possible, seeds.probable, sure, seeds.sure_bg)


def with_off_table(
    mask: np.ndarray, seeds: Seeds, i: int, cue: TableCue | None, region: Region
) -> np.ndarray:
    """What the hull is carved with: the mask plus the pixels of the possible region that
    clearly stand off the table (GrabCut may drop object parts coloured like the table;
    the hull keeps them when every view agrees)."""
    if cue is None or not region.table:
        return mask
    box = work_box(seeds.possible)
    if box is None:
        return mask
    return mask | (cue.off_table(i, box) & seeds.possible)


def check_consistency(
    views: list[View],
    region: Region,
    masks: list[np.ndarray],
    p: MaskParams,
    allowed: dict[int, np.ndarray],
    rounds: list[dict],
    cue: TableCue | None = None,
    abstain: list[np.ndarray] | None = None,
) -> Refined:
    """Cut each mask to the hull of all masks (what most views agree on) and score its
    agreement with the hull (``agreement``); redo the frames below
    ``consistency_min`` from tight seeds of the hulls and keep the better."""
    t0 = time.perf_counter()
    loose = hull_of(region, views, masks, p.hull_miss_frac, abstain=abstain)
    sils = parallel_map(lambda i, v: loose.silhouette(v), views, p.n_jobs, "mask: hull check")
    scores = np.array([agreement(m, s) for m, s in zip(masks, sils, strict=True)])
    masks = [clean(m & dilate(s, 1)) if m.any() else m for m, s in zip(masks, sils, strict=True)]
    retried = [int(i) for i in np.flatnonzero(scores < p.consistency_min)]
    if retried:
        strict = hull_of(loose, views, masks, 0.0, dilate_px=0, inside=True, abstain=abstain)
    for i in retried:
        v = views[i]
        seeds = hull_seeds(v, loose, strict, 2, p.fg_erode_px)
        seeds = with_off_table_sure(seeds, i, cue, loose, strict.silhouette(v))
        seeds = limit(with_table(seeds, i, cue, loose), allowed.get(i))
        redo = segment(v.image, seeds, p.grabcut_iters)
        score = agreement(redo, sils[i])
        if score > scores[i]:
            masks[i], scores[i] = clean(redo & dilate(sils[i], 1)), score
    rounds.append({"round": "check", "voxels": int(loose.occupied.sum()), "retried": len(retried),
                   "wall_s": round(time.perf_counter() - t0, 3)})  # fmt: skip
    return Refined(masks, loose, scores, retried, rounds)


def agreement(mask: np.ndarray, hull_sil: np.ndarray) -> float:
    """1 - the larger of: the mask's share outside the hull's silhouette (a leak no other
    view supports) and the share of the silhouette's core (3 px in) the mask lacks (a miss
    the others disagree with). The hull is a little fatter than the object, so IoU with it
    would punish a right mask."""
    if not mask.any() or not hull_sil.any():
        return 0.0
    leak = np.count_nonzero(mask & ~dilate(hull_sil, 1)) / np.count_nonzero(mask)
    core = erode(hull_sil, 3)
    miss = np.count_nonzero(core & ~mask) / max(np.count_nonzero(core), 1)
    return 1.0 - max(leak, miss)
