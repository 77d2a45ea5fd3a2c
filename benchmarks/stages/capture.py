"""Benchmark stage `capture` (per object): synthetic capture + ground-truth stage inputs.

    python -m benchmarks.stages.capture --params benchmarks/params.yaml --object NAME \\
        --in-source benchmarks/data/NAME/source.json --out-capture benchmarks/data/NAME/capture

Renders the object upright and flipped (pipeline/synth, the object's seed), runs the
real frames stage on each video, and writes what the sfm, marker, mask and register
stages would, from the ground truth: ``sfm/<v>/cameras.json`` (GT poses, metres, board
frame), ``markers/<v>.json`` (identity, scaled), ``masks/<v>`` (exact masks, with the
mask stage's ``border_frac``) and ``register.json`` (GT ``ref_from_video``). So the table
measures mesh extraction alone: no SfM, masking or registration error enters. Layout::

    synth/     write_capture output (videos, masks, object/, ground_truth.json)
    frames/ sfm/ masks/  one folder per video;  markers/<v>.json;  register.json

A mesh the locate stage found absent from the shared data folder: ``skipped.json`` with
the reason.
"""

from __future__ import annotations

import sys
from pathlib import Path

import cv2
import numpy as np

from benchmarks.stages._bench import VIDEOS, cli, write_skip
from benchmarks.stages.locate import resolve_source
from pipeline.errors import InputError
from pipeline.io.atomic import atomic_dir, read_json, write_json
from pipeline.io.cameras import known_cameras_for_frames, write_cameras_json
from pipeline.io.capture import GroundTruth, read_ground_truth, write_capture
from pipeline.io.masks import write_masks
from pipeline.io.stage_inputs import frame_image_size, read_frames
from pipeline.mask.quality import mask_stats
from pipeline.params import FramesParams, MarkerParams
from stages import frames as frames_stage

INPUTS = ["source"]
OUTPUTS = ["capture"]


def video_inputs(gt: GroundTruth, video: str, root: Path, max_side_px: int) -> None:
    """frames/, sfm/, markers/, masks/ of one video from its ground truth."""
    vgt = gt.videos[video]
    fp = FramesParams(fps=None, blur_min_ratio=0.0, max_frames=100_000, min_frames=2,
                      max_side_px=max_side_px)  # fmt: skip
    frames = root / "frames" / video
    frames_stage.main({"frames": fp}, {"video": vgt.file},
                      {"frames": frames, "metrics": root / "frames_metrics" / f"{video}.json"},
                      video)  # fmt: skip
    manifest, kept = read_frames(frames)
    # the frames stage records the video's path, here inside a random temporary folder:
    # name it relative to the capture, so the same capture gives the same bytes (DVC hash)
    write_json(frames / "manifest.json", {**manifest, "source": f"synth/{video}.mp4"})
    w, h = frame_image_size(frames / "images" / kept[0]["name"])
    cams = known_cameras_for_frames(gt.camera_set(video), kept, (w, h), manifest["scale"])
    write_cameras_json(root / "sfm" / video / "cameras.json", cams)
    write_json(
        root / "markers" / f"{video}.json",
        {"video": video, "scaled": True, "scale": 1.0, "world_from_sfm": np.eye(4)},
    )
    masks, entries = {}, []
    for f in kept:
        m = vgt.mask(int(f["source_index"])).astype(np.uint8)
        m = cv2.resize(m, (w, h), interpolation=cv2.INTER_NEAREST) > 0  # [h, w]
        masks[f["name"]] = m
        s = mask_stats(m)
        entries.append({"name": f["name"], "area_px": s["area_px"], "usable": s["area_px"] > 0,
                        "border_frac": round(s["border_frac"], 4)})  # fmt: skip
    write_masks(
        root / "masks" / video, masks, {"video": video, "method": "ground_truth", "frames": entries}
    )


def main(params: dict, inputs: dict[str, Path], outputs: dict[str, Path]) -> None:
    bench, name = params["bench"], params["object"]
    obj = bench.objects[name]
    located = read_json(inputs["source"])
    if not located["available"]:
        write_skip(outputs["capture"], located["reason"])
        print(f"capture[{name}]: skipped ({located['reason']})", file=sys.stderr)
        return
    path, reason = resolve_source(obj)
    if path is None and not obj.source.startswith("procedural:"):
        raise InputError(f"{obj.source} vanished since the locate stage: {reason}")
    source = obj.source if path is None else str(path)
    cap = bench.settings.capture
    with atomic_dir(outputs["capture"]) as tmp:
        gt_path = write_capture(cap.synth(obj, source), MarkerParams().board, tmp / "synth",
                                video_ids=list(VIDEOS), progress=False)  # fmt: skip
        gt = read_ground_truth(gt_path)
        for video in VIDEOS:
            video_inputs(gt, video, tmp, max(cap.width_px, cap.height_px))
        w_ref = gt.videos[VIDEOS[0]].world_from_object
        write_json(tmp / "register.json", {"reference": VIDEOS[0], "videos": {
            v: {"ref_from_video": w_ref @ np.linalg.inv(gt.videos[v].world_from_object),
                "method": "reference" if v == VIDEOS[0] else "ground_truth"}
            for v in VIDEOS}})  # fmt: skip
        write_json(tmp / "scale.json", {"reference": VIDEOS[0], "fused_rel_sigma": 0.0})
    print(f"capture[{name}]: {cap.width_px}x{cap.height_px}, {len(VIDEOS)} videos", file=sys.stderr)


if __name__ == "__main__":
    sys.exit(cli("capture", __doc__, INPUTS, OUTPUTS, main))
