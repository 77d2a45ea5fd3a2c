"""End-to-end time of `dvc repro` on a capture, per stage, with the final mesh's figures.

    python benchmarks/bench_demo.py --variant default       # the committed params (~16 min)
    python benchmarks/bench_demo.py --variant quick         # the quick preview (~5 min)
    python benchmarks/bench_demo.py --variant quick --capture /tmp/soup_capture

A copy of the project (pyproject, dvc.yaml, params.yaml, pipeline/, stages/, the
capture) in a temporary git repository runs `dvc repro` from nothing: frames, SfM,
markers, masks, per-video fields, registration, the joint field, mesh, decimation,
texture, evaluation and report. Stage times come from the moments DVC starts each stage
(streamed output). ``quick`` = the preview: per-video fields at 1000 steps, the joint
field's quick preset, marching cubes at 192, a 1024 px texture; everything else as
committed. ``--capture``: another capture folder (``neuralmeshing synth`` layout
with ``ground_truth.json``), e.g. a HOPE scan; its video ids replace params.yaml's.
Writes benchmarks/results/demo_<variant>[_<capture>].json.
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
import yaml

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))
COPY = ["pyproject.toml", "dvc.yaml", "params.yaml", "pipeline", "stages", ".dvc/config",
        ".dvcignore", ".gitignore"]  # fmt: skip
VARIANTS = {
    "default": {},
    "quick": {"field": {"steps": 1000}, "joint_field": {"preset": "quick"},
              "mesh": {"resolution": 192}, "texture": {"size": 1024}},  # fmt: skip
}


def copy_files(root: Path, rels: list[str]) -> None:
    """Copy the repository's files and folders ``rels`` (those that exist) to ``root``,
    at the same relative paths, without __pycache__ (also the DVC test's project copy)."""
    for rel in rels:
        src, dst = REPO / rel, root / rel
        if not src.exists():
            continue
        dst.parent.mkdir(parents=True, exist_ok=True)
        if src.is_dir():
            shutil.copytree(src, dst, ignore=shutil.ignore_patterns("__pycache__"))
        else:
            shutil.copy2(src, dst)


def make_project(root: Path, variant: str, capture: Path) -> None:
    copy_files(root, COPY)
    shutil.copytree(capture, root / "data" / "capture")
    params = yaml.safe_load((root / "params.yaml").read_text())
    for section, values in VARIANTS[variant].items():
        params[section].update(values)
    gt = json.loads((capture / "ground_truth.json").read_text())
    if set(gt["videos"]) != set(params["videos"]):
        # a capture with other video ids: theirs, in the ground truth's order
        from pipeline.params import VideoParams

        # every key the stages' DVC params list, as in params.yaml
        params["videos"] = {v: VideoParams(path=f"data/capture/{d['file']}").model_dump()
                            for v, d in gt["videos"].items()}  # fmt: skip
    (root / "params.yaml").write_text(yaml.safe_dump(params, sort_keys=False))
    env = git_env()
    for cmd in (["git", "init", "-q"], ["git", "add", "-A"], ["git", "commit", "-qm", "copy"]):
        subprocess.run(cmd, cwd=root, env=env, check=True, capture_output=True)


def git_env() -> dict:
    """The environment for git and DVC in a project copy: this Python's scripts first on
    PATH, a commit identity if none is set, no DVC analytics (also the DVC test's)."""
    env = dict(os.environ)
    env["PATH"] = f"{Path(sys.executable).parent}{os.pathsep}{env.get('PATH', '')}"
    for k, v in {"GIT_AUTHOR_NAME": "nm", "GIT_AUTHOR_EMAIL": "nm@nm", "GIT_COMMITTER_NAME": "nm",
                 "GIT_COMMITTER_EMAIL": "nm@nm", "DVC_NO_ANALYTICS": "1"}.items():  # fmt: skip
        env.setdefault(k, v)
    return env


def timed_repro(root: Path) -> tuple[dict[str, float], float, int, list[str]]:
    """(seconds per stage, total seconds, return code, the output's last lines) of
    `dvc repro` in ``root``."""
    t0 = time.perf_counter()
    starts: list[tuple[str, float]] = []
    tail: list[str] = []
    proc = subprocess.Popen(
        [sys.executable, "-m", "dvc", "repro"], cwd=root, env=git_env(),
        stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True,
    )  # fmt: skip
    assert proc.stdout is not None
    for line in proc.stdout:
        tail = (tail + [line.rstrip()])[-40:]
        if line.startswith("Running stage '"):
            starts.append((line.split("'")[1], time.perf_counter() - t0))
            print(f"[{starts[-1][1]:7.1f} s] {starts[-1][0]}", file=sys.stderr, flush=True)
    rc = proc.wait()
    total = time.perf_counter() - t0
    ends = [t for _, t in starts[1:]] + [total]
    times = {name: round(end - t, 1) for (name, t), end in zip(starts, ends, strict=True)}
    return times, total, rc, tail


def registration_errors(root: Path, capture: Path) -> dict | None:
    """Per other video: rotation error (deg) and the object's points' RMS offset (mm)
    against the capture's ground truth, for the register stage's result and for the
    joint field's refinement of it."""
    from pipeline.geometry import rotation_angle_deg, transform_points
    from pipeline.io.capture import read_ground_truth

    if not (capture / "ground_truth.json").exists():
        return None
    gt = read_ground_truth(capture / "ground_truth.json")
    out = {}
    for name, rel in (("register", "data/register/transforms.json"),
                      ("refined", "data/refined/transforms.json")):  # fmt: skip
        path = root / rel
        if not path.exists():
            continue
        reg = json.loads(path.read_text())
        ref = reg["reference"]
        for video, rec in reg["videos"].items():
            if video == ref:
                continue
            truth = gt.videos[ref].world_from_object @ np.linalg.inv(
                gt.videos[video].world_from_object)
            got = np.asarray(rec["ref_from_video"], float)
            pts = gt.object_mesh(video).vertices
            err = transform_points(got, pts) - transform_points(truth, pts)
            out.setdefault(video, {})[name] = {
                "rotation_deg": round(rotation_angle_deg(got[:3, :3] @ truth[:3, :3].T), 3),
                "points_rms_mm": round(float(np.sqrt((err**2).sum(1).mean()) * 1e3), 3)}
    return out


def summary(root: Path) -> dict:
    def read(rel: str) -> dict | None:
        path = root / rel
        return json.loads(path.read_text()) if path.exists() else None

    ev = read("data/eval/metrics.json") or {}
    geo = ev.get("geometry") or {}
    full = geo.get("vertex_colors") or {}
    return {
        "chamfer_mm": full.get("chamfer_mm"),
        "completeness_within_2mm": full.get("completeness_within"),
        "extents": geo.get("extents"),
        "registration": read("data/metrics/register.json"),
        "psnr_masked": {k: ev[k]["masked"]["psnr"] for k in ("textured", "vertex_colors")
                        if k in ev},  # fmt: skip
        "dimensions": read("data/out/dimensions.json"),
    }


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--variant", choices=sorted(VARIANTS), default="quick")
    p.add_argument("--capture", type=Path, default=REPO / "data" / "capture")
    p.add_argument("--keep", type=Path, default=None, help="run here and keep it (else a temp dir)")
    p.add_argument("--out", type=Path, default=None)
    args = p.parse_args(argv)
    if not (args.capture / "ground_truth.json").exists():
        print(f"no capture with ground_truth.json at {args.capture}", file=sys.stderr)
        return 1
    tag = "" if args.capture.resolve() == (REPO / "data" / "capture").resolve() else (
        f"_{args.capture.name}")  # fmt: skip
    out = args.out or REPO / "benchmarks" / "results" / f"demo_{args.variant}{tag}.json"
    tmp = None if args.keep else tempfile.TemporaryDirectory(prefix="nm_demo_")
    root = args.keep or Path(tmp.name) / "project"
    try:
        make_project(root, args.variant, args.capture)
        stages, total, rc, tail = timed_repro(root)
        if rc != 0:
            print("\n".join(tail), file=sys.stderr)
        report = {"variant": args.variant, "overrides": VARIANTS[args.variant],
                  "capture": str(args.capture), "returncode": rc, "total_s": round(total, 1),
                  "stage_s": stages, **summary(root),
                  "registration_error": registration_errors(root, args.capture),
                  "output_tail": tail if rc != 0 else [],
                  "machine": {"cpus": os.cpu_count(),
                              "load_avg_1_5_15": list(os.getloadavg())}}  # fmt: skip
    finally:
        if tmp is not None:
            tmp.cleanup()
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(json.dumps(report, indent=2) + "\n")
    print(f"wrote {out}: dvc repro rc {rc} in {total / 60:.1f} min", file=sys.stderr)
    return rc


if __name__ == "__main__":
    sys.exit(main())
