"""`neuralmeshing select-box`: draw the object's box in one frame, store it in params.yaml.

The box goes to ``videos.<id>.mask_box`` as ``{frame: <frame file name>, box_px: [x0, y0,
x1, y1]}`` in that frame's pixels (the frames stage's images). params.yaml is edited as
text, only the video's ``mask_box`` line, so its comments and layout stay (no ruamel
here); the result is parsed back and validated before it replaces the file.
"""

from __future__ import annotations

import os
import re
import sys
from pathlib import Path

import cv2
import yaml

from pipeline.errors import InputError, ParamsError
from pipeline.io.atomic import atomic_file
from pipeline.io.stage_inputs import read_frames
from pipeline.params import parse_params


def gui_problem() -> str | None:
    """Why no OpenCV window can open here (None: it can)."""
    gui = re.search(r"^\s*GUI:\s*(\S+)", cv2.getBuildInformation(), re.MULTILINE)
    if gui is None or gui.group(1).upper() == "NONE":
        return ("this OpenCV has no GUI support (opencv-python-headless); `pip install "
                "opencv-python` instead for the window")  # fmt: skip
    if sys.platform.startswith("linux") and not (
        os.environ.get("DISPLAY") or os.environ.get("WAYLAND_DISPLAY")
    ):
        return "no display (DISPLAY / WAYLAND_DISPLAY unset)"
    return None


def box_line(frame: str, box_px: tuple[int, int, int, int], indent: str) -> str:
    x0, y0, x1, y1 = box_px
    return f"{indent}mask_box: {{frame: {frame}, box_px: [{x0}, {y0}, {x1}, {y1}]}}\n"


def _depth(line: str) -> int | None:
    """Indentation of a content line (None for blank and comment lines)."""
    body = line.strip()
    return None if not body or body.startswith("#") else len(line) - len(line.lstrip())


def _block_end(lines: list[str], start: int, depth: int) -> int:
    """First line after ``start`` whose content is indented no deeper than ``depth``."""
    end = start + 1
    while end < len(lines) and (_depth(lines[end]) is None or _depth(lines[end]) > depth):
        end += 1
    return end


def set_mask_box_text(text: str, video: str, frame: str, box_px: tuple[int, int, int, int]) -> str:
    """params.yaml text with ``videos.<video>.mask_box`` set (replaced or added), all else
    untouched. ParamsError when the file is not laid out as a block mapping we can edit."""
    lines = text.splitlines(keepends=True)
    top = [i for i, ln in enumerate(lines) if re.match(r"^videos:\s*(#.*)?$", ln)]
    if len(top) != 1:
        raise ParamsError("params.yaml: no block-style top-level `videos:` to edit")
    videos_end = _block_end(lines, top[0], 0)
    depths = [d for d in map(_depth, lines[top[0] + 1:videos_end]) if d is not None]
    if not depths:
        raise ParamsError("params.yaml: `videos:` lists no video")
    entry = next((i for i in range(top[0] + 1, videos_end) if _depth(lines[i]) == depths[0]
                  and re.match(r"^\s*" + re.escape(video) + r":\s*(#.*)?$", lines[i])), None)
    if entry is None:
        raise ParamsError(f"params.yaml: video {video!r} is not listed under videos:")
    end = _block_end(lines, entry, depths[0])
    inner = [d for d in map(_depth, lines[entry + 1:end]) if d is not None]
    child = " " * (inner[0] if inner else depths[0] + 2)
    new = box_line(frame, box_px, child)
    for j in range(entry + 1, end):
        if lines[j].startswith(child + "mask_box:"):
            stop = j + 1  # and a block-style old value's deeper lines
            while stop < end and (_depth(lines[stop]) or 0) > len(child):
                stop += 1
            comment = re.search(r"\s+#.*$", lines[j].rstrip("\n"))
            if comment:
                new = new.rstrip("\n") + comment.group(0) + "\n"
            return "".join(lines[:j] + [new] + lines[stop:])
    last = end
    while last > entry + 1 and _depth(lines[last - 1]) is None:
        last -= 1
    return "".join(lines[:last] + [new] + lines[last:])


def write_mask_box(params_path: Path, video: str, frame: str, box_px) -> None:
    """Edit params.yaml in place (atomically), after checking the result parses and validates."""
    text = params_path.read_text()
    new = set_mask_box_text(text, video, frame, tuple(int(v) for v in box_px))
    raw = yaml.safe_load(new)
    parse_params(raw, "videos", source=str(params_path))
    if raw["videos"][video]["mask_box"] != {"frame": frame, "box_px": list(box_px)}:
        raise ParamsError("params.yaml edit did not take (unexpected layout): set it by hand")
    with atomic_file(params_path) as f:
        f.write(new)


def pick_frame(frames_dir: Path, frame: str | None) -> tuple[str, Path]:
    """The named kept frame, or the middle one."""
    if not (frames_dir / "manifest.json").exists():
        raise InputError(f"{frames_dir} has no frames yet: run `dvc repro frames@<video>` first")
    _, kept = read_frames(frames_dir)
    names = [f["name"] for f in kept]
    if frame is None:
        frame = names[len(names) // 2]
    elif frame not in names:
        raise InputError(f"frame {frame!r} is not a kept frame of {frames_dir} "
                         f"({names[0]} ... {names[-1]})")  # fmt: skip
    return frame, frames_dir / "images" / frame


def manual_instructions(video: str, frame: str, image: Path, why: str) -> str:
    return (
        f"cannot open a window: {why}.\n"
        f"Set the box by hand: open {image} in any image viewer, note the object's box in "
        "pixels, and either run\n"
        f"    neuralmeshing select-box {video} --frame {frame} --box X0,Y0,X1,Y1\n"
        "or write in params.yaml\n"
        f"    videos:\n      {video}:\n"
        f"        mask_box: {{frame: {frame}, box_px: [X0, Y0, X1, Y1]}}\n"
        "then set mask.method: box (or sam2) and run `dvc repro`."
    )


def select_in_window(image_path: Path, title: str) -> tuple[int, int, int, int] | None:
    """cv2.selectROI on the frame: (x0, y0, x1, y1), or None if cancelled."""
    image = cv2.imread(str(image_path))
    if image is None:
        raise InputError(f"cannot read {image_path}")
    x, y, w, h = cv2.selectROI(title, image, showCrosshair=True, fromCenter=False)
    cv2.destroyAllWindows()
    if w <= 0 or h <= 0:
        return None
    return int(x), int(y), int(x + w - 1), int(y + h - 1)
