"""End to end: `dvc repro` on the embedded demo capture, scored against its ground truth.

One run (session scope, tests/conftest.py, in a temporary copy of the project:
tests/_dvc_project.py) serves every check: SfM accuracy, marker scale, masks, per-video
fields and partial meshes, the DVC graph's content hashing and bad input (and the mask
tests of tests/test_mask_capture.py read its masks). The copy trains the fields with the
`quick` preset and a smaller fan-in (FIELD_OVERRIDES, FAN_IN_OVERRIDES) to keep the
default test run short.
"""

from __future__ import annotations

import json
import os
import sys
import time
from pathlib import Path

import cv2
import numpy as np
import pytest
import yaml

from pipeline.cameras import CameraSet
from pipeline.geometry import (
    camera_centers,
    pose_errors,
    rotation_angle_deg,
    similarity_scale,
    transform_points,
)
from pipeline.io.atomic import read_json
from pipeline.io.capture import read_ground_truth
from pipeline.io.masks import read_masks
from tests._dvc_project import (
    FAN_IN,
    N_EVAL,
    PER_VIDEO,
    VIDEOS,
    dvc,
    ran_stages,
    sh,
)


def test_repro_runs_every_stage(project, front_end_repro, repro):
    ran = ran_stages(front_end_repro) | ran_stages(repro)
    assert ran == {f"{s}@{v}" for s in PER_VIDEO for v in VIDEOS} | set(FAN_IN)
    for v in VIDEOS:
        assert (project / f"data/sfm/{v}/cameras.json").exists()
        assert (project / f"data/sfm/{v}/transforms.json").exists()
        assert (project / f"data/sfm/{v}/colmap/images.bin").exists()
        assert (project / f"data/markers/{v}.json").exists()
        assert (project / f"data/fields/{v}/model.pt").exists()
        assert (project / f"data/plots/field/{v}.csv").exists()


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


# --- fan-in: registration, joint field, final mesh, exports ------------------------------
def test_registration_finds_the_flip(project, repro):
    gt = read_ground_truth(project / "data/capture/ground_truth.json")
    reg = read_json(project / "data/register/transforms.json")
    assert reg["reference"] == "upright" and reg["videos"]["flipped"]["method"] == "auto"
    wfo = {v: gt.videos[v].world_from_object for v in VIDEOS}
    truth = wfo["upright"] @ np.linalg.inv(wfo["flipped"])  # flipped board -> upright board
    got = np.asarray(reg["videos"]["flipped"]["ref_from_video"])
    assert rotation_angle_deg(got[:3, :3] @ truth[:3, :3].T) <= 2.0
    # the object's points land within 2 mm RMS of their true place (the translation of
    # the 4x4 itself also carries the rotation error times the board-to-object distance)
    pts = gt.object_mesh("flipped").vertices
    err = transform_points(got, pts) - transform_points(truth, pts)
    assert np.sqrt((err**2).sum(1).mean()) <= 0.002
    # what the later stages read: the joint field's refinement of it (off in the quick
    # preset this test runs: the registration as it is; the default's is benchmarked)
    refined = read_json(project / "data/refined/transforms.json")
    np.testing.assert_allclose(refined["videos"]["flipped"]["ref_from_video"], got, atol=1e-12)
    assert refined["videos"]["flipped"]["refinement"]["rotation_deg"] == 0


