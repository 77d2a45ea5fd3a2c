"""Stage `field` (per video): train the neural SDF on the masked frames, metric board frame.

    python -m stages.field --params params.yaml --video upright \\
        --in-frames data/frames/upright --in-sfm data/sfm/upright \\
        --in-marker data/markers/upright.json --in-masks data/masks/upright \\
        --out-field data/fields/upright --out-log data/plots/field/upright.csv \\
        --out-metrics data/metrics/field/upright.json [--work data/work/field/upright]

Frames used: kept, registered, with a usable mask. Cameras go to the board frame in
metres with the marker's ``world_from_sfm`` (SfM units when the video is unscaled).
The object's region (visual hull -> unit sphere, occupancy init) comes from
pipeline/field/bounds.py. Training checkpoints every ``--checkpoint-every`` steps or
``CHECKPOINT_EVERY_S`` seconds, whichever comes first, into ``--work`` (outside DVC's
outputs), keyed by a hash of everything the result depends on, so a killed ``dvc
repro`` continues where it stopped (saying so) and ends with the same weights as an
uninterrupted run; the metrics count this run's steps (``steps_run``,
``resumed_from_step``). Writes ``<out-field>/{model.pt, field.json}``,
the training log CSV (``dvc plots``) and the metrics JSON, all or nothing.
"""

from __future__ import annotations

import csv
import hashlib
import io
import json
import logging
import shutil
import sys
import time
from collections.abc import Callable
from pathlib import Path

import numpy as np
import torch

from pipeline.field.bounds import ObjectBounds, object_bounds
from pipeline.field.config import config_dict, resolve_preset
from pipeline.field.progress import CHECKPOINT_EVERY_S
from pipeline.field.train import train_field
from pipeline.field.views import TrainView
from pipeline.io.atomic import atomic_file, write_json
from pipeline.io.field import hull_state, load_checkpoint, save_checkpoint, write_field
from pipeline.io.views import load_views, read_board_frame
from pipeline.params import BoundsParams, FieldParams, load_params
from stages._common import run_stage, split_paths, stage_parser

STAGE = "field"
INPUTS = ["frames", "sfm", "marker", "masks"]
OUTPUTS = ["field", "log", "metrics"]
DEFAULT_WORK = Path("data/work/field")
CHECKPOINT = "checkpoint.pt"
KEY_FILE = "key.json"
CHECKPOINT_EVERY = 200
CACHE_VERSION = 1  # bump when the meaning of a checkpoint changes
FIELD_CODE = Path(__file__).resolve().parents[1] / "pipeline" / "field"
log = logging.getLogger(__name__)


def code_fingerprint(root: Path | None = None) -> str:
    """Hash of the training code's sources (``FIELD_CODE``): a checkpoint from another
    version of the field code (an upgrade, a fix) must not be resumed as this one's."""
    h = hashlib.sha256()
    for path in sorted((root or FIELD_CODE).glob("*.py")):
        h.update(path.name.encode())
        h.update(path.read_bytes())
    return h.hexdigest()[:16]


def cache_key(views: list[TrainView], field: FieldParams, bounds: BoundsParams,
              start: dict[str, np.ndarray] | None = None) -> str:  # fmt: skip
    """Hash of everything a checkpoint depends on: pixels, masks, cameras, params, code
    and the arrays training starts from (``start``: the unit sphere, the occupancy, a
    warm-start state), which the joint field derives from more than its own inputs."""
    h = hashlib.sha256()
    meta = {
        "version": CACHE_VERSION,
        "torch": torch.__version__,
        "code": code_fingerprint(),
        "field": field.model_dump(mode="json"),
        "bounds": bounds.model_dump(mode="json"),
    }
    h.update(json.dumps(meta, sort_keys=True).encode())
    for v in views:
        h.update(v.name.encode())
        h.update(np.ascontiguousarray(v.image).tobytes())
        h.update(np.packbits(v.mask).tobytes())
        h.update(json.dumps(v.intrinsics.to_dict(), sort_keys=True).encode())
        h.update(np.round(np.asarray(v.cam_from_world, float), 12).tobytes())
    for name, arr in sorted((start or {}).items()):
        a = np.ascontiguousarray(arr)
        h.update(f"{name}:{a.dtype}:{a.shape}".encode())
        h.update(np.round(a, 12).tobytes() if a.dtype.kind == "f" else a.tobytes())
    return h.hexdigest()[:20]


