"""sfm stage with known cameras: transforms.json, COLMAP models and IDR npz files read,
written, renamed to our frames and scaled; DTU's cameras against its own poses and masks."""

from __future__ import annotations

import subprocess
import sys
from dataclasses import replace
from pathlib import Path

import cv2
import numpy as np
import pytest

from pipeline.errors import InputError, ReconstructionError
from pipeline.geometry import pose_errors
from pipeline.io.atomic import read_json
from pipeline.io.cameras import (
    camera_set_from_transforms,
    known_cameras_for_frames,
    read_cameras_npz,
    read_colmap_model,
    read_known_cameras,
    read_transforms_json,
    reconstruction_from_camera_set,
    write_colmap_model,
    write_transforms_json,
)
from pipeline.io.stage_inputs import read_cameras
from pipeline.params import SfmParams
from tests._sfm_helpers import assert_same_cameras, frames_from_folder, random_cameras, run_stage
from tests._shared import require_shared

REPO = Path(__file__).resolve().parents[1]



# --- known cameras: transforms.json, COLMAP, IDR npz --------------------------------------------
@pytest.mark.parametrize("per_frame", [False, True])
def test_transforms_json_round_trip(tmp_path, per_frame):
    cams = random_cameras(5, per_frame)
    write_transforms_json(tmp_path / "transforms.json", cams, "../frames/images/")
    d = read_json(tmp_path / "transforms.json")
    assert d["frames"][0]["file_path"] == "../frames/images/frame_000000.png"
    # nerfstudio / instant-ngp put pixel centres at +0.5: cx moves by half a pixel.
    assert d["cx"] == pytest.approx(cams.intrinsics[0].cx + 0.5)
    assert_same_cameras(read_transforms_json(tmp_path / "transforms.json"), cams)


def test_transforms_json_instant_ngp_angle_only():
    c2w_gl = np.eye(4)
    c2w_gl[:3, 3] = [0.0, 0.0, 2.0]  # on +z looking down -z (OpenGL camera)
    d = {"camera_angle_x": 2 * np.arctan(400 / 500),
         "frames": [{"file_path": "./train/r_0", "transform_matrix": c2w_gl.tolist()}]}  # fmt: skip
    cams = camera_set_from_transforms(d, image_size=(800, 800))
    k = cams.intrinsics[0]
    assert (k.width, k.height, k.fx, k.fy) == (800, 800, pytest.approx(500), pytest.approx(500))
    assert (k.cx, k.cy) == (399.5, 399.5)
    # OpenCV camera z looks along world -z; the world origin is 2 in front.
    np.testing.assert_allclose(cams.cam_from_world[0] @ [0, 0, 0, 1], [0, 0, 2, 1], atol=1e-12)
    with pytest.raises(InputError, match="image size"):
        camera_set_from_transforms(d)
    with pytest.raises(InputError, match="camera_model"):
        camera_set_from_transforms({**d, "camera_model": "OPENCV_FISHEYE"}, (800, 800))


@pytest.mark.parametrize("per_frame", [False, True])
def test_colmap_model_round_trip(tmp_path, per_frame):
    cams = random_cameras(4, per_frame, seed=1)
    write_colmap_model(tmp_path / "bin", cams)
    assert (tmp_path / "bin" / "images.bin").exists()
    assert_same_cameras(read_colmap_model(tmp_path / "bin"), cams)
    (tmp_path / "txt").mkdir()
    reconstruction_from_camera_set(cams).write_text(tmp_path / "txt")
    assert_same_cameras(read_known_cameras(tmp_path / "txt", (1, 1)), cams, tol=1e-6)


def test_known_cameras_renamed_and_scaled_to_frames():
    cams = random_cameras(4, per_frame=False)  # for 640x480 source images
    frames = [{"name": f"frame_{i:06d}.png", "source_name": "", "source_index": i}
              for i in (0, 2, 3, 7)]  # fmt: skip
    out = known_cameras_for_frames(cams, frames, (320, 240), scale=0.5)
    assert out.names == ["frame_000000.png", "frame_000002.png", "frame_000003.png"]
    assert out.unregistered == ["frame_000007.png"]
    assert out.intrinsics[0] == cams.intrinsics[0].scaled(0.5)
    np.testing.assert_array_equal(out.cam_from_world, cams.cam_from_world[[0, 2, 3]])
    with pytest.raises(InputError, match="aspect"):
        known_cameras_for_frames(cams, frames, (320, 320), scale=0.5)


