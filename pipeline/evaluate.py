"""Evaluation of the final meshes against the video frames (and the truth, when known).

Protocol (stage ``evaluate``; the paper's Table I rerender scores, made exact):

1. **Frames.** Candidates are the frames of every registered video that have a camera
   and a usable mask (``usable`` in data/masks/<v>/manifest.json) and whose mask covers
   at most ``eval.max_border_frac`` of the image border (manifest ``border_frac``; an old
   manifest with only ``touches_border`` counts a touching mask as 1): the object is in
   view. They are sorted by (video, frame name); ``numpy.random.default_rng(eval.seed)``
   draws ``eval.frames`` of them without replacement (all when fewer), and they are
   scored in that sorted order. The draw depends only on the candidate list and the seed.
2. **Rerender.** Each mesh is ray cast (open3d, one ray per pixel centre, the frame's
   OpenCV distortion applied: pipeline/render/mesh_render.py) into the frame's camera
   in the reference frame (``geometry.cam_from_ref``),
   unlit: texture (the decimated OBJ) or vertex colours (the full mesh.ply), background
   black (0, 0, 0).
3. **Target.** The frame as RGB in [0, 1] (uint8 / 255) with every pixel outside the
   object mask set to the same black: the mesh holds only the object.
4. **Errors**, over all three channels of a pixel set, pooled over the frames (every
   pixel weighs the same): ``masked`` = rendered silhouette ∪ object mask (a missing
   and a spurious part both count); ``frame`` = every pixel of the frame (outside the
   union both images are black, so it is the masked error diluted by the background).
   MAE = mean |render - target|, RMSE = sqrt(mean (render - target)^2), PSNR = -10
   log10(MSE) dB for a peak of 1 (100 dB for an exact match). The mean and the minimum
   of the per-frame PSNRs and the silhouette IoU (render vs mask) are reported too.
5. **Geometry** (only with a ground truth): the GT object mesh placed in the
   reference video's GT board frame vs the mesh as written (so pose and scale errors
   of the board count): ``eval.gt_samples`` area-uniform samples on each surface
   (seeded); accuracy = distances reconstruction -> GT, completeness = GT -> mesh
   (the whole GT surface, the bottom included), Chamfer = their mean, in mm;
   completeness within ``eval.within_m`` = share of GT samples that close. Scale error
   = 1/s - 1 with s the scale of the least-squares similarity (Umeyama) from the
   estimated camera centres (reference frame) to the GT centres (in the reference's GT
   board frame): + means the reconstruction is too large. Extents error = the
   upright box (pipeline/dimensions.py: height along z, length/width of the footprint
   rectangle) of the mesh minus that of the GT mesh, mm and relative.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import cv2
import numpy as np

from pipeline.dimensions import upright_box
from pipeline.errors import InputError
from pipeline.geometry import decompose_similarity, transform_points, umeyama
from pipeline.render.compare import (
    distances_to_mesh,
    outward_distances,
    outward_summary_mm,
    surface_samples,
)
from pipeline.render.evaluate import EvalView, masked_target
from pipeline.render.mesh_render import MeshRenderer
from pipeline.render.metrics import (
    ErrorSums,
    boundary_offsets_px,
    image_errors,
    mask_iou,
    offset_stats,
    summarize,
)


@dataclass(frozen=True)
class Candidate:
    video: str
    name: str  # frame file name
    border_frac: float  # share of the image border the mask covers
    usable: bool = True


def candidates_from_manifest(video: str, manifest: dict, names: Sequence[str]) -> list[Candidate]:
    """Candidates of one video: the frames ``names`` (those with a camera and a mask)
    with their mask manifest entries."""
    entries = {f["name"]: f for f in manifest.get("frames", [])}
    out = []
    for name in names:
        f = entries.get(name, {})
        border = f.get("border_frac", 1.0 if f.get("touches_border", False) else 0.0)
        out.append(Candidate(video, name, float(border), bool(f.get("usable", True))))
    return out


def select_frames(
    candidates: Sequence[Candidate], n: int, seed: int, max_border_frac: float
) -> list[Candidate]:
    """``n`` eligible candidates drawn with ``seed`` (protocol step 1), sorted."""
    eligible = sorted((c for c in candidates if c.usable and c.border_frac <= max_border_frac),
                      key=lambda c: (c.video, c.name))  # fmt: skip
    if not eligible:
        raise InputError(
            f"no frame to evaluate: all {len(candidates)} frames are unusable or their mask "
            f"covers more than eval.max_border_frac = {max_border_frac} of the image border; "
            "raise eval.max_border_frac or film the object whole"
        )
    rng = np.random.default_rng(seed)
    idx = rng.choice(len(eligible), size=min(n, len(eligible)), replace=False)
    return [eligible[i] for i in sorted(idx)]


@dataclass
class FrameScore:
    errors: dict[str, ErrorSums]  # "frame", "masked"
    mask_iou: float | None
    render: np.ndarray  # [H, W, 3] float in [0, 1]
    target: np.ndarray  # [H, W, 3] float, masked frame
    silhouette: np.ndarray | None = None  # [H, W] bool: the mesh's (outline_offsets)


def score_frame(renderer: MeshRenderer, view: EvalView) -> FrameScore:
    """Protocol steps 2-4 for one frame."""
    out = renderer.render(view.intrinsics, view.cam_from_world)
    target = masked_target(view, renderer.background)
    errors = image_errors(out.rgb, target, out.mask, view.mask)
    iou = mask_iou(out.mask, view.mask) if view.mask is not None else None
    return FrameScore(errors, iou, out.rgb, target, out.mask)


def summarize_scores(scores: Sequence[FrameScore]) -> dict:
    """Pooled MAE / RMSE / PSNR per pixel set, per-frame PSNR mean/min, mean IoU."""
    ious = [s.mask_iou for s in scores if s.mask_iou is not None]
    return {**summarize([s.errors for s in scores]),
            "mask_iou_mean": float(np.mean(ious)) if ious else None}  # fmt: skip


MIN_MESH_IOU = 0.7  # a mesh that fits its masks agrees far better: below, the field failed


def check_mesh_fits_masks(ious_by_video: dict[str, list[float]]) -> None:
    """InputError naming the video whose evaluation frames' mask IoU with the mesh's
    silhouettes falls below MIN_MESH_IOU (a completed run must not be a bad mesh)."""
    means = {v: float(np.mean(x)) for v, x in ious_by_video.items() if x}
    if not means:
        return
    worst = min(means, key=means.get)
    if means[worst] < MIN_MESH_IOU:
        raise InputError(
            f"the mesh does not fit the masks of video {worst!r}: its silhouettes overlap "
            f"them at IoU {means[worst]:.2f} over {len(ious_by_video[worst])} evaluation "
            f"frames (< {MIN_MESH_IOU}), so the fields fitted something else. Look at the "
            f"masks' contact sheet (data/masks/{worst}/contact_sheet.jpg): they must cover "
            "the object and only it; draw a tighter box or give the masks"
        )


def score_row(prefix: str, s: FrameScore) -> dict:
    """Per-frame CSV columns of one mesh's score."""
    row = {}
    for key in ("masked", "frame"):
        e = s.errors[key]
        row |= {f"{prefix}_{key}_mae": e.mae, f"{prefix}_{key}_rmse": e.rmse,
                f"{prefix}_{key}_psnr": e.psnr}  # fmt: skip
    row[f"{prefix}_mask_iou"] = s.mask_iou
    row[f"{prefix}_masked_px"] = s.errors["masked"].n // 3
    return row


