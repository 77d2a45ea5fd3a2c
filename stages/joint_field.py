"""Stage `joint_field` (fan-in): one neural field on every registered video's frames.

    python -m stages.joint_field --params params.yaml \\
        --in-frames data/frames --in-sfm data/sfm --in-markers data/markers \\
        --in-masks data/masks --in-register data/register/transforms.json \\
        --in-fields data/fields \\
        --out-field data/joint --out-log data/plots/joint_field.csv \\
        --out-metrics data/metrics/joint_field.json \\
        --out-register data/refined/transforms.json [--work data/work/joint_field]

World = the reference video's board frame (metres, z up): every other video's cameras
are mapped there with the register stage's ``ref_from_video``. The object's region is
the visual hull of all videos' masks (the table clip is off: the flipped video sees
the bottom). Warm start: the reference video's field when its model has the same
shape (``joint_field.warm_start``; the per-video fields normally use a shorter
preset, and then the hull fit of all videos is the start). Training is the per-video
`field` code as is, with the same resumable checkpoints (``--work``) and outputs
(``read_field`` format).

Pose refinement (``pose_refine_lr``, pipeline/field/poses.py): the field also corrects
every other video's registration rigidly while it trains; ``--out-register`` is the
register stage's file with those corrections applied (``ref_from_video``) and recorded
(``refinement``). The stages after this one take their cameras from it.
"""

from __future__ import annotations

import logging
import sys
import time
from pathlib import Path

import numpy as np

from pipeline.field.bounds import object_bounds, other_tables, with_other_tables
from pipeline.field.config import config_dict, resolve_preset
from pipeline.field.train import train_field
from pipeline.geometry import rotation_angle_deg
from pipeline.io.atomic import write_json
from pipeline.io.fanin import load_registered_views, read_registration, reference_frame
from pipeline.io.field import read_field, save_checkpoint
from pipeline.io.stage_inputs import read_stage_json
from pipeline.params import BoundsParams, JointFieldParams, load_params
from stages._common import run_stage, split_paths, stage_parser
from stages.field import (
    CHECKPOINT,
    CHECKPOINT_EVERY,
    bounds_start,
    cache_key,
    open_work,
    write_outputs,
)

STAGE = "joint_field"
INPUTS = ["frames", "sfm", "markers", "masks", "register", "fields"]
OUTPUTS = ["field", "log", "metrics", "register"]
DEFAULT_WORK = Path("data/work/joint_field")
LARGE_CORRECTION = (2.0, 3.0)  # deg, mm: more than registration leaves (it validates to ~1)
log = logging.getLogger(__name__)


def warm_start_state(fields_root: Path, reference: str, cfg_dict: dict) -> tuple[dict, dict] | None:
    """(model state, info) of the reference video's field when its model config equals
    the joint one in every key that shapes the network; None otherwise (logged)."""
    try:
        state, info = read_field(fields_root / reference)
    except Exception as err:  # an unreadable field only costs the warm start
        log.warning("joint_field: no warm start (%s)", err)
        return None
    theirs = state.get("config", {})
    shape_keys = [k for k in theirs if k in cfg_dict and not _is_schedule_key(k)]
    if any(theirs[k] != cfg_dict[k] for k in shape_keys):
        log.info("joint_field: warm start skipped (the reference field %s has another "
                 "model shape, e.g. another preset); starting from the hull of all videos",
                 reference)  # fmt: skip
        return None
    return state["model"], info


def _is_schedule_key(key: str) -> bool:
    """Config keys that only steer training, not the network's shape."""
    shape = {"n_levels", "n_features_per_level", "log2_table_size", "base_resolution",
             "max_resolution", "hidden_dim", "hidden_layers", "geo_feat_dim", "color_hidden_dim",
             "color_hidden_layers", "dir_encoding", "sh_degree"}  # fmt: skip
    return key not in shape


def refined_registration(register: dict, corrections: dict[str, np.ndarray],
                         center_m: np.ndarray) -> dict:  # fmt: skip
    """The register stage's file with ref_from_video' = C ref_from_video per video and
    each correction recorded: its angle and how far it moves the object's centre
    ``center_m`` (identity, 0 deg / 0 mm, when refinement is off)."""
    out = {**register, "videos": {}}
    center = np.append(np.asarray(center_m, float), 1.0)
    for video, rec in register["videos"].items():
        c = corrections.get(video, np.eye(4))
        ref_from_video = c @ np.asarray(rec["ref_from_video"], float).reshape(4, 4)
        out["videos"][video] = {
            **rec, "ref_from_video": ref_from_video.tolist(),
            "refinement": {"rotation_deg": rotation_angle_deg(c[:3, :3]),
                           "center_shift_mm": float(np.linalg.norm((c @ center - center)[:3])
                                                    * 1e3),
                           "correction": c.tolist()},
        }  # fmt: skip
    out["refined_by"] = "joint_field"
    return out


