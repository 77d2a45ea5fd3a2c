"""The object's bounds and the `field` / `partial_mesh` stages, on ground-truth inputs.

The demo capture (data/capture: synthetic box, exact cameras and masks) gives the
known answers: the object's true bounding box must lie inside the bounds, the sphere
must not be much bigger. The stages run end to end on a small copy of one video
(ground-truth cameras and masks, see tests/_gt_workspace.py), including a bad input
and a resume after a simulated kill that must end with identical weights.
"""

from __future__ import annotations

import csv
import json
import re

import numpy as np
import pytest
import torch
import yaml
from scipy import ndimage

from pipeline.errors import InputError
from pipeline.field.bounds import look_at_point, object_bounds
from pipeline.geometry import look_at_cam_from_world, transform_points
from pipeline.hull import VoxelGrid, render_silhouette
from pipeline.io.atomic import read_json
from pipeline.io.capture import read_ground_truth
from pipeline.io.dtu import read_idr_scan, unit_sphere
from pipeline.io.field import hull_of, load_checkpoint, read_field, read_ply
from pipeline.params import BoundsParams, FieldParams, PartialMeshParams, load_params
from stages import field as field_stage
from stages import partial_mesh as mesh_stage
from tests._gt_workspace import build_workspace
from tests._shared import REPO, require_shared

DEMO = REPO / "data" / "capture" / "ground_truth.json"
# Small and fast: 240x180 frames, every 2nd frame, a few dozen quick-preset steps
FIELD = FieldParams(preset="quick", steps=40, samples_per_step=4096, log_every=10, device="cpu")
BOUNDS = BoundsParams(coarse_resolution=48, hull_resolution=64, max_views=24)


@pytest.fixture(scope="module")
def demo():
    if not DEMO.exists():
        pytest.skip("demo capture data/capture absent")
    return read_ground_truth(DEMO)


# --- bounds ---------------------------------------------------------------------------
def _gt_masks(demo, video: str):
    v = demo.videos[video]
    return [v.mask(int(i)) for i in v.frame_index], v.cam_from_world


@pytest.mark.parametrize(("video", "board_frame"), [("upright", True), ("flipped", True),
                                                    ("upright", False)])  # fmt: skip
def test_bounds_contain_object_and_are_tight(demo, video, board_frame):
    masks, cfw = _gt_masks(demo, video)
    b = object_bounds(masks, [demo.intrinsics], cfw, BOUNDS, board_frame=board_frame,
                      occupancy_resolution=32)  # fmt: skip
    verts = demo.object_mesh(video).vertices  # [V, 3] world
    lo, hi = verts.min(0), verts.max(0)
    assert np.all(b.hull_lo <= lo + 1e-9) and np.all(b.hull_hi >= hi - 1e-9)
    unit = transform_points(b.unit_from_world, verts)
    assert np.linalg.norm(unit, axis=1).max() < 0.95  # inside the sphere, with margin
    half_diag = np.linalg.norm(hi - lo) / 2
    assert b.radius < 1.35 * half_diag  # and not much bigger than the object
    # occupancy: every object vertex in an occupied cell, most of the cube empty
    r = b.occupancy.shape[0]
    ijk = np.clip(np.floor((unit + 1) * r / 2).astype(int), 0, r - 1)
    assert b.occupancy[ijk[:, 0], ijk[:, 1], ijk[:, 2]].all()
    assert b.occupancy.mean() < 0.3
    # the hull the partial mesh is clipped to: holds the object (to a cell: voxel-centre
    # tests), ends within a few mm of it (the views surround the object), but below:
    # under the table nothing contradicts it (the table plane cuts there)
    h, c = b.hull_unit, b.hull_unit.shape[0]
    assert c == BOUNDS.clip_resolution
    ijk = np.clip(np.floor((unit + 1) * c / 2).astype(int), 0, c - 1)
    assert ndimage.binary_dilation(h)[ijk[:, 0], ijk[:, 1], ijk[:, 2]].all()
    assert h[ijk[:, 0], ijk[:, 1], ijk[:, 2]].mean() > 0.9
    idx = np.argwhere(h)
    h_lo = b.center + (-1 + idx.min(0) * 2 / c) * b.radius
    h_hi = b.center + (-1 + (idx.max(0) + 1) * 2 / c) * b.radius
    slack = 0.15 * half_diag
    assert np.all(h_lo[:2] > lo[:2] - slack) and np.all(h_hi < hi + slack), (h_lo - lo, h_hi - hi)
    if board_frame:  # the field ends at the table: no cell wholly below z = 0
        z_top = (b.center[2] + (-1 + (np.arange(r) + 1) * 2 / r) * b.radius)  # cells' tops
        assert not b.occupancy[:, :, z_top < -1e-9].any()
        np.testing.assert_allclose(transform_points(np.linalg.inv(b.unit_from_world),
                                   np.array([[0, 0, -b.keep_plane_unit[0, 3]]]))[0, 2], 0.0,
                                   atol=1e-12)  # fmt: skip
    else:
        assert b.keep_plane_unit is None


