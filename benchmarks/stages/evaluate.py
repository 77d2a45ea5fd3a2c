"""Benchmark stage `evaluate` (per object and method): Table I scores of one method's mesh.

    python -m benchmarks.stages.evaluate --params benchmarks/params.yaml --object NAME \\
        --method METHOD --in-capture benchmarks/data/NAME/capture \\
        --in-mesh benchmarks/data/NAME/meshes/METHOD \\
        --out-result benchmarks/results/table/NAME/METHOD.json

The main `evaluate` stage's protocol (pipeline/evaluate.py, reusing stages/evaluate.py):
``eval.frames`` frames drawn with ``eval.seed`` from both placements (frames whose mask
covers more than ``eval.max_border_frac`` of the border excluded), the mesh ray cast
into each (textured OBJ when the method has one, else the PLY's vertex colours), MAE /
RMSE / PSNR on [0, 1] RGB over the masked pixels (rendered silhouette U mask) and the
whole frame; and the geometry against the GT mesh placed in the reference frame
(Chamfer, completeness within ``eval.within_m``). A skipped object gives its reason.
"""

from __future__ import annotations

import sys
import time
from pathlib import Path

from benchmarks.stages._bench import cli, fan_in_inputs, skip_reason, write_skip
from pipeline.errors import InputError
from pipeline.evaluate import score_frame, summarize_scores
from pipeline.io.atomic import read_json, write_json
from pipeline.io.capture import read_ground_truth
from pipeline.io.fanin import load_registered_views, read_registration
from pipeline.io.field import read_ply
from pipeline.io.mesh import read_obj
from pipeline.render.evaluate import EvalView
from pipeline.render.mesh_render import MeshRenderer
from stages.evaluate import draw_views, geometry

INPUTS = ["capture", "mesh"]
OUTPUTS = ["result"]


def load_renderer(mesh_dir: Path) -> tuple[MeshRenderer, tuple]:
    """(renderer, (vertices, faces)) of a method's output folder."""
    obj = Path(mesh_dir) / "textured" / "mesh.obj"
    if obj.is_file():
        mesh = read_obj(obj)
        return MeshRenderer.from_textured(mesh), (mesh.vertices, mesh.triangles)
    verts, faces, colors = read_ply(Path(mesh_dir) / "mesh.ply")
    if colors is None:
        raise InputError(f"{mesh_dir}/mesh.ply has no vertex colours")
    return MeshRenderer(verts, faces, colors), (verts, faces)


def main(params: dict, inputs: dict[str, Path], outputs: dict[str, Path]) -> None:
    bench, name, method = params["bench"], params["object"], params["method"]
    cfg = bench.settings.eval
    out = Path(outputs["result"])
    reason = skip_reason(inputs["mesh"]) or skip_reason(inputs["capture"])
    if reason is not None:
        write_skip(out, reason, as_file=True)
        return
    t0 = time.perf_counter()
    ins = fan_in_inputs(inputs["capture"])
    reg = read_registration(ins["register"])
    views, _ = load_registered_views(ins, reg)
    chosen, drawn, n_cands = draw_views(cfg, views, ins["masks"], reg.videos)
    renderer, (verts, faces) = load_renderer(inputs["mesh"])
    scores = [score_frame(renderer, EvalView(v.name, v.image, v.mask, v.intrinsics,
                                             v.cam_from_world)) for v in drawn]  # fmt: skip
    gt = read_ground_truth(Path(inputs["capture"]) / "synth" / "ground_truth.json")
    geo = geometry(cfg, gt, reg, views, ins["frames"], {"vertex_colors": (verts, faces)})
    method_metrics = read_json(Path(inputs["mesh"]) / "metrics.json")
    write_json(out, {
        "object": name, "method": method,
        "protocol": {"frames": len(chosen), "seed": cfg.seed, "candidates": n_cands,
                     "max_border_frac": cfg.max_border_frac, "drawn": [
                         f"{c.video}/{c.name}" for c in chosen], "doc": "pipeline/evaluate.py"},
        **summarize_scores(scores),
        "geometry": {"surface": geo["vertex_colors"], "extents": geo["extents"]},
        "faces": len(faces), "mesh_metrics": method_metrics,
        "eval_s": round(time.perf_counter() - t0, 2),
    })  # fmt: skip
    m = summarize_scores(scores)["masked"]
    print(f"evaluate[{name}/{method}]: masked PSNR {m['psnr']:.2f} dB, Chamfer "
          f"{geo['vertex_colors']['chamfer_mm']:.2f} mm", file=sys.stderr)  # fmt: skip


if __name__ == "__main__":
    sys.exit(cli("evaluate", __doc__, INPUTS, OUTPUTS, main))