def bounds_start(bounds: ObjectBounds) -> dict[str, np.ndarray]:
    """What training starts from in ``bounds``, for ``cache_key``."""
    start = {"unit_from_world": np.asarray(bounds.unit_from_world, float)}
    if bounds.occupancy is not None:
        start["occupancy"] = np.asarray(bounds.occupancy, bool)
    if bounds.keep_plane_unit is not None:
        start["keep_plane_unit"] = np.asarray(bounds.keep_plane_unit, float)
    return start


def open_work(work: Path, key: str) -> dict | None:
    """The checkpoint to resume from when ``work`` holds one for this key (else clear it)."""
    key_file = work / KEY_FILE
    if key_file.is_file():
        try:
            same = json.loads(key_file.read_text()).get("key") == key
        except (json.JSONDecodeError, OSError):
            same = False
        if same:
            return load_checkpoint(work / CHECKPOINT)
    if work.exists():
        shutil.rmtree(work)
    work.mkdir(parents=True)
    write_json(key_file, {"key": key})
    return None


def log_csv(rows: list[dict]) -> str:
    """The training log as CSV: step first, then the other numeric columns."""
    keys = ["step", "loss", "psnr", "s_per_step"]
    extra = sorted({k for r in rows for k, v in r.items()
                    if k not in keys and isinstance(v, (int, float))})  # fmt: skip
    buf = io.StringIO()
    w = csv.DictWriter(buf, fieldnames=keys + extra, extrasaction="ignore", lineterminator="\n")
    w.writeheader()
    for r in rows:
        w.writerow({k: r.get(k, "") for k in keys + extra})
    return buf.getvalue()


def _final(rows: list[dict], key: str, n: int = 5) -> float | None:
    vals = [float(r[key]) for r in rows[-n:] if isinstance(r.get(key), (int, float))]
    return float(np.mean(vals)) if vals else None


def main(
    params: dict,
    inputs: dict[str, Path],
    outputs: dict[str, Path],
    video: str,
    *,
    checkpoint_every: int = CHECKPOINT_EVERY,
    checkpoint_every_s: float = CHECKPOINT_EVERY_S,
    after_checkpoint: Callable[[dict], None] | None = None,
) -> None:
    """``after_checkpoint`` runs after each checkpoint is on disk (tests simulate kills)."""
    field, bounds_params = params["field"], params["bounds"]
    t0 = time.perf_counter()
    views, cams, scaled = load_views(Path(inputs["frames"]), Path(inputs["sfm"]),
                                     Path(inputs["marker"]), Path(inputs["masks"]))  # fmt: skip
    for v in views:
        v.video = video
    board_frame = read_board_frame(Path(inputs["marker"]))  # metric cameras: their own axes
    cfg = resolve_preset(field)
    bounds = object_bounds([v.mask for v in views], cams.intrinsics, cams.cam_from_world,
                           bounds_params, board_frame=board_frame,
                           occupancy_resolution=cfg.occupancy_resolution)  # fmt: skip
    work = Path(inputs.get("work") or DEFAULT_WORK / video)
    key = cache_key(views, field, bounds_params, start=bounds_start(bounds))
    resume = open_work(work, key)

    def on_checkpoint(state: dict) -> None:
        save_checkpoint(work / CHECKPOINT, state)
        if after_checkpoint is not None:
            after_checkpoint(state)

    t_train = time.perf_counter()
    result = train_field(
        views, bounds.unit_from_world, field, occupancy_init=bounds.occupancy,
        device=field.device, resume=resume, checkpoint_every=checkpoint_every,
        checkpoint_every_s=checkpoint_every_s, on_checkpoint=on_checkpoint,
    )  # fmt: skip
    train_s = time.perf_counter() - t_train
    save_checkpoint(work / CHECKPOINT, result.state)  # a rerun of a finished run is instant
    write_outputs(outputs, result, bounds, cfg_dict=config_dict(cfg), field=field, views=views,
                  scaled=scaled, video=video, key=key,
                  times={"train": train_s, "stage": time.perf_counter() - t0},
                  board_frame=board_frame)  # fmt: skip


