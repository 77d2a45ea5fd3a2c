"""Stage `mask` (per video): an object mask for every kept frame.

Reads the kept frames, the SfM cameras and points and the marker's board frame, and
writes ``<out-masks>/<frame name>.png`` (0/255) for every kept frame, its
``manifest.json`` (per-frame area, box, usable/flag) and ``contact_sheet.jpg``, plus a
metrics file (area over time, flagged frames). With ``videos.<id>.masks`` (a folder of
given masks, e.g. DTU's) it reads those, matched to the frames by source name or index.

    python -m stages.mask --params params.yaml --video upright \\
        --in-frames data/frames/upright --in-sfm data/sfm/upright \\
        --in-marker data/markers/upright.json \\
        --out-masks data/masks/upright --out-metrics data/metrics/mask/upright.json
"""

from __future__ import annotations

import shutil
import sys
import time
from pathlib import Path

import cv2
import numpy as np
import pycolmap

from pipeline.errors import InputError
from pipeline.geometry import transform_points
from pipeline.io.atomic import write_json
from pipeline.io.masks import read_given_masks, write_masks
from pipeline.io.stage_inputs import read_cameras, read_frames, read_stage_json
from pipeline.mask import MaskResult, ScenePoints, given_result, segment_video
from pipeline.mask.sheet import contact_sheet, encode_jpeg
from pipeline.mask.views import views_from_cameras
from pipeline.params import BoardParams, MaskBox, MaskParams, load_params
from stages._common import run_stage, split_paths, stage_parser

STAGE = "mask"
INPUTS = ["frames", "sfm", "marker"]
OUTPUTS = ["masks", "metrics"]
UNREGISTERED = "no camera: SfM did not register this frame"


def read_points(colmap_dir: Path) -> ScenePoints:
    """SfM points (SfM frame) of the sfm stage's COLMAP model; none for known cameras."""
    if not (colmap_dir / "points3D.bin").exists() and not (colmap_dir / "points3D.txt").exists():
        return ScenePoints.empty()
    try:
        rec = pycolmap.Reconstruction(str(colmap_dir))
    except Exception as err:  # noqa: BLE001 - pycolmap raises plain RuntimeErrors
        raise InputError(f"cannot read the SfM model {colmap_dir} ({err}): rerun sfm") from None
    pts = list(rec.points3D.values())
    if not pts:
        return ScenePoints.empty()
    return ScenePoints(np.array([q.xyz for q in pts], float), np.array([q.error for q in pts]),
                       np.array([q.track.length() for q in pts], int))  # fmt: skip


def read_images(frames_dir: Path, names: list[str]) -> dict[str, np.ndarray]:
    images = {}
    for name in names:
        image = cv2.imread(str(frames_dir / "images" / name), cv2.IMREAD_COLOR)
        if image is None:
            raise InputError(f"cannot read frame {frames_dir / 'images' / name}: rerun frames")
        images[name] = image
    return images


def run(
    p: MaskParams, box: MaskBox | None, frames_dir: Path, sfm_dir: Path, marker_path: Path,
    given: str | None = None,
) -> tuple[MaskResult, dict[str, np.ndarray]]:
    """The masks of every kept frame, and the frame images (video order); ``given``: a
    folder of masks to read instead of segmenting (videos.<id>.masks)."""
    _, kept = read_frames(frames_dir)
    names = [f["name"] for f in kept]
    cameras = read_cameras(sfm_dir)
    marker = read_stage_json(marker_path, "marker")
    points = read_points(sfm_dir / "colmap")
    # only a board gives the table plane z = 0 (metric cameras keep their own axes)
    table = bool(marker.get("board_frame", marker.get("scaled"))) and bool(marker.get("scaled"))
    if table:  # the board frame: metres, table z = 0
        world_from_sfm = np.asarray(marker["world_from_sfm"], float)
        cameras = cameras.transformed(world_from_sfm, units="m")
        points = ScenePoints(transform_points(world_from_sfm, points.xyz), points.error_px,
                             points.track_length)  # fmt: skip
    registered = [n for n in names if n in cameras.names]
    if not registered:
        raise InputError(f"none of the {len(names)} kept frames has a camera in {sfm_dir}: "
                         "the frames and sfm outputs do not belong together")  # fmt: skip
    images = read_images(frames_dir, names)
    shape = images[names[0]].shape[:2]
    for n in registered:
        k = cameras.intrinsics_of(cameras.index(n))
        if images[n].shape[:2] != (k.height, k.width):
            raise InputError(f"frame {n} is {images[n].shape[1]}x{images[n].shape[0]} px, its "
                             f"camera {k.width}x{k.height}: rerun sfm")  # fmt: skip
    if given is not None:
        t0 = time.perf_counter()
        masks = read_given_masks(given, [f for f in kept if f["name"] in registered],
                                 (shape[1], shape[0]))  # fmt: skip
        result = given_result(registered, masks, shape, p, time.perf_counter() - t0)
        return result.including(names, shape, UNREGISTERED), images
    views = views_from_cameras(cameras.subset(registered), images)
    board = BoardParams(**marker["board"]) if table and marker.get("board") else None
    result = segment_video(views, p, points=points, table=table, box=box, board=board)
    return result.including(names, shape, UNREGISTERED), images


def main(params: dict, inputs: dict[str, Path], outputs: dict[str, Path], video: str) -> None:
    p: MaskParams = params["mask"]
    videos = params.get("videos") or {}
    box = videos[video].mask_box if video in videos else None
    given = videos[video].masks if video in videos else None
    result, images = run(p, box, Path(inputs["frames"]), Path(inputs["sfm"]),
                         Path(inputs["marker"]), given)  # fmt: skip
    labels = [n.rsplit(".", 1)[0].replace("frame_", "") for n in result.names]
    sheet = contact_sheet([images[n] for n in result.names], result.masks, labels,
                          [not u for u in result.usable], p.sheet_tile_px, p.sheet_max_tiles)
    masks = dict(zip(result.names, result.masks, strict=True))
    write_masks(outputs["masks"], masks, result.manifest(video),
                extra_files={"contact_sheet.jpg": encode_jpeg(sheet)})  # fmt: skip
    try:
        write_json(outputs["metrics"], result.metrics(video))
    except BaseException:
        shutil.rmtree(outputs["masks"], ignore_errors=True)
        raise
    m = result.metrics(video)
    print(f"mask[{video}]: {result.method}, {m['n_usable']} of {m['n_frames']} frames usable, mean "
          f"area {100 * m['mean_area_frac']:.1f} % of the frame, {m['s_per_frame']:.2f} s/frame",
          file=sys.stderr)  # fmt: skip


def cli(argv: list[str] | None = None) -> int:
    parser = stage_parser(__doc__.splitlines()[0], INPUTS, OUTPUTS)
    args = parser.parse_args(argv)
    ins, outs = split_paths(args)

    def go() -> None:
        main(load_params(args.params, "mask", "videos"), ins, outs, args.video)

    return run_stage(STAGE, args.video, go)


if __name__ == "__main__":
    sys.exit(cli())
