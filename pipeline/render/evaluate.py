"""Rerender a mesh into frames and score it (the paper's MAE / RMSE / PSNR evaluation).

The target is the frame with its background replaced by the renderer's background
colour where an object mask is given (the field was trained on masked frames, and
the mesh holds only the object). Two pixel sets: the whole frame, and ``masked`` =
rendered silhouette ∪ object mask (pipeline/render/metrics.py).
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from pipeline.cameras import Intrinsics
from pipeline.render.mesh_render import MeshRenderer
from pipeline.render.metrics import ErrorSums, as_float_rgb, image_errors, mask_iou, summarize


@dataclass
class EvalView:
    name: str
    image: np.ndarray  # [H, W, 3] uint8 RGB (or float in [0, 1])
    mask: np.ndarray | None  # [H, W] bool object mask
    intrinsics: Intrinsics
    cam_from_world: np.ndarray  # [4, 4], the mesh's world


def masked_target(view: EvalView, background: np.ndarray) -> np.ndarray:
    """[H, W, 3] float: the frame, background colour outside the mask."""
    img = as_float_rgb(view.image)
    if view.mask is None:
        return img
    return np.where(view.mask[..., None], img, np.asarray(background, np.float32))


def rerender_errors(renderer: MeshRenderer, view: EvalView) -> tuple[dict[str, ErrorSums], dict]:
    """(error sums per pixel set, extras: silhouette IoU with the mask) for one view."""
    out = renderer.render(view.intrinsics, view.cam_from_world)
    target = masked_target(view, renderer.background)
    errors = image_errors(out.rgb, target, out.mask, view.mask)
    extra = {"mask_iou": mask_iou(out.mask, view.mask) if view.mask is not None else None}
    return errors, extra


def evaluate_views(renderer: MeshRenderer, views: Sequence[EvalView]) -> dict:
    """Pooled metrics over ``views`` plus one row per view (PSNRs and mask IoU)."""
    per_view, rows = [], []
    for v in views:
        errors, extra = rerender_errors(renderer, v)
        per_view.append(errors)
        rows.append({"name": v.name, **{f"psnr_{k}": e.psnr for k, e in errors.items()}, **extra})
    ious = [r["mask_iou"] for r in rows if r["mask_iou"] is not None]
    return {
        **summarize(per_view),
        "mask_iou_mean": float(np.mean(ious)) if ious else None,
        "views": rows,
    }
