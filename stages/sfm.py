"""Stage ``sfm`` (per video): cameras of the video's frames, by SfM or from a known-cameras file.

    python -m stages.sfm --params params.yaml --video upright --in-frames data/frames/upright \\
        --out-sfm data/sfm/upright --out-metrics data/metrics/sfm/upright.json \\
        [--work data/work/sfm/upright]

Writes ``<out-sfm>/cameras.json`` (our schema, what later stages read),
``<out-sfm>/transforms.json`` (nerfstudio / instant-ngp, images referenced
relative to it) and ``<out-sfm>/colmap/`` (binary COLMAP model; without points
for known cameras), plus the metrics JSON. ``--work`` keeps the pycolmap
database between runs (outside the DVC outputs) so a rerun skips extraction
and matching when nothing changed.
"""

from __future__ import annotations

import logging
import os
import sys
import time
from pathlib import Path

from pipeline.cameras import CameraSet
from pipeline.errors import ParamsError
from pipeline.io.atomic import atomic_dir, write_json
from pipeline.io.cameras import (
    known_cameras_for_frames,
    read_known_cameras,
    write_cameras_json,
    write_colmap_model,
    write_transforms_json,
)
from pipeline.io.stage_inputs import frame_image_size, read_frames
from pipeline.params import load_params
from pipeline.sfm import check_registration, registration_ratio, run_sfm
from stages._common import run_stage, split_paths, stage_parser

INPUTS = ["frames"]
OUTPUTS = ["sfm", "metrics"]

STAGE = "sfm"
DEFAULT_WORK = Path("data/work/sfm")
log = logging.getLogger(__name__)


def known_cameras(cameras_path: Path, frames_dir: Path, manifest: dict, kept: list[dict]):
    """-> (CameraSet for our frames, metrics) from a known-cameras file."""
    t0 = time.perf_counter()
    scale = float(manifest.get("scale", 1.0))
    w, h = frame_image_size(Path(frames_dir) / "images" / kept[0]["name"])
    known = read_known_cameras(cameras_path, (round(w / scale), round(h / scale)))
    cams = known_cameras_for_frames(known, kept, (w, h), scale)
    metrics = {
        "source": cams.source,
        "n_known_cameras": len(known),
        "n_frames": len(kept),
        "n_registered": len(cams),
        "registered_ratio": registration_ratio(cams),
        "unregistered": cams.unregistered,
        "intrinsics": cams.intrinsics[0].to_dict(),
        "wall_time_s": {"import": round(time.perf_counter() - t0, 3)},
    }
    return cams, metrics


def write_outputs(out_dir: Path, cams: CameraSet, image_dir: Path, reconstruction=None) -> None:
    """cameras.json, transforms.json and colmap/ into ``out_dir``, atomically."""
    prefix = os.path.relpath(Path(image_dir).absolute(), Path(out_dir).absolute()) + "/"
    with atomic_dir(out_dir) as tmp:
        write_cameras_json(tmp / "cameras.json", cams)
        write_transforms_json(tmp / "transforms.json", cams, prefix)
        if reconstruction is not None:
            (tmp / "colmap").mkdir()
            reconstruction.write(tmp / "colmap")
        else:
            write_colmap_model(tmp / "colmap", cams)


def main(params: dict, inputs: dict[str, Path], outputs: dict[str, Path], video: str) -> None:
    sfm = params["sfm"]
    if video not in params["videos"]:
        known = ", ".join(params["videos"])
        raise ParamsError(f"video {video!r} is not in params videos ({known})")
    frames_dir = Path(inputs["frames"])
    image_dir = frames_dir / "images"
    manifest, kept = read_frames(frames_dir)
    t0 = time.perf_counter()
    cameras_path = params["videos"][video].cameras
    reconstruction = None
    if cameras_path:
        log.info("sfm: %s: known cameras from %s", video, cameras_path)
        cams, metrics = known_cameras(Path(cameras_path), frames_dir, manifest, kept)
        check_registration(
            cams,
            sfm.min_registered_ratio,
            video,
            hint=f"{cameras_path} has no camera for these frames: its image names (or indices) "
            "must match the frames' source names (or source indices)",
        )
    else:
        work = Path(inputs.get("work") or DEFAULT_WORK / video)
        result = run_sfm(image_dir, [f["name"] for f in kept], work, sfm, video)
        cams, metrics, reconstruction = result.cameras, result.metrics, result.reconstruction
    write_outputs(Path(outputs["sfm"]), cams, image_dir, reconstruction)
    metrics["video"] = video
    metrics["wall_time_s"]["stage"] = round(time.perf_counter() - t0, 3)
    write_json(outputs["metrics"], metrics)
    log.info("sfm: %s: %d/%d frames with cameras -> %s", video, len(cams), len(kept),
             outputs["sfm"])  # fmt: skip


def cli(argv: list[str] | None = None) -> int:
    parser = stage_parser(__doc__.splitlines()[0], inputs=INPUTS, outputs=OUTPUTS)
    parser.add_argument(
        "--work", type=Path, default=None, help=f"database cache (default {DEFAULT_WORK}/<video>)"
    )
    args = parser.parse_args(argv)
    if not args.video:
        parser.error("--video is required")
    inputs, outputs = split_paths(args)
    inputs["work"] = args.work
    if not logging.getLogger().handlers:
        logging.basicConfig(level=logging.INFO, format="%(message)s")

    def run() -> None:
        main(load_params(args.params, "sfm", "videos"), inputs, outputs, args.video)

    return run_stage(STAGE, args.video, run)


if __name__ == "__main__":
    sys.exit(cli())
