"""Per-frame statistics and flags of a video's masks, and the errors a video cannot pass.

A frame is *usable* unless flagged: its mask is empty, it covers much of the image border
(the object leaves the view: its mask is cut), its area collapses against its neighbours
in the video, or it disagrees with the visual hull of all the others. Later stages leave
flagged frames out, as the paper's evaluation does with frames where the object leaves
the view.
"""

from __future__ import annotations

import numpy as np

from pipeline.board import board_points
from pipeline.errors import InputError
from pipeline.mask.region import Region
from pipeline.mask.views import View, project
from pipeline.params import BoardParams, MaskParams

NEIGHBOURS = 3  # frames on each side for the area-collapse test
BOARD_COVER_MAX = 0.5  # an object beside the board (or at its edge) covers a few per cent


def mask_stats(mask: np.ndarray) -> dict:
    """area_px, area_frac, bbox_px [x0, y0, x1, y1] (inclusive) or None, touches_border,
    border_frac (share of the image border the mask covers)."""
    mask = np.asarray(mask, dtype=bool)  # [H, W]
    h, w = mask.shape
    area = int(np.count_nonzero(mask))
    border = np.concatenate([mask[0], mask[-1], mask[1:-1, 0], mask[1:-1, -1]])
    stats = {"area_px": area, "area_frac": area / float(h * w), "bbox_px": None,
             "touches_border": bool(border.any()),
             "border_frac": float(border.mean())}  # fmt: skip
    if area:
        ys = np.flatnonzero(mask.any(axis=1))
        xs = np.flatnonzero(mask.any(axis=0))
        stats["bbox_px"] = [int(xs[0]), int(ys[0]), int(xs[-1]), int(ys[-1])]
    return stats


def flag_frames(
    stats: list[dict], agreement: np.ndarray | None, p: MaskParams
) -> list[str | None]:
    """The reason each frame is unusable, or None (video order)."""
    areas = np.array([s["area_frac"] for s in stats])
    flags: list[str | None] = []
    for i, s in enumerate(stats):
        lo, hi = max(0, i - NEIGHBOURS), min(len(stats), i + NEIGHBOURS + 1)
        others = np.delete(areas[lo:hi], i - lo)
        others = others[others > p.min_area_frac]
        if s["area_frac"] <= p.min_area_frac:
            flags.append("empty mask")
        elif s["border_frac"] > p.out_of_view_border_frac:
            flags.append(f"out of view: mask covers {100 * s['border_frac']:.0f} % of the "
                         "image border")  # fmt: skip
        elif len(others) and s["area_frac"] < p.collapse_ratio * float(np.median(others)):
            flags.append(f"area collapse: {s['area_frac'] / np.median(others):.2f} x the "
                         "neighbouring frames'")  # fmt: skip
        elif agreement is not None and agreement[i] < p.consistency_min:
            flags.append(f"inconsistent with the other views (agreement {agreement[i]:.2f})")
        else:
            flags.append(None)
    return flags


def check_video(
    names: list[str], flags: list[str | None], p: MaskParams, spread: bool = False
) -> None:
    """InputError when no frame is usable, naming the commonest reason and what to do;
    ``spread``: the object's SfM points lie well inside the frames the masks leave."""
    if any(f is None for f in flags):
        return
    if all(f == "empty mask" for f in flags):
        raise InputError(
            f"every one of the {len(names)} masks is empty: the object was not found; set a "
            "box (videos.<id>.mask_box, `neuralmeshing select-box <video>`) and mask.method: box"
        )
    if all(f is not None and f.startswith("out of view") for f in flags):
        if spread:
            raise InputError(
                f"the masks spread over the table to the image border in all {len(names)} "
                "frames, though the object's SfM points lie inside them: the geometric "
                "masks tell table from object by the table's texture, and this table has "
                "too little (a plain surface). Film on a textured surface (a newspaper or a "
                "patterned cloth under the object and the board)"
            )
        raise InputError(
            f"the object touches the image border in all {len(names)} frames (masks cover "
            f"more than mask.out_of_view_border_frac = {p.out_of_view_border_frac} of it): "
            "film it whole with some margin, or raise mask.out_of_view_border_frac (1 keeps "
            "cropped views)"
        )
    sample = "; ".join(f"{n}: {f}" for n, f in list(zip(names, flags, strict=True))[:4])
    raise InputError(f"no usable mask in {len(names)} frames ({sample}, ...)")


def points_inside(points: np.ndarray, views: list[View], margin_frac: float = 0.1) -> float:
    """Share of the views that see all ``points`` [N, 3] in front, inside the image and
    ``margin_frac`` of its size away from the border (no points: 0)."""
    if len(points) == 0:
        return 0.0
    inside = []
    for view in views:
        h, w = view.shape
        uv, depth = project(points, view.intr, view.cam_from_world)
        lo, hi = margin_frac * np.array([w, h]), (1 - margin_frac) * np.array([w, h])
        inside.append(bool(np.all(depth > 0) and np.all((uv >= lo) & (uv <= hi))))
    return float(np.mean(inside))


def board_cover(region: Region, board: BoardParams) -> float:
    """Share of the board's printed pattern (z = 0, world = board frame) under the
    region's footprint."""
    pts = board_points(board)[:, :2]
    lo, hi = pts.min(0) - board.square_m, pts.max(0) + board.square_m  # the outer squares
    x, y, _ = region.grid.axes()
    foot = region.occupied.any(axis=2)  # [nx, ny]
    inside = ((x >= lo[0]) & (x <= hi[0]))[:, None] & ((y >= lo[1]) & (y <= hi[1]))[None]
    area = np.count_nonzero(foot & inside) * region.grid.voxel_m**2
    return float(area / np.prod(hi - lo))


def check_off_board(region: Region, board: BoardParams) -> None:
    """InputError when the object's region takes in the board: it stands on the board,
    whose plain squares and margin the table cue cannot tell from an object."""
    cover = board_cover(region, board)
    if cover > BOARD_COVER_MAX:
        raise InputError(
            f"the masks take in the board: the object's region covers {100 * cover:.0f} % of "
            "the board's printed pattern, so the object stands on the board and its plain "
            "squares and paper pass for the object. Film it again with the object beside "
            "the board (a few cm off its edge), not on it"
        )


def video_metrics(
    names: list[str], stats: list[dict], flags: list[str | None], agreement: np.ndarray | None
) -> dict:
    """Flat numbers for `dvc metrics` plus per-frame lists."""
    usable = [f is None for f in flags]
    areas = [s["area_frac"] for s in stats]
    out = {
        "n_frames": len(names),
        "n_usable": int(sum(usable)),
        "n_flagged": int(len(names) - sum(usable)),
        "n_out_of_view": int(sum(f is not None and f.startswith("out of view") for f in flags)),
        "mean_area_frac": float(np.mean(areas)) if areas else 0.0,
        "mean_area_px": float(np.mean([s["area_px"] for s in stats])) if stats else 0.0,
        "area_frac_over_time": [round(a, 6) for a in areas],
        "flagged": {n: f for n, f in zip(names, flags, strict=True) if f is not None},
    }
    if agreement is not None:
        out["mean_agreement"] = float(np.mean(agreement))
        out["min_agreement"] = float(np.min(agreement))
    return out
