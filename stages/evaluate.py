"""Stage `evaluate` (fan-in): rerender scores of the final meshes at drawn frames, + truth.

    python -m stages.evaluate --params params.yaml \\
        --in-textured data/out/textured --in-mesh data/out/mesh.ply \\
        --in-frames data/frames --in-sfm data/sfm --in-markers data/markers \\
        --in-masks data/masks --in-register data/refined/transforms.json \\
        --out-metrics data/eval/metrics.json --out-csv data/eval/frames.csv \\
        --out-images data/eval/side_by_side

Scores the textured decimated mesh (data/out/textured/mesh.obj) and the full
vertex-coloured mesh (data/out/mesh.ply) by the protocol of pipeline/evaluate.py:
``eval.frames`` frames drawn with ``eval.seed`` from every registered video. Writes
metrics.json (pooled MAE / RMSE / PSNR per mesh and pixel set; geometry when a ground
truth exists), frames.csv (one row per drawn frame) and side_by_side/<video>_<frame>.jpg
(per mesh: frame | render | error heat map). All three or none.

Ground truth (``eval.ground_truth``): ``auto`` looks for ``ground_truth.json`` in the
folder of the reference video's file (params ``videos.<reference>.path``), where
`neuralmeshing synth` writes it; a path uses that file; null skips the geometry. DVC does
not track that file: it changes only with the capture, which reruns every stage anyway.
"""

from __future__ import annotations

import csv
import io
import shutil
import sys
import time
from dataclasses import replace
from pathlib import Path

import cv2
import numpy as np
from tqdm import tqdm

from pipeline.errors import InputError
from pipeline.evaluate import (
    Candidate,
    candidates_from_manifest,
    check_mesh_fits_masks,
    extents_error,
    outline_offsets,
    scale_error,
    score_frame,
    score_row,
    select_frames,
    side_by_side,
    summarize_scores,
    surface_metrics,
)
from pipeline.field.views import TrainView
from pipeline.geometry import (
    camera_centers,
    invert_similarity,
    similarity_scale,
    transform_points,
    umeyama,
)
from pipeline.io.atomic import atomic_dir, atomic_file, write_json
from pipeline.io.capture import GroundTruth, read_ground_truth
from pipeline.io.fanin import (
    Registration,
    load_registered_views,
    read_registration,
    reference_frame,
)
from pipeline.io.field import read_ply
from pipeline.io.mesh import read_obj
from pipeline.io.stage_inputs import read_frames, read_stage_json
from pipeline.params import EvalParams, load_params
from pipeline.render.evaluate import EvalView
from pipeline.render.mesh_render import MeshRenderer
from stages._common import run_stage, split_paths, stage_parser

STAGE = "evaluate"
INPUTS = ["textured", "mesh", "frames", "sfm", "markers", "masks", "register"]
OUTPUTS = ["metrics", "csv", "images"]
MESHES = ("textured", "vertex_colors")  # the decimated OBJ, the full mesh.ply


def draw_views(
    cfg: EvalParams, views: list[TrainView], masks_root: Path, videos: list[str]
) -> tuple[list[Candidate], list[TrainView], int]:
    """(drawn candidates, their views, number of candidates) by protocol step 1."""
    cands: list[Candidate] = []
    for video in videos:
        manifest = read_stage_json(masks_root / video / "manifest.json", "mask manifest")
        cands += candidates_from_manifest(video, manifest,
                                          [v.name for v in views if v.video == video])  # fmt: skip
    chosen = select_frames(cands, cfg.frames, cfg.seed, cfg.max_border_frac)
    by_key = {(v.video, v.name): v for v in views}
    return chosen, [by_key[(c.video, c.name)] for c in chosen], len(cands)


def find_ground_truth(cfg: EvalParams, videos: dict, reference: str) -> Path | None:
    if cfg.ground_truth is None:
        return None
    if cfg.ground_truth == "auto":
        vp = videos.get(reference)
        path = None if vp is None else Path(vp.path).parent / "ground_truth.json"
        return path if path is not None and path.is_file() else None
    path = Path(cfg.ground_truth)
    if not path.is_file():
        raise InputError(f"eval.ground_truth {path} not found: give an existing "
                         "ground_truth.json, `auto`, or null")  # fmt: skip
    return path


