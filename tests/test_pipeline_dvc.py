"""End to end: `dvc repro` on the embedded demo capture, scored against its ground truth.

One run (session scope, in a temporary copy of the project) serves every check:
SfM accuracy, marker scale, the DVC graph's content hashing and bad input.
"""

from __future__ import annotations

import os
import shutil
import subprocess
import sys
from pathlib import Path

import cv2
import numpy as np
import pytest
import yaml

from pipeline.cameras import CameraSet
from pipeline.geometry import camera_centers, pose_errors, similarity_scale
from pipeline.io.atomic import read_json
from pipeline.io.capture import read_ground_truth

REPO = Path(__file__).resolve().parents[1]
VIDEOS = ("upright", "flipped")
COPY = ["pyproject.toml", "dvc.yaml", "params.yaml", "pipeline", "stages", "data/capture",
        ".dvc/config", ".dvcignore", ".gitignore"]  # fmt: skip


def _env() -> dict:
    env = dict(os.environ)
    env["PATH"] = f"{Path(sys.executable).parent}{os.pathsep}{env.get('PATH', '')}"
    for k, v in {"GIT_AUTHOR_NAME": "t", "GIT_AUTHOR_EMAIL": "t@t", "GIT_COMMITTER_NAME": "t",
                 "GIT_COMMITTER_EMAIL": "t@t", "DVC_NO_ANALYTICS": "1"}.items():  # fmt: skip
        env.setdefault(k, v)
    return env


def _sh(cwd: Path, *cmd: str, check: bool = True) -> subprocess.CompletedProcess:
    proc = subprocess.run(cmd, cwd=cwd, env=_env(), capture_output=True, text=True)
    if check and proc.returncode != 0:
        tail = f"{proc.stdout[-3000:]}\n{proc.stderr[-3000:]}"
        raise AssertionError(f"{' '.join(cmd)} failed:\n{tail}")
    return proc


def _dvc(cwd: Path, *args: str, check: bool = True) -> subprocess.CompletedProcess:
    return _sh(cwd, sys.executable, "-m", "dvc", *args, check=check)


def _ran(proc: subprocess.CompletedProcess) -> set[str]:
    out = proc.stdout + proc.stderr
    return {line.split("'")[1] for line in out.splitlines() if line.startswith("Running stage '")}


@pytest.fixture(scope="session")
def project(tmp_path_factory) -> Path:
    root = tmp_path_factory.mktemp("project")
    for rel in COPY:
        src, dst = REPO / rel, root / rel
        if not src.exists():
            continue
        dst.parent.mkdir(parents=True, exist_ok=True)
        if src.is_dir():
            shutil.copytree(src, dst, ignore=shutil.ignore_patterns("__pycache__"))
        else:
            shutil.copy2(src, dst)
    _sh(root, "git", "init", "-q")
    _sh(root, "git", "add", "-A")
    _sh(root, "git", "commit", "-qm", "copy")
    return root


@pytest.fixture(scope="session")
def repro(project) -> subprocess.CompletedProcess:
    return _dvc(project, "repro")


def test_repro_runs_every_stage(project, repro):
    ran = _ran(repro)
    assert ran == {f"{s}@{v}" for s in ("frames", "sfm", "marker") for v in VIDEOS}
    for v in VIDEOS:
        assert (project / f"data/sfm/{v}/cameras.json").exists()
        assert (project / f"data/sfm/{v}/transforms.json").exists()
        assert (project / f"data/sfm/{v}/colmap/images.bin").exists()
        assert (project / f"data/markers/{v}.json").exists()


def _scored(project: Path, video: str):
    gt = read_ground_truth(project / "data/capture/ground_truth.json").videos[video]
    cams = CameraSet.from_dict(read_json(project / f"data/sfm/{video}/cameras.json"))
    manifest = read_json(project / f"data/frames/{video}/manifest.json")
    index = {f["name"]: f["source_index"] for f in manifest["frames"]}
    gt_cam_from_world = gt.cam_from_world[[index[n] for n in cams.names]]
    marker = read_json(project / f"data/markers/{video}.json")
    return gt, cams, manifest, gt_cam_from_world, marker


