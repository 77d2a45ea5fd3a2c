"""Training views from stage outputs: frames + cameras (metric board frame) + masks."""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np

from pipeline.cameras import CameraSet
from pipeline.errors import InputError
from pipeline.field.views import TrainView
from pipeline.io.masks import read_masks
from pipeline.io.stage_inputs import read_cameras, read_frames, read_stage_json

MIN_VIEWS = 5


def read_board_cameras(sfm_dir: Path, marker_path: Path) -> tuple[CameraSet, bool]:
    """A video's SfM cameras in its board frame (metres when the marker stage scaled it:
    the second value), by the marker's ``world_from_sfm``."""
    cams = read_cameras(sfm_dir)
    marker = read_stage_json(marker_path, "marker")
    scaled = bool(marker.get("scaled", False))
    world_from_sfm = np.asarray(marker.get("world_from_sfm", np.eye(4)), float)
    return cams.transformed(world_from_sfm, units="m" if scaled else cams.units), scaled


def read_board_frame(marker_path: Path) -> bool:
    """Whether the marker stage's world is a board frame (z up, table z = 0): a board's,
    not metric cameras' own axes nor an unscaled SfM frame."""
    return board_frame_of(read_stage_json(marker_path, "marker"))


def board_frame_of(marker: dict) -> bool:
    """``read_board_frame`` of a marker result already read."""
    # files written before board_frame existed: scaled meant a board
    return bool(marker.get("board_frame", bool(marker.get("scaled", False))))


def load_views(
    frames_dir: Path, sfm_dir: Path, marker_path: Path, masks_dir: Path
) -> tuple[list[TrainView], CameraSet, bool]:
    """The training views (video order), their cameras in the output world, scaled?"""
    _, kept = read_frames(frames_dir)
    cams, scaled = read_board_cameras(sfm_dir, marker_path)
    _, masks = read_masks(masks_dir)
    names = [f["name"] for f in kept if f["name"] in cams.names and f["name"] in masks]
    if len(names) < MIN_VIEWS:
        raise InputError(
            f"only {len(names)} frames have both a camera and a usable mask (kept "
            f"{len(kept)}, registered {len(cams)}, usable masks {len(masks)}); the field "
            f"needs at least {MIN_VIEWS}: check the mask stage's manifest and contact sheet"
        )
    cams = cams.subset(names)
    views = []
    for i, name in enumerate(names):
        bgr = cv2.imread(str(frames_dir / "images" / name), cv2.IMREAD_COLOR)
        if bgr is None:
            raise InputError(f"cannot read frame {frames_dir / 'images' / name}")
        intr, mask = cams.intrinsics_of(i), masks[name]
        if bgr.shape[:2] != (intr.height, intr.width) or mask.shape != bgr.shape[:2]:
            raise InputError(
                f"{name}: image {bgr.shape[1]}x{bgr.shape[0]}, mask {mask.shape[1]}x"
                f"{mask.shape[0]}, camera {intr.width}x{intr.height} differ: rerun the stages"
            )
        views.append(TrainView(name, np.ascontiguousarray(bgr[..., ::-1]), mask, intr,
                               cams.cam_from_world[i], video=""))  # fmt: skip
    return views, cams, scaled