def test_known_cameras_match_by_source_stem_or_bare_index_only():
    cams = random_cameras(3, per_frame=False)
    folder = [{"name": "a.png", "source_name": "a.jpg", "source_index": 0},
              {"name": "frame_000002.png", "source_name": "b.jpg", "source_index": 1}]  # fmt: skip
    by_stem = replace(cams, names=["x.jpg", "A.jpg", "b.jpg"])  # stems are case-sensitive
    assert known_cameras_for_frames(by_stem, folder, (640, 480)).names == ["frame_000002.png"]
    by_stem = replace(cams, names=["x.jpg", "a.jpg", "b.jpg"])
    matched = known_cameras_for_frames(by_stem, folder, (640, 480))
    np.testing.assert_array_equal(matched.cam_from_world, cams.cam_from_world[[1, 2]])
    indexed = replace(cams, names=["0", "1", "2"])  # npz cameras: by source_index
    matched = known_cameras_for_frames(indexed, folder, (640, 480))
    np.testing.assert_array_equal(matched.cam_from_world, cams.cam_from_world[[0, 1]])
    # Numbers inside names never match: "frame_00002" is not our frame 2 of another sampling.
    video = [{"name": "frame_000002.png", "source_name": "", "source_index": 2}]
    renumbered = replace(cams, names=["frame_00000.png", "frame_00001.png", "frame_00002.png"])
    with pytest.raises(InputError, match="no camera matches"):
        known_cameras_for_frames(renumbered, video, (640, 480))


def test_fox_reference_transforms_json_reads():
    path = require_shared("real", "fox", "transforms.json")
    cams = read_transforms_json(path)
    raw = read_json(path)
    assert len(cams) == len(raw["frames"]) == 67 and len(cams.intrinsics) == 1
    k = cams.intrinsics[0]
    assert (k.width, k.height, k.fx, k.k1) == (1080, 1920, raw["fl_x"], raw["k1"])
    assert k.cx == pytest.approx(raw["cx"] - 0.5) and k.k3 == 0.0


@pytest.fixture(scope="module")
def dtu_frames(tmp_path_factory):
    """DTU scan37 through our frames stage at 400 px (names 000000.png ..., scale 0.25)."""
    images = require_shared("real", "dtu_scan37", "image_jpg")
    return frames_from_folder(images, tmp_path_factory.mktemp("dtu") / "dtu", max_side_px=400)


def test_dtu_npz_cameras_agree_with_llff_poses_and_masks():
    root = require_shared("real", "dtu_scan37")
    cams = read_cameras_npz(root / "cameras_sphere.npz", (1600, 1200))
    assert len(cams) == 49
    # LLFF poses_bounds.npy: camera-to-world columns [down, right, backwards], then H W f.
    llff = np.load(root / "poses_bounds.npy")[:, :15].reshape(-1, 3, 5)
    world_from_cam = np.tile(np.eye(4), (len(llff), 1, 1))
    world_from_cam[:, :3, :3] = np.stack([llff[:, :, 1], llff[:, :, 0], -llff[:, :, 2]], axis=-1)
    world_from_cam[:, :3, 3] = llff[:, :, 3]
    rot, centre, _ = pose_errors(cams.cam_from_world, np.linalg.inv(world_from_cam))
    # LLFF's poses are an independent COLMAP run with the principal point at the image
    # centre, 23 px (0.45 deg) from DTU's calibrated one: agreement to ~1 deg, not better.
    assert np.median(rot) < 0.6 and rot.max() < 1.0
    assert np.median(centre) < 0.01 * np.ptp(world_from_cam[:, :3, 3], 0).max()
    assert len(cams.intrinsics) == 1  # 49 copies of one calibration, shared
    assert cams.intrinsics[0].fx == pytest.approx(llff[0, 2, 4], rel=0.03)
    # The object's mask centroids triangulate to one point that reprojects into every mask.
    views = range(0, 49, 6)
    masks = [cv2.imread(str(root / "mask" / f"{i:03d}.png"), cv2.IMREAD_GRAYSCALE) > 127
             for i in views]  # fmt: skip
    centroids = [np.argwhere(m).mean(0)[::-1] for m in masks]  # (x, y)
    proj = [cams.intrinsics_of(i).K @ cams.cam_from_world[i, :3] for i in views]
    rows = [row for p, (x, y) in zip(proj, centroids, strict=True)
            for row in (x * p[2] - p[0], y * p[2] - p[1])]  # fmt: skip
    point = np.linalg.svd(np.array(rows))[2][-1]
    for p, m in zip(proj, masks, strict=True):
        u, v, w = p @ point
        assert w / point[3] > 0, "object behind the camera"
        assert m[int(round(v / w)), int(round(u / w))], "triangulated object centre outside mask"


