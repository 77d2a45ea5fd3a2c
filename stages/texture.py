"""Stage `texture` (fan-in): UV atlas of the decimated mesh, texture baked, OBJ/MTL/PNG + GLB.

    python -m stages.texture --params params.yaml \\
        --in-mesh data/decimated/mesh.ply --in-field data/joint \\
        --in-frames data/frames --in-sfm data/sfm --in-markers data/markers \\
        --in-masks data/masks --in-register data/refined/transforms.json \\
        --out-textured data/out/textured --out-metrics data/metrics/texture.json

xatlas unwraps the mesh into a ``texture.size`` atlas; every texel gets its surface
point (pipeline/texture/atlas.py). ``texture.method``: ``field`` = the joint field's
colour MLP along -normal (the paper's colour); ``frames`` = the best unoccluded
frames of every registered video blended (pipeline/texture/frames.py), texels no
frame sees take the field's colour; ``auto`` = frames (the benchmark,
benchmarks/bench_texture.py, scores it higher: label text stays readable). Cameras
go to the reference frame by ``geometry.cam_from_ref`` (rigid, also for a similarity).
The metrics rerender the textured and the vertex-coloured mesh into ``eval_views``
frames (frames the bake used: a consistency check, not a held-out score), and give the
surface that neither texture nor silhouettes pin (``unsupported``,
pipeline/texture/support.py, on at most SUPPORT_VIEWS frames), also written as
``unsupported.ply`` / ``.json`` beside the exports for the report.
"""

from __future__ import annotations

import sys
import time
from pathlib import Path

import numpy as np
import torch

from pipeline.errors import InputError
from pipeline.field.model import NeuSField
from pipeline.field.views import TrainView
from pipeline.io.atomic import write_json
from pipeline.io.export import write_textured
from pipeline.io.fanin import load_registered_views, read_registration
from pipeline.io.field import read_field, read_ply
from pipeline.params import TextureParams, load_params
from pipeline.render.evaluate import EvalView, evaluate_views
from pipeline.render.mesh_render import MeshRenderer
from pipeline.texture.atlas import texel_surface, unwrap
from pipeline.texture.field_color import field_texel_colors
from pipeline.texture.frames import FramesBakeConfig, bake_frames, even_subset
from pipeline.texture.support import SurfaceSupport, surface_support
from stages._common import run_stage, split_paths, stage_parser

STAGE = "texture"
INPUTS = ["mesh", "field", "frames", "sfm", "markers", "masks", "register"]
OUTPUTS = ["textured", "metrics"]
# frames checked for unsupported surface: a bounded cost, and as many as the bake's
# default so that a curved side lies close to the rim of some frame's silhouette
SUPPORT_VIEWS = 48


def reference_views(inputs: dict[str, Path], max_views: int | None = None) -> list[TrainView]:
    """Every registered video's views with cameras in the reference (output) frame."""
    roots = {k: Path(inputs[k]) for k in ("frames", "sfm", "markers", "masks")}
    views, _ = load_registered_views(roots, read_registration(inputs["register"]))
    if not views:
        raise InputError(f"{inputs['register']} lists no videos: rerun the register stage")
    return views if max_views is None else even_subset(views, max_views)


def views_or_reference(inputs: dict[str, Path], views: list[TrainView]) -> list[TrainView]:
    """The bake's views, else every registered view (none without a registration)."""
    if views:
        return views
    try:
        return reference_views(inputs)
    except InputError:
        return []


def load_model(field_dir: Path, device: str) -> tuple[NeuSField, np.ndarray]:
    state, info = read_field(field_dir)
    dev = "cuda" if device == "auto" and torch.cuda.is_available() else device
    dev = "cpu" if dev == "auto" else dev
    model = NeuSField.from_state(state).to(dev).eval()
    return model, np.asarray(info["unit_from_world"], float)


def resolve_method(method: str, inputs: dict[str, Path]) -> str:
    if method != "auto":
        return method
    reg, frames = inputs.get("register"), inputs.get("frames")
    have = reg is not None and Path(reg).is_file() and frames is not None and Path(frames).is_dir()
    return "frames" if have else "field"


