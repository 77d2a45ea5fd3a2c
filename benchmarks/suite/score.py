"""One capture's record from its finished project copy: the final mesh against the truth.

Reuses bench_demo's readers (``summary``: the evaluate stage's metrics and dimensions.json;
``registration_errors``: the placements against the ground truth) and adds the figures
the suite's targets need: extents error with σ per axis, scale error, the share of frames
where the board was found. A real capture (benchmarks/suite/real.py) has no ground-truth
geometry: its score is the textured mesh rendered into the held-out photos.
"""

from __future__ import annotations

import json
from pathlib import Path

import cv2
import numpy as np

from benchmarks.bench_demo import registration_errors, summary
from benchmarks.suite.real import INFO, images_in
from benchmarks.suite.spec import empty_record
from pipeline.evaluate import score_frame, summarize_scores
from pipeline.io.atomic import read_json
from pipeline.io.cameras import read_cameras_npz
from pipeline.io.mesh import read_obj
from pipeline.render.evaluate import EvalView
from pipeline.render.mesh_render import MeshRenderer


def first_error(lines: list[str], rc: int) -> str:
    """The first ``error:`` line of a failed run's output (the stage's own message), else
    DVC's own ``ERROR:`` line."""
    for prefix in ("error:", "ERROR:"):
        for line in lines:
            if line.strip().startswith(prefix):
                return line.strip()[len(prefix) :].strip()
    return f"dvc repro exited with code {rc}"


def _read(root: Path, rel: str) -> dict:
    path = root / rel
    return json.loads(path.read_text()) if path.is_file() else {}


def _registration_deg(root: Path, capture: Path) -> float | None:
    """The largest rotation error over the other placements, after the joint field's
    refinement where it ran (what the mesh was built with)."""
    errs = registration_errors(root, capture) or {}
    worst = [max((r.get("refined") or r["register"])["rotation_deg"], 0.0) for r in errs.values()]
    return max(worst) if worst else None


def board_frames_frac(root: Path) -> float | None:
    """The smallest share, over the videos, of kept frames in which the board was found."""
    fracs = []
    for path in sorted((root / "data" / "metrics" / "marker").glob("*.json")):
        frames = _read(root, f"data/frames/{path.stem}/manifest.json").get("frames", [])
        kept = sum(bool(f.get("kept")) for f in frames)
        if kept:
            fracs.append(json.loads(path.read_text()).get("n_frames_detected", 0) / kept)
    return round(min(fracs), 4) if fracs else None


def score(root: Path, capture: Path, name: str, conditions: str) -> dict:
    """The record of a completed run in project copy ``root`` of capture folder ``capture``."""
    s = summary(root)
    ext, up = s["extents"] or {}, (s["dimensions"] or {}).get("upright") or {}
    gt_mm = np.asarray(ext.get("gt_extents_mm") or [np.nan] * 3, float)
    got_mm = np.asarray(up.get("extents_mm") or [np.nan] * 3, float)
    scale = (_read(root, "data/eval/metrics.json").get("geometry") or {}).get("scale") or {}
    return empty_record(name, conditions, None) | {
        "completed": True,
        "chamfer_mm": s["chamfer_mm"],
        "completeness_2mm": s["completeness_within_2mm"],
        "extent_err_mm": [round(float(x), 3) for x in got_mm - gt_mm],
        "extent_sigma_mm": up.get("sigma_mm"),
        "scale_err_rel": scale.get("scale_error"),
        "registration_err_deg": _registration_deg(root, capture),
        "masked_psnr_db": s["psnr_masked"].get("textured"),
        "gt_diagonal_mm": round(float(np.linalg.norm(gt_mm)), 3),
        "gt_extents_mm": [round(float(x), 3) for x in gt_mm],
        "board_frames_frac": board_frames_frac(root),
        "unsupported_area_frac": (
            _read(root, "data/metrics/texture.json").get("unsupported") or {}
        ).get("area_frac"),
    }


def heldout_views(capture: Path, frame_size: tuple[int, int], unit_m: float) -> list[EvalView]:
    """The held-out photos at the frames' size, cameras in metres (the mesh's frame)."""
    files = images_in(capture / "heldout" / "images")
    h0, w0 = cv2.imread(str(files[0])).shape[:2]
    cams = read_cameras_npz(capture / "heldout" / "cameras.npz", (w0, h0))
    w, h = frame_size
    views = []
    for i, f in enumerate(files):
        bgr = cv2.resize(cv2.imread(str(f)), (w, h), interpolation=cv2.INTER_AREA)
        m = cv2.imread(str(capture / "heldout" / "masks" / f"{f.stem}.png"), cv2.IMREAD_GRAYSCALE)
        mask = cv2.resize(m.astype(np.float32) / 255, (w, h), interpolation=cv2.INTER_AREA) > 0.5
        cam_from_world = cams.cam_from_world[i].copy()
        cam_from_world[:3, 3] *= unit_m  # the file's units -> metres
        intr = cams.intrinsics_of(i).scaled(w / w0)
        views.append(
            EvalView(f.name, np.ascontiguousarray(bgr[..., ::-1]), mask, intr, cam_from_world)
        )
    return views


def score_real(root: Path, capture: Path, name: str, conditions: str) -> dict:
    """A completed real capture's record: held-out masked PSNR of the textured mesh, or
    without held-out views the evaluate stage's (training frames); no ground-truth
    geometry, so the geometric figures stay null."""
    rec = empty_record(name, conditions, None) | {"completed": True, "real": True}
    info = read_json(capture / INFO)
    if not info["heldout"]:  # no cameras to hold out in: the frames it trained on (labelled)
        textured = _read(root, "data/eval/metrics.json").get("textured") or {}
        return rec | {"train_masked_psnr_db": (textured.get("masked") or {}).get("psnr")}
    frame = next((root / "data" / "frames" / info["video"] / "images").iterdir())
    h, w = cv2.imread(str(frame)).shape[:2]
    renderer = MeshRenderer.from_textured(read_obj(root / "data" / "out" / "textured" / "mesh.obj"))
    views = heldout_views(capture, (w, h), info["cameras_unit_m"] or 1.0)
    scores = [score_frame(renderer, v) for v in views]
    s = summarize_scores(scores)
    return rec | {"masked_psnr_db": round(s["masked"]["psnr"], 3),
                  "heldout_views": len(scores),
                  "heldout_mask_iou": round(s["mask_iou_mean"], 4)}  # fmt: skip
