"""Stage `register` (fan-in): every video's partial mesh onto the reference video's.

    python -m stages.register --params params.yaml --in-partial data/partial \\
        --in-masks data/masks --in-frames data/frames --in-sfm data/sfm \\
        --in-markers data/markers --in-scale data/fused/scale.json \\
        --out-register data/register/transforms.json --out-metrics data/metrics/register.json

Automatic by default (FPFH + RANSAC hypotheses, ICP, silhouette-IoU validation: see
pipeline/register/pair.py); a video with point pairs in ``register.points`` starts from
them instead. A registration that fails validation, or whose relative scale disagrees
past ``register.max_scale_disagreement``, is an error naming the video; nothing is written.
One video: nothing to register (the identity; a partial capture of one placement). Videos
without a metric scale (no board): each other video's relative scale is measured with its
registration (pipeline/register/unscaled.py); ``ref_from_video`` is then a similarity into
the reference video's SfM units, with ``scale`` and ``scale_sigma``.
"""

from __future__ import annotations

import math
import sys
from pathlib import Path

import cv2
import numpy as np

from pipeline.errors import InputError, ReconstructionError
from pipeline.io.atomic import write_json
from pipeline.io.field import read_ply
from pipeline.io.masks import read_masks
from pipeline.io.stage_inputs import read_frames, read_stage_json
from pipeline.io.views import read_board_cameras
from pipeline.params import RegisterParams, load_params
from pipeline.register import PairResult, PartialMesh, VideoSide, ViewSet, register_pair
from pipeline.register.unscaled import UnscaledResult, register_unscaled, sfm_transform
from pipeline.scale import combined_rel_sigma, video_scale
from stages._common import run_stage, split_paths, stage_parser

STAGE = "register"
INPUTS = ["partial", "masks", "frames", "sfm", "markers", "scale"]
OUTPUTS = ["register", "metrics"]


def load_side(inputs: dict[str, Path], video: str, p: RegisterParams, metric: bool = True,
              board: bool = True) -> VideoSide:  # fmt: skip
    """A video's partial mesh and a few validation views (metric board frame; SfM frame and
    units where not ``metric``; ``board``: its world is a board frame, from scale.json)."""
    verts, faces, colors = read_ply(Path(inputs["partial"]) / f"{video}.ply")
    cams, scaled = read_board_cameras(Path(inputs["sfm"]) / video,
                                      Path(inputs["markers"]) / f"{video}.json")  # fmt: skip
    if scaled != metric:
        raise InputError(f"video {video!r} is {'not ' * (not scaled)}metric unlike the "
                         "reference (marker stage): rerun the scale stage, which names the "
                         "problem", video=video)  # fmt: skip
    _, kept = read_frames(Path(inputs["frames"]) / video)
    _, masks = read_masks(Path(inputs["masks"]) / video)
    names = [f["name"] for f in kept if f["name"] in cams.names and f["name"] in masks]
    if len(names) < 2:
        raise InputError(f"video {video!r}: only {len(names)} frames have a camera and a usable "
                         "mask: registration cannot be validated", video=video)  # fmt: skip
    cams = cams.subset(names)
    intrinsics = [cams.intrinsics_of(i) for i in range(len(names))]
    views = ViewSet.build(intrinsics, cams.cam_from_world, [masks[n] for n in names], p.n_views,
                          p.render_max_side_px, board_frame=board)  # fmt: skip
    photo = feats = None
    if p.photo_max_side_px > 0 or p.feature_views > 0:
        images = [read_grey(Path(inputs["frames"]) / video / "images" / n) for n in names]
        usable = [masks[n] for n in names]
        if p.photo_max_side_px > 0:
            photo = ViewSet.build(intrinsics, cams.cam_from_world, usable, p.n_views,
                                  p.photo_max_side_px, images=images)  # fmt: skip
        if p.feature_views > 0:
            feats = ViewSet.build(intrinsics, cams.cam_from_world, usable, p.feature_views,
                                  p.feature_max_side_px, images=images)  # fmt: skip
    return VideoSide(video, PartialMesh(verts, faces, colors), views, photo, feats)