def main(params: dict, inputs: dict[str, Path], outputs: dict[str, Path], video=None) -> None:
    field: JointFieldParams = params["joint_field"]
    bounds_params: BoundsParams = params["bounds"]
    t0 = time.perf_counter()
    reg = read_registration(Path(inputs["register"]))
    roots = {k: Path(inputs[k]) for k in ("frames", "sfm", "markers", "masks")}
    views, counts = load_registered_views(roots, reg)
    scaled, board_frame = reference_frame(roots["markers"], reg)  # no board: no table to end at
    cfg = resolve_preset(field)
    cfg_dict = config_dict(cfg)
    warm = warm_start_state(Path(inputs["fields"]), reg.reference, cfg_dict) if field.warm_start \
        else None  # fmt: skip
    # The object stands on the reference video's table, so it ends there in every video's
    # frames too (bounds.clip_table): unclipped, the joint field closed the HOPE soup
    # can's recessed bottom with a dome 4.5 mm below the table. What the other videos see
    # of the bottom lies on or above it, up to the registration's error. It also ends at
    # every other video's table (registered into this frame): the upright video's masks
    # leave a dome above the can's top (7 mm at the default preset), the flipped video
    # stood it on its rim.
    bounds = object_bounds(  # no clip hull: only the per-video partial meshes are cut
        [v.mask for v in views], [v.intrinsics for v in views],
        np.stack([v.cam_from_world for v in views]),
        bounds_params.model_copy(update={"clip_resolution": 0}), board_frame=board_frame,
        occupancy_resolution=cfg.occupancy_resolution,
        unit_from_world=None if warm is None else np.asarray(warm[1]["unit_from_world"], float),
        other_tables=other_tables(reg.ref_from_video, reg.reference),
    )  # fmt: skip
    work = Path(inputs.get("work") or DEFAULT_WORK)
    start = bounds_start(bounds)
    if warm is not None:  # the reference field's weights: they change with its own inputs
        start.update({f"warm.{k}": t.detach().cpu().numpy() for k, t in warm[0].items()})
    key = cache_key(views, field, bounds_params, start=start)
    resume = open_work(work, key)
    t_train = time.perf_counter()
    result = train_field(
        views, bounds.unit_from_world, field, occupancy_init=bounds.occupancy,
        device=field.device, resume=resume, init_model_state=None if warm is None else warm[0],
        checkpoint_every=CHECKPOINT_EVERY,
        on_checkpoint=lambda state: save_checkpoint(work / CHECKPOINT, state),
    )  # fmt: skip
    times = {"train": time.perf_counter() - t_train}
    save_checkpoint(work / CHECKPOINT, result.state)
    refined = refined_registration(read_stage_json(Path(inputs["register"]), "register"),
                                   result.video_corrections, bounds.center)  # fmt: skip
    moved = {v: r["refinement"] for v, r in refined["videos"].items() if v != reg.reference}
    # The mesh ends at the other videos' tables where the refinement put them, as in the
    # refined registration that the later stages use. Training cut the occupancy at the
    # registration's tables, but in whole cells (3 mm on the demo) kept on their side, so
    # the field is trained past a table moved by a ~0.5 mm correction. Heights, at the
    # registration's tables -> the refined ones: HOPE soup 84.87 -> 83.63 mm (truth 83.55);
    # demo box 110.49 -> 110.30 and 110.26 -> 110.42 (truth 110: the refinement levels its
    # top, tilt 0.4-0.56 -> 0.12 deg, but its shift in z is no better there).
    refined_from = {v: r["ref_from_video"] for v, r in refined["videos"].items()}
    bounds = with_other_tables(bounds, other_tables(refined_from, reg.reference))
    for v, r in moved.items():
        log.info("joint_field: %s registration refined by %.3f deg, object centre moved "
                 "%.3f mm", v, r["rotation_deg"], r["center_shift_mm"])  # fmt: skip
        # unscaled: the shift is in thousandths of an SfM unit, not mm; only the turn is judged
        shift = r["center_shift_mm"] if scaled else 0.0
        if r["rotation_deg"] > LARGE_CORRECTION[0] or shift > LARGE_CORRECTION[1]:
            log.warning("joint_field: the correction of %s is large: its registration was off "
                        "by that much, or the refinement drifted (set joint_field."
                        "pose_refine_lr: 0 to compare)", v)  # fmt: skip
    write_json(outputs["register"], refined)
    times["stage"] = time.perf_counter() - t0
    info = {"reference": reg.reference, "views_per_video": counts, "warm_start": warm is not None}
    refinement = {v: {k: round(r[k], 4) for k in ("rotation_deg", "center_shift_mm")}
                  for v, r in moved.items()}  # fmt: skip
    try:
        write_outputs(outputs, result, bounds, cfg_dict=cfg_dict, field=field, views=views,
                      scaled=scaled, video="joint", key=key, times=times, board_frame=board_frame,
                      extra_info=info,
                      extra_metrics={"refinement": refinement})  # fmt: skip
    except BaseException:  # no partial output: write_outputs removed its own
        Path(outputs["register"]).unlink(missing_ok=True)
        raise


def cli(argv: list[str] | None = None) -> int:
    parser = stage_parser(__doc__.splitlines()[0], INPUTS, OUTPUTS)
    parser.add_argument("--work", type=Path, default=None,
                        help=f"checkpoint cache (default {DEFAULT_WORK})")  # fmt: skip
    args = parser.parse_args(argv)
    ins, outs = split_paths(args)
    ins["work"] = args.work
    if not logging.getLogger().handlers:
        logging.basicConfig(level=logging.INFO, format="%(message)s")
    return run_stage(STAGE, None,
                     lambda: main(load_params(args.params, "joint_field", "bounds"), ins, outs))


if __name__ == "__main__":
    sys.exit(cli())
