"""Stage `marker` (per video): metric scale and the board (gravity) frame.

Reads the kept frames and the SfM cameras, detects the board in every registered
frame, and writes ``world_from_sfm`` (board frame, metres) with its uncertainty,
plus a flat metrics file for ``dvc metrics``. With ``videos.<id>.cameras_unit_m`` (known
metric cameras) it writes their scale instead (``scale_source: cameras``, no board frame).

    python -m stages.marker --params params.yaml --video upright \\
        --in-frames data/frames/upright --in-sfm data/sfm/upright \\
        --out-marker data/markers/upright.json --out-metrics data/metrics/marker/upright.json
"""

from __future__ import annotations

import sys
from pathlib import Path

import cv2
from joblib import Parallel, delayed
from tqdm import tqdm

from pipeline.board import BoardDetection, detect_board
from pipeline.cameras import CameraSet
from pipeline.errors import InputError
from pipeline.io.atomic import write_json
from pipeline.io.stage_inputs import read_cameras, read_frames
from pipeline.marker import MarkerResult, camera_marker, estimate_marker
from pipeline.params import BoardParams, MarkerParams, load_params
from stages._common import run_stage, split_paths, stage_parser

STAGE = "marker"
INPUTS = ["frames", "sfm"]
OUTPUTS = ["marker", "metrics"]
# OpenCV releases the GIL, so threads run detections side by side without pickling
# images; on the 2-core dev machine: 43 -> 27 ms per 640x480 frame (read + detect),
# at 1280x960 a gain only when OpenCV's own threads are idle. Processes (loky) were slower.
N_JOBS = 2


def _detect_file(
    path: Path, board: BoardParams, size: tuple[int, int]
) -> BoardDetection | InputError | None:
    """Detection in one frame file; a bad file is returned, not raised (see detect_frames)."""
    image = cv2.imread(str(path), cv2.IMREAD_GRAYSCALE)
    if image is None:
        return InputError(f"cannot read frame image {path}: rerun the frames stage")
    if (image.shape[1], image.shape[0]) != size:
        return InputError(
            f"{path} is {image.shape[1]}x{image.shape[0]} px but its SfM camera is "
            f"{size[0]}x{size[1]}: the frames and sfm outputs are out of date, rerun them"
        )
    return detect_board(image, board)


def detect_frames(
    frames_dir: Path, cameras: CameraSet, names: list[str], board: BoardParams, n_jobs: int = N_JOBS
) -> dict[str, BoardDetection]:
    """Board detections of the named frames (those where the board was found)."""
    jobs = []
    for name in names:
        k = cameras.intrinsics_of(cameras.index(name))
        jobs.append(delayed(_detect_file)(frames_dir / "images" / name, board, (k.width, k.height)))
    # Errors come back as values and are raised once every job is done: raising while
    # worker threads are still inside OpenCV aborts the interpreter at exit.
    results = Parallel(n_jobs=n_jobs, prefer="threads", return_as="generator")(jobs)
    bar = tqdm(results, total=len(jobs), desc="marker: detect board", unit="frame",
               disable=None, file=sys.stderr)  # fmt: skip
    found = dict(zip(names, bar, strict=True))
    for result in found.values():
        if isinstance(result, InputError):
            raise result
    return {n: d for n, d in found.items() if d is not None}


def run(marker: MarkerParams, frames_dir: Path, sfm_dir: Path, video: str,
        cameras_unit_m: float | None = None) -> MarkerResult:
    """The board's scale and frame; with ``cameras_unit_m`` (metric known cameras) the
    cameras' own scale instead, and no board is searched."""
    cameras = read_cameras(sfm_dir)
    if cameras_unit_m is not None:
        if cameras.source.startswith("sfm"):
            raise InputError(f"videos.{video}.cameras_unit_m is set but {sfm_dir} holds SfM "
                             "cameras (arbitrary units): rerun the sfm stage with "
                             f"videos.{video}.cameras, or set cameras_unit_m: null")  # fmt: skip
        return camera_marker(cameras, cameras_unit_m, marker, video=video)
    kept = [f["name"] for f in read_frames(frames_dir)[1]]
    names = [n for n in kept if n in cameras.names]  # unregistered frames are skipped
    if not names:
        raise InputError(
            f"none of the {len(kept)} kept frames in {frames_dir} is registered in "
            f"{sfm_dir / 'cameras.json'}: the frames and sfm outputs do not belong together"
        )
    detections = detect_frames(frames_dir, cameras, names, marker.board)
    return estimate_marker(detections, cameras.subset(names), marker, video=video)


def main(params: dict, inputs: dict[str, Path], outputs: dict[str, Path], video: str) -> None:
    videos = params.get("videos") or {}
    unit_m = videos[video].cameras_unit_m if video in videos else None
    result = run(params["marker"], Path(inputs["frames"]), Path(inputs["sfm"]), video, unit_m)
    data, metrics = result.to_dict(), result.metrics()
    # Both files are complete or absent: everything is computed before either is
    # written, and the marker file goes again if the metrics cannot be written.
    write_json(outputs["marker"], data)
    try:
        write_json(outputs["metrics"], metrics)
    except BaseException:
        Path(outputs["marker"]).unlink(missing_ok=True)
        raise
    print(f"marker[{video}]: {summary(result)}", file=sys.stderr)


def summary(result: MarkerResult) -> str:
    if not result.scaled:
        return f"UNSCALED: {result.reason}"
    if result.scale_source == "cameras":
        return (f"scale {result.scale:.6g} m per camera-file unit from the known cameras "
                f"(videos.<id>.cameras_unit_m) +- {100 * result.scale_rel_sigma:.3f} %, "
                "no board frame")  # fmt: skip
    sigma = "" if result.scale_sigma is None else f" +- {100 * result.scale_rel_sigma:.3f} %"
    return (
        f"scale {result.scale:.6g} m per SfM unit{sigma}, paper method differs by "
        f"{100 * result.disagreement_rel:+.3f} %, board in {len(result.frames_detected)} of "
        f"{result.n_frames_searched} frames, {result.n_corners_used} corners"
    )


def cli(argv: list[str] | None = None) -> int:
    parser = stage_parser(__doc__.splitlines()[0], INPUTS, OUTPUTS)
    args = parser.parse_args(argv)
    ins, outs = split_paths(args)

    def go() -> None:
        main(load_params(args.params, "marker", "videos"), ins, outs, args.video)

    return run_stage(STAGE, args.video, go)


if __name__ == "__main__":
    sys.exit(cli())
