"""frames stage: sampling, blur rejection, resizing, manifest, bad input."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import cv2
import numpy as np
import pytest

from pipeline.errors import InputError
from pipeline.frames import reject_blurred, reject_blurred_reference
from pipeline.io.atomic import read_json
from pipeline.params import FramesParams
from stages import frames as frames_stage

REPO = Path(__file__).resolve().parents[1]


def _texture(seed: int = 0, size: int = 900) -> np.ndarray:
    rng = np.random.default_rng(seed)
    img = np.zeros((size, size, 3), np.float32)
    for cell in (3, 9, 27):  # multi-scale noise: sharp detail at every scale
        small = rng.random((size // cell + 1, size // cell + 1, 3)).astype(np.float32)
        img += cv2.resize(small, (size, size), interpolation=cv2.INTER_NEAREST)[:size, :size]
    return (img / 3 * 255).astype(np.uint8)


def _frames(n: int, blurred: set[int], w: int = 320, h: int = 240) -> list[np.ndarray]:
    tex = _texture()
    out = []
    for i in range(n):
        crop = tex[100 + 3 * i : 100 + 3 * i + h, 50 + 4 * i : 50 + 4 * i + w].copy()
        out.append(cv2.GaussianBlur(crop, (0, 0), 3.0) if i in blurred else crop)
    return out


def _write_video(path: Path, frames: list[np.ndarray], fps: float) -> None:
    h, w = frames[0].shape[:2]
    writer = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*"MJPG"), fps, (w, h))
    assert writer.isOpened()
    for f in frames:
        writer.write(f)
    writer.release()


def _run(tmp: Path, source: Path, **params) -> tuple[Path, dict]:
    out = tmp / "frames" / "vid"
    fp = FramesParams(**params)
    frames_stage.main(
        {"frames": fp}, {"video": source}, {"frames": out, "metrics": tmp / "m.json"}, "vid"
    )
    return out, read_json(out / "manifest.json")


def test_blur_rejection_matches_reference():
    rng = np.random.default_rng(3)
    for _ in range(50):
        sharp = rng.random(int(rng.integers(1, 30))) * 100
        window, ratio = int(rng.integers(3, 10)), float(rng.random())
        np.testing.assert_array_equal(
            reject_blurred(sharp, window, ratio), reject_blurred_reference(sharp, window, ratio)
        )


def test_video_blurred_frames_rejected_and_sampled(tmp_path):
    blurred = {5, 12, 20}
    video = tmp_path / "v.avi"
    _write_video(video, _frames(30, blurred), fps=10.0)
    out, man = _run(tmp_path, video, fps=None, min_frames=4)
    rejected = {f["source_index"] for f in man["frames"] if not f["kept"]}
    assert rejected == blurred
    kept = sorted(p.name for p in (out / "images").iterdir())
    assert kept == [f"frame_{i:06d}.png" for i in range(30) if i not in blurred]
    assert man["source_fps"] == pytest.approx(10.0)


def test_sampling_rate_picks_sharpest_per_interval(tmp_path):
    # 10 fps source sampled at 2.5 fps: one frame per 4; frame 5 is blurred so
    # interval [4, 8) must pick one of its sharp frames, never 5.
    video = tmp_path / "v.avi"
    _write_video(video, _frames(40, {5}), fps=10.0)
    _, man = _run(tmp_path, video, fps=2.5, min_frames=4)
    idx = [f["source_index"] for f in man["frames"]]
    assert len(idx) == 10
    assert [i // 4 for i in idx] == list(range(10))
    assert 5 not in idx


def test_resize_and_cap(tmp_path):
    video = tmp_path / "v.avi"
    _write_video(video, _frames(30, set()), fps=10.0)
    out, man = _run(tmp_path, video, fps=None, max_side_px=160, max_frames=12, min_frames=4)
    assert man["size_px"] == [160, 120] and man["scale"] == pytest.approx(0.5)
    assert sum(f["kept"] for f in man["frames"]) == 12
    img = cv2.imread(str(next((out / "images").iterdir())))
    assert img.shape == (120, 160, 3)


def test_image_folder_keeps_names(tmp_path):
    folder = tmp_path / "imgs"
    folder.mkdir()
    for i, f in enumerate(_frames(10, set())):
        cv2.imwrite(str(folder / f"shot_{i:02d}.jpg"), f)
    out, man = _run(tmp_path, folder, fps=None, min_frames=4, image_ext="jpg")
    assert [f["name"] for f in man["frames"]] == [f"shot_{i:02d}.jpg" for i in range(10)]
    assert [f["source_name"] for f in man["frames"]][0] == "shot_00.jpg"


def test_image_folder_mixed_sizes_is_error(tmp_path):
    folder = tmp_path / "imgs"
    folder.mkdir()
    for i, f in enumerate(_frames(10, set())):
        cv2.imwrite(str(folder / f"shot_{i:02d}.png"), f if i != 6 else f[:200])
    with pytest.raises(InputError, match="shot_06.png is 320x200"):
        _run(tmp_path, folder, fps=None, min_frames=4)


@pytest.mark.parametrize("content", [b"", b"this is not a video" * 100])
def test_corrupt_or_empty_video_is_clear_error(tmp_path, content):
    bad = tmp_path / "bad.mp4"
    bad.write_bytes(content)
    with pytest.raises(InputError, match="bad.mp4"):
        _run(tmp_path, bad)
    assert not (tmp_path / "frames" / "vid").exists()


def test_too_few_frames(tmp_path):
    video = tmp_path / "v.avi"
    _write_video(video, _frames(5, set()), fps=10.0)
    with pytest.raises(InputError, match="min_frames"):
        _run(tmp_path, video, fps=None, min_frames=8)
    assert not (tmp_path / "frames").exists() or not any((tmp_path / "frames").iterdir())


def test_cli_error_names_stage_and_video(tmp_path):
    bad = tmp_path / "broken.mp4"
    bad.write_bytes(b"\x00" * 1000)
    out = tmp_path / "out"
    proc = subprocess.run(
        [sys.executable, "-m", "stages.frames", "--params", str(REPO / "params.yaml"),
         "--video", "cam7", "--in-video", str(bad), "--out-frames", str(out),
         "--out-metrics", str(tmp_path / "m.json")],
        cwd=REPO, capture_output=True, text=True,
    )  # fmt: skip
    assert proc.returncode == 2
    assert "stage=frames" in proc.stderr and "video=cam7" in proc.stderr
    assert "broken.mp4" in proc.stderr
    assert not out.exists() and not (tmp_path / "m.json").exists()