def gt_camera_centers(
    gt: GroundTruth, reg: Registration, views: list[TrainView], frames_root: Path
) -> dict[str, tuple[np.ndarray, np.ndarray]]:
    """video -> (estimated centres [N, 3] in the reference frame, true centres [N, 3] in
    the reference's GT board frame), for the views of videos the truth knows."""
    w_ref = gt.videos[reg.reference].world_from_object
    out = {}
    for video in reg.videos:
        if video not in gt.videos:
            continue
        vgt = gt.videos[video]
        ref_from_video = w_ref @ np.linalg.inv(vgt.world_from_object)  # the true registration
        row = {int(i): k for k, i in enumerate(vgt.frame_index)}
        source = {f["name"]: int(f["source_index"]) for f in read_frames(frames_root / video)[1]}
        vs = [v for v in views if v.video == video and source.get(v.name) in row]
        if len(vs) < 3:
            continue
        est = camera_centers(np.stack([v.cam_from_world for v in vs]))
        true = vgt.world_from_cam[[row[source[v.name]] for v in vs], :3, 3]
        out[video] = (est, transform_points(ref_from_video, true))
    return out


def geometry(cfg: EvalParams, gt: GroundTruth, reg: Registration, views, frames_root: Path,
             meshes: dict[str, tuple[np.ndarray, np.ndarray]],
             evaluated: list[tuple[str, EvalView, np.ndarray]],
             scaled: bool = True) -> dict:  # fmt: skip
    """Protocol step 5: surface errors per mesh, extents and scale errors, and the masks'
    and the mesh's outlines against the true object's at the ``evaluated`` frames. Not
    ``scaled`` (the reference video's SfM frame and units): the meshes are first brought to
    the truth by the similarity of the reference's camera centres onto the true ones, so
    the figures are the shape's up to that fitted scale (``fitted_similarity``)."""
    if reg.reference not in gt.videos:
        raise InputError(f"ground truth {gt.path} has videos {sorted(gt.videos)}, not the "
                         f"reference {reg.reference!r}: set eval.ground_truth: null")  # fmt: skip
    truth = gt.object_mesh(reg.reference)
    out: dict = {"ground_truth": str(gt.path)}
    centres = gt_camera_centers(gt, reg, views, frames_root)
    gt_from_out = np.eye(4)
    if not scaled:
        if reg.reference not in centres:
            raise InputError(f"too few frames of the reference {reg.reference!r} in the "
                             "truth to fit the unscaled mesh to it: set eval.ground_truth: "
                             "null")  # fmt: skip
        gt_from_out = umeyama(*centres[reg.reference])
        meshes = {k: (transform_points(gt_from_out, v), f) for k, (v, f) in meshes.items()}
        out["fitted_similarity"] = {"gt_from_mesh": gt_from_out.tolist(),
                                    "m_per_unit": similarity_scale(gt_from_out)}
    for name, (v, f) in meshes.items():
        out[name] = surface_metrics(v, f, truth.vertices, truth.triangles, cfg.gt_samples,
                                    cfg.seed, cfg.within_m)  # fmt: skip
    rec_v, rec_f = meshes["vertex_colors"]
    out["extents"] = extents_error(rec_v, truth.vertices, rec_f, truth.triangles)
    truth_out = transform_points(invert_similarity(gt_from_out), truth.vertices)  # cameras' frame
    out["outlines_px"] = outline_offsets(evaluated, MeshRenderer(truth_out, truth.triangles))
    if centres:
        per = {k: scale_error(e, t) for k, (e, t) in centres.items()}
        ref = per.get(reg.reference)
        for e in per.values():  # the registration's relative scale against the truth's
            e["relative_scale_error"] = None if ref is None else float(
                (1.0 + ref["scale_error"]) / (1.0 + e["scale_error"]) - 1.0)
        out["scale"] = {"videos": per}
        if scaled:
            est = np.concatenate([e for e, _ in centres.values()])
            true = np.concatenate([t for _, t in centres.values()])
            out["scale"] |= scale_error(est, true)
    return out


def write_outputs(outputs: dict[str, Path], metrics: dict, rows: list[dict],
                  images: dict[str, bytes]) -> None:  # fmt: skip
    """Images, CSV, metrics: all or none (earlier ones removed when a later one fails)."""
    with atomic_dir(outputs["images"]) as tmp:
        for name, data in images.items():
            (tmp / name).write_bytes(data)
    try:
        buf = io.StringIO()
        writer = csv.DictWriter(buf, fieldnames=list(rows[0]), lineterminator="\n")
        writer.writeheader()
        writer.writerows([{k: "" if x is None else x for k, x in r.items()} for r in rows])
        with atomic_file(outputs["csv"]) as f:
            f.write(buf.getvalue())
        write_json(outputs["metrics"], metrics)
    except BaseException:
        shutil.rmtree(outputs["images"], ignore_errors=True)
        Path(outputs["csv"]).unlink(missing_ok=True)
        raise


