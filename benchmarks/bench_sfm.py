"""SfM wall time and accuracy: sequential + global (our default) vs exhaustive + incremental.

    python benchmarks/bench_sfm.py                       # 60-frame 640x480 synthetic capture
    python benchmarks/bench_sfm.py --frames data/frames/upright --reference cams.json

Both configurations run from an empty work dir on the same frames. Accuracy is
scored against ground-truth cameras after a similarity alignment
(pipeline.geometry.pose_errors): the synthetic capture's own, or ``--reference``
(any known-cameras format: transforms.json, COLMAP model, cameras_sphere.npz).
Writes benchmarks/results/sfm.json. Targets: <= 30 s per 60-frame video and
>= 2x faster than exhaustive + incremental at equal accuracy.
"""

from __future__ import annotations

import argparse
import logging
import os
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

from pipeline.cameras import CameraSet  # noqa: E402
from pipeline.geometry import pose_errors  # noqa: E402
from pipeline.io.atomic import write_json  # noqa: E402
from pipeline.io.cameras import known_cameras_for_frames, read_known_cameras  # noqa: E402
from pipeline.io.stage_inputs import frame_image_size, read_frames  # noqa: E402
from pipeline.params import FramesParams, SfmParams  # noqa: E402
from pipeline.sfm import run_sfm  # noqa: E402
from stages import frames as frames_stage  # noqa: E402

CONFIGS = {
    "sequential+global": {"matcher": "sequential", "mapper": "global"},
    "exhaustive+incremental": {"matcher": "exhaustive", "mapper": "incremental"},
}


def synthetic_frames(root: Path, n_frames: int) -> tuple[Path, CameraSet]:
    """Render one 640x480 video of ``n_frames`` and run our frames stage keeping all."""
    from pipeline.io.capture import read_ground_truth, write_capture
    from pipeline.params import BoardParams, SynthParams

    synth = SynthParams(fps=10.0, duration_s=n_frames / 10.0, placements=["upright"])
    gt = read_ground_truth(write_capture(synth, BoardParams(), root / "capture", ["upright"]))
    frames = root / "frames" / "upright"
    params = FramesParams(fps=None, blur_min_ratio=0.0, max_frames=10_000)
    outputs = {"frames": frames, "metrics": root / "frames_metrics.json"}
    frames_stage.main({"frames": params}, {"video": gt.videos["upright"].file}, outputs, "upright")
    return frames, gt.camera_set("upright")


def reference_for(frames: Path, path: Path) -> CameraSet:
    manifest, kept = read_frames(frames)
    scale = float(manifest.get("scale", 1.0))
    w, h = frame_image_size(frames / "images" / kept[0]["name"])
    known = read_known_cameras(path, (round(w / scale), round(h / scale)))
    return known_cameras_for_frames(known, kept, (w, h), scale)


def run_config(frames: Path, ref: CameraSet | None, work: Path, **kw) -> dict:
    _, kept = read_frames(frames)
    names = [f["name"] for f in kept]
    cpu0, t0 = time.process_time(), time.perf_counter()
    result = run_sfm(frames / "images", names, work, SfmParams(**kw), "bench")
    out = {
        "wall_s": round(time.perf_counter() - t0, 2),
        "cpu_s": round(time.process_time() - cpu0, 2),  # all threads: robust to a busy machine
        **{k: result.metrics[k] for k in ("n_frames", "n_registered", "registered_ratio",
                                          "n_pairs", "n_points", "mean_reprojection_error_px",
                                          "mean_track_length", "mapper", "fallback_used",
                                          "wall_time_s", "cpu_time_s", "intrinsics")},
    }  # fmt: skip
    if ref is not None:
        common = [n for n in result.cameras.names if n in set(ref.names)]
        rot, centre, _ = pose_errors(
            result.cameras.subset(common).cam_from_world, ref.subset(common).cam_from_world
        )
        out.update(rotation_error_deg={"median": float(np.median(rot)), "max": float(rot.max())},
                   centre_error={"median": float(np.median(centre)), "max": float(centre.max()),
                                 "units": ref.units})  # fmt: skip
    return out


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--frames", type=Path, help="a frames-stage output (default: synthetic)")
    p.add_argument("--reference", type=Path, help="known cameras of --frames to score against")
    p.add_argument("--n-frames", type=int, default=60)
    p.add_argument("--configs", default=",".join(CONFIGS), help="comma-separated subset")
    p.add_argument("--out", type=Path, default=REPO / "benchmarks" / "results" / "sfm.json")
    args = p.parse_args(argv)
    logging.basicConfig(level=logging.INFO, format="%(message)s")
    with tempfile.TemporaryDirectory(prefix="bench_sfm_") as tmp:
        tmp = Path(tmp)
        if args.frames:
            frames = args.frames
            ref = reference_for(frames, args.reference) if args.reference else None
            dataset = str(frames)
        else:
            frames, ref = synthetic_frames(tmp, args.n_frames)
            dataset = f"synthetic procedural:box, 1 video, {args.n_frames} frames 640x480"
        results = {}
        for name in args.configs.split(","):
            logging.info("=== %s ===", name)
            results[name] = run_config(frames, ref, tmp / "work" / name, **CONFIGS[name])
            logging.info("%s: %s", name, results[name])
    report = {
        "dataset": dataset,
        "machine": {"cpus": os.cpu_count(), "load_avg_1_5_15": list(os.getloadavg())},
        "results": results,
    }
    if len(results) == 2:
        a, b = (results[n] for n in CONFIGS)
        report["speedup_wall"] = round(b["wall_s"] / a["wall_s"], 2)
        report["speedup_cpu"] = round(b["cpu_s"] / a["cpu_s"], 2)
    report["targets"] = {"wall_s_per_60_frames": 30, "speedup_vs_exhaustive_incremental": 2}
    write_json(args.out, report)
    print(f"wrote {args.out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
