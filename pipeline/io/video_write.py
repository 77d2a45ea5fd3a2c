"""Write a synthetic capture's videos: OpenCV's FFmpeg writer for mp4v / vp9 / ffv1, the
ffmpeg of the imageio-ffmpeg package for H.264 (OpenCV's wheel has no H.264 encoder)
and for a phone's rotation tag (a remux that sets the display matrix).
"""

from __future__ import annotations

import subprocess
from pathlib import Path

import cv2
import numpy as np

from pipeline.errors import InputError

# OpenCV's FFmpeg writer (it ignores bitrate and quality: mp4v is lossy, FFV1 lossless;
# the codecs' quality and size are in docs/decisions.md, `synth.video_codec`).
FOURCC = {"mp4v": "mp4v", "vp9": "vp09", "ffv1": "FFV1"}


def ffmpeg_exe() -> str:
    try:
        import imageio_ffmpeg
    except ImportError as e:  # a dependency, but keep the message useful
        raise InputError("H.264 and rotated videos need ffmpeg: pip install imageio-ffmpeg") from e
    return imageio_ffmpeg.get_ffmpeg_exe()


def set_rotation(src: Path, dst: Path, rotate_deg: int) -> None:
    """Copy the streams of ``src`` to ``dst`` with a rotation tag: a player turns the
    stored frames ``rotate_deg`` clockwise (ffmpeg's display rotation is anticlockwise)."""
    cmd = [ffmpeg_exe(), "-y", "-loglevel", "error", "-display_rotation", str(-rotate_deg),
           "-i", str(src), "-c", "copy", str(dst)]  # fmt: skip
    run = subprocess.run(cmd, capture_output=True, text=True)
    if run.returncode != 0:
        raise InputError(f"ffmpeg could not tag {dst} with a rotation: {run.stderr.strip()}")


class VideoSink:
    """Frames in as the phone showed them (upright RGB); stored turned back by the tag."""

    def __init__(self, path: Path, codec: str, fps: float, size: tuple[int, int],
                 rotate_deg: int = 0, bitrate_kbps: float | None = None):  # fmt: skip
        self.path, self.rotate_deg = Path(path), rotate_deg
        self.target = self.path.with_name(self.path.stem + ".unrotated.mp4") if rotate_deg \
            else self.path  # fmt: skip
        w, h = size if rotate_deg % 180 == 0 else size[::-1]  # stored frame size
        self._cv, self._gen = None, None
        if codec == "h264":
            self._gen = self._ffmpeg(self.target, fps, (w, h), bitrate_kbps)
        else:
            self._cv = cv2.VideoWriter(str(self.target), cv2.VideoWriter_fourcc(*FOURCC[codec]),
                                       fps, (w, h))  # fmt: skip
            if not self._cv.isOpened():
                raise InputError(f"OpenCV cannot write {codec} video {self.target}: "
                                 "is FFmpeg support missing?")  # fmt: skip

    @staticmethod
    def _ffmpeg(path: Path, fps: float, size: tuple[int, int], bitrate_kbps: float | None):
        ffmpeg_exe()  # first: its error says how to install the package
        import imageio_ffmpeg

        if size[0] % 2 or size[1] % 2:
            raise InputError(f"h264 (yuv420p) needs an even frame size, not {size[0]}x{size[1]}")
        gen = imageio_ffmpeg.write_frames(
            str(path), size, fps=fps, codec="libx264", quality=None, macro_block_size=1,
            bitrate=None if bitrate_kbps is None else f"{int(round(bitrate_kbps))}k",
            pix_fmt_out="yuv420p", ffmpeg_log_level="error",
        )  # fmt: skip
        gen.send(None)
        return gen

    def write(self, rgb: np.ndarray) -> None:
        stored = np.rot90(rgb, self.rotate_deg // 90) if self.rotate_deg else rgb
        if self._gen is not None:
            self._gen.send(np.ascontiguousarray(stored))
        else:
            self._cv.write(np.ascontiguousarray(stored[..., ::-1]))

    def close(self) -> None:
        if self._gen is not None:
            self._gen.close()
        if self._cv is not None:
            self._cv.release()
        self._gen = self._cv = None

    def finish(self) -> None:
        """Close, then tag the rotation (one remux) when there is one."""
        self.close()
        if self.rotate_deg:
            set_rotation(self.target, self.path, self.rotate_deg)
            self.target.unlink()
