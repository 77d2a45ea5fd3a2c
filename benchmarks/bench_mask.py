"""Mask stage speed and accuracy: geometric method on synthetic captures, box mode on DTU.

    python benchmarks/bench_mask.py            # demo capture + HOPE soup can + DTU (if present)
    python benchmarks/bench_mask.py --quick    # demo capture (procedural box) only
    python benchmarks/bench_mask.py --quick --capture /tmp/cap_fuze --out /tmp/mask.json

Each capture goes through frames -> sfm -> marker first (untimed, in a temporary folder);
then the mask method is timed on its own (segment_video: what the stage spends beyond
reading files) and scored against the ground-truth masks (IoU per frame). DTU runs box
mode from the bounding box of its given mask of frame 0, with its known cameras, at
800x600. Writes benchmarks/results/mask.json. Target: <= 0.5 s per 640x480 frame on the
2-core machine (geometric, 2 threads). The load average is recorded: on a shared
machine the wall times are upper bounds; cpu_s is the CPU time of all threads.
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

from pipeline.io.atomic import write_json  # noqa: E402
from pipeline.io.capture import read_ground_truth, write_capture  # noqa: E402
from pipeline.io.stage_inputs import read_frames  # noqa: E402
from pipeline.mask import segment_video  # noqa: E402
from pipeline.mask.views import iou  # noqa: E402
from pipeline.params import MarkerParams, MaskBox, MaskParams, SynthParams  # noqa: E402
from pipeline.render.metrics import boundary_offsets_px, offset_stats  # noqa: E402
from tests._shared import shared_data  # noqa: E402
from tests.test_mask_capture import board_frame_views, front_end  # noqa: E402

log = logging.getLogger("bench_mask")


def timed(fn, *args, **kw):
    cpu0, t0 = time.process_time(), time.perf_counter()
    out = fn(*args, **kw)
    return out, round(time.perf_counter() - t0, 2), round(time.process_time() - cpu0, 2)


def bench_capture(capture: Path, work: Path, videos: list[str], p: MaskParams) -> dict:
    gt = read_ground_truth(capture / "ground_truth.json")
    out = {}
    for video in videos:
        inputs = front_end(capture, video, work)
        views, points = board_frame_views(inputs)
        res, wall, cpu = timed(segment_video, views, p, points=points, table=True)
        index = {f["name"]: f["source_index"] for f in read_frames(inputs["frames"])[1]}
        truth = gt.videos[video]
        pairs = [(m, truth.mask(index[n])) for n, m in zip(res.names, res.masks, strict=True)]
        ious = np.array([iou(m, t) for m, t in pairs])
        # the outline's offsets (px, + outward): IoU hides a 1 px bias, a field does not
        outline = offset_stats(np.concatenate([boundary_offsets_px(m, t) for m, t in pairs]))
        h, w = views[0].shape
        out[video] = {
            "n_frames": len(views), "size_px": [w, h], "wall_s": wall, "cpu_s": cpu,
            "s_per_frame": round(wall / len(views), 3),
            "cpu_s_per_frame": round(cpu / len(views), 3),
            "iou_mean": round(float(ious.mean()), 4), "iou_min": round(float(ious.min()), 4),
            "n_usable": int(sum(res.usable)), "rounds": res.rounds, "outline_px": outline,
        }  # fmt: skip
        log.info("%s/%s: %s", capture.name, video, {k: out[video][k] for k in
                 ("s_per_frame", "iou_mean", "iou_min", "n_usable", "outline_px")})  # fmt: skip
    return out


def bench_dtu(width_px: int, step: int) -> dict | None:
    root = shared_data()
    if root is None or not (root / "real" / "dtu_scan37").exists():
        log.info("DTU scan 37 absent: skipped")
        return None
    from tests.test_mask_dtu import DTU_PARAMS, box_of, dtu_views

    views, truth = dtu_views(width_px, step)
    box = MaskBox(frame=views[0].name, box_px=box_of(truth[0]))
    res, wall, cpu = timed(segment_video, views, DTU_PARAMS, box=box)
    ious = np.array([iou(m, t) for m, t in zip(res.masks, truth, strict=True)])
    out = {"n_frames": len(views), "size_px": [views[0].shape[1], views[0].shape[0]],
           "wall_s": wall, "cpu_s": cpu, "s_per_frame": round(wall / len(views), 3),
           "iou_mean": round(float(ious.mean()), 4), "iou_min": round(float(ious.min()), 4),
           "iou_per_frame": [round(float(x), 4) for x in ious]}  # fmt: skip
    log.info("DTU: %s", {k: out[k] for k in ("s_per_frame", "iou_mean", "iou_min")})
    return out


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--videos", default="upright,flipped")
    ap.add_argument("--quick", action="store_true", help="demo capture only (no HOPE, no DTU)")
    ap.add_argument("--capture", type=Path, action="append", default=[],
                    help="also this capture folder (`neuralmeshing synth` layout); repeatable")
    ap.add_argument("--dtu-width", type=int, default=800)
    ap.add_argument("--n-jobs", type=int, default=2)
    ap.add_argument("--out", type=Path, default=REPO / "benchmarks" / "results" / "mask.json")
    args = ap.parse_args(argv)
    logging.basicConfig(level=logging.INFO, format="%(message)s")
    p = MaskParams(n_jobs=args.n_jobs)
    videos = args.videos.split(",")
    load_before = list(os.getloadavg())
    report: dict = {"params": p.model_dump(mode="json"), "results": {}}
    with tempfile.TemporaryDirectory(prefix="bench_mask_") as tmp:
        tmp = Path(tmp)
        demo = bench_capture(REPO / "data/capture", tmp / "demo", videos, p)
        report["results"]["demo_procedural_box"] = demo
        mesh = (shared_data() or Path("/nonexistent")) / "meshes/hope_alphabet_soup/textured.obj"
        if not args.quick and mesh.exists():
            synth = SynthParams(object=str(mesh), object_scale=0.01, object_up="+y",
                                duration_s=5.0, placements=videos)  # fmt: skip
            write_capture(synth, MarkerParams().board, tmp / "hope", progress=False)
            report["results"]["hope_alphabet_soup"] = bench_capture(tmp / "hope", tmp / "hw",
                                                                    videos, p)  # fmt: skip
        for capture in args.capture:
            report["results"][f"capture_{capture.name}"] = bench_capture(
                capture, tmp / f"capture_{capture.name}", videos, p)
    if not args.quick:
        report["results"]["dtu_scan37_box"] = bench_dtu(args.dtu_width, 1)
    report["machine"] = {"cpus": os.cpu_count(), "load_avg_before": load_before,
                         "load_avg_after": list(os.getloadavg())}  # fmt: skip
    per_frame = [v["s_per_frame"] for r in report["results"].values() if r and "n_frames" not in r
                 for v in r.values()]  # fmt: skip
    report["geometric_s_per_frame_max"] = max(per_frame) if per_frame else None
    args.out.parent.mkdir(parents=True, exist_ok=True)
    write_json(args.out, report)
    log.info("wrote %s", args.out)
    return 0


if __name__ == "__main__":
    sys.exit(main())
