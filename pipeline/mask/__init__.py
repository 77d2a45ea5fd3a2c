"""Object masks of every frame of a video (stage `mask`).

Methods (``mask.method``):

- ``geometric`` (default, no operator, no weights): the SfM points standing on the table
  (board frame from the marker stage) locate the object; its 3D region is projected into
  every frame to seed GrabCut, and a visual hull of the masks keeps them consistent along
  the video (geometric.py, propagate.py). A table cue by plane parallax (plane.py) marks
  table pixels and what stands off the table.
- ``box``: a box around the object in one frame (``videos.<id>.mask_box``) is lifted to a
  3D region through the cameras, then the same propagation (box.py). No board needed.
- ``sam2``: SAM2's video predictor prompted with the user's box, or with the box of the
  geometric method's most consistent frame (sam2.py; optional package and weights).

``segment_video`` runs one and flags unusable frames (quality.py).
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field

import cv2
import numpy as np

from pipeline.errors import InputError
from pipeline.mask.box import segment_box
from pipeline.mask.consensus import consensus_cut
from pipeline.mask.geometric import NO_POINTS_HINT, ScenePoints, geometric_region, object_points
from pipeline.mask.plane import TableCue
from pipeline.mask.propagate import Refined, refine
from pipeline.mask.quality import (
    check_off_board,
    check_video,
    flag_frames,
    mask_stats,
    points_inside,
    video_metrics,
)
from pipeline.mask.refine import clean
from pipeline.mask.views import View, scene_centre
from pipeline.params import BoardParams, MaskBox, MaskParams

__all__ = ["MaskResult", "ScenePoints", "View", "segment_video"]


@dataclass
class MaskResult:
    method: str
    names: list[str]  # video order
    masks: list[np.ndarray]  # bool [H, W] per frame
    flags: list[str | None]  # why a frame is unusable, or None
    stats: list[dict]  # quality.mask_stats per frame
    agreement: np.ndarray | None  # [N] mask vs visual hull (None for sam2)
    prompt: dict | None = None  # the box used (box, sam2)
    rounds: list[dict] = field(default_factory=list)
    wall_s: float = 0.0

    @property
    def usable(self) -> list[bool]:
        return [f is None for f in self.flags]

    def including(self, all_names: list[str], shape: tuple[int, int], reason: str) -> MaskResult:
        """The result over ``all_names`` (video order): frames it lacks get an empty,
        unusable mask flagged with ``reason``."""
        have = dict(zip(self.names, range(len(self.names)), strict=True))
        empty = np.zeros(shape, bool)
        masks, flags, stats, agree = [], [], [], []
        for name in all_names:
            i = have.get(name)
            masks.append(empty if i is None else self.masks[i])
            flags.append(reason if i is None else self.flags[i])
            stats.append(mask_stats(empty) if i is None else self.stats[i])
            if self.agreement is not None:
                agree.append(0.0 if i is None else float(self.agreement[i]))
        return MaskResult(self.method, list(all_names), masks, flags, stats,
                          None if self.agreement is None else np.array(agree), self.prompt,
                          self.rounds, self.wall_s)  # fmt: skip

    def manifest(self, video: str) -> dict:
        frames = []
        for i, name in enumerate(self.names):
            s = self.stats[i]
            entry = {"name": name, "area_px": s["area_px"], "area_frac": round(s["area_frac"], 6),
                     "bbox_px": s["bbox_px"], "touches_border": s["touches_border"],
                     "border_frac": round(s["border_frac"], 4), "usable": self.flags[i] is None,
                     "flag": self.flags[i]}  # fmt: skip
            if self.agreement is not None:
                entry["agreement"] = round(float(self.agreement[i]), 4)
            frames.append(entry)
        return {"schema": "neuralmeshing.masks/1", "video": video, "method": self.method,
                "prompt": self.prompt, "frames": frames}  # fmt: skip

    def metrics(self, video: str) -> dict:
        out = {"video": video, "method": self.method,
               **video_metrics(self.names, self.stats, self.flags, self.agreement),
               "wall_s": round(self.wall_s, 3),
               "s_per_frame": round(self.wall_s / max(len(self.names), 1), 4),
               "rounds": self.rounds}  # fmt: skip
        return out


def _geometric(
    views: list[View], p: MaskParams, points: ScenePoints | None, table: bool
) -> Refined:
    if not table:
        raise InputError(
            "mask.method geometric needs the table plane, which the marker stage gives (it "
            f"found no board: scaled is false): {NO_POINTS_HINT}"
        )
    centre = scene_centre(views)
    obj = object_points(points or ScenePoints.empty(), centre, p)
    cue = _cue(views, centre, p, table)
    region = geometric_region(obj, views, p, cue)
    return refine(views, region, p, cue=cue)


def _cue(views: list[View], centre: np.ndarray, p: MaskParams, table: bool) -> TableCue | None:
    if not (table and p.plane_cue):
        return None
    cue = TableCue(views, centre, p.plane_diff_max, p.plane_texture_min)
    cue.prepare(p.n_jobs)
    return cue


def _box(views, p, points, table, box: MaskBox | None) -> Refined:
    if box is None:
        raise InputError(
            "mask.method is box but this video has no box: set videos.<id>.mask_box "
            "({frame: <frame file name>, box_px: [x0, y0, x1, y1]}) or run "
            "`neuralmeshing select-box <video>`"
        )
    cue = _cue(views, scene_centre(views), p, table)
    return segment_box(views, box.frame, box.box_px, p, points=points, table=table, cue=cue)


def _sam2(views, p, points, table, box: MaskBox | None) -> tuple[list[np.ndarray], dict]:
    from pipeline.mask.sam2 import check_available, segment_sam2

    check_available(p)  # before any other work
    names = [v.name for v in views]
    if box is not None:
        if box.frame not in names:
            raise InputError(f"mask box frame {box.frame!r} is not a registered frame")
        prompt = {"frame": box.frame, "box_px": list(box.box_px), "source": "user"}
    else:
        geo = _geometric(views, p, points, table)
        best = int(np.argmax(geo.agreement))
        x0, y0, x1, y1 = mask_stats(geo.masks[best])["bbox_px"]
        prompt = {"frame": names[best], "box_px": [x0, y0, x1, y1], "source": "geometric"}
    masks = segment_sam2([v.image for v in views], names.index(prompt["frame"]),
                         tuple(prompt["box_px"]), p)  # fmt: skip
    return masks, prompt


def _consensus(
    views: list[View], masks: list[np.ndarray], region, p: MaskParams
) -> tuple[list[np.ndarray], dict | None]:
    """The masks cut to what the other views back near their outlines (consensus.py), and
    the round's record (None when the cut is off)."""
    if p.consensus_band_px <= 0:
        return masks, None
    t0 = time.perf_counter()
    cut = consensus_cut(views, masks, region, p.consensus_band_px, p.consensus_miss_frac,
                        p.consensus_tol_px, p.n_jobs)  # fmt: skip
    cut = [clean(c, open_px=0) if c.any() else c for c in cut]
    removed = [int(np.count_nonzero(m & ~c)) for m, c in zip(masks, cut, strict=True)]
    return cut, {"round": "consensus", "removed_px_mean": round(float(np.mean(removed)), 1),
                 "removed_px_max": max(removed),
                 "wall_s": round(time.perf_counter() - t0, 3)}  # fmt: skip