def main(params: dict, inputs: dict[str, Path], outputs: dict[str, Path], video=None) -> None:
    cfg: TextureParams = params["texture"]
    times: dict[str, float] = {}
    t0 = time.perf_counter()
    verts, faces, vcolors = read_ply(inputs["mesh"])
    method = resolve_method(cfg.method, inputs)
    atlas = unwrap(verts, faces, cfg.size, cfg.padding_px, cfg.max_chart_frac)
    surface = texel_surface(verts, faces, atlas, grow_px=max(1, cfg.padding_px // 2))
    times["unwrap_s"] = time.perf_counter() - t0
    model, unit_from_world = load_model(Path(inputs["field"]), cfg.device)
    views: list[TrainView] = []
    extra: dict = {}
    t1 = time.perf_counter()
    if method == "frames":
        views = reference_views(inputs, cfg.max_views)
        bake = bake_frames(surface, verts, faces, views, FramesBakeConfig(
            cfg.blend_views, cfg.min_cos, cfg.mask_erode_px, cfg.visibility_tol_m,
            cfg.balance_videos))  # fmt: skip
        seen = bake.weight > 0
        colors = bake.colors.copy()
        if not seen.all():  # never seen (e.g. hidden in every video): the field's colour
            colors[~seen], _ = field_texel_colors(model, unit_from_world, surface.points[~seen],
                                                  cfg.field_project_steps)  # fmt: skip
        blended = float(bake.n_views[seen].mean()) if seen.any() else 0.0
        extra = {"seen_fraction": float(seen.mean()), "views_used": len(views),
                 "mean_views_blended": blended}  # fmt: skip
    else:
        colors, _ = field_texel_colors(model, unit_from_world, surface.points,
                                       cfg.field_project_steps)  # fmt: skip
    times["bake_s"] = time.perf_counter() - t1
    texture = surface.image(colors)
    metrics = {"method": method, "method_param": cfg.method, "size": cfg.size, "faces": len(faces),
               "charts_texel_fraction": float((~surface.grown).sum()) / cfg.size**2, **extra}
    views = views_or_reference(inputs, views)  # the field method's checks need frames too
    metrics["eval"] = evaluate(cfg, views, verts, faces, vcolors, atlas, texture)
    t2 = time.perf_counter()
    support = support_of(cfg, views, verts, faces)
    metrics["unsupported"] = None if support is None else support.summary()
    times["support_s"] = time.perf_counter() - t2
    paths = write_textured(outputs["textured"], verts, faces, atlas, texture, support)
    times["stage_s"] = time.perf_counter() - t0
    metrics.update({k: round(v, 3) for k, v in times.items()})
    try:
        write_json(outputs["metrics"], metrics)
    except BaseException:
        for p in paths.values():
            p.unlink(missing_ok=True)
        raise
    ev = metrics["eval"]
    score = "" if not ev else f", rerender PSNR {ev['textured_psnr']:.2f} dB"
    if ev.get("vertex_colors_psnr") is not None:
        score += f" (vertex colours {ev['vertex_colors_psnr']:.2f} dB)"
    if support is not None:
        score += f", unsupported {100 * metrics['unsupported']['area_frac']:.1f} % of the area"
    print(f"texture: {method}, {cfg.size}px atlas in {times['stage_s']:.1f} s{score}",
          file=sys.stderr)


def evaluate(cfg: TextureParams, views, verts, faces, vcolors, atlas, texture) -> dict:
    """Masked rerender PSNR of the textured vs the vertex-coloured mesh on a few frames."""
    if cfg.eval_views == 0 or not views:
        return {}
    ev = [EvalView(v.name, v.image, v.mask, v.intrinsics, v.cam_from_world)
          for v in even_subset(views, cfg.eval_views)]  # fmt: skip
    tex = evaluate_views(MeshRenderer(verts, faces, triangle_uvs=atlas.triangle_uvs(),
                                      texture=texture), ev)  # fmt: skip
    out = {"n_views": len(ev), "textured_psnr": tex["masked"]["psnr"]}
    if vcolors is not None:
        out["vertex_colors_psnr"] = evaluate_views(MeshRenderer(verts, faces, vcolors),
                                                   ev)["masked"]["psnr"]  # fmt: skip
    return out


def support_of(cfg: TextureParams, views, verts, faces) -> SurfaceSupport | None:
    """Where neither texture nor silhouettes pin the mesh, on at most SUPPORT_VIEWS frames."""
    if not views:
        return None
    return surface_support(verts, faces, even_subset(views, SUPPORT_VIEWS),
                           visibility_tol_m=cfg.visibility_tol_m)  # fmt: skip


def cli(argv: list[str] | None = None) -> int:
    parser = stage_parser(__doc__.splitlines()[0], INPUTS, OUTPUTS)
    args = parser.parse_args(argv)
    ins, outs = split_paths(args)
    return run_stage(STAGE, None, lambda: main(load_params(args.params, "texture"), ins, outs))


if __name__ == "__main__":
    sys.exit(cli())
