"""Partial mesh of one synthetic video vs its ground truth: Chamfer to the visible surface.

    python benchmarks/bench_field_synth.py                       # demo capture, upright video
    python benchmarks/bench_field_synth.py --capture DIR/ground_truth.json --video upright
    python benchmarks/bench_field_synth.py --fresh               # render a new 640x480 capture
    python benchmarks/bench_field_synth.py --preset quick --steps 300 --out /tmp/s.json
    python benchmarks/bench_field_synth.py --set sh_degree=4 --out /tmp/s_sh4.json

Ground-truth cameras and masks (tests/_gt_workspace.py) feed the real `field` and
`partial_mesh` stages (board frame, metres). The ground-truth surface counts where a
training camera sees it (ray cast, pipeline/render/compare.py). Reported in mm:
accuracy (partial mesh -> GT surface), completeness (visible GT -> partial mesh), Chamfer
= their mean; plus the vertex colours' error against the ground truth's shaded texture
for the paper's opposite-normal query and a fixed straight-down query, and the
rerender of every 4th training view (masked PSNR, silhouette IoU).
Writes benchmarks/results/field_synth.json. Target: Chamfer <= 1.5 mm.
"""

from __future__ import annotations

import argparse
import os
import shutil
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
import torch

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

from pipeline.field.extract import vertex_colors  # noqa: E402
from pipeline.field.model import NeuSField  # noqa: E402
from pipeline.geometry import decompose_similarity, transform_points  # noqa: E402
from pipeline.io.atomic import read_json, write_json  # noqa: E402
from pipeline.io.capture import read_ground_truth, write_capture  # noqa: E402
from pipeline.io.field import read_field, read_ply  # noqa: E402
from pipeline.params import (  # noqa: E402
    BoardParams,
    BoundsParams,
    FieldParams,
    PartialMeshParams,
    SynthParams,
)
from pipeline.render.compare import (  # noqa: E402
    chamfer,
    face_normals,
    outward_distances,
    outward_summary_mm,
    surface_colors,
    surface_samples,
    visible_from_cameras,
    winding_sign,
)
from pipeline.render.evaluate import EvalView, evaluate_views  # noqa: E402
from pipeline.render.mesh_render import MeshRenderer  # noqa: E402
from stages import field as field_stage  # noqa: E402
from stages import partial_mesh as mesh_stage  # noqa: E402
from tests._gt_workspace import build_workspace  # noqa: E402

DEMO = REPO / "data" / "capture" / "ground_truth.json"
N_SAMPLES = 100_000
NEAR_M = 0.002  # colour comparison: vertices within this distance of the GT surface


