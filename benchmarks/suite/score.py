"""One capture's record from its finished project copy: the final mesh against the truth.

Reuses bench_demo's readers (``summary``: the evaluate stage's metrics and dimensions.json;
``registration_errors``: the placements against the ground truth) and adds the figures
the suite's targets need: extents error with σ per axis, scale error, the share of frames
where the board was found.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np

from benchmarks.bench_demo import registration_errors, summary
from benchmarks.suite.spec import empty_record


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
        "board_frames_frac": board_frames_frac(root),
    }
