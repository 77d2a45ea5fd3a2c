"""Reading the outputs of earlier stages (frames manifest, SfM cameras) with clear errors."""

from __future__ import annotations

import json
from pathlib import Path

import cv2

from pipeline.cameras import CameraSet
from pipeline.errors import InputError
from pipeline.io.atomic import read_json


def read_stage_json(path: Path, what: str):
    """JSON written by an earlier stage; missing or broken is an InputError saying so."""
    try:
        return read_json(path)
    except FileNotFoundError:
        raise InputError(f"{what} {path} not found: run the previous stage first") from None
    except (json.JSONDecodeError, UnicodeDecodeError) as err:
        raise InputError(
            f"{what} {path} is not valid JSON ({err}): rerun the stage that wrote it"
        ) from None


def read_frames(frames_dir: Path) -> tuple[dict, list[dict]]:
    """The frames stage's manifest and its kept frames (video order), images checked."""
    frames_dir = Path(frames_dir)
    manifest = read_stage_json(frames_dir / "manifest.json", "frames manifest")
    try:
        kept = [f for f in manifest["frames"] if f.get("kept", False)]
    except (KeyError, TypeError, AttributeError) as err:
        raise InputError(f"{frames_dir / 'manifest.json'}: no frames list ({err!r})") from None
    missing = [f["name"] for f in kept if not (frames_dir / "images" / f["name"]).exists()]
    if missing:
        raise InputError(f"{frames_dir}/images lacks {len(missing)} kept frames: {missing[:5]}")
    if not kept:
        raise InputError(f"{frames_dir / 'manifest.json'}: no kept frames")
    return manifest, kept


def read_cameras(sfm_dir: Path) -> CameraSet:
    """The sfm stage's ``cameras.json``."""
    path = Path(sfm_dir) / "cameras.json"
    data = read_stage_json(path, "SfM cameras")
    try:
        return CameraSet.from_dict(data)
    except (KeyError, TypeError, ValueError) as err:
        raise InputError(f"{path} is not a cameras file ({err!r})") from None


def frame_image_size(path: Path) -> tuple[int, int]:
    """(width, height) of an image file."""
    image = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
    if image is None:
        raise InputError(f"{path}: not a readable image")
    return image.shape[1], image.shape[0]