def colour_errors(gt_mesh, verts: np.ndarray, colors: dict[str, np.ndarray], vis_tri) -> dict:
    """Mean abs colour error vs the GT's shaded texture at the closest visible surface point."""
    ref, dist, tri = surface_colors(gt_mesh, verts)
    use = (dist < NEAR_M) & vis_tri[tri]
    out = {"n_vertices": int(use.sum()), "near_m": NEAR_M}
    for name, c in colors.items():
        out[name] = {"mae": float(np.abs(c[use] - ref[use]).mean()),
                     "rmse": float(np.sqrt(((c[use] - ref[use]) ** 2).mean()))}  # fmt: skip
    return out


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--capture", type=Path, default=DEMO, help="a ground_truth.json")
    p.add_argument("--fresh", action="store_true", help="render a fresh 40-frame capture")
    p.add_argument("--video", default="upright")
    p.add_argument("--preset", default="default", choices=["quick", "default", "gpu"])
    p.add_argument("--steps", type=int, default=None)
    p.add_argument("--resolution", type=int, default=PartialMeshParams().resolution)
    p.add_argument("--max-side-px", type=int, default=640)
    p.add_argument("--device", default="auto", choices=["auto", "cpu", "cuda"])
    p.add_argument("--set", nargs="*", default=[], metavar="KEY=VALUE",
                   help="field overrides (pipeline/field/config.py keys), e.g. sh_degree=4")
    p.add_argument("--out", type=Path, default=REPO / "benchmarks/results/field_synth.json")
    p.add_argument("--keep-mesh", type=Path, default=None, help="copy the partial mesh here")
    args = p.parse_args(argv)
    torch.set_num_threads(max(1, os.cpu_count() or 1))
    with tempfile.TemporaryDirectory(prefix="bench_field_synth_") as tmp:
        tmp = Path(tmp)
        if args.fresh or not args.capture.exists():
            synth = SynthParams(placements=["upright"], fps=8.0, duration_s=5.0)
            args.capture = write_capture(synth, BoardParams(), tmp / "capture", ["upright"])
            args.video = "upright"
        gt = read_ground_truth(args.capture)
        ws = build_workspace(gt, args.video, tmp / "ws", max_side_px=args.max_side_px)
        overrides = dict(kv.split("=", 1) for kv in args.set)  # pydantic checks keys and types
        field = FieldParams(preset=args.preset, steps=args.steps, device=args.device,
                            **overrides)  # fmt: skip
        outs = {"field": tmp / "field", "log": tmp / "log.csv", "metrics": tmp / "field.json"}
        t0 = time.perf_counter()
        field_stage.main({"field": field, "bounds": BoundsParams()},
                         {**ws.inputs, "work": tmp / "work"}, outs, args.video)  # fmt: skip
        field_s = time.perf_counter() - t0
        mesh_out = {"mesh": tmp / "partial.ply", "metrics": tmp / "partial.json"}
        pm = PartialMeshParams(resolution=args.resolution, device=args.device)
        t0 = time.perf_counter()
        mesh_stage.main({"partial_mesh": pm}, {"field": outs["field"]}, mesh_out, args.video)
        mesh_s = time.perf_counter() - t0
        field_metrics, mesh_metrics = read_json(outs["metrics"]), read_json(mesh_out["metrics"])
        verts, faces, colors = read_ply(mesh_out["mesh"])
        if args.keep_mesh is not None:
            shutil.copyfile(mesh_out["mesh"], args.keep_mesh)
        state, info = read_field(outs["field"])
        views, _, _ = field_stage.load_views(*(ws.inputs[k] for k in ("frames", "sfm", "marker",
                                                                        "masks")))  # fmt: skip
        evals = [EvalView(v.name, v.image, v.mask, v.intrinsics, v.cam_from_world)
                 for v in views[::4]]  # fmt: skip
        rerender = evaluate_views(MeshRenderer(verts, faces, colors), evals)

    gt_mesh = gt.object_mesh(args.video)
    gv, gf = gt_mesh.vertices, gt_mesh.triangles
    gt_pts, gt_tri = surface_samples(gv, gf, N_SAMPLES, seed=0)
    normals = face_normals(gv, gf)[gt_tri] * winding_sign(gt_mesh)
    cams = ws.cameras
    vis = visible_from_cameras(gt_pts, normals, gv, gf, cams.intrinsics, cams.cam_from_world)
    vis_tri = np.zeros(len(gf), bool)
    vis_tri[gt_tri[vis]] = True
    rec_pts, _ = surface_samples(verts, faces, N_SAMPLES, seed=1)
    ch = chamfer(rec_pts, verts, faces, gt_pts[vis], gv, gf)

    # the NeuS2-style baseline colours: the same vertices queried looking straight down
    model = NeuSField.from_state(state).eval()
    u = np.asarray(info["unit_from_world"])
    rot = decompose_similarity(u)[1]
    fixed, _ = vertex_colors(model, transform_points(u, verts), "fixed_dir",
                             rot @ np.array([0.0, 0.0, -1.0]))  # fmt: skip
    col = colour_errors(gt_mesh, verts, {"opposite_normal": colors, "fixed_dir": fixed}, vis_tri)

    def mm(d: dict) -> dict:
        return {k: round(v * 1000, 4) for k, v in d.items()}

    report = {
        "dataset": f"{args.capture} video {args.video}: {len(cams)} frames "
                   f"{cams.intrinsics[0].width}x{cams.intrinsics[0].height}, GT cameras+masks",
        "preset": args.preset,
        "overrides": dict(kv.split("=", 1) for kv in args.set),
        "steps": field_metrics["steps"],
        "field_stage_s": round(field_s, 1),
        "train_s": field_metrics["train_s"],
        "partial_mesh_s": round(mesh_s, 1),
        "final_train_psnr": field_metrics["psnr"],
        "mesh": mesh_metrics,
        "visible_gt_fraction": float(vis.mean()),
        "chamfer_mm": round(ch["chamfer"] * 1000, 4),
        "accuracy_mm": mm(ch["accuracy"]),
        "completeness_mm": mm(ch["completeness"]),
        "outward_mm": {k: round(v, 4) for k, v in
                       outward_summary_mm(outward_distances(rec_pts, gv, gf)).items()},
        # axis-aligned extents in the object's own frame (a box: its sides), both meshes
        "object_frame_extents_mm": object_frame_extents_mm(gt, args.video, verts),
        "vertex_colour_error": col,
        "rerender_training_views": {k: rerender[k] for k in ("masked", "frame", "mask_iou_mean")},
        "machine": {"cpus": os.cpu_count(), "torch_threads": torch.get_num_threads(),
                    "load_avg_1_5_15": list(os.getloadavg())},  # fmt: skip
        "targets": {"chamfer_mm_max": 1.5},
    }
    write_json(args.out, report)
    acc, comp = report["accuracy_mm"]["mean"], report["completeness_mm"]["mean"]
    opp, fix = col["opposite_normal"]["mae"], col["fixed_dir"]["mae"]
    print(f"wrote {args.out}: Chamfer {report['chamfer_mm']:.3f} mm (accuracy {acc:.3f}, "
          f"completeness {comp:.3f}), colour MAE opposite-normal {opp:.4f} vs fixed {fix:.4f}")
    return 0


def object_frame_extents_mm(gt, video: str, verts: np.ndarray) -> dict:
    """{"reconstruction", "truth"}: max - min of each object-frame axis in mm. The video's
    table cuts the reconstruction's bottom, so its last axis (up) is the visible height."""
    object_from_world = np.linalg.inv(gt.videos[video].world_from_object)
    truth = gt.object_mesh().vertices
    rec = transform_points(object_from_world, verts)
    return {name: [round(float(e) * 1000, 3) for e in v.max(0) - v.min(0)]
            for name, v in (("reconstruction", rec), ("truth", truth))}  # fmt: skip


if __name__ == "__main__":
    sys.exit(main())
