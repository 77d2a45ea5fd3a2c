"""sfm stage: pycolmap SfM on real photos, failure reporting, resume (known cameras:
test_sfm_known_cameras.py).

Expensive runs are module-scoped fixtures shared by the tests that read them.
"""

from __future__ import annotations

import json
import time
from pathlib import Path

import cv2
import numpy as np
import pytest

from pipeline.errors import ReconstructionError
from pipeline.geometry import look_at_cam_from_world, make_transform, pose_errors
from pipeline.io.atomic import read_json
from pipeline.io.cameras import (
    camera_set_from_transforms,
    decompose_projection,
    read_colmap_model,
    read_transforms_json,
)
from pipeline.io.sfm_workspace import SfmWorkspace, file_digests
from pipeline.io.stage_inputs import read_cameras
from pipeline.params import SfmParams
from pipeline.sfm import _extract, cache_keys, run_sfm, sequential_pairs
from tests._sfm_helpers import (
    assert_same_cameras,
    frames_from_folder,
    random_cameras,
    run_stage,
    write_frames_dir,
)
from tests._shared import require_shared

FOX_MAX_SIDE_PX = 640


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
