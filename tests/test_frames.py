"""frames stage: sampling, blur rejection, resizing, manifest, bad input."""

from __future__ import annotations

import struct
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
DEMO = REPO / "data" / "capture" / "upright.mp4"
MP4_STTS_PATH = [b"moov", b"trak", b"mdia", b"minf", b"stbl", b"stts"]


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


def _stage_cli(tmp: Path, video: Path, vid: str = "upright") -> subprocess.CompletedProcess:
    return subprocess.run(
        [sys.executable, "-m", "stages.frames", "--params", str(REPO / "params.yaml"),
         "--video", vid, "--in-video", str(video), "--out-frames", str(tmp / "out"),
         "--out-metrics", str(tmp / "m.json")],
        cwd=REPO, capture_output=True, text=True,
    )  # fmt: skip


def _corrupt_demo(tmp: Path) -> Path:
    """The demo video with bytes 400 000-1 200 000 overwritten by (seeded) random data."""
    data = bytearray(DEMO.read_bytes())
    data[400_000:1_200_000] = np.random.default_rng(0).bytes(800_000)
    bad = tmp / "upright.mp4"
    bad.write_bytes(data)
    return bad


def _boxes(data: bytes, start: int, end: int):
    """(offset, size, kind) of the mp4 boxes in data[start:end]."""
    while start < end:
        size, kind = struct.unpack(">I4s", data[start : start + 8])
        yield start, size, kind
        start += size


def _find_box(data: bytes, path: list[bytes]) -> list[int]:
    """Offsets of the boxes along ``path`` from the top level."""
    offsets, start, end = [], 0, len(data)
    for kind in path:
        start, size = next((o, n) for o, n, k in _boxes(data, start, end) if k == kind)
        offsets.append(start)
        start, end = start + 8, start + size
    return offsets


def _with_time_gap(data: bytes, frame: int, slots: int) -> bytes:
    """The mp4 with ``frame`` lasting ``slots`` frame times: a hole in time after it."""
    data = bytearray(data)
    *parents, at = _find_box(data, MP4_STTS_PATH)
    assert _find_box(data, [b"mdat"])[0] < parents[0]  # growing moov moves no sample
    assert struct.unpack(">I", data[at + 12 : at + 16])[0] == 1  # one run: constant rate
    count, delta = struct.unpack(">II", data[at + 16 : at + 24])
    runs = [(frame, delta), (1, delta * slots), (count - frame - 1, delta)]
    stts = struct.pack(">I4sII", 16 + 8 * len(runs), b"stts", 0, len(runs))
    stts += b"".join(struct.pack(">II", *run) for run in runs)
    data[at : at + 24] = stts
    for o in parents:
        size = struct.unpack(">I", data[o : o + 4])[0] + len(stts) - 24
        data[o : o + 4] = struct.pack(">I", size)
    edts = _find_box(data, [b"moov", b"trak", b"edts"])[-1]
    data[edts + 4 : edts + 8] = b"free"  # its edit list would cut the longer track
    return bytes(data)


def _gap_mp4(tmp: Path) -> Path:
    """40 frames at 10 fps; frame 20 lasts 4 frame times, so slots 21-23 are a hole."""
    video = tmp / "gap.mp4"
    h, w = 240, 320
    writer = cv2.VideoWriter(str(video), cv2.VideoWriter_fourcc(*"mp4v"), 10.0, (w, h))
    for f in _frames(40, set(), w, h):
        writer.write(f)
    writer.release()
    video.write_bytes(_with_time_gap(video.read_bytes(), frame=20, slots=4))
    return video


def _truncated_avi(tmp: Path) -> Path:
    """40 frames at 10 fps declared; the file ends where frame 37 starts."""
    video = tmp / "cut.avi"
    _write_video(video, _frames(40, set()), fps=10.0)
    data = video.read_bytes()
    movi, idx1 = data.find(b"movi"), data.find(b"idx1")
    chunks = [i for i in range(movi, idx1) if data.startswith(b"00dc", i)]
    assert len(chunks) == 40
    video.write_bytes(data[: chunks[37]])
    return video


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


def test_corrupt_video_cut_short_is_error(tmp_path):
    # the corruption: OpenCV decodes frames 0-8 (0-1 s), then read() fails
    proc = _stage_cli(tmp_path, _corrupt_demo(tmp_path))
    assert proc.returncode == 2
    errors = [line for line in proc.stderr.splitlines() if line.startswith("error:")]
    assert len(errors) == 1, proc.stderr
    line = errors[0]
    assert line.startswith("error: [stage=frames, video=upright]")
    assert "declares 40 frames (5.000 s)" in line and "stops decoding after 1.000 s" in line
    assert "31 of 40 frames" in line
    assert "re-copy the video" in line and "raise frames.max_missing_frac" in line
    assert not (tmp_path / "out").exists() and not (tmp_path / "m.json").exists()


@pytest.mark.parametrize(
    ("make", "decoded", "missing", "indices", "what"),
    [
        (_truncated_avi, 37, 3, list(range(37)), "stops decoding after 3.600 s (frame 36)"),
        (_gap_mp4, 40, 3, [*range(21), *range(24, 43)], "1 hole(s) in time (2.000-2.400 s)"),
    ],
)
def test_missing_frames_within_threshold_warn(tmp_path, capsys, make, decoded, missing,
                                              indices, what):  # fmt: skip
    video = make(tmp_path)
    _, man = _run(tmp_path, video, fps=None, min_frames=4, max_missing_frac=0.1)
    metrics = read_json(tmp_path / "m.json")
    for record in (man, metrics):
        assert record["declared_frames"] == 40 and record["decoded_frames"] == decoded
        assert record["missing_frames"] == missing
        assert len(record["warnings"]) == 1 and what in record["warnings"][0]
    assert [f["source_index"] for f in man["frames"]] == indices
    assert f"WARNING: [stage=frames, video=vid] video {video}" in capsys.readouterr().err
    with pytest.raises(InputError, match=r"over frames.max_missing_frac=0.02"):
        _run(tmp_path / "strict", video, fps=None, min_frames=4)


def test_intact_video_has_no_warning(tmp_path, capsys):
    _, man = _run(tmp_path, DEMO, fps=None)
    metrics = read_json(tmp_path / "m.json")
    for record in (man, metrics):
        assert record["declared_frames"] == record["decoded_frames"] == 40
        assert record["missing_frames"] == 0 and record["warnings"] == []
    assert man["gaps_s"] == [] and len(man["frames"]) == 40
    assert "WARNING" not in capsys.readouterr().err


def test_image_folder_has_no_declared_length(tmp_path):
    folder = tmp_path / "imgs"
    folder.mkdir()
    for i, f in enumerate(_frames(10, set())):
        cv2.imwrite(str(folder / f"shot_{i:02d}.png"), f)
    _, man = _run(tmp_path, folder, fps=None, min_frames=4)
    assert man["declared_frames"] is None and man["decoded_frames"] == 10
    assert man["missing_frames"] == 0 and man["warnings"] == []