def heat_map(render: np.ndarray, target: np.ndarray, max_err: float) -> np.ndarray:
    """uint8 BGR [H, W, 3]: mean absolute channel error, 0..max_err on the inferno scale."""
    err = np.abs(np.asarray(render, np.float32) - np.asarray(target, np.float32)).mean(2)
    level = np.clip(err / max_err * 255.0 + 0.5, 0, 255).astype(np.uint8)
    return cv2.applyColorMap(level, cv2.COLORMAP_INFERNO)


def side_by_side(
    frame_rgb: np.ndarray, rows: Sequence[tuple[str, FrameScore]], max_err: float
) -> np.ndarray:
    """uint8 BGR image: one row per mesh, frame | render | error heat map, labelled."""

    def bgr(rgb: np.ndarray) -> np.ndarray:
        a = np.asarray(rgb)
        a = a if a.dtype == np.uint8 else np.clip(a * 255.0 + 0.5, 0, 255).astype(np.uint8)
        return np.ascontiguousarray(a[..., ::-1])

    def label(img: np.ndarray, text: str) -> np.ndarray:
        scale = max(0.4, img.shape[0] / 600)
        for color, thick in (((0, 0, 0), 3), ((255, 255, 255), 1)):
            cv2.putText(img, text, (6, int(22 * scale)), cv2.FONT_HERSHEY_SIMPLEX, scale, color,
                        thick, cv2.LINE_AA)  # fmt: skip
        return img

    lines = []
    for name, s in rows:
        psnr = s.errors["masked"].psnr
        lines.append(np.concatenate([
            label(bgr(frame_rgb), "frame"),
            label(bgr(s.render), f"{name}: {psnr:.2f} dB (masked)"),
            label(heat_map(s.render, s.target, max_err), f"|error| 0..{max_err:g}"),
        ], axis=1))  # fmt: skip
    return np.concatenate(lines, axis=0)


# ---- geometry against a ground truth ----


