"""Stage inputs of a synthetic video with ground-truth cameras and masks (no SfM, no masking).

Runs the real frames stage on a capture's video, then writes what the sfm, marker and
mask stages would: ``cameras.json`` from the ground-truth poses (metres, board frame),
a marker file with ``world_from_sfm`` = identity, and the exact masks in the mask
stage's layout (pipeline/io/masks.py). Used by the field tests and benchmarks.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np

from pipeline.cameras import CameraSet
from pipeline.io.atomic import write_json
from pipeline.io.cameras import known_cameras_for_frames, write_cameras_json
from pipeline.io.capture import GroundTruth
from pipeline.io.masks import write_masks
from pipeline.io.stage_inputs import frame_image_size, read_frames
from pipeline.params import FramesParams
from stages import frames as frames_stage


@dataclass
class Workspace:
    root: Path
    video: str
    inputs: dict[str, Path]  # frames, sfm, marker, masks
    cameras: CameraSet  # of the kept frames, metres, board frame
    source_index: dict[str, int]  # frame name -> video frame index


def build_workspace(
    gt: GroundTruth,
    video: str,
    root: Path,
    max_side_px: int = 640,
    every: int = 1,
    unusable: set[int] | None = None,
) -> Workspace:
    """frames/, sfm/cameras.json, marker.json, masks/ of ``video`` under ``root``.

    ``every``: keep every n-th video frame; ``unusable``: video frame indices whose
    masks are flagged ``usable: false`` (all of them gives the no-usable-mask case).
    """
    root = Path(root)
    vgt = gt.videos[video]
    inputs = {k: root / k for k in ("frames", "sfm", "masks")} | {"marker": root / "marker.json"}
    fp = FramesParams(fps=None, blur_min_ratio=0.0, max_frames=10_000, min_frames=2,
                      max_side_px=max_side_px)  # fmt: skip
    frames_stage.main({"frames": fp}, {"video": vgt.file},
                      {"frames": inputs["frames"], "metrics": root / "frames_metrics.json"},
                      video)  # fmt: skip
    manifest, kept = read_frames(inputs["frames"])
    kept = [f for f in kept if f["source_index"] % every == 0]
    w, h = frame_image_size(inputs["frames"] / "images" / kept[0]["name"])
    cams = known_cameras_for_frames(gt.camera_set(video), kept, (w, h), manifest["scale"])
    write_cameras_json(inputs["sfm"] / "cameras.json", cams)
    write_json(inputs["marker"], {"video": video, "scaled": True, "scale": 1.0,
                                  "world_from_sfm": np.eye(4)})  # fmt: skip
    masks, entries = {}, []
    for f in kept:
        m = vgt.mask(int(f["source_index"])).astype(np.uint8)
        m = cv2.resize(m, (w, h), interpolation=cv2.INTER_NEAREST) > 0  # [h, w]
        masks[f["name"]] = m
        ok = unusable is None or int(f["source_index"]) not in unusable
        # the manifest fields read_masks needs (plus the area, for a reader's eye)
        entries.append({"name": f["name"], "area_px": int(m.sum()), "usable": ok,
                        "flag": None if ok else "test: flagged"})  # fmt: skip
    write_masks(inputs["masks"], masks, {"video": video, "method": "ground_truth",
                                         "frames": entries})  # fmt: skip
    return Workspace(root, video, inputs, cams,
                     {f["name"]: int(f["source_index"]) for f in kept})  # fmt: skip


def fan_in_roots(workspaces: dict[str, Workspace], root: Path,
                 ref_from_video: dict[str, np.ndarray]) -> dict[str, Path]:  # fmt: skip
    """The fan-in stages' input folders (``frames``, ``sfm``, ``masks``, ``markers`` holding
    one entry per video, symlinks to the workspaces) and ``register``: a transforms.json
    with the given ``ref_from_video`` (the first video is the reference)."""
    root = Path(root)
    ins = {k: root / k for k in ("frames", "sfm", "masks", "markers")}
    for d in ins.values():
        d.mkdir(parents=True, exist_ok=True)
    for video, ws in workspaces.items():
        for k in ("frames", "sfm", "masks"):
            (ins[k] / video).symlink_to(ws.inputs[k])
        (ins["markers"] / f"{video}.json").symlink_to(ws.inputs["marker"])
    ref = next(iter(ref_from_video))
    ins["register"] = root / "transforms.json"
    write_json(ins["register"], {"reference": ref, "videos": {
        v: {"ref_from_video": t, "method": "reference" if v == ref else "ground_truth"}
        for v, t in ref_from_video.items()}})  # fmt: skip
    return ins
