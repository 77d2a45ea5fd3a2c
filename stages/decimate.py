"""Stage `decimate` (fan-in): the final mesh reduced for export, closed and metric.

    python -m stages.decimate --params params.yaml \\
        --in-mesh data/out/mesh.ply \\
        --out-mesh data/decimated/mesh.ply --out-metrics data/metrics/decimate.json

fast-simplification to ``decimate.target_faces`` (or ``decimate.ratio`` of the
faces); when a collapse breaks the closed surface (or folds it through itself) the
other tries of pipeline/mesh/decimate.py run, and the metrics name the attempt that was
kept and whether the result is watertight (closed, no crossing faces: open3d's test).
Vertex colours are carried over from the nearest original vertex.
"""

from __future__ import annotations

import sys
import time
from pathlib import Path

import numpy as np

from pipeline.geometry import signed_volume
from pipeline.io.atomic import write_json
from pipeline.io.field import read_ply, write_ply
from pipeline.mesh.decimate import (
    decimate,
    surface_distances_m,
    target_face_count,
)
from pipeline.params import DecimateParams, load_params
from stages._common import run_stage, split_paths, stage_parser

STAGE = "decimate"
INPUTS = ["mesh"]
OUTPUTS = ["mesh", "metrics"]


def _extents_mm(v: np.ndarray) -> list[float]:
    return [round(float(e) * 1000, 3) for e in v.max(0) - v.min(0)]


def main(params: dict, inputs: dict[str, Path], outputs: dict[str, Path], video=None) -> None:
    cfg: DecimateParams = params["decimate"]
    t0 = time.perf_counter()
    verts, faces, colors = read_ply(inputs["mesh"])
    target = target_face_count(len(faces), cfg.target_faces, cfg.ratio)
    out = decimate(verts, faces, colors, target)
    closed, crossing = out.closed, out.self_intersecting_pairs
    dist = surface_distances_m(out.vertices_m, out.faces, verts, faces)
    metrics = {
        "faces_in": len(faces), "faces_out": len(out.faces), "target_faces": target,
        "vertices_in": len(verts), "vertices_out": len(out.vertices_m),
        "input_closed": out.input_closed, "closed": closed, "self_intersecting_pairs": crossing,
        "watertight": closed and crossing == 0, "method": out.method, "agg": out.agg,
        "attempts": out.attempts,
        "mean_dist_mm": round(1000 * max(dist["a_to_b"]["mean"], dist["b_to_a"]["mean"]), 4),
        "max_dist_mm": round(1000 * max(dist["a_to_b"]["max"], dist["b_to_a"]["max"]), 4),
        "extents_in_mm": _extents_mm(verts), "extents_out_mm": _extents_mm(out.vertices_m),
        "volume_ratio": signed_volume(out.vertices_m, out.faces) / signed_volume(verts, faces),
        "stage_s": 0.0,
    }  # fmt: skip
    write_ply(outputs["mesh"], out.vertices_m, out.faces, out.colors)
    metrics["stage_s"] = round(time.perf_counter() - t0, 3)
    try:
        write_json(outputs["metrics"], metrics)
    except BaseException:
        Path(outputs["mesh"]).unlink(missing_ok=True)
        raise
    note = "" if out.method == "fast_simplification" else f" ({out.method})"
    print(f"decimate: {len(faces)} -> {len(out.faces)} faces{note}, closed {closed}, "
          f"crossing face pairs {crossing}, max distance {metrics['max_dist_mm']:.3f} mm",
          file=sys.stderr)  # fmt: skip


def cli(argv: list[str] | None = None) -> int:
    parser = stage_parser(__doc__.splitlines()[0], INPUTS, OUTPUTS)
    args = parser.parse_args(argv)
    ins, outs = split_paths(args)
    return run_stage(STAGE, None, lambda: main(load_params(args.params, "decimate"), ins, outs))


if __name__ == "__main__":
    sys.exit(cli())
