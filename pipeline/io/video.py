"""Decode a capture: a video file (OpenCV/FFmpeg: mp4, mov, avi, ...) or an image folder."""

from __future__ import annotations

from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path

import cv2
import numpy as np

from pipeline.errors import InputError

IMAGE_EXTS = {".png", ".jpg", ".jpeg", ".bmp", ".tif", ".tiff"}
# A step between frame times past this many frame times is a hole: clock jitter is far smaller.
GAP_SLOTS = 1.5
# clockwise rotation tag (CAP_PROP_ORIENTATION_META) -> cv2.rotate code that shows it upright
UPRIGHT = {90: cv2.ROTATE_90_CLOCKWISE, 180: cv2.ROTATE_180, 270: cv2.ROTATE_90_COUNTERCLOCKWISE}


@dataclass(frozen=True)
class DecodedFrame:
    index: int  # position in the source (video frame number or image order)
    time_s: float
    name: str  # source name: "" for video frames, the file name for images
    image: np.ndarray  # [H, W, 3] uint8 BGR


@dataclass
class DecodeStats:
    """What decoding a video saw, filled in as its frames are read (image folders: declared None).

    Frames missing are those the container declares but that never decoded plus the
    frame slots skipped by holes in time; the frames stage decides what is too many.
    """

    fps: float | None = None
    declared_frames: int | None = None  # the container's frame count; None when unknown
    decoded_frames: int = 0
    slots: int = 0  # frame slots the decoded stream spans, holes in time included
    gaps_s: list[tuple[float, float]] = field(default_factory=list)  # (before, after) a hole

    @property
    def expected_frames(self) -> int:
        return max(self.declared_frames or 0, self.slots)

    @property
    def missing_frames(self) -> int:
        return self.expected_frames - self.decoded_frames


def iter_frames(
    path: str | Path, folder_fps: float = 1.0, stats: DecodeStats | None = None
) -> Iterator[DecodedFrame]:
    """Yield every frame of the capture in order; ``stats`` (if given) records what decoded.

    Image folders are sorted by file name and given times ``index / folder_fps``.
    Video frames are indexed by frame slot, so frames after a hole in time keep
    their source numbers. An unreadable, corrupt or empty source is an InputError;
    a video that decodes only in part is not: check ``stats``.
    """
    path = Path(path)
    stats = DecodeStats() if stats is None else stats
    if not path.exists():
        raise InputError(f"capture {path} does not exist")
    if path.is_dir():
        yield from _iter_folder(path, folder_fps, stats)
    else:
        yield from _iter_video(path, stats)


def _slot_step(prev_ms: float | None, time_ms: float, fps: float) -> int:
    """Frame slots from the previous frame's time to this one's (1 unless there is a hole)."""
    if prev_ms is None or not np.isfinite(time_ms) or time_ms <= prev_ms:
        return 1  # no usable clock: trust the decode order
    slots = (time_ms - prev_ms) / 1000.0 * fps
    return max(2, round(slots)) if slots > GAP_SLOTS else 1


def _iter_video(path: Path, stats: DecodeStats) -> Iterator[DecodedFrame]:
    if path.stat().st_size == 0:
        raise InputError(f"video {path} is empty (0 bytes)")
    cap = cv2.VideoCapture(str(path))
    if not cap.isOpened():
        raise InputError(f"cannot open video {path}: not a video OpenCV/FFmpeg can decode")
    fps = cap.get(cv2.CAP_PROP_FPS)
    if not fps or not np.isfinite(fps) or fps <= 0:
        cap.release()
        raise InputError(f"video {path} declares no frame rate; re-encode it (e.g. ffmpeg -r 30)")
    declared = cap.get(cv2.CAP_PROP_FRAME_COUNT)
    turn = _manual_rotation(cap)
    stats.fps = float(fps)
    stats.declared_frames = int(declared) if np.isfinite(declared) and declared > 0 else None
    index, prev_ms = -1, None
    try:
        while True:
            ok, image = cap.read()
            if not ok:
                break
            if image is None or image.ndim != 3:
                raise InputError(f"video {path}: frame {index + 1} is not a colour image")
            if turn is not None:
                image = cv2.rotate(image, turn)
            time_ms = cap.get(cv2.CAP_PROP_POS_MSEC)
            step = _slot_step(prev_ms, time_ms, fps)
            if step > 1:
                stats.gaps_s.append((prev_ms / 1000.0, time_ms / 1000.0))
            index, prev_ms = index + step, time_ms
            stats.decoded_frames += 1
            stats.slots = index + 1
            yield DecodedFrame(index, index / fps, "", image)
    finally:
        cap.release()
    if index < 0:
        raise InputError(f"video {path} has no decodable frame (corrupt or zero-length?)")


def _manual_rotation(cap: cv2.VideoCapture) -> int | None:
    """Frames come out as a phone shows them: OpenCV's FFmpeg backend turns them by the
    container's rotation tag itself; a backend that cannot leaves it to us (a cv2.rotate code)."""
    cap.set(cv2.CAP_PROP_ORIENTATION_AUTO, 1)
    if cap.get(cv2.CAP_PROP_ORIENTATION_AUTO):
        return None
    return UPRIGHT.get(int(round(cap.get(cv2.CAP_PROP_ORIENTATION_META))) % 360)


def _iter_folder(path: Path, fps: float, stats: DecodeStats) -> Iterator[DecodedFrame]:
    files = sorted(p for p in path.iterdir() if p.suffix.lower() in IMAGE_EXTS)
    if not files:
        raise InputError(f"image folder {path} holds no images ({', '.join(sorted(IMAGE_EXTS))})")
    for index, file in enumerate(files):
        image = cv2.imread(str(file), cv2.IMREAD_COLOR)
        if image is None:
            raise InputError(f"cannot read image {file} (corrupt or not an image)")
        stats.decoded_frames, stats.slots = index + 1, index + 1
        yield DecodedFrame(index, index / fps, file.name, image)
