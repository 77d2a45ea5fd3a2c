"""Frames folders, stage runs and camera sets shared by the sfm tests."""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np

from pipeline.cameras import CameraSet, Intrinsics
from pipeline.geometry import look_at_cam_from_world
from pipeline.io.atomic import read_json, write_json
from pipeline.params import FramesParams, SfmParams, VideoParams
from stages import frames as frames_stage
from stages import sfm as sfm_stage


def write_frames_dir(out: Path, images: list[tuple[str, np.ndarray]], scale: float = 1.0) -> Path:
    """A frames-stage output: manifest.json + images/<name> (all kept, video order)."""
    (out / "images").mkdir(parents=True)
    for name, image in images:
        assert cv2.imwrite(str(out / "images" / name), image)
    frames = [
        {"name": n, "kept": True, "source_index": i, "source_name": n, "time_s": float(i)}
        for i, (n, _) in enumerate(images)
    ]
    write_json(out / "manifest.json", {"video": out.name, "scale": scale, "frames": frames})
    return out


def frames_from_folder(source: Path, out: Path, max_side_px: int) -> Path:
    """Our frames stage on an image folder, keeping every image."""
    params = FramesParams(fps=None, max_side_px=max_side_px, blur_min_ratio=0.0, max_frames=500)
    frames_stage.main({"frames": params}, {"video": source},
                      {"frames": out, "metrics": out.parent / f"{out.name}_frames.json"},
                      out.name)  # fmt: skip
    return out


def run_stage(tmp: Path, frames: Path, video: str, sfm: SfmParams, cameras: str | None = None):
    outputs = {"sfm": tmp / "sfm" / video, "metrics": tmp / "metrics" / f"{video}.json"}
    params = {"sfm": sfm, "videos": {video: VideoParams(path="unused", cameras=cameras)}}
    inputs = {"frames": frames, "work": tmp / "work" / video}
    sfm_stage.main(params, inputs, outputs, video)
    return outputs["sfm"], read_json(outputs["metrics"])


def random_cameras(n: int, per_frame: bool, seed: int = 0) -> CameraSet:
    rng = np.random.default_rng(seed)
    poses = [
        look_at_cam_from_world(rng.normal(size=3) * 0.3 + [0, 0, 0.5], rng.normal(size=3) * 0.02)
        for _ in range(n)
    ]
    intr = [
        Intrinsics(640, 480, 500 + rng.random(), 502.0, 319.3, 241.2, 0.01 * rng.random(),
                   -0.002, 1e-4, -2e-4, 0.0)
        for _ in range(n if per_frame else 1)
    ]  # fmt: skip
    return CameraSet(intr, [f"frame_{i:06d}.png" for i in range(n)], np.array(poses))


def assert_same_cameras(a: CameraSet, b: CameraSet, tol: float = 1e-9) -> None:
    assert a.names == b.names
    np.testing.assert_allclose(a.cam_from_world, b.cam_from_world, atol=tol)
    assert len(a.intrinsics) == len(b.intrinsics)
    for ka, kb in zip(a.intrinsics, b.intrinsics, strict=True):
        assert (ka.width, ka.height) == (kb.width, kb.height)
        np.testing.assert_allclose(
            [ka.fx, ka.fy, ka.cx, ka.cy, *ka.dist], [kb.fx, kb.fy, kb.cx, kb.cy, *kb.dist],
            atol=tol,
        )  # fmt: skip
