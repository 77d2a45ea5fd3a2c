"""Neural field on real photos: DTU scan 37 with its cameras and masks, held-out rerender PSNR.

    python benchmarks/bench_field_dtu.py                 # default preset, 800x600 (~20 min)
    python benchmarks/bench_field_dtu.py --quick         # smoke run: quick preset, 400x300
    python benchmarks/bench_field_dtu.py --steps 500 --out /tmp/dtu.json
    python benchmarks/bench_field_dtu.py --set sh_degree=1 --out /tmp/dtu_sh1.json

Every 8th view (0, 8, 16, ...) is held out; the field trains on the rest (masked
frames, cameras_sphere.npz poses, millimetres), bounds from the visual hull of the
training masks (no board: frustum intersection). The mesh (marching cubes at
``--resolution``, largest component) is rerendered with vertex colours into the
held-out views and scored against the masked photos: masked PSNR (rendered
silhouette ∪ mask), whole-frame PSNR, MAE, RMSE, for the paper's opposite-normal
colours and for a fixed view direction (the mean viewing direction of the training
cameras, NeuS2-style). Writes benchmarks/results/field_dtu.json.
Targets (default preset, this 2-core CPU): <= 20 min training, >= 20 dB masked PSNR.
"""

from __future__ import annotations

import argparse
import os
import sys
import time
from pathlib import Path

import numpy as np
import torch

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

from pipeline.field.bounds import object_bounds  # noqa: E402
from pipeline.field.config import config_dict, resolve_preset  # noqa: E402
from pipeline.field.extract import extract_mesh, mesh_stats, vertex_colors  # noqa: E402
from pipeline.field.train import train_field  # noqa: E402
from pipeline.field.views import TrainView  # noqa: E402
from pipeline.geometry import decompose_similarity, transform_points  # noqa: E402
from pipeline.io.atomic import write_json  # noqa: E402
from pipeline.io.dtu import read_idr_scan  # noqa: E402
from pipeline.io.field import save_checkpoint  # noqa: E402
from pipeline.params import BoundsParams, FieldParams  # noqa: E402
from pipeline.render.evaluate import EvalView, evaluate_views  # noqa: E402
from pipeline.render.mesh_render import MeshRenderer  # noqa: E402

DEFAULT_DTU = REPO.parent / "shared" / "data" / "real" / "dtu_scan37"


def dtu_root() -> Path:
    env = os.environ.get("NM_SHARED_DATA")
    return Path(env) / "real" / "dtu_scan37" if env else DEFAULT_DTU


def load_dtu(root: Path, scale: float) -> list[TrainView]:
    """All views at ``scale`` x 1600x1200: image, mask, camera (world: the file's mm)."""
    return [TrainView(v.name, v.image, v.mask, v.intrinsics, v.cam_from_world, "dtu_scan37")
            for v in read_idr_scan(root, scale)]  # fmt: skip


def mean_view_dir(views: list[TrainView]) -> np.ndarray:
    """Mean optical axis (world) of the views: the fixed colour query direction."""
    d = np.mean([v.cam_from_world[2, :3] for v in views], axis=0)
    return d / np.linalg.norm(d)


