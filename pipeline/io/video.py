"""Decode a capture: a video file (OpenCV/FFmpeg: mp4, mov, avi, ...) or an image folder."""

from __future__ import annotations

from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np

from pipeline.errors import InputError

IMAGE_EXTS = {".png", ".jpg", ".jpeg", ".bmp", ".tif", ".tiff"}


@dataclass(frozen=True)
class DecodedFrame:
    index: int  # position in the source (video frame number or image order)
    time_s: float
    name: str  # source name: "" for video frames, the file name for images
    image: np.ndarray  # [H, W, 3] uint8 BGR


def probe_fps(path: Path) -> float | None:
    """Frame rate a video declares, or None for image folders / unknown."""
    if path.is_dir():
        return None
    cap = cv2.VideoCapture(str(path))
    fps = cap.get(cv2.CAP_PROP_FPS) if cap.isOpened() else 0.0
    cap.release()
    return float(fps) if fps and np.isfinite(fps) and fps > 0 else None


def iter_frames(path: str | Path, folder_fps: float = 1.0) -> Iterator[DecodedFrame]:
    """Yield every frame of the capture in order.

    Image folders are sorted by file name and given times ``index / folder_fps``.
    An unreadable, corrupt or empty source is an InputError.
    """
    path = Path(path)
    if not path.exists():
        raise InputError(f"capture {path} does not exist")
    if path.is_dir():
        yield from _iter_folder(path, folder_fps)
    else:
        yield from _iter_video(path)


def _iter_video(path: Path) -> Iterator[DecodedFrame]:
    if path.stat().st_size == 0:
        raise InputError(f"video {path} is empty (0 bytes)")
    cap = cv2.VideoCapture(str(path))
    if not cap.isOpened():
        raise InputError(f"cannot open video {path}: not a video OpenCV/FFmpeg can decode")
    fps = cap.get(cv2.CAP_PROP_FPS)
    if not fps or not np.isfinite(fps) or fps <= 0:
        cap.release()
        raise InputError(f"video {path} declares no frame rate; re-encode it (e.g. ffmpeg -r 30)")
    index = 0
    try:
        while True:
            ok, image = cap.read()
            if not ok:
                break
            if image is None or image.ndim != 3:
                raise InputError(f"video {path}: frame {index} is not a colour image")
            yield DecodedFrame(index, index / fps, "", image)
            index += 1
    finally:
        cap.release()
    if index == 0:
        raise InputError(f"video {path} has no decodable frame (corrupt or zero-length?)")


def _iter_folder(path: Path, fps: float) -> Iterator[DecodedFrame]:
    files = sorted(p for p in path.iterdir() if p.suffix.lower() in IMAGE_EXTS)
    if not files:
        raise InputError(f"image folder {path} holds no images ({', '.join(sorted(IMAGE_EXTS))})")
    for index, file in enumerate(files):
        image = cv2.imread(str(file), cv2.IMREAD_COLOR)
        if image is None:
            raise InputError(f"cannot read image {file} (corrupt or not an image)")
        yield DecodedFrame(index, index / fps, file.name, image)
