"""sfm stage: pycolmap SfM on real photos, known-camera imports, failure reporting, resume.

Expensive runs are module-scoped fixtures shared by the tests that read them.
"""

from __future__ import annotations

import json
import subprocess
import sys
import time
from dataclasses import replace
from pathlib import Path

import cv2
import numpy as np
import pytest

from pipeline.cameras import CameraSet, Intrinsics
from pipeline.errors import InputError, ReconstructionError
from pipeline.geometry import look_at_cam_from_world, make_transform, pose_errors
from pipeline.io.atomic import read_json, write_json
from pipeline.io.cameras import (
    camera_set_from_transforms,
    decompose_projection,
    known_cameras_for_frames,
    read_cameras_npz,
    read_colmap_model,
    read_known_cameras,
    read_transforms_json,
    reconstruction_from_camera_set,
    write_colmap_model,
    write_transforms_json,
)
from pipeline.io.sfm_workspace import SfmWorkspace, file_digests
from pipeline.io.stage_inputs import read_cameras
from pipeline.params import FramesParams, SfmParams, VideoParams
from pipeline.sfm import _extract, cache_keys, run_sfm, sequential_pairs
from stages import frames as frames_stage
from stages import sfm as sfm_stage
from tests._shared import require_shared

REPO = Path(__file__).resolve().parents[1]
FOX_MAX_SIDE_PX = 640


# --- helpers ---------------------------------------------------------------------------------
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


# --- pure parts ------------------------------------------------------------------------------
def test_sequential_pairs_window_and_loop_closure():
    pairs = sequential_pairs(20, overlap=3, loop_closure_stride=5)
    assert pairs == sorted(set(pairs)) and all(i < j for i, j in pairs)
    window = {(i, j) for i in range(20) for j in range(i + 1, min(20, i + 4))}
    loop = {(0, 5), (0, 10), (0, 15), (5, 10), (5, 15), (10, 15)}
    assert set(pairs) == window | loop
    assert set(sequential_pairs(20, 3, 0)) == window


def test_cache_keys_separate_features_from_matching():
    names, sizes = ["a.png", "b.png"], ["d1", "d2"]
    base = cache_keys(names, sizes, SfmParams())
    assert cache_keys(names, sizes, SfmParams()) == base
    other_match = cache_keys(names, sizes, SfmParams(overlap=3))
    assert other_match["features"] == base["features"] and other_match["matches"] != base["matches"]
    other_frames = cache_keys(names, ["d1", "d3"], SfmParams())
    assert other_frames["features"] != base["features"]
    assert other_frames["matches"] != base["matches"]


def test_decompose_projection_recovers_k_and_pose_for_any_sign_and_scale():
    k = np.array([[800.0, 0, 330], [0, 790, 250], [0, 0, 1]])
    cam_from_world = look_at_cam_from_world([0.3, -0.4, 0.5], [0, 0, 0])
    p = k @ cam_from_world[:3]
    for s in (1.0, 3.7, -0.02):
        k2, cfw2 = decompose_projection(s * p)
        np.testing.assert_allclose(k2, k, atol=1e-6)
        np.testing.assert_allclose(cfw2, cam_from_world, atol=1e-9)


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
    params.write_text(
        f"videos:\n  dtu: {{path: x, cameras: {npz}}}\n  bad: {{path: x, "
        f"cameras: {tmp_path / 'missing.json'}}}\nsfm: {{min_registered_ratio: 0.9}}\n"
    )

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
    bad = cli("bad")
    assert bad.returncode == 2 and "stage=sfm, video=bad" in bad.stderr
    assert "missing.json" in bad.stderr and not (tmp_path / "sfm" / "bad").exists()


# --- SfM on real photos -------------------------------------------------------------------------
@pytest.fixture(scope="module")
def fox_sfm(tmp_path_factory):
    """The fox photos through our frames stage (max side 640) and the sfm stage (defaults)."""
    images = require_shared("real", "fox", "images")
    tmp = tmp_path_factory.mktemp("fox")
    frames = frames_from_folder(images, tmp / "frames" / "fox", FOX_MAX_SIDE_PX)
    t0 = time.perf_counter()
    out, metrics = run_stage(tmp, frames, "fox", SfmParams())
    metrics["test_wall_s"] = time.perf_counter() - t0
    print(f"\nfox SfM: {json.dumps(metrics['wall_time_s'])}")
    return frames, out, metrics


def test_fox_registers_and_matches_reference_poses(fox_sfm):
    frames, out, metrics = fox_sfm
    n_images = len(list(require_shared("real", "fox", "images").glob("*.jpg")))
    cams = read_cameras(out)
    assert len(cams) >= 0.9 * n_images and metrics["n_registered"] == len(cams)
    assert len(cams.intrinsics) == 1 and cams.units == "sfm"
    ref = read_transforms_json(require_shared("real", "fox", "transforms.json"))
    by_stem = {Path(n).stem: i for i, n in enumerate(ref.names)}
    ref_cfw = ref.cam_from_world[[by_stem[Path(n).stem] for n in cams.names]]
    rot, _, _ = pose_errors(cams.cam_from_world, ref_cfw)
    print(f"fox rotation error vs reference: median {np.median(rot):.3f} max {rot.max():.3f} deg")
    assert np.median(rot) <= 1.0
    # One OPENCV camera with refined focal length and distortion, principal point kept.
    k, k_ref = cams.intrinsics[0], ref.intrinsics[0].scaled(FOX_MAX_SIDE_PX / 1920)
    assert k.fx == pytest.approx(k_ref.fx, rel=0.01) and k.k1 == pytest.approx(k_ref.k1, abs=0.01)
    assert (k.cx, k.cy) == ((k.width - 1) / 2, (k.height - 1) / 2) and k.k3 == 0.0