def read_grey(path: Path) -> np.ndarray:
    image = cv2.imread(str(path), cv2.IMREAD_GRAYSCALE)
    if image is None:
        raise InputError(f"cannot read frame {path}: rerun the frames stage")
    return image


def entry(result: PairResult, sigma: float, p: RegisterParams,
          unscaled: UnscaledResult | None = None) -> dict:  # fmt: skip
    """transforms.json's record of one registered video; scale checks (error / warning).
    ``unscaled``: its relative scale is what was measured, so there is nothing to check."""
    best, video = result.best, result.video
    off = abs(result.scale_ratio - 1.0)
    warnings = list(result.warnings)
    # the ratio of two reconstructions' sizes is only as exact as they are: the markers'
    # sigma alone flagged every correct box capture (0.981-0.994 at 3 x 0.09 %)
    check = math.hypot(sigma, p.scale_sigma_floor)
    if unscaled is None and off > p.max_scale_disagreement:
        raise ReconstructionError(
            f"video {video!r}: after registration its mesh is {result.scale_ratio:.4f} x the "
            f"reference's size (markers' sigma {100 * sigma:.3f} %, limit "
            f"register.max_scale_disagreement {p.max_scale_disagreement}): one of the boards "
            "was measured wrong (check marker.board.square_m, the printout's scale) or the "
            "registration is wrong", video=video)  # fmt: skip
    if unscaled is None and check > 0 and off > 3 * check:
        warnings.append(f"scale ratio {result.scale_ratio:.5f} is {off / check:.1f} sigma from 1 "
                        f"(sigma {100 * check:.2f} %: the markers' {100 * sigma:.3f} % and "
                        f"register.scale_sigma_floor {p.scale_sigma_floor})")  # fmt: skip
    rec = {
        "ref_from_video": np.asarray(best.ref_from_video).tolist(),
        "method": result.method, "hypothesis": best.label,
        "iou_mean": best.iou_mean, "iou_min": best.iou_min,
        "iou_ref_in_video": best.iou_ref_in_video, "iou_video_in_ref": best.iou_video_in_ref,
        "color_corr": best.color_corr, "photo_corr": best.photo_corr,
        "feature_places": best.feature_places, "fitness": best.fitness,
        "inlier_rmse_m": best.inlier_rmse_m, "scale_ratio": result.scale_ratio,
        "scale_ratio_sigma": sigma, "scale_check_sigma": check, "points_rms_m": result.points_rms_m,
        "scale": 1.0, "scale_sigma": sigma,
        "warnings": warnings, "wall_s": round(result.wall_s, 2), "ray_fit": result.ray_fit,
        "hypotheses": [h.to_dict() for h in result.hypotheses],
    }  # fmt: skip
    return rec if unscaled is None else rec | unscaled_fields(unscaled)


def unscaled_fields(u: UnscaledResult) -> dict:
    """An unscaled video's transforms in the SfM frames, its relative scale and rounds; the
    ``*_m`` scores stay in the nominal metres the search ran in."""
    n_ref, n_vid = u.nominal_m_per_sfm.values()
    hyps = [h.to_dict() | {"ref_from_video": sfm_transform(h.ref_from_video, n_ref,
                                                           n_vid).tolist()}
            for h in u.result.hypotheses]  # fmt: skip
    return {"ref_from_video": u.ref_from_video.tolist(), "scale": u.scale,
            "scale_sigma": u.scale_sigma, "scale_ratio_sigma": None, "scale_check_sigma": None,
            "units": "sfm", "nominal_m_per_sfm": u.nominal_m_per_sfm, "scale_rounds": u.rounds,
            "wall_s": round(sum(r["wall_s"] for r in u.rounds), 2), "hypotheses": hyps}


def _ray_note(fit: dict | None) -> str:
    if not fit:
        return ""
    how = "moved" if fit["kept"] else "not kept: would move"
    return (f", rays of {fit['n_pairs']} matches {fit['median_px_before']} -> "
            f"{fit['median_px']} px ({how} {fit['moved_deg']} deg, {fit['moved_mm']} mm)")