@pytest.mark.shared_data
def test_bounds_on_dtu_without_board():
    """Real photos, no board: the hull of the masks seen by most of the 49 cameras."""
    root = require_shared("real", "dtu_scan37")
    views = read_idr_scan(root, scale=0.125)  # 200x150: masks only matter here
    cfw = np.array([v.cam_from_world for v in views])
    b = object_bounds([v.mask for v in views], [v.intrinsics for v in views], cfw,
                      BoundsParams(coarse_resolution=40, hull_resolution=48),
                      board_frame=False, occupancy_resolution=32)  # fmt: skip
    centre, radius = unit_sphere(root)  # the region IDR / NeuS reconstruct (mm)
    assert np.linalg.norm(b.center - centre) < 0.5 * radius
    assert 0.6 * radius < b.radius < 1.6 * radius
    # the occupancy grid covers what every camera sees of the object
    r = b.occupancy.shape[0]
    cells = VoxelGrid.from_bounds(b.center - b.radius, b.center + b.radius, r)
    for v in views[::6]:
        sil = render_silhouette(b.occupancy, cells, v.intrinsics, v.cam_from_world)
        assert (sil & v.mask).sum() >= 0.99 * v.mask.sum()


def test_look_at_point_of_converging_cameras():
    target = np.array([0.1, -0.2, 0.05])
    eyes = [[0.5, 0, 0.3], [0, 0.6, 0.4], [-0.5, 0.1, 0.2], [0.2, -0.5, 0.5]]
    cfw = np.array([look_at_cam_from_world(e, target) for e in eyes])
    np.testing.assert_allclose(look_at_point(cfw), target, atol=1e-9)


def test_bounds_bad_input(demo):
    masks, cfw = _gt_masks(demo, "upright")
    with pytest.raises(InputError, match="at least"):
        object_bounds(masks[:2], [demo.intrinsics], cfw[:2], BOUNDS, board_frame=True)
    empty = [np.zeros_like(m) for m in masks]
    with pytest.raises(InputError, match="empty"):
        object_bounds(empty, [demo.intrinsics], cfw, BOUNDS, board_frame=True)


# --- stages ---------------------------------------------------------------------------
@pytest.fixture(scope="module")
def workspace(demo, tmp_path_factory):
    return build_workspace(demo, "upright", tmp_path_factory.mktemp("ws"), max_side_px=240,
                           every=2)  # fmt: skip


def _outputs(root, tag: str) -> dict:
    return {"field": root / f"fields/{tag}", "log": root / f"plots/{tag}.csv",
            "metrics": root / f"metrics/{tag}.json"}  # fmt: skip


def _run_field(ws, tag: str, **kw) -> dict:
    outputs = _outputs(ws.root, tag)
    inputs = {**ws.inputs, "work": ws.root / f"work/{tag}"}
    kw = {"checkpoint_every": 10, **kw}
    field_stage.main({"field": FIELD, "bounds": BOUNDS}, inputs, outputs, "upright", **kw)
    return outputs


@pytest.fixture(scope="module")
def trained(workspace):
    return _run_field(workspace, "full")


def test_field_stage_outputs(workspace, trained):
    state, info = read_field(trained["field"])
    assert info["steps"] == FIELD.steps and info["preset"] == "quick" and info["board_frame"]
    assert info["frames"] == sorted(workspace.source_index)  # every frame: all usable
    u = np.asarray(info["unit_from_world"])
    assert np.allclose(u[:3, :3], u[0, 0] * np.eye(3)) and u[0, 0] > 1  # metres -> unit
    assert "model" in state and state["occupancy"].ndim == 3
    with open(trained["log"]) as f:
        rows = list(csv.DictReader(f))
    assert [int(r["step"]) for r in rows] == [10, 20, 30, 40]
    assert {"loss", "psnr", "s_per_step"} <= set(rows[0])
    assert all(float(r["s_per_step"]) > 0 for r in rows)
    m = read_json(trained["metrics"])
    assert m["steps"] == FIELD.steps and m["n_views"] == len(workspace.source_index)
    assert np.isfinite(m["loss"]) and not m["resumed"]