def test_fox_outputs_readable_by_others(fox_sfm):
    frames, out, metrics = fox_sfm
    cams = read_cameras(out)
    # transforms.json: same cameras, image paths relative to it that exist.
    t = read_json(out / "transforms.json")
    assert all((out / f["file_path"]).is_file() for f in t["frames"])
    assert_same_cameras(read_transforms_json(out / "transforms.json"), cams, tol=1e-9)
    # colmap/: the binary model with points; our cameras are its registered images.
    model = read_colmap_model(out / "colmap")
    assert_same_cameras(model, cams, tol=1e-9)
    for key in ("registered_ratio", "n_points", "mean_reprojection_error_px", "mean_track_length",
                "mapper", "fallback_used", "wall_time_s"):  # fmt: skip
        assert key in metrics
    assert metrics["mapper"] == "global" and not metrics["fallback_used"]
    assert 0 < metrics["mean_reprojection_error_px"] < 1.5 and metrics["mean_track_length"] > 3


# --- too few registered, resume, determinism ---------------------------------------------------
@pytest.fixture(scope="module")
def mixed_frames(tmp_path_factory):
    """10 fox photos then 3 frames that cannot register: 2 DTU photos (another scene) and a
    blank image, all 270x480."""
    fox = sorted(require_shared("real", "fox", "images").glob("*.jpg"))[:10]
    dtu = [require_shared("real", "dtu_scan37", "image_jpg", f"{i:06d}.jpg") for i in (0, 30)]
    size = (270, 480)
    images = [(p.stem + ".png", cv2.resize(cv2.imread(str(p)), size, interpolation=cv2.INTER_AREA))
              for p in fox]  # fmt: skip
    for p in dtu:
        crop = cv2.imread(str(p))[:, 462:1138]  # portrait crop of the 1600x1200 photo
        images.append(
            (f"zz_dtu_{p.stem}.png", cv2.resize(crop, size, interpolation=cv2.INTER_AREA))
        )
    images.append(("zz_blank.png", np.full((size[1], size[0], 3), 128, np.uint8)))
    return write_frames_dir(tmp_path_factory.mktemp("mixed") / "mixed", images)


UNRELATED = ["zz_dtu_000000.png", "zz_dtu_000030.png", "zz_blank.png"]


def test_too_few_registered_lists_frames_then_resumes(tmp_path, mixed_frames):
    names = [f["name"] for f in read_json(mixed_frames / "manifest.json")["frames"]]
    work = tmp_path / "work" / "mixed"
    # A run killed during feature extraction: 5 frames in the database, not marked done.
    params = SfmParams(max_num_features=2048)
    killed = SfmWorkspace(work)
    killed.prepare(cache_keys(names, file_digests(mixed_frames / "images", names), params))
    _extract(killed, mixed_frames / "images", names[:5], params)
    # 10/13 = 77 % < 80 %: global, then the incremental fallback, then an error naming frames.
    with pytest.raises(ReconstructionError) as err:
        run_stage(tmp_path, mixed_frames, "mixed", SfmParams(max_num_features=2048))
    message = str(err.value)
    assert "mixed" in message and all(n in message for n in UNRELATED)
    assert "0001.png" not in message
    assert not (tmp_path / "sfm" / "mixed").exists() and not (tmp_path / "metrics").exists()
    # Rerun with the same frames: features and matches come from the work dir.
    params = SfmParams(max_num_features=2048, min_registered_ratio=0.7)
    first = run_sfm(mixed_frames / "images", names, work, params, "mixed")
    assert first.metrics["cached"] == {"features": True, "matches": True}
    assert first.metrics["mapper"] == "global" and not first.metrics["fallback_used"]
    assert len(first.reconstruction.cameras) == 1 and len(first.cameras.intrinsics) == 1
    assert set(first.cameras.unregistered) == set(UNRELATED)
    again = run_sfm(mixed_frames / "images", names, work, params, "mixed")
    # Same seed, same database: the same poses (up to multi-threaded float summation order).
    np.testing.assert_allclose(again.cameras.cam_from_world, first.cameras.cam_from_world,
                               atol=1e-9)  # fmt: skip
    # Other matching params: features stay, matches are redone.
    other = run_sfm(mixed_frames / "images", names, work,
                    params.model_copy(update={"matcher": "exhaustive"}), "mixed")  # fmt: skip
    assert other.metrics["cached"] == {"features": True, "matches": False}
    assert other.metrics["n_pairs"] == 13 * 12 // 2


def test_sfm_no_model_is_error_with_hint(tmp_path):
    blank = [(f"b{i}.png", np.full((240, 320, 3), 40 * i, np.uint8)) for i in range(4)]
    frames = write_frames_dir(tmp_path / "blank", blank)
    with pytest.raises(ReconstructionError, match="texture"):
        run_sfm(frames / "images", [n for n, _ in blank], tmp_path / "work", SfmParams())


def test_transforms_world_change_keeps_projection():
    """The exported pose convention is the one the importer reads (guards GL/CV axes)."""
    cams = random_cameras(3, per_frame=False, seed=3)
    moved = cams.transformed(make_transform(np.eye(3), [1.0, 2.0, 3.0], 2.0))
    back = camera_set_from_transforms(moved.to_transforms_json(""))
    assert_same_cameras(back, moved)