def test_stage_known_npz_cameras(tmp_path, dtu_frames):
    npz = require_shared("real", "dtu_scan37", "cameras_sphere.npz")
    out, metrics = run_stage(tmp_path, dtu_frames, "dtu", SfmParams(), cameras=str(npz))
    cams = read_cameras(out)
    full = read_cameras_npz(npz, (1600, 1200))
    assert cams.names[:2] == ["000000.png", "000001.png"] and len(cams) == 49
    assert cams.unregistered == [] and metrics["registered_ratio"] == 1.0
    assert cams.intrinsics_of(5) == full.intrinsics_of(5).scaled(0.25)
    np.testing.assert_array_equal(cams.cam_from_world, full.cam_from_world)
    assert "idr_npz" in metrics["source"]
    # transforms.json points at the frames; later stages read the same files as after SfM.
    first = read_json(out / "transforms.json")["frames"][0]["file_path"]
    assert (out / first).resolve() == (dtu_frames / "images" / "000000.png").resolve()
    assert_same_cameras(read_colmap_model(out / "colmap"), cams, tol=1e-6)


def test_stage_known_cameras_missing_frames_is_error(tmp_path, dtu_frames):
    cams = read_cameras_npz(
        require_shared("real", "dtu_scan37", "cameras_sphere.npz"), (1600, 1200)
    )
    write_transforms_json(tmp_path / "t.json", cams.subset(cams.names[:30]), "")
    with pytest.raises(ReconstructionError, match="000048.png") as err:
        run_stage(tmp_path, dtu_frames, "dtu", SfmParams(), cameras=str(tmp_path / "t.json"))
    assert "000029.png" not in str(err.value)
    assert not (tmp_path / "sfm" / "dtu").exists()


def test_cli_known_cameras_and_error_exit(tmp_path, dtu_frames):
    npz = require_shared("real", "dtu_scan37", "cameras_sphere.npz")
    params = tmp_path / "params.yaml"
    dtu = f"dtu: {{path: {npz.parent / 'image_jpg'}, cameras: {npz}}}"
    params.write_text(f"videos:\n  {dtu}\nsfm: {{min_registered_ratio: 0.9}}\n")

    def cli(video):
        args = {
            "params": params,
            "video": video,
            "in-frames": dtu_frames,
            "work": tmp_path,
            "out-sfm": tmp_path / "sfm" / video,
            "out-metrics": tmp_path / "m" / "x.json",
        }
        cmd = [sys.executable, "-m", "stages.sfm"]
        cmd += [a for k, v in args.items() for a in (f"--{k}", str(v))]
        return subprocess.run(cmd, cwd=REPO, capture_output=True, text=True, timeout=120)

    ok = cli("dtu")
    assert ok.returncode == 0, ok.stderr
    assert read_json(tmp_path / "m" / "x.json")["n_registered"] == 49
    assert (tmp_path / "sfm" / "dtu" / "transforms.json").is_file()
    # a missing cameras file is caught by the params check, naming the key
    params.write_text(f"videos:\n  {dtu}\n  bad: {{path: {npz.parent / 'image_jpg'}, "
                      f"cameras: {tmp_path / 'missing.json'}}}\n")  # fmt: skip
    bad = cli("bad")
    assert "videos.bad.cameras" in bad.stderr
    assert bad.returncode == 2 and "stage=sfm, video=bad" in bad.stderr
    assert "missing.json" in bad.stderr and not (tmp_path / "sfm" / "bad").exists()
