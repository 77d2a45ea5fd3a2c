"""Image error metrics of rerenders against frames: MAE, RMSE, PSNR (the paper's table).

Images are RGB floats in [0, 1] (uint8 images are divided by 255). Errors are taken
over every channel of a set of pixels: the whole frame, or the *masked* set = the
union of the rendered silhouette and the object mask, so that both a missing part
of the object and a spurious one count. ``ErrorSums`` add up over views, so a video's
pooled figure weights every pixel the same (the mean of per-view PSNRs is reported
alongside by the callers that want it).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import cv2
import numpy as np


@dataclass(frozen=True)
class ErrorSums:
    """Sums of absolute and squared errors over ``n`` values (pixels x channels)."""

    abs_sum: float = 0.0
    sq_sum: float = 0.0
    n: int = 0

    def __add__(self, other: ErrorSums) -> ErrorSums:
        return ErrorSums(self.abs_sum + other.abs_sum, self.sq_sum + other.sq_sum,
                         self.n + other.n)  # fmt: skip

    @property
    def mae(self) -> float:
        return self.abs_sum / self.n if self.n else math.nan

    @property
    def mse(self) -> float:
        return self.sq_sum / self.n if self.n else math.nan

    @property
    def rmse(self) -> float:
        return math.sqrt(self.mse)

    @property
    def psnr(self) -> float:
        """dB for a peak of 1; capped at 100 dB for an exact match."""
        return psnr_from_mse(self.mse)

    def to_dict(self) -> dict:
        return {"mae": self.mae, "rmse": self.rmse, "psnr": self.psnr, "n_px": self.n // 3}


def psnr_from_mse(mse: float) -> float:
    if math.isnan(mse):
        return math.nan
    return 100.0 if mse <= 1e-10 else -10.0 * math.log10(mse)


def as_float_rgb(image: np.ndarray) -> np.ndarray:
    """[H, W, 3] float32 in [0, 1] from uint8 or float input."""
    image = np.asarray(image)
    if image.dtype == np.uint8:
        return image.astype(np.float32) / np.float32(255)
    return image.astype(np.float32)


def error_sums(pred: np.ndarray, target: np.ndarray, pixels: np.ndarray | None = None) -> ErrorSums:
    """Error sums of ``pred`` vs ``target`` ([H, W, 3]) over ``pixels`` (bool [H, W]; None: all)."""
    p, t = as_float_rgb(pred), as_float_rgb(target)
    if p.shape != t.shape or p.ndim != 3 or p.shape[2] != 3:
        raise ValueError(f"images must both be [H, W, 3]: {p.shape} vs {t.shape}")
    d = (p - t) if pixels is None else (p - t)[np.asarray(pixels, bool)]  # [.., 3]
    d = d.astype(np.float64)
    return ErrorSums(float(np.abs(d).sum()), float((d * d).sum()), int(d.size))


def masked_pixels(rendered_mask: np.ndarray, object_mask: np.ndarray | None) -> np.ndarray:
    """The masked pixel set: rendered silhouette OR object mask (bool [H, W])."""
    out = np.asarray(rendered_mask, bool)
    return out if object_mask is None else out | np.asarray(object_mask, bool)


def image_errors(
    pred: np.ndarray,
    target: np.ndarray,
    rendered_mask: np.ndarray | None = None,
    object_mask: np.ndarray | None = None,
) -> dict[str, ErrorSums]:
    """{"frame": whole image, "masked": silhouette ∪ mask} (masked only given a mask)."""
    out = {"frame": error_sums(pred, target)}
    if rendered_mask is not None or object_mask is not None:
        base = np.zeros(np.shape(pred)[:2], bool) if rendered_mask is None else rendered_mask
        out["masked"] = error_sums(pred, target, masked_pixels(base, object_mask))
    return out


def mask_iou(a: np.ndarray, b: np.ndarray) -> float:
    a, b = np.asarray(a, bool), np.asarray(b, bool)
    union = int((a | b).sum())
    return float((a & b).sum()) / union if union else 1.0


def summarize(per_view: list[dict[str, ErrorSums]]) -> dict:
    """Pooled figures per pixel set plus the mean/min of the per-view PSNRs."""
    out: dict = {}
    for key in sorted({k for v in per_view for k in v}):
        views = [v[key] for v in per_view if key in v]
        pooled = sum(views, ErrorSums())
        psnrs = [s.psnr for s in views]
        out[key] = {**pooled.to_dict(), "psnr_mean_of_views": float(np.mean(psnrs)),
                    "psnr_min_of_views": float(np.min(psnrs)), "n_views": len(views)}  # fmt: skip
    return out


def boundary_offsets_px(mask: np.ndarray, truth: np.ndarray) -> np.ndarray:
    """Signed offsets (px, + = ``mask`` reaches further out) of mask's outline from the
    outline of ``truth`` (both bool [H, W]), one per pixel of truth's inner boundary: an
    object pixel inside ``mask`` that is d px from mask's nearest background pixel has
    mask's outline d - 1 px past truth's; one outside ``mask``, d px from mask's nearest
    object pixel, has it d px inside. IoU hides a 1 px bias on a 300 px object (~1 %);
    these do not, and a field follows its masks' outlines (the demo box's sides do)."""
    m = np.asarray(mask, bool)
    t = np.asarray(truth, bool)
    cross = cv2.getStructuringElement(cv2.MORPH_CROSS, (3, 3))  # a 4-neighbour outside
    inner = t & ~cv2.erode(t.astype(np.uint8), cross).astype(bool)
    if not inner.any():
        return np.zeros(0)
    pad = ((1, 1), (1, 1))  # the image's border counts as background for both
    d_out = cv2.distanceTransform(np.pad(m, pad).astype(np.uint8), cv2.DIST_L2,
                                  cv2.DIST_MASK_PRECISE)[1:-1, 1:-1]  # fmt: skip
    d_in = cv2.distanceTransform(np.pad(~m, pad, constant_values=True).astype(np.uint8),
                                 cv2.DIST_L2, cv2.DIST_MASK_PRECISE)[1:-1, 1:-1]  # fmt: skip
    return np.where(m, d_out - 1.0, -d_in)[inner].astype(float)


def offset_stats(offsets: np.ndarray) -> dict:
    """median / mean / p10 / p90 / p99 of boundary offsets (px), and how many."""
    o = np.asarray(offsets, float)
    if not o.size:
        return {"n": 0}
    q = np.percentile(o, [10, 50, 90, 99])
    return {"n": int(o.size), "mean": round(float(o.mean()), 3), "p10": round(float(q[0]), 3),
            "median": round(float(q[1]), 3), "p90": round(float(q[2]), 3),
            "p99": round(float(q[3]), 3)}  # fmt: skip