def reference_entry() -> dict:
    return {"ref_from_video": np.eye(4).tolist(), "method": "reference", "hypothesis": None,
            "iou_mean": None, "iou_min": None, "fitness": None, "inlier_rmse_m": None,
            "scale_ratio": 1.0, "scale_ratio_sigma": 0.0, "scale_check_sigma": 0.0,
            "scale": 1.0, "scale_sigma": 0.0, "warnings": [],
            "hypotheses": []}  # fmt: skip


def main(params: dict, inputs: dict[str, Path], outputs: dict[str, Path], video=None) -> None:
    p: RegisterParams = params["register"]
    fused = read_stage_json(Path(inputs["scale"]), "fused scale")
    ref, order = fused["reference"], list(fused["videos"])
    unknown = sorted(set(p.points) - set(order) - {ref})
    if unknown:
        raise InputError(f"register.points names unknown video(s) {', '.join(unknown)} "
                         f"(videos: {', '.join(order)})")  # fmt: skip
    scales = {v: video_scale(v, d) for v, d in fused["videos"].items()}
    videos = {ref: reference_entry()}
    if len(order) == 1:  # one placement: nothing to register, a partial capture
        print(f"register: one video ({ref}): nothing to register", file=sys.stderr)
        write_outputs(outputs, {"reference": ref, "videos": videos, "single_video": True})
        return
    metric = scales[ref].scaled  # else every video is in its own SfM units (the scale stage)
    if not scales[ref].board_frame:  # metric cameras or none: no table at z = 0 to rest on or cut
        p = p.model_copy(update={"table_contact": False, "table_cut_m": -math.inf})
    ref_side = load_side(inputs, ref, p, metric, scales[ref].board_frame)
    for vid in order:
        if vid == ref:
            continue
        pairs = [(np.array(q.ref), np.array(q.video)) for q in p.points.get(vid, [])]
        side = load_side(inputs, vid, p, metric, scales[vid].board_frame)
        if metric:
            result = register_pair(ref_side, side, p, pairs or None)
            videos[vid] = entry(result, combined_rel_sigma(scales[ref], scales[vid]), p)
        else:
            u = register_unscaled(ref_side, side, p, pairs or None)
            videos[vid] = entry(u.result, 0.0, p, u)
        e = videos[vid]
        rel = "" if metric else (f", relative scale {e['scale']:.5f} +- "
                                 f"{100 * e['scale_sigma']:.2f} % in {len(e['scale_rounds'])} "
                                 "rounds")  # fmt: skip
        print(f"register[{vid}]: {e['method']} ({e['hypothesis']}), IoU {e['iou_mean']:.3f} "
              f"(min {e['iou_min']:.3f}), colour {e['color_corr']}, SIFT places "
              f"{e['feature_places']}{_ray_note(e['ray_fit'])}, scale ratio "
              f"{e['scale_ratio']:.5f}{rel}, {len(e['hypotheses'])} hypotheses, {e['wall_s']} s"
              + "".join(f"\n  warning: {w}" for w in e["warnings"]), file=sys.stderr)
    write_outputs(outputs, {"reference": ref, "videos": videos})


def metrics_of(data: dict) -> dict:
    keys = ("iou_mean", "iou_min", "color_corr", "fitness", "inlier_rmse_m", "scale_ratio",
            "scale_ratio_sigma", "scale", "scale_sigma")  # fmt: skip
    return {"reference": data["reference"],
            "videos": {v: {k: e.get(k) for k in keys} | {"method": e["method"],
                                                          "warnings": len(e["warnings"])}
                       for v, e in data["videos"].items()}}  # fmt: skip


def write_outputs(outputs: dict[str, Path], data: dict) -> None:
    """Both files or neither (everything is computed before either is written)."""
    metrics = metrics_of(data)
    write_json(outputs["register"], data)
    try:
        write_json(outputs["metrics"], metrics)
    except BaseException:
        Path(outputs["register"]).unlink(missing_ok=True)
        raise


def cli(argv: list[str] | None = None) -> int:
    parser = stage_parser(__doc__.splitlines()[0], INPUTS, OUTPUTS)
    args = parser.parse_args(argv)
    ins, outs = split_paths(args)

    def go() -> None:
        main(load_params(args.params, "register"), ins, outs)

    return run_stage(STAGE, None, go)


if __name__ == "__main__":
    sys.exit(cli())