def test_manual_points_on_the_reconstructed_meshes_agree_with_auto(project, repro, tmp_path):
    """The manual path on the fields' own partial meshes: four box corners clicked ~2 mm
    off in each video's board frame; ICP from there lands where the automatic search did."""
    gt = read_ground_truth(project / "data/capture/ground_truth.json")
    corners = np.array([[0, 0, 0], [0.07, 0, 0.11], [0.07, 0.05, 0], [0, 0.05, 0.11]])
    corners = corners - [0.035, 0.025, 0]  # the demo box, centred in x, y
    rng = np.random.default_rng(1)
    clicked = {v: transform_points(gt.videos[v].world_from_object, corners)
               + rng.normal(0, 0.002, (4, 3)) for v in VIDEOS}  # fmt: skip
    params = yaml.safe_load((project / "params.yaml").read_text())
    params["register"]["points"] = {"flipped": [
        {"ref": a.tolist(), "video": b.tolist()}
        for a, b in zip(clicked["upright"], clicked["flipped"], strict=True)]}  # fmt: skip
    (tmp_path / "params.yaml").write_text(yaml.safe_dump(params, sort_keys=False))
    out = tmp_path / "transforms.json"
    sh(project, sys.executable, "-m", "stages.register", "--params", str(tmp_path / "params.yaml"),
        "--in-partial", "data/partial", "--in-masks", "data/masks", "--in-frames", "data/frames",
        "--in-sfm", "data/sfm", "--in-markers", "data/markers",
        "--in-scale", "data/fused/scale.json", "--out-register", str(out),
        "--out-metrics", str(tmp_path / "metrics.json"))  # fmt: skip
    manual = read_json(out)["videos"]["flipped"]
    auto = read_json(project / "data/register/transforms.json")["videos"]["flipped"]
    assert manual["method"] == "manual" and auto["method"] == "auto"
    got, ref = np.asarray(manual["ref_from_video"]), np.asarray(auto["ref_from_video"])
    pts = gt.object_mesh("flipped").vertices
    rms_mm = 1e3 * np.sqrt(((transform_points(got, pts) - transform_points(ref, pts)) ** 2)
                           .sum(1).mean())  # fmt: skip
    assert rotation_angle_deg(got[:3, :3] @ ref[:3, :3].T) <= 0.5 and rms_mm <= 1.0, rms_mm


def test_final_mesh_is_complete_metric_and_closed(project, repro):
    from pipeline.io.field import read_ply
    from pipeline.render.compare import distances_to_mesh, surface_samples

    gt = read_ground_truth(project / "data/capture/ground_truth.json")
    truth = gt.object_mesh("upright")
    verts, faces, colors = read_ply(project / "data/out/mesh.ply")
    pts, _ = surface_samples(truth.vertices, truth.triangles, 20000)
    completeness = distances_to_mesh(pts, verts, faces)
    accuracy = distances_to_mesh(verts, truth.vertices, truth.triangles)
    # quick fields (the default joint preset is benchmarked): mean 1.5 mm each way
    assert accuracy.mean() < 0.0015 and completeness.mean() < 0.0015
    bottom = pts[:, 2] < 1e-4  # the face on the table, seen only by the flipped video
    assert (completeness[bottom] < 0.003).mean() > 0.8
    mesh = read_json(project / "data/metrics/mesh.json")
    assert mesh["closed"] and mesh["watertight"]  # open3d's sense: no crossing faces either
    dims = read_json(project / "data/out/dimensions.json")["upright"]["extents_mm"]
    # the demo box, mm; a quick field bulges a few mm at the extremes, +4 to +6.2 mm over
    # runs (SfM and masks are multi-threaded); a scale error would be proportional
    # (the default joint field's +2 mm is benchmarked)
    np.testing.assert_allclose(dims, [70.0, 50.0, 110.0], atol=8.0)


def test_exports_reload_with_texture(project, repro):
    import trimesh

    out = project / "data/out/textured"
    for name in ("mesh.obj", "mesh.mtl", "mesh.png", "mesh.glb"):
        assert (out / name).stat().st_size > 0, name
    glb = trimesh.load(out / "mesh.glb", force="mesh", process=False)
    assert glb.visual.kind == "texture" and glb.visual.material.baseColorTexture is not None
    decimated = read_json(project / "data/metrics/decimate.json")
    assert len(glb.faces) == decimated["faces_out"] and decimated["watertight"]
    lo, hi = glb.bounds
    assert 0.09 < np.max(hi - lo) < 0.13  # metres: the 110 mm box


def test_evaluation_and_report(project, repro):
    m = read_json(project / "data/eval/metrics.json")
    assert m["protocol"]["frames"] == N_EVAL
    # rerendered at the frames, the frame-baked texture beats vertex colours (issue 5)
    assert m["textured"]["masked"]["psnr"] > m["vertex_colors"]["masked"]["psnr"]
    assert m["textured"]["mask_iou_mean"] > 0.9
    rows = (project / "data/eval/frames.csv").read_text().splitlines()
    assert len(rows) == N_EVAL + 1  # header + one row per evaluated frame
    assert len(list((project / "data/eval/side_by_side").glob("*.jpg"))) == N_EVAL
    html = (project / "data/out/report.html").read_text()
    assert "<model-viewer" in html and 'id="glb-data"' in html  # viewer and mesh inlined


