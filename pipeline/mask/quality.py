"""Per-frame statistics and flags of a video's masks, and the errors a video cannot pass.

A frame is *usable* unless flagged: its mask is empty, it covers much of the image border
(the object leaves the view: its mask is cut), its area collapses against its neighbours
in the video, or it disagrees with the visual hull of all the others. Later stages leave
flagged frames out, as the paper's evaluation does with frames where the object leaves
the view.
"""

from __future__ import annotations

import numpy as np

from pipeline.errors import InputError
from pipeline.params import MaskParams

NEIGHBOURS = 3  # frames on each side for the area-collapse test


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


def check_video(names: list[str], flags: list[str | None], p: MaskParams) -> None:
    """InputError when no frame is usable, naming the commonest reason and what to do."""
    if any(f is None for f in flags):
        return
    if all(f == "empty mask" for f in flags):
        raise InputError(
            f"every one of the {len(names)} masks is empty: the object was not found; set a "
            "box (videos.<id>.mask_box, `neuralmeshing select-box <video>`) and mask.method: box"
        )
    if all(f is not None and f.startswith("out of view") for f in flags):
        raise InputError(
            f"the object touches the image border in all {len(names)} frames (masks cover "
            f"more than mask.out_of_view_border_frac = {p.out_of_view_border_frac} of it): "
            "film it whole with some margin, or raise mask.out_of_view_border_frac (1 keeps "
            "cropped views)"
        )
    sample = "; ".join(f"{n}: {f}" for n, f in list(zip(names, flags, strict=True))[:4])
    raise InputError(f"no usable mask in {len(names)} frames ({sample}, ...)")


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
