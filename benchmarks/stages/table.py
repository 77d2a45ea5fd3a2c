"""Benchmark stage `table`: benchmarks/table.md and table.tex from the per-method results.

    python -m benchmarks.stages.table --params benchmarks/params.yaml \\
        --in-results benchmarks/results/table \\
        --out-md benchmarks/table.md --out-tex benchmarks/table.tex

Reads ``<results>/<object>/<method>.json`` for every object and method of the params,
lays them out as the paper's Table I (benchmarks/table_layout.py), with the settings and
the machine as provenance and no timestamp: the same results give the same bytes.
"""

from __future__ import annotations

import argparse
import os
import platform
import sys
from pathlib import Path

import torch

from benchmarks import table_layout as layout
from benchmarks.bench_params import BenchParams, load_bench_params
from pipeline.field.config import resolve_preset
from pipeline.io.atomic import atomic_file, read_json
from stages._common import run_stage

INPUTS = ["results"]
OUTPUTS = ["md", "tex"]


def caption(bench: BenchParams) -> str:
    s = bench.settings
    return (
        "Rerender error of the final mesh (MAE, RMSE on RGB in [0, 1]; PSNR in dB) on "
        f"synthetic captures rendered by pipeline/synth ({s.capture.width_px}x"
        f"{s.capture.height_px}, two placements: upright and flipped, fixed seeds), "
        f"{s.eval.frames} frames drawn with seed {s.eval.seed} from both placements "
        f"(frames whose mask covers more than {s.eval.max_border_frac:g} of the border "
        "excluded), as the pipeline's evaluate stage does. Ground-truth cameras, masks and "
        "registration between the placements are used, so no SfM, masking or registration "
        "error enters: the rows differ only in how the mesh and its colours are extracted. "
        "The three SDF rows share one trained field per object. Geometry: Chamfer distance "
        f"to the GT mesh and GT surface within {s.eval.within_m * 1e3:g} mm, mean over "
        "the objects."
    )


def provenance(bench: BenchParams) -> list[tuple[str, str]]:
    s = bench.settings
    cfg = resolve_preset(s.field)
    d = bench.digits
    return [
        ("variant", bench.variant),
        ("field", f"preset {s.field.preset}, {cfg.steps} steps, device {s.field.device}, "
                  f"{s.torch_threads} torch thread(s), seed {s.field.seed}"),
        ("mesh", f"marching cubes resolution {s.mesh.resolution}; texture method: decimated "
                 f"to {s.decimate.target_faces} faces, {s.texture.size}px atlas"),
        ("capture", f"{s.capture.width_px}x{s.capture.height_px}, {s.capture.fps:g} fps x "
                    f"{s.capture.duration_s:g} s per placement, codec {s.capture.video_codec}"),
        ("evaluation", f"{s.eval.frames} frames, seed {s.eval.seed}, "
                       f"{s.eval.gt_samples} surface samples"),
        ("machine", f"{platform.machine()}, {os.cpu_count()} CPUs, torch {torch.__version__}"),
        ("rounding", f"MAE/RMSE {d['mae']}, PSNR {d['psnr']}, Chamfer {d['chamfer_mm']}, "
                     f"completeness {d['completeness_pct']} decimals"),
        ("regenerate", "cd benchmarks && dvc repro (see benchmarks/README.md)"),
    ]  # fmt: skip


def main(params: dict, inputs: dict[str, Path], outputs: dict[str, Path]) -> None:
    bench: BenchParams = params["bench"]
    root = Path(inputs["results"])
    results = {m: {o: read_json(root / o / f"{m}.json") for o in bench.objects}
               for m in bench.methods}  # fmt: skip
    labels = {k: o.label for k, o in bench.objects.items()}
    masked = layout.build(results, labels, bench.methods, "masked")
    frame = layout.build(results, labels, bench.methods, "frame")
    cap = caption(bench)
    md = layout.document(masked, frame, bench.digits, cap, provenance(bench))
    tex = layout.latex(masked, bench.digits, cap)
    with atomic_file(outputs["md"]) as f:
        f.write(md)
    with atomic_file(outputs["tex"]) as f:
        f.write(tex)
    print(
        f"table: {len(masked.objects)} objects ({len(masked.skipped)} skipped), "
        f"{len(bench.methods)} methods -> {outputs['md']}",
        file=sys.stderr,
    )


def cli(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--params", type=Path, default=Path("benchmarks/params.yaml"))
    for name in INPUTS:
        p.add_argument(f"--in-{name}", dest=f"in_{name}", type=Path, required=True)
    for name in OUTPUTS:
        p.add_argument(f"--out-{name}", dest=f"out_{name}", type=Path, required=True)
    args = p.parse_args(argv)
    ins = {k: getattr(args, f"in_{k}") for k in INPUTS}
    outs = {k: getattr(args, f"out_{k}") for k in OUTPUTS}
    return run_stage(
        "bench table", None, lambda: main({"bench": load_bench_params(args.params)}, ins, outs)
    )


if __name__ == "__main__":
    sys.exit(cli())