def main(params: dict, inputs: dict[str, Path], outputs: dict[str, Path], video=None) -> None:
    cfg: EvalParams = params["eval"]
    t0 = time.perf_counter()
    reg = read_registration(inputs["register"])
    gt_path = find_ground_truth(cfg, params.get("videos", {}), reg.reference)  # fail early
    roots = {k: Path(inputs[k]) for k in ("frames", "sfm", "markers", "masks")}
    views, _ = load_registered_views(roots, reg)
    chosen, drawn, n_cands = draw_views(cfg, views, roots["masks"], reg.videos)
    textured = read_obj(Path(inputs["textured"]) / "mesh.obj")
    verts, faces, colors = read_ply(inputs["mesh"])
    if colors is None:
        raise InputError(f"{inputs['mesh']} has no vertex colours: rerun the mesh stage")
    renderers = {"textured": MeshRenderer.from_textured(textured),
                 "vertex_colors": MeshRenderer(verts, faces, colors)}  # fmt: skip
    scores: dict[str, list] = {k: [] for k in MESHES}
    rows, images, evaluated = [], {}, []
    pairs = list(zip(chosen, drawn, strict=True))
    for i, (c, v) in enumerate(tqdm(pairs, desc="evaluate", unit="frame", disable=None,
                                    file=sys.stderr)):  # fmt: skip
        ev = EvalView(v.name, v.image, v.mask, v.intrinsics, v.cam_from_world)
        per = {k: score_frame(r, ev) for k, r in renderers.items()}
        evaluated.append((c.video, ev, per["vertex_colors"].silhouette))  # the full mesh's
        row = {"index": i, "video": c.video, "frame": c.name, "border_frac": c.border_frac}
        for k in MESHES:
            row |= score_row(k, per[k])
            scores[k].append(replace(per[k], render=None, target=None, silhouette=None))  # sums
        rows.append(row)
        img = side_by_side(v.image, [(k, per[k]) for k in MESHES], cfg.heat_max)
        ok, jpg = cv2.imencode(".jpg", img, [cv2.IMWRITE_JPEG_QUALITY, cfg.jpeg_quality])
        if not ok:
            raise InputError(f"could not encode the side-by-side image of {c.video}/{c.name}")
        images[f"{c.video}_{Path(c.name).stem}.jpg"] = jpg.tobytes()
    metrics: dict = {
        "protocol": {"frames": len(chosen), "frames_param": cfg.frames, "seed": cfg.seed,
                     "candidates": n_cands, "max_border_frac": cfg.max_border_frac,
                     "background_rgb": [0.0, 0.0, 0.0], "doc": "pipeline/evaluate.py"},
        **{k: summarize_scores(scores[k]) for k in MESHES},
        "faces": {"textured": len(textured.triangles), "vertex_colors": len(faces)},
    }  # fmt: skip
    if gt_path is not None:
        meshes = {"textured": (textured.vertices, textured.triangles),
                  "vertex_colors": (verts, faces)}  # fmt: skip
        scaled = reference_frame(roots["markers"], reg)[0]  # else: SfM units, fit to the truth
        metrics["geometry"] = geometry(cfg, read_ground_truth(gt_path), reg, views,
                                       roots["frames"], meshes, evaluated, scaled)  # fmt: skip
    ious: dict[str, list[float]] = {}
    for c, score in zip(chosen, scores["vertex_colors"], strict=True):
        if score.mask_iou is not None:
            ious.setdefault(c.video, []).append(score.mask_iou)
    check_mesh_fits_masks(ious)  # before any output
    metrics["stage_s"] = round(time.perf_counter() - t0, 3)
    write_outputs(outputs, metrics, rows, images)
    t, g = metrics["textured"]["masked"], metrics.get("geometry")
    extra = f", Chamfer {g['vertex_colors']['chamfer_mm']:.3f} mm" if g else ""
    print(f"evaluate: {len(chosen)} frames, textured PSNR {t['psnr']:.2f} dB (masked), "
          f"vertex colours {metrics['vertex_colors']['masked']['psnr']:.2f} dB{extra}",
          file=sys.stderr)  # fmt: skip


def cli(argv: list[str] | None = None) -> int:
    parser = stage_parser(__doc__.splitlines()[0], INPUTS, OUTPUTS)
    args = parser.parse_args(argv)
    ins, outs = split_paths(args)
    return run_stage(STAGE, None,
                     lambda: main(load_params(args.params, "eval", "videos"), ins, outs))


if __name__ == "__main__":
    sys.exit(cli())