def mm_world_stats(stats: dict) -> dict:
    """mesh_stats' "_mm" figures take the world for metres; DTU's world is millimetres."""
    return {**stats, "extents_mm": [round(e / 1000, 3) for e in stats["extents_mm"]],
            "voxel_mm": round(stats["voxel_mm"] / 1000, 4), "world_units": "mm"}  # fmt: skip


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--data", type=Path, default=None, help="dtu_scan37 folder")
    p.add_argument("--preset", default="default", choices=["quick", "default", "gpu"])
    p.add_argument("--steps", type=int, default=None, help="override the preset's steps")
    p.add_argument("--scale", type=float, default=0.5, help="image scale (0.5: 800x600)")
    p.add_argument("--resolution", type=int, default=256, help="marching cubes resolution")
    p.add_argument("--device", default="auto", choices=["auto", "cpu", "cuda"])
    p.add_argument("--quick", action="store_true", help="smoke run: quick preset, scale 0.25")
    p.add_argument("--set", nargs="*", default=[], metavar="KEY=VALUE",
                   help="field overrides (pipeline/field/config.py keys), e.g. sh_degree=1")
    p.add_argument("--out", type=Path, default=REPO / "benchmarks" / "results" / "field_dtu.json")
    p.add_argument("--save-state", type=Path, default=None,
                   help="also torch.save the trained state and bounds here (for re-scoring)")
    args = p.parse_args(argv)
    if args.quick:
        args.preset, args.scale, args.resolution = "quick", 0.25, 128
    root = args.data or dtu_root()
    if not (root / "cameras_sphere.npz").exists():
        print(f"DTU scan 37 not found at {root} (set NM_SHARED_DATA)", file=sys.stderr)
        return 1
    torch.set_num_threads(max(1, os.cpu_count() or 1))
    overrides = dict(kv.split("=", 1) for kv in args.set)  # pydantic checks keys and types
    field = FieldParams(preset=args.preset, steps=args.steps, device=args.device, **overrides)
    cfg = resolve_preset(field)

    views = load_dtu(root, args.scale)
    test = [v for i, v in enumerate(views) if i % 8 == 0]
    train = [v for i, v in enumerate(views) if i % 8 != 0]
    t0 = time.perf_counter()
    bounds = object_bounds(
        [v.mask for v in train], [v.intrinsics for v in train],
        np.array([v.cam_from_world for v in train]), BoundsParams(), board_frame=False,
        occupancy_resolution=cfg.occupancy_resolution,
    )  # fmt: skip
    bounds_s = time.perf_counter() - t0
    t0 = time.perf_counter()
    result = train_field(train, bounds.unit_from_world, field, occupancy_init=bounds.occupancy,
                         device=args.device)  # fmt: skip
    train_s = time.perf_counter() - t0
    if args.save_state:
        save_checkpoint(args.save_state, {"state": result.state, "bounds": bounds.to_dict(),
                                          "unit_from_world": bounds.unit_from_world,
                                          "occupancy": bounds.occupancy})  # fmt: skip
    t0 = time.perf_counter()
    mesh = extract_mesh(result.model, bounds.unit_from_world, args.resolution,
                        occupancy=bounds.occupancy)  # fmt: skip
    extract_s = time.perf_counter() - t0
    d_world = mean_view_dir(train)
    rot = decompose_similarity(bounds.unit_from_world)[1]
    fixed, _ = vertex_colors(result.model, transform_points(bounds.unit_from_world,
                                                            mesh.vertices_m),
                             "fixed_dir", rot @ d_world)  # fmt: skip
    evals = [EvalView(v.name, v.image, v.mask, v.intrinsics, v.cam_from_world) for v in test]
    scores = {}
    for name, colors in (("opposite_normal", mesh.colors), ("fixed_dir", fixed)):
        scores[name] = evaluate_views(MeshRenderer(mesh.vertices_m, mesh.faces, colors), evals)
    log = result.log
    report = {
        "dataset": f"DTU scan 37, {len(views)} views at {test[0].intrinsics.width}x"
                   f"{test[0].intrinsics.height}, every 8th held out ({len(test)} test, "
                   f"{len(train)} train)",  # fmt: skip
        "preset": args.preset,
        "config": config_dict(cfg),
        "device": str(result.model.variance.device),
        "steps": cfg.steps,
        "train_s": round(train_s, 1),
        "s_per_step": round(train_s / max(cfg.steps, 1), 4),
        "bounds_s": round(bounds_s, 2),
        "extract_s": round(extract_s, 2),
        "final_train_psnr": log[-1]["psnr"] if log else None,
        "mesh": {**mm_world_stats(mesh_stats(mesh)), "resolution": args.resolution},
        "bounds": bounds.to_dict(),
        "heldout": {k: {"masked": v["masked"], "frame": v["frame"], "mask_iou_mean":
                        v["mask_iou_mean"]} for k, v in scores.items()},  # fmt: skip
        "heldout_views": scores["opposite_normal"]["views"],
        "fixed_dir_world": d_world.tolist(),
        "machine": {"cpus": os.cpu_count(), "torch_threads": torch.get_num_threads(),
                    "load_avg_1_5_15": list(os.getloadavg())},  # fmt: skip
        "targets": {"train_s_max": 1200, "masked_psnr_min_db": 20.0, "preset": "default"},
    }
    write_json(args.out, report)
    m = scores["opposite_normal"]["masked"]
    print(f"wrote {args.out}: {cfg.steps} steps in {train_s:.0f} s, held-out masked PSNR "
          f"{m['psnr']:.2f} dB (fixed dir {scores['fixed_dir']['masked']['psnr']:.2f} dB), "
          f"frame PSNR {scores['opposite_normal']['frame']['psnr']:.2f} dB")  # fmt: skip
    return 0


if __name__ == "__main__":
    sys.exit(main())