def _stats_mm(d_m: np.ndarray) -> dict:
    return {"mean": float(d_m.mean() * 1e3), "median": float(np.median(d_m) * 1e3),
            "p90": float(np.percentile(d_m, 90) * 1e3), "max": float(d_m.max() * 1e3)}  # fmt: skip


def surface_metrics(
    rec_vertices: np.ndarray, rec_faces: np.ndarray,  # metres, reference frame
    gt_vertices: np.ndarray, gt_faces: np.ndarray,
    n_samples: int, seed: int, within_m: float,
) -> dict:
    """Accuracy / completeness / Chamfer in mm and completeness within ``within_m``."""
    rec_pts, _ = surface_samples(rec_vertices, rec_faces, n_samples, seed)
    gt_pts, _ = surface_samples(gt_vertices, gt_faces, n_samples, seed + 1)
    signed = outward_distances(rec_pts, gt_vertices, gt_faces)  # [n], + outside the truth
    acc = np.abs(signed)
    comp = distances_to_mesh(gt_pts, rec_vertices, rec_faces)  # [n]
    return {
        "chamfer_mm": float((acc.mean() + comp.mean()) / 2 * 1e3),
        "accuracy_mm": _stats_mm(acc),
        "completeness_mm": _stats_mm(comp),
        "within_mm": within_m * 1e3,
        "completeness_within": float((comp <= within_m).mean()),
        "accuracy_within": float((acc <= within_m).mean()),
        "outward_mm": outward_summary_mm(signed),  # how far it stands out of the truth
    }


def _upright_mm(vertices: np.ndarray, faces: np.ndarray | None = None) -> np.ndarray:
    box = upright_box(vertices, faces)
    return np.array([box["length"], box["width"], box["height"]]) * 1e3  # [3]


def extents_error(rec_vertices: np.ndarray, gt_vertices: np.ndarray,
                  rec_faces: np.ndarray | None = None,
                  gt_faces: np.ndarray | None = None) -> dict:  # fmt: skip
    """Upright-box extents (length, width, height) of the mesh vs the truth's, each
    measured as dimensions.json does (between the sides, with faces; else the span), and
    the truth's span (``gt_span_mm``: thin rims and tabs that stand out of a side)."""
    rec, gt = _upright_mm(rec_vertices, rec_faces), _upright_mm(gt_vertices, gt_faces)
    rel = (rec - gt) / gt
    return {"axes": ["length", "width", "height"], "extents_mm": rec.tolist(),
            "gt_extents_mm": gt.tolist(), "gt_span_mm": _upright_mm(gt_vertices).tolist(),
            "error_mm": (rec - gt).tolist(), "rel_error": rel.tolist(),
            "max_abs_rel_error": float(np.abs(rel).max())}  # fmt: skip


def outline_offsets(views: Sequence[tuple[str, EvalView, np.ndarray]],
                    truth: MeshRenderer) -> dict:  # fmt: skip
    """How far the masks' and the mesh's outlines stand out of the true object's (px, +
    outward; render.metrics.boundary_offsets_px), all in the pipeline's own cameras, per
    video and over all. views: (video, view with the mask the fields trained on, the
    mesh's silhouette there as score_frame rendered it). A mesh that is right on average
    (Chamfer) can still be wide where its masks leak; the extents add the worst of both
    sides."""
    per: dict[str, dict[str, list]] = {}
    for video, v, mesh_sil in views:
        true_sil = truth.render(v.intrinsics, v.cam_from_world).mask
        got = per.setdefault(video, {"masks": [], "mesh": []})
        if v.mask is not None:
            got["masks"].append(boundary_offsets_px(v.mask, true_sil))
        got["mesh"].append(boundary_offsets_px(mesh_sil, true_sil))
    every = {k: [o for d in per.values() for o in d[k]] for k in ("masks", "mesh")}
    out = {video: {k: _pooled_offsets(o) for k, o in d.items()} for video, d in per.items()}
    out["all"] = {k: _pooled_offsets(o) for k, o in every.items()}
    return out


def _pooled_offsets(offsets: list[np.ndarray]) -> dict:
    return offset_stats(np.concatenate(offsets) if offsets else np.zeros(0))


def scale_error(est_centers: np.ndarray, gt_centers: np.ndarray) -> dict:
    """Scale error of estimated camera centres [N, 3] against the true ones [N, 3]
    (the same frame up to a similarity): 1/s - 1 of ``gt ~ s R est + t``, and the
    centres' RMS residual after that fit (mm)."""
    gt_from_est = umeyama(est_centers, gt_centers)
    s = decompose_similarity(gt_from_est)[0]
    resid = transform_points(gt_from_est, est_centers) - gt_centers
    return {"scale_error": float(1.0 / s - 1.0), "n_cameras": len(est_centers),
            "camera_rmse_mm": float(np.sqrt((resid**2).sum(1).mean()) * 1e3)}  # fmt: skip