def test_partial_mesh_stage(demo, workspace, trained):
    out = {"mesh": workspace.root / "partial/upright.ply",
           "metrics": workspace.root / "partial/metrics.json"}  # fmt: skip
    params = {"partial_mesh": PartialMeshParams(resolution=48, device="cpu")}
    mesh_stage.main(params, {"field": trained["field"]}, out, "upright")
    verts, faces, colors = read_ply(out["mesh"])
    assert len(faces) > 100 and colors is not None and colors.shape == verts.shape
    # metres, board frame: near the true object (a 40-step field is still coarse)
    lo, hi = demo.object_mesh("upright").bounds
    centre = (lo + hi) / 2
    assert np.linalg.norm(verts.mean(0) - centre) < 0.05
    assert verts[:, 2].min() > -1e-6  # cut at the table
    m = read_json(out["metrics"])
    assert m["vertices"] == len(verts) and m["faces"] == len(faces)
    assert m["closed"] is True and len(m["extents_mm"]) == 3  # marching cubes of a clipped field
    # clipped to the video's visual hull saved with the field: no vertex beyond it
    state, info = read_field(trained["field"])
    hull = hull_of(state)
    assert hull is not None and hull.shape == (BOUNDS.clip_resolution,) * 3
    c = hull.shape[0]
    unit = transform_points(np.asarray(info["unit_from_world"]), verts)
    ijk = np.clip(np.floor((unit + 1) * c / 2).astype(int), 0, c - 1)
    # the clip's cell of margin, plus a marching-cubes sample (interpolated between them)
    step_cells = m["voxel_mm"] / 1000 * np.asarray(info["unit_from_world"])[0, 0] * c / 2
    grown = ndimage.binary_dilation(hull, iterations=2 + int(np.ceil(step_cells)))
    assert grown[ijk[:, 0], ijk[:, 1], ijk[:, 2]].all()


def test_field_stage_without_usable_masks_fails_cleanly(demo, tmp_path, capsys):
    ws = build_workspace(demo, "upright", tmp_path, max_side_px=160, every=8,
                         unusable=set(range(1000)))  # fmt: skip
    params = tmp_path / "params.yaml"
    params.write_text("videos: {upright: {path: data/capture/upright.mp4}}\n"
                      "field:\n  preset: quick\nbounds: {}\n")  # fmt: skip
    outs = _outputs(tmp_path, "bad")
    argv = ["--params", str(params), "--video", "upright", "--work", str(tmp_path / "work")]
    argv += [f"--in-{k}={v}" for k, v in ws.inputs.items()]
    argv += [f"--out-{k}={v}" for k, v in outs.items()]
    assert field_stage.cli(argv) == 2
    err = capsys.readouterr().err
    assert "stage=field" in err and "no usable mask" in err
    assert not any(p.exists() for p in outs.values())


class _Killed(Exception):
    pass


def test_resume_after_kill_gives_identical_weights(workspace, trained, capsys):
    def kill_at_20(state: dict) -> None:
        if state["step"] == 20:
            raise _Killed

    with pytest.raises(_Killed):
        _run_field(workspace, "resumed", after_checkpoint=kill_at_20)
    outs = _outputs(workspace.root, "resumed")
    assert not any(p.exists() for p in outs.values())  # all or nothing
    capsys.readouterr()
    _run_field(workspace, "resumed")
    assert "field: resumed from step 20 (of 40)" in capsys.readouterr().err.splitlines()
    m, m_full = read_json(outs["metrics"]), read_json(trained["metrics"])
    assert m["resumed"] and m["resumed_from_step"] == 20 and m["steps_run"] == 20
    assert m["steps"] == m_full["steps"] == FIELD.steps and m["s_per_step"] > 0
    assert m_full["resumed_from_step"] is None and m_full["steps_run"] == FIELD.steps
    a, _ = read_field(trained["field"])
    b, _ = read_field(outs["field"])
    assert a["model"].keys() == b["model"].keys()
    for k in a["model"]:
        assert torch.equal(a["model"][k], b["model"][k]), k
    with open(trained["log"]) as fa, open(outs["log"]) as fb:
        la, lb = list(csv.DictReader(fa)), list(csv.DictReader(fb))
    assert [r["loss"] for r in la] == [r["loss"] for r in lb]


