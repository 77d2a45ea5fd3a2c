"""DVC stage `frames` (per video): decode, sample, reject blur, resize, write frames + manifest.

    python -m stages.frames --video upright --in-video data/videos/upright.mp4 \
        --out-frames data/frames/upright --out-metrics data/metrics/frames/upright.json
"""

from __future__ import annotations

import sys
from pathlib import Path

import cv2
from tqdm import tqdm

from pipeline.errors import InputError
from pipeline.frames import best_per_interval, check_missing, decide, frame_name
from pipeline.io.atomic import atomic_dir, write_json
from pipeline.io.video import DecodeStats, iter_frames
from pipeline.params import FramesParams, load_params
from stages._common import run_stage, split_paths, stage_parser

INPUTS = ["video"]
OUTPUTS = ["frames", "metrics"]


def main(params: dict, inputs: dict[str, Path], outputs: dict[str, Path], video: str) -> None:
    fp: FramesParams = params["frames"]
    source = inputs["video"]
    stats = DecodeStats()
    # An image folder has no clock: its images are frames at the sampling rate.
    decoded = iter_frames(source, folder_fps=fp.fps or 1.0, stats=stats)
    stream = ((f.index, f.time_s, f.name, f.image) for f in decoded)
    progress = tqdm(stream, desc=f"frames {video}", unit="frame", file=sys.stderr)
    candidates = decide(list(best_per_interval(progress, fp.fps, fp.max_side_px)), fp)
    # before min_frames: a cut-short video must say so, not that it has few frames
    warnings = check_missing(stats, fp.max_missing_frac, source)
    kept = [c for c in candidates if c.kept]
    if len(kept) < fp.min_frames:
        raise InputError(
            f"only {len(kept)} usable frames (of {len(candidates)} sampled) from {source}; "
            f"need frames.min_frames={fp.min_frames}: record a longer video, raise frames.fps, "
            "or reduce motion blur"
        )
    names = [frame_name(c, fp.image_ext) for c in candidates]
    if len(set(names)) != len(names):
        raise InputError(f"{source}: two images share a file stem; rename them")
    first = candidates[0]
    out_h, out_w = first.image.shape[:2]
    manifest = {
        "schema": "neuralmeshing.frames/1",
        "video": video,
        "source": str(source),
        "source_fps": stats.fps,
        "sample_fps": fp.fps,
        "size_px": [out_w, out_h],
        "scale": first.scale,
        **_decode_summary(stats, warnings),
        "gaps_s": [[round(a, 6), round(b, 6)] for a, b in stats.gaps_s],
        "frames": [
            {
                "name": name,
                "source_index": c.source_index,
                "source_name": c.source_name,
                "time_s": round(c.time_s, 6),
                "sharpness": round(c.sharpness, 3),
                "kept": c.kept,
                "reason": c.reason,
            }
            for c, name in zip(candidates, names, strict=True)
        ],
    }
    with atomic_dir(outputs["frames"]) as tmp:
        (tmp / "images").mkdir()
        for c, name in zip(candidates, names, strict=True):
            if c.kept and not cv2.imwrite(str(tmp / "images" / name), c.image):
                raise InputError(f"could not write frame {name}")
        write_json(tmp / "manifest.json", manifest)
    write_json(
        outputs["metrics"],
        {
            "sampled": len(candidates),
            "kept": len(kept),
            "rejected_blur": sum(1 for c in candidates if c.reason and "blur" in c.reason),
            "width_px": out_w,
            "height_px": out_h,
            **_decode_summary(stats, warnings),
        },
    )
    for w in warnings:
        print(f"WARNING: [stage=frames, video={video}] {w}", file=sys.stderr)


def _decode_summary(stats: DecodeStats, warnings: list[str]) -> dict:
    """Frames the source declared, decoded and missed, for the manifest, metrics and report."""
    return {
        "declared_frames": stats.declared_frames,
        "decoded_frames": stats.decoded_frames,
        "missing_frames": stats.missing_frames,
        "warnings": warnings,
    }


def cli(argv: list[str] | None = None) -> int:
    args = stage_parser(__doc__, INPUTS, OUTPUTS).parse_args(argv)
    inputs, outputs = split_paths(args)

    def run() -> None:
        main(load_params(args.params, "frames"), inputs, outputs, args.video)

    return run_stage("frames", args.video, run)


if __name__ == "__main__":
    sys.exit(cli())