def write_outputs(outputs, result, bounds: ObjectBounds, *, cfg_dict, field: FieldParams,
                  views, scaled, video, key, times, board_frame: bool,
                  extra_info: dict | None = None,
                  extra_metrics: dict | None = None) -> None:  # fmt: skip
    rows = result.log
    steps = int(rows[-1]["step"]) if rows else int(cfg_dict["steps"])
    s_per_step = None if result.s_per_step is None else round(result.s_per_step, 5)
    final = {"loss": _final(rows, "loss"), "psnr": _final(rows, "psnr"),
             "s_per_step": s_per_step}  # this process's steps only (not the resumed ones)
    info = {
        "video": video,
        "unit_from_world": np.asarray(result.unit_from_world).tolist(),
        "units": "m" if scaled else "sfm",
        "board_frame": board_frame,
        "preset": field.preset,
        "config": cfg_dict,
        "frames": [v.name for v in views],
        "steps": steps,
        "final": final,
        "bounds": bounds.to_dict(),
        "cache_key": key,
        **(extra_info or {}),
    }
    state = {
        "config": result.model.config_dict(),
        "model": {k: v.detach().cpu() for k, v in result.model.state_dict().items()},
        "unit_from_world": np.asarray(result.unit_from_world),
        "occupancy": bounds.occupancy,
        "keep_plane_unit": bounds.keep_plane_unit,
        **hull_state(bounds.hull_unit),
    }
    metrics = {
        "video": video, "n_views": len(views), "steps": steps, **final,
        "train_s": round(times["train"], 2), "stage_s": round(times["stage"], 2),
        "resumed": result.resumed_from_step is not None,
        "resumed_from_step": result.resumed_from_step, "steps_run": result.steps_run,
        "units": "m" if scaled else "sfm", "radius": bounds.radius,
        "hull_extents": [float(e) for e in bounds.hull_hi - bounds.hull_lo],
        **(extra_metrics or {}),
    }  # fmt: skip
    out_field, out_log = Path(outputs["field"]), Path(outputs["log"])
    write_field(out_field, state, info)
    try:
        with atomic_file(out_log) as f:
            f.write(log_csv(rows))
        write_json(outputs["metrics"], metrics)
    except BaseException:
        shutil.rmtree(out_field, ignore_errors=True)
        out_log.unlink(missing_ok=True)
        raise
    psnr = "n/a" if final["psnr"] is None else f"{final['psnr']:.2f} dB"
    resumed = ("" if result.resumed_from_step is None
               else f" (resumed from step {result.resumed_from_step} of {steps})")
    print(f"field[{video}]: {len(views)} views, {result.steps_run} steps{resumed} in "
          f"{times['train']:.0f} s, training PSNR {psnr}", file=sys.stderr)  # fmt: skip


def cli(argv: list[str] | None = None) -> int:
    parser = stage_parser(__doc__.splitlines()[0], INPUTS, OUTPUTS)
    parser.add_argument("--work", type=Path, default=None,
                        help=f"checkpoint cache (default {DEFAULT_WORK}/<video>)")  # fmt: skip
    parser.add_argument("--checkpoint-every", type=int, default=CHECKPOINT_EVERY)
    args = parser.parse_args(argv)
    if not args.video:
        parser.error("--video is required")
    ins, outs = split_paths(args)
    ins["work"] = args.work
    if not logging.getLogger().handlers:
        logging.basicConfig(level=logging.INFO, format="%(message)s")

    def go() -> None:
        main(load_params(args.params, "field", "bounds"), ins, outs, args.video,
             checkpoint_every=args.checkpoint_every)  # fmt: skip

    return run_stage(STAGE, args.video, go)


if __name__ == "__main__":
    sys.exit(cli())