def test_checkpoint_by_time_before_the_step_interval(workspace):
    def kill(state: dict) -> None:
        raise _Killed

    with pytest.raises(_Killed):  # every step takes longer than the interval
        _run_field(workspace, "timed", checkpoint_every=1000, checkpoint_every_s=1e-9,
                   after_checkpoint=kill)  # fmt: skip
    work = workspace.root / "work/timed"
    assert load_checkpoint(work / field_stage.CHECKPOINT)["step"] == 1
    assert sorted(p.name for p in work.iterdir()) == sorted([field_stage.CHECKPOINT,
                                                             field_stage.KEY_FILE])  # fmt: skip


def test_work_dir_is_keyed_by_inputs(tmp_path):
    work = tmp_path / "work"
    assert field_stage.open_work(work, "a") is None
    (work / field_stage.CHECKPOINT).write_bytes(b"x")
    assert field_stage.open_work(work, "a") is None  # unreadable checkpoint: a miss, kept
    assert (work / field_stage.CHECKPOINT).exists()
    assert field_stage.open_work(work, "b") is None  # other key: cleared
    assert not (work / field_stage.CHECKPOINT).exists()
    assert json.loads((work / field_stage.KEY_FILE).read_text()) == {"key": "b"}


def test_cache_key_covers_the_code_and_the_arrays_training_starts_from(tmp_path, monkeypatch):
    fp, bp = FieldParams(), BoundsParams()
    occ = np.zeros((8, 8, 8), bool)
    start = {"unit_from_world": np.eye(4), "occupancy": occ}
    base = field_stage.cache_key([], fp, bp, start=start)
    assert field_stage.cache_key([], fp, bp, start={k: v.copy() for k, v in start.items()}) == base
    occ2 = occ.copy()
    occ2[3, 4, 5] = True  # one more occupied cell (e.g. another video's table moved)
    assert field_stage.cache_key([], fp, bp, start={**start, "occupancy": occ2}) != base
    u2 = np.eye(4)
    u2[0, 3] = 1e-6
    assert field_stage.cache_key([], fp, bp, start={**start, "unit_from_world": u2}) != base
    assert field_stage.cache_key([], fp, bp) != base
    # the training code: a copy of pipeline/field keys the same, an edited one does not
    code = tmp_path / "field"
    code.mkdir()
    for src in field_stage.FIELD_CODE.glob("*.py"):
        (code / src.name).write_bytes(src.read_bytes())
    monkeypatch.setattr(field_stage, "FIELD_CODE", code)
    assert field_stage.cache_key([], fp, bp, start=start) == base
    with open(code / "render.py", "a") as f:
        f.write("\n# a fix\n")
    assert field_stage.cache_key([], fp, bp, start=start) != base


# --- params and dvc.yaml ----------------------------------------------------------------
def test_params_yaml_mirrors_defaults():
    p = load_params(REPO / "params.yaml", "bounds", "partial_mesh")
    assert p["bounds"] == BoundsParams() and p["partial_mesh"] == PartialMeshParams()


@pytest.mark.parametrize(("name", "module", "params"),
                         [("field", field_stage, ["field", "bounds"]),
                          ("partial_mesh", mesh_stage, ["partial_mesh"])])  # fmt: skip
def test_dvc_stage_matches_entry_point(name, module, params):
    stage = yaml.safe_load((REPO / "dvc.yaml").read_text())["stages"][name]["do"]
    cmd = stage["cmd"]
    assert f"python -m stages.{name} " in cmd
    assert set(re.findall(r"--in-(\w+)", cmd)) == set(module.INPUTS)
    assert set(re.findall(r"--out-(\w+)", cmd)) == set(module.OUTPUTS)
    assert stage["params"] == params  # partial meshes never depend on mesh.*
    for dep in stage["deps"]:
        if "${" not in dep:
            assert (REPO / dep).exists(), dep
    assert f"stages/{name}.py" in stage["deps"]