def test_mesh_resolution_experiment_reruns_only_mesh_and_after(project, repro):
    before = sh(project, "git", "stash", "list").stdout
    proc = dvc(project, "exp", "run", "-S", "mesh.resolution=96")
    ran = ran_stages(proc)
    assert ran == {"mesh", "decimate", "texture", "evaluate", "report"}, ran
    m = read_json(project / "data/metrics/mesh.json")
    assert m["resolution"] == 96
    # back to the committed params and outputs for the tests that follow
    # params.yaml, dvc.lock and the uncached metrics/plots are in git (the repro commit),
    # the cached outputs in DVC's cache
    sh(project, "git", "checkout", "--", ".")
    dvc(project, "checkout", "--force")
    assert sh(project, "git", "stash", "list").stdout == before
    assert "changed" not in dvc(project, "status").stdout


SWEEP = (64, 96)


def _exp_rows(shown: list) -> dict[int, dict]:
    """`dvc exp show --json` -> {mesh.resolution: mesh metrics} of the experiments."""
    rows = {}
    for base in shown:
        for exp in base.get("experiments") or []:
            for rev in exp.get("revs") or []:
                data = rev.get("data") or {}
                res = data.get("params", {}).get("params.yaml", {}).get("data", {})
                mesh = data.get("metrics", {}).get("data/metrics/mesh.json", {}).get("data")
                if mesh:
                    rows[int(res["mesh"]["resolution"])] = mesh
    return rows


@pytest.mark.slow
def test_queued_resolution_sweep(project, repro):
    """The README's sweep: queued experiments, one worker, then a table of resolution vs
    mesh size, time and metrics. Each experiment reruns mesh and the stages after it."""
    head = sh(project, "git", "rev-parse", "HEAD").stdout
    dvc(project, "exp", "run", "--queue", "-S", f"mesh.resolution={','.join(map(str, SWEEP))}")
    dvc(project, "queue", "start", "-j", "1")
    deadline = time.monotonic() + 1800
    while time.monotonic() < deadline:
        status = dvc(project, "queue", "status").stdout
        if not any(w in status for w in ("Queued", "Running")):
            break
        time.sleep(10)
    assert "Failed" not in status, status
    rows = _exp_rows(json.loads(dvc(project, "exp", "show", "--json").stdout))
    assert set(rows) >= set(SWEEP), (rows.keys(), status)
    faces = [rows[r]["faces"] for r in SWEEP]
    assert faces == sorted(faces) and faces[0] < faces[-1]  # finer grid, more faces
    assert all(rows[r]["resolution"] == r and rows[r]["closed"] for r in SWEEP)
    table = dvc(project, "exp", "show", "--md", "--only-changed").stdout
    assert "mesh.resolution" in table and "psnr" in table.lower()
    # queued experiments never touch the workspace
    assert sh(project, "git", "rev-parse", "HEAD").stdout == head
    assert "changed" not in dvc(project, "status").stdout
    dvc(project, "exp", "remove", "--all-commits")


def test_changing_one_video_reruns_only_its_branch(project, repro):
    assert "changed" not in dvc(project, "status").stdout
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
    status = dvc(project, "status").stdout
    assert "frames@upright" in status and "flipped" not in status
    # Rerun the branch's first two stages (the new frames flow into SfM; the rest would
    # retrain fields: minutes, and DVC's status already says what they would do).
    ran = ran_stages(dvc(project, "repro", "sfm@upright"))
    assert ran == {"frames@upright", "sfm@upright"}, ran
    left = _changed_stages(dvc(project, "status").stdout)
    # the stages that read the new frames or SfM, then at most the rest of the branch and
    # the fan-in (it reads every video's outputs); never flipped's
    readers = {"marker@upright", "mask@upright", "field@upright"}
    assert readers <= left <= {f"{s}@upright" for s in PER_VIDEO} | set(FAN_IN), left


