"""Automatic registration accuracy and time: upright/flipped pairs with known answers.

    python benchmarks/bench_register.py [--meshes hope_milk,hope_cream_cheese]

Cases: the demo capture's ground truth (its box in both placements, GT cameras and masks)
and, when ../shared/data is present, HOPE scans placed like the demo (upright; flipped
= the demo's flipped rotation, resting on the table) seen by the demo's cameras, masks
ray-cast from the placed mesh. Partial meshes = the placed GT mesh, vertex-coloured (3 mm
triangles). Also a wrong-object case per pair (the rejection's IoU margin). Writes
benchmarks/results/register.json.
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

from pipeline.errors import ReconstructionError  # noqa: E402
from pipeline.geometry import rotation_angle_deg  # noqa: E402
from pipeline.io.atomic import write_json  # noqa: E402
from pipeline.io.capture import load_object, read_ground_truth  # noqa: E402
from pipeline.params import RegisterParams, SynthParams  # noqa: E402
from pipeline.register import VideoSide, ViewSet, register_pair  # noqa: E402
from pipeline.register.synthetic import dense_colored, gt_views  # noqa: E402
from pipeline.register.validate import Silhouettes  # noqa: E402
from pipeline.synth.scene import make_box  # noqa: E402
from tests._shared import shared_data  # noqa: E402

EDGE_M = 0.003


def placed(mesh, world_from_object_demo: np.ndarray) -> np.ndarray:
    """The demo's placement rotation and xy, lifted so the object rests on z = 0."""
    t = world_from_object_demo.copy()
    z = mesh.vertices @ t[:3, :3].T
    t[2, 3] = -z[:, 2].min()
    return t


def rendered_views(gt, video: str, mesh, p: RegisterParams) -> ViewSet:
    """The demo video's cameras (downscaled) with masks ray-cast from ``mesh``."""
    views = gt_views(gt, video, p.n_views, p.render_max_side_px)
    sil = Silhouettes(mesh)
    masks = [sil.render(k, c) for k, c in zip(views.intrinsics, views.cam_from_world, strict=True)]
    return ViewSet(views.intrinsics, views.cam_from_world, masks)


def run_case(name, ref, vid, truth, wrong, p) -> dict:
    t0 = time.perf_counter()
    res = register_pair(ref, vid, p)
    wall = time.perf_counter() - t0
    t = res.best.ref_from_video
    out = {"case": name, "rot_err_deg": rotation_angle_deg(t[:3, :3] @ truth[:3, :3].T),
           "trans_err_mm": 1000 * float(np.linalg.norm(t[:3, 3] - truth[:3, 3])),
           "iou_mean": res.best.iou_mean, "iou_min": res.best.iou_min,
           "color_corr": res.best.color_corr, "scale_ratio": res.scale_ratio,
           "hypothesis": res.best.label, "n_hypotheses": len(res.hypotheses),
           "wall_s": round(wall, 2)}  # fmt: skip
    t0 = time.perf_counter()
    try:
        bad = register_pair(ref, VideoSide(vid.name, wrong, vid.views), p)
        out["wrong_object"] = {"rejected": False, "iou_mean": bad.best.iou_mean}
    except ReconstructionError as err:
        out["wrong_object"] = {"rejected": True, "message": str(err)[:120]}
    out["wrong_object"]["wall_s"] = round(time.perf_counter() - t0, 2)
    print(f"{name}: rot {out['rot_err_deg']:.3f} deg, trans {out['trans_err_mm']:.3f} mm, IoU "
          f"{out['iou_mean']:.3f}, {wall:.1f} s; wrong object rejected: "
          f"{out['wrong_object']['rejected']}", file=sys.stderr)  # fmt: skip
    return out


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--meshes", default="hope_milk,hope_cream_cheese")
    args = ap.parse_args()
    p = RegisterParams()
    gt = read_ground_truth(REPO / "data/capture/ground_truth.json")
    a, b = gt.videos["upright"].world_from_object, gt.videos["flipped"].world_from_object
    wrong_box = make_box((0.09, 0.045, 0.075))
    cases = []
    ref = VideoSide("upright", dense_colored(gt.object_mesh("upright"), EDGE_M),
                    gt_views(gt, "upright", p.n_views, p.render_max_side_px))  # fmt: skip
    vid = VideoSide("flipped", dense_colored(gt.object_mesh("flipped"), EDGE_M),
                    gt_views(gt, "flipped", p.n_views, p.render_max_side_px))  # fmt: skip
    cases.append(run_case("demo box", ref, vid, a @ np.linalg.inv(b),
                          dense_colored(wrong_box.transformed(b), EDGE_M), p))  # fmt: skip
    root = shared_data()
    for name in args.meshes.split(",") if root else []:
        objs = sorted((root / "meshes" / name).glob("*.obj"))
        obj = next((o for o in objs if "col" not in o.stem), None)
        if obj is None:
            continue
        mesh, _ = load_object(SynthParams(object=str(obj), object_scale=0.01, object_up="+y"))
        wa, wb = placed(mesh, a), placed(mesh, b)
        ma, mb = dense_colored(mesh.transformed(wa), EDGE_M), dense_colored(mesh.transformed(wb),
                                                                            EDGE_M)  # fmt: skip
        ref = VideoSide("upright", ma, rendered_views(gt, "upright", ma, p))
        vid = VideoSide("flipped", mb, rendered_views(gt, "flipped", mb, p))
        cases.append(run_case(name, ref, vid, wa @ np.linalg.inv(wb),
                              dense_colored(wrong_box.transformed(b), EDGE_M), p))  # fmt: skip
    out = REPO / "benchmarks/results/register.json"
    write_json(out, {"params": p.model_dump(), "cases": cases,
                     "note": "2-core dev machine, shared with other jobs (timings noisy)"})
    print(f"wrote {out}", file=sys.stderr)


if __name__ == "__main__":
    main()