@pytest.mark.parametrize("video", VIDEOS)
def test_sfm_accuracy_against_ground_truth(project, repro, video):
    _, cams, manifest, gt_cfw, _ = _scored(project, video)
    kept = [f for f in manifest["frames"] if f["kept"]]
    assert len(cams) / len(kept) >= 0.95
    rot_deg, centre_m, _ = pose_errors(cams.cam_from_world, gt_cfw)
    assert np.median(rot_deg) <= 0.2
    assert np.median(centre_m) <= 1e-3
    k = cams.intrinsics[0]
    assert k.k3 == 0.0 and abs(k.fx / 554.256 - 1) < 0.01  # the synth camera: 60 deg hfov


@pytest.mark.parametrize("video", VIDEOS)
def test_marker_scale_and_board_frame(project, repro, video):
    _, cams, _, gt_cfw, marker = _scored(project, video)
    assert marker["scaled"]
    _, _, gt_from_sfm = pose_errors(cams.cam_from_world, gt_cfw)
    true_scale = similarity_scale(gt_from_sfm)
    err = marker["scale"] / true_scale - 1
    assert abs(err) <= 3e-3
    assert abs(err) <= 3 * marker["scale_rel_sigma"]  # the reported sigma covers the error
    # world_from_sfm puts the cameras in the board frame: metres, z up
    metric = cams.transformed(np.array(marker["world_from_sfm"]), units="m")
    centre_err = np.linalg.norm(metric.centers - camera_centers(gt_cfw), axis=1)
    assert np.median(centre_err) <= 2e-3
    assert np.all(metric.centers[:, 2] > 0)  # every camera above the table


def test_outputs_are_readable_by_nerf_tools(project, repro):
    tj = read_json(project / "data/sfm/upright/transforms.json")
    frame = tj["frames"][0]
    image = cv2.imread(str(project / "data/sfm/upright" / frame["file_path"]))
    assert image is not None and image.shape[:2] == (tj["h"], tj["w"])
    assert np.asarray(frame["transform_matrix"]).shape == (4, 4)


def test_changing_one_video_reruns_only_its_branch(project, repro):
    assert "changed" not in _dvc(project, "status").stdout
    video = project / "data/capture/upright.mp4"
    cap = cv2.VideoCapture(str(video))
    frames = []
    while True:
        ok, f = cap.read()
        if not ok:
            break
        frames.append(f)
    cap.release()
    # a new take of the same video: re-encoded, slightly brighter
    tmp = video.with_suffix(".new.mp4")
    writer = cv2.VideoWriter(str(tmp), cv2.VideoWriter_fourcc(*"mp4v"), 8.0, (640, 480))
    for f in frames:
        writer.write(cv2.convertScaleAbs(f, alpha=1.0, beta=3))
    writer.release()
    os.replace(tmp, video)
    status = _dvc(project, "status").stdout
    assert "frames@upright" in status and "flipped" not in status
    ran = _ran(_dvc(project, "repro"))
    assert "frames@upright" in ran and not any("flipped" in s for s in ran)
    assert _dvc(project, "status").stdout.strip().endswith("up to date.")


def test_params_typo_fails_naming_key(project, repro):
    params = project / "params.yaml"
    original = params.read_text()
    raw = yaml.safe_load(original)
    raw["sfm"]["overlapp"] = 3
    params.write_text(yaml.safe_dump(raw))
    try:
        proc = _dvc(project, "repro", "--force", "-s", "sfm@flipped", check=False)
        assert proc.returncode != 0
        assert "sfm.overlapp" in proc.stderr + proc.stdout
        assert "stage=sfm, video=flipped" in proc.stderr + proc.stdout
        assert not (project / "data/sfm/flipped").exists()  # no partial output
    finally:
        params.write_text(original)
