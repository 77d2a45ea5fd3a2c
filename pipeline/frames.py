"""Frame selection: sample at a target rate, keep the sharpest, reject blurred frames.

Pure functions on arrays; decoding lives in pipeline.io.video and writing in
stages/frames.py.
"""

from __future__ import annotations

import math
import statistics
from collections.abc import Iterable, Iterator
from dataclasses import dataclass

import cv2
import numpy as np

from pipeline.errors import InputError
from pipeline.io.video import DecodeStats
from pipeline.params import FramesParams


@dataclass
class Candidate:
    """The sharpest source frame of one sampling interval."""

    source_index: int
    time_s: float
    source_name: str
    sharpness: float
    image: np.ndarray  # [H, W, 3] uint8, already resized
    scale: float = 1.0  # written pixels per source pixel
    kept: bool = True
    reason: str | None = None


def sharpness(image: np.ndarray) -> float:
    """Variance of the Laplacian of the grey image: high for sharp frames."""
    gray = cv2.cvtColor(image, cv2.COLOR_BGR2GRAY) if image.ndim == 3 else image
    return float(cv2.Laplacian(gray, cv2.CV_64F, ksize=3).var())


def resize_factor(width: int, height: int, max_side_px: int) -> float:
    return min(1.0, max_side_px / max(width, height))


def resize(image: np.ndarray, factor: float) -> np.ndarray:
    if factor == 1.0:
        return image
    h, w = image.shape[:2]
    size = (int(round(w * factor)), int(round(h * factor)))
    return cv2.resize(image, size, interpolation=cv2.INTER_AREA)


def best_per_interval(
    frames: Iterable[tuple[int, float, str, np.ndarray]], fps: float | None, max_side_px: int
) -> Iterator[Candidate]:
    """Group frames (index, time_s, name, image) into 1/fps intervals; yield each one's sharpest.

    ``fps=None`` keeps every frame. Streaming, so only one interval's best frame
    is held in memory besides what the caller keeps.
    """
    best: Candidate | None = None
    current = None
    factor, shape = None, None
    for index, time_s, name, image in frames:
        if factor is None:
            shape = image.shape
            factor = resize_factor(image.shape[1], image.shape[0], max_side_px)
        elif image.shape != shape:
            # one camera per video: a folder mixing image sizes is not one capture
            raise InputError(
                f"frame {name or index} is {image.shape[1]}x{image.shape[0]} px, the first "
                f"was {shape[1]}x{shape[0]}: one capture must have one image size"
            )
        small = resize(image, factor)
        cand = Candidate(index, time_s, name, sharpness(small), small, factor)
        interval = index if fps is None else math.floor(time_s * fps + 1e-6)
        if interval != current:
            if best is not None:
                yield best
            best, current = cand, interval
        elif cand.sharpness > best.sharpness:
            best = cand
    if best is not None:
        yield best


def reject_blurred(sharp: np.ndarray, window: int, min_ratio: float) -> np.ndarray:
    """Boolean [N]: frame i is blurred if sharp[i] < min_ratio * median of its neighbours.

    Relative, so the test adapts to how textured the scene is; the neighbours
    exclude the frame itself so a lone blurred frame stands out.
    """
    n = len(sharp)
    half = window // 2
    blurred = np.zeros(n, dtype=bool)
    for i in range(n):
        lo, hi = max(0, i - half), min(n, i + half + 1)
        neigh = np.concatenate([sharp[lo:i], sharp[i + 1 : hi]])
        if len(neigh) and sharp[i] < min_ratio * np.median(neigh):
            blurred[i] = True
    return blurred


def reject_blurred_reference(sharp: np.ndarray, window: int, min_ratio: float) -> np.ndarray:
    """Slow, obvious reference of reject_blurred for the tests."""
    half = window // 2
    out = []
    for i, s in enumerate(sharp):
        neigh = [sharp[j] for j in range(i - half, i + half + 1) if 0 <= j < len(sharp) and j != i]
        out.append(bool(neigh) and s < min_ratio * statistics.median(neigh))
    return np.array(out, dtype=bool)


def decide(candidates: list[Candidate], params: FramesParams) -> list[Candidate]:
    """Mark blurred frames, then cap the count by even subsampling of the rest."""
    sharp = np.array([c.sharpness for c in candidates])
    for c, is_blurred in zip(
        candidates, reject_blurred(sharp, params.blur_window, params.blur_min_ratio), strict=True
    ):
        if is_blurred:
            c.kept, c.reason = False, "blurred (sharpness below neighbours)"
    kept = [c for c in candidates if c.kept]
    if len(kept) > params.max_frames:
        chosen = set(np.linspace(0, len(kept) - 1, params.max_frames).round().astype(int))
        for i, c in enumerate(kept):
            if i not in chosen:
                c.kept, c.reason = False, f"over max_frames={params.max_frames}"
    return candidates


def frame_name(c: Candidate, ext: str) -> str:
    """Video frames are named by source index; images keep their file stem."""
    stem = c.source_name.rsplit(".", 1)[0] if c.source_name else f"frame_{c.source_index:06d}"
    return f"{stem}.{ext}"


def _missing_where(stats: DecodeStats, source: object) -> str:
    """Where a video's frames are missing: a cut-short stream, holes in time, or both."""
    declared = stats.declared_frames
    where = []
    if declared and stats.slots < declared:
        last = stats.slots - 1  # the last frame that decoded
        where.append(f"stops decoding after {last / stats.fps:.3f} s (frame {last})")
    if stats.gaps_s:
        holes = ", ".join(f"{a:.3f}-{b:.3f} s" for a, b in stats.gaps_s[:3])
        more = ", ..." if len(stats.gaps_s) > 3 else ""
        where.append(f"has {len(stats.gaps_s)} hole(s) in time ({holes}{more})")
    length = f" declares {declared} frames ({declared / stats.fps:.3f} s) but" if declared else ""
    return f"video {source}{length} {' and '.join(where)}"


def check_missing(stats: DecodeStats, max_missing_frac: float, source: object) -> list[str]:
    """Warnings on frames a video should hold but did not decode; past the threshold, an error.

    [] when nothing is missing (always for image folders: they declare no length).
    """
    missing, expected = stats.missing_frames, stats.expected_frames
    if missing <= 0:
        return []
    share = missing / expected
    what = f"{_missing_where(stats, source)}: {missing} of {expected} frames ({share:.1%}) missing"
    if share > max_missing_frac:
        raise InputError(
            f"{what}, over frames.max_missing_frac={max_missing_frac:g}: the file is truncated "
            "or corrupt; re-export or re-copy the video, or raise frames.max_missing_frac to "
            "accept the loss"
        )
    return [
        f"{what} (accepted: frames.max_missing_frac={max_missing_frac:g}); the frames cover "
        "less of the capture: re-export or re-copy the video to recover them"
    ]
