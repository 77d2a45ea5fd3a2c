"""Synthetic capture render speed (640x480), by supersampling, and write_capture throughput.

    python benchmarks/bench_synth.py     # -> benchmarks/results/synth.json

Target: >= 10 frames/s at 640x480 with the default settings on the 2-core CI machine.
"""

from __future__ import annotations

import os
import sys
import tempfile
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

from pipeline.io.atomic import write_json  # noqa: E402
from pipeline.io.capture import load_object, write_capture  # noqa: E402
from pipeline.params import BoardParams, SynthParams  # noqa: E402
from pipeline.synth.capture import plan_capture, render_video  # noqa: E402


def render_fps(supersample: int) -> dict:
    synth = SynthParams(supersample=supersample)
    mesh, _ = load_object(synth)
    plan = plan_capture(synth, BoardParams(), mesh)
    n, wall, cpu = 0, time.perf_counter(), time.process_time()
    for video in plan.videos:
        for _ in render_video(plan, video, synth):
            n += 1
    wall = time.perf_counter() - wall
    return {"frames": n, "fps": round(n / wall, 1),
            "cpu_ms_per_frame": round((time.process_time() - cpu) / n * 1000, 1)}  # fmt: skip


def main() -> None:
    results = {f"render_supersample_{ss}": render_fps(ss) for ss in (1, 2, 3)}
    for codec in ("mp4v", "vp9"):
        synth = SynthParams(video_codec=codec)
        with tempfile.TemporaryDirectory() as d:
            t = time.perf_counter()
            gt = write_capture(synth, BoardParams(), Path(d) / "c", progress=False)
            wall = time.perf_counter() - t
            size = sum(f.stat().st_size for f in gt.parent.glob("*.mp4"))
        n = 2 * round(synth.fps * synth.duration_s)
        results[f"write_capture_{codec}"] = {
            "frames": n, "wall_s": round(wall, 1), "fps": round(n / wall, 1), "video_bytes": size
        }  # fmt: skip
    out = {"machine": {"cpus": os.cpu_count(), "load_avg": os.getloadavg()}, "results": results}
    write_json(REPO / "benchmarks" / "results" / "synth.json", out)
    print(out)


if __name__ == "__main__":
    main()