def shrink_edges(mask: np.ndarray, px: int) -> np.ndarray:
    """The mask eroded by ``px`` (4-neighbour steps). GrabCut labels the frames' mixed
    pixels at the object's edge as object: the demo's geometric masks were 0.55 px larger
    than the exact ones ((area - true area) / true perimeter), -0.34 px after one step.
    The fields fit the masks, so the box's edges (its silhouettes) flared: one step took
    the default joint field's extents from +4.3 / +2.8 / +1.5 mm to +1.9 / +1.6 / +1.1.
    Not ``views.erode``: that one erodes at the image border too, and the out-of-view
    flags need a mask the border cuts to still touch it."""
    if px <= 0 or not mask.any():
        return mask
    kernel = cv2.getStructuringElement(cv2.MORPH_CROSS, (3, 3))
    return cv2.erode(mask.astype(np.uint8), kernel, iterations=px) > 0


def segment_video(
    views: list[View],
    p: MaskParams,
    points: ScenePoints | None = None,
    table: bool = False,
    box: MaskBox | None = None,
    board: BoardParams | None = None,
) -> MaskResult:
    """Masks of all views (world = board frame with the table at z = 0 when ``table``;
    ``board``: the board printed there). InputError when nothing usable comes out."""
    t0 = time.perf_counter()
    if not views:
        raise InputError("no registered frame to mask")
    prompt, agreement, rounds = None, None, []
    if p.method == "sam2":
        masks, prompt = _sam2(views, p, points, table, box)
    else:
        res = _geometric(views, p, points, table) if p.method == "geometric" else _box(
            views, p, points, table, box)  # fmt: skip
        masks, agreement, rounds = res.masks, res.agreement, res.rounds
        if p.method == "geometric":
            # Not in box mode: on DTU's real photos (49 views, a hemisphere) the cut took
            # the IoU from 0.905 to 0.900 and tripled the time per frame.
            masks, record = _consensus(views, masks, res.region, p)
            rounds = rounds + [record] if record else rounds
            masks = [shrink_edges(m, p.edge_shrink_px) for m in masks]
        if box is not None and p.method == "box":
            prompt = {"frame": box.frame, "box_px": list(box.box_px), "source": "user"}
    names = [v.name for v in views]
    stats = [mask_stats(m) for m in masks]
    flags = flag_frames(stats, agreement, p)
    # the object in view but its masks at the border: they spread (a plain table)
    spread = p.method == "geometric" and points_inside(res.region.points, views) > 0.5
    check_video(names, flags, p, spread)
    if p.method != "sam2" and table and board is not None:
        check_off_board(res.region, board)
    return MaskResult(p.method, names, masks, flags, stats, agreement, prompt, rounds,
                      time.perf_counter() - t0)  # fmt: skip


def given_result(names: list[str], given: dict[str, np.ndarray], shape: tuple[int, int],
                 p: MaskParams, wall_s: float = 0.0) -> MaskResult:
    """The result of given masks (``videos.<id>.masks``) over ``names`` (video order), flagged
    like segmented ones; frames without one are empty and unusable."""
    empty = np.zeros(shape, bool)
    masks = [given.get(n, empty) for n in names]
    stats = [mask_stats(m) for m in masks]
    flags = [f if n in given else "no given mask for this frame"
             for n, f in zip(names, flag_frames(stats, None, p), strict=True)]  # fmt: skip
    check_video(names, flags, p)
    return MaskResult("given", list(names), masks, flags, stats, None, None, [], wall_s)