def test_params_typo_fails_naming_key(project, repro):
    params = project / "params.yaml"
    original = params.read_text()
    raw = yaml.safe_load(original)
    raw["sfm"]["overlapp"] = 3
    params.write_text(yaml.safe_dump(raw))
    try:
        proc = dvc(project, "repro", "--force", "-s", "sfm@flipped", check=False)
        assert proc.returncode != 0
        assert "sfm.overlapp" in proc.stderr + proc.stdout
        assert "stage=sfm, video=flipped" in proc.stderr + proc.stdout
        assert not (project / "data/sfm/flipped").exists()  # no partial output
    finally:
        params.write_text(original)
        dvc(project, "checkout", "--force", "sfm@flipped")  # later tests read its outputs
        sh(project, "git", "checkout", "--", ".")  # its metrics (in git, not DVC's cache)


# --- masks, fields, partial meshes ---------------------------------------------------------
def _iou(a: np.ndarray, b: np.ndarray) -> float:
    return float((a & b).sum() / max((a | b).sum(), 1))


@pytest.mark.parametrize("video", VIDEOS)
def test_masks_match_ground_truth(project, repro, video):
    gt = read_ground_truth(project / "data/capture/ground_truth.json").videos[video]
    manifest = read_json(project / f"data/frames/{video}/manifest.json")
    index = {f["name"]: f["source_index"] for f in manifest["frames"]}
    mask_manifest, masks = read_masks(project / f"data/masks/{video}")
    assert len(masks) >= 0.9 * len([f for f in manifest["frames"] if f["kept"]])
    ious = [_iou(m, gt.mask(index[name])) for name, m in masks.items()]
    assert np.mean(ious) >= 0.95 and min(ious) >= 0.85, ious
    assert (project / f"data/masks/{video}/contact_sheet.jpg").exists()


@pytest.mark.parametrize("video", VIDEOS)
def test_partial_mesh_in_board_frame(project, repro, video):
    import open3d as o3d

    mesh = o3d.io.read_triangle_mesh(str(project / f"data/partial/{video}.ply"))
    assert len(mesh.triangles) > 1000 and mesh.has_vertex_colors()
    gt = read_ground_truth(project / "data/capture/ground_truth.json")
    truth = gt.object_mesh(video)
    lo, hi = truth.vertices.min(0), truth.vertices.max(0)
    got = np.asarray(mesh.vertices)
    # Metres in the board frame (a wrong frame or SfM units miss by far more): around
    # the true box and spanning most of it. The slack is the quick field's current
    # overshoot (~2.5 cm below the unseen bottom, issue 4); accuracy is benchmarked.
    assert np.all(got.min(0) > lo - 0.03) and np.all(got.max(0) < hi + 0.03)
    assert np.all((got.max(0) - got.min(0)) > 0.8 * (hi - lo))


def _changed_stages(status: str) -> set[str]:
    return {line.rstrip(":").strip() for line in status.splitlines()
            if line and not line.startswith("\t") and line.rstrip().endswith(":")}  # fmt: skip


def _with_params(project: Path, edit) -> set[str]:
    """Stages whose params change when params.yaml is edited with ``edit(raw)`` (from
    `dvc status --json`: only params changes count, so stages that earlier tests left
    stale for other reasons do not blur the answer); the file is restored."""
    params = project / "params.yaml"
    original = params.read_text()
    raw = yaml.safe_load(original)
    edit(raw)
    params.write_text(yaml.safe_dump(raw))
    try:
        status = json.loads(dvc(project, "status", "--json").stdout or "{}")
    finally:
        params.write_text(original)
    return {stage for stage, changes in status.items() if _params_changed(changes)}


def _params_changed(changes: list) -> bool:
    for change in changes:
        deps = change.get("changed deps", {}) if isinstance(change, dict) else {}
        if isinstance(deps.get("params.yaml"), dict):
            return True
    return False


def test_mask_params_rerun_only_masks_and_after(project, repro):
    def edit(raw):
        raw["mask"]["grabcut_iters"] += 1

    changed = _with_params(project, edit)
    assert {f"mask@{v}" for v in VIDEOS} <= changed
    assert not any(s.split("@")[0] in ("frames", "sfm", "marker") for s in changed), changed


def test_partial_mesh_resolution_reextracts_only(project, repro):
    def edit(raw):
        raw["partial_mesh"]["resolution"] = 64

    changed = _with_params(project, edit)
    assert changed == {f"partial_mesh@{v}" for v in VIDEOS}, changed
