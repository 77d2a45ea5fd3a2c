"""Videos without a metric scale (no board): cameras mapped by a similarity, the sides
brought to nominal metres, and the relative scale measured by registration rounds
(pipeline/register/unscaled.py); end to end on the demo capture without its board (slow)."""

from __future__ import annotations

import json
import time

import numpy as np
import pytest
import yaml

from pipeline.cameras import Intrinsics
from pipeline.geometry import (
    cam_from_ref,
    camera_centers,
    decompose_similarity,
    invert_similarity,
    look_at_cam_from_world,
    make_transform,
    rotation_angle_deg,
    rotation_from_axis_angle,
    transform_points,
    umeyama,
)
from pipeline.io.capture import read_ground_truth
from pipeline.params import RegisterParams
from pipeline.projection import project
from pipeline.register import VideoSide
from pipeline.register.synthetic import dense_colored, gt_views
from pipeline.register.unscaled import (
    NOMINAL_CAMERA_DISTANCE_M,
    nominal_scale,
    register_unscaled,
    scaled_side,
)
from tests._shared import REPO

K = Intrinsics(640, 480, 500.0, 500.0, 319.5, 239.5)


def _similarity(deg: float, axis, t, s: float) -> np.ndarray:
    return make_transform(rotation_from_axis_angle(np.asarray(axis, float), np.radians(deg)), t, s)


def _pixels(cam_from_world: np.ndarray, points: np.ndarray) -> np.ndarray:
    return project(points, K, cam_from_world)[0]


def test_cam_from_ref_maps_a_camera_through_a_similarity():
    ref_from_video = _similarity(70.0, [1, 2, 0.5], [0.3, -1.2, 2.0], 2.5)
    cfv = look_at_cam_from_world([0.4, 0.1, 0.3], [0, 0, 0.02])
    x_video = np.array([[0.01, 0.02, 0.03], [-0.02, 0.0, 0.05]])
    got = cam_from_ref(cfv, ref_from_video)
    np.testing.assert_allclose(_pixels(got, transform_points(ref_from_video, x_video)),
                               _pixels(cfv, x_video), atol=1e-9)  # fmt: skip
    r = got[:3, :3]
    np.testing.assert_allclose(r @ r.T, np.eye(3), atol=1e-12)  # rigid
    assert np.linalg.det(r) == pytest.approx(1.0) and np.allclose(got[3], [0, 0, 0, 1])
    # the camera centre is where the similarity puts it; a batch gives the same
    centre = camera_centers(cfv[None])[0]
    np.testing.assert_allclose(camera_centers(got[None])[0],
                               transform_points(ref_from_video, centre[None])[0], atol=1e-12)
    np.testing.assert_allclose(cam_from_ref(np.stack([cfv, cfv]), ref_from_video)[1], got)
    rigid = _similarity(30.0, [0, 0, 1], [1, 2, 3], 1.0)  # = cam_from_video @ inv(rigid)
    np.testing.assert_allclose(cam_from_ref(cfv, rigid), cfv @ np.linalg.inv(rigid), atol=1e-12)


def test_nominal_scale_and_scaled_side_keep_the_pixels():
    target = np.array([0.2, -0.1, 0.05])
    eyes = [target + 3.0 * np.array([np.cos(a), np.sin(a), 0.6]) / np.linalg.norm([1, 0.6])
            for a in np.linspace(0, 2 * np.pi, 8, endpoint=False)]  # fmt: skip
    cfw = np.stack([look_at_cam_from_world(e, target) for e in eyes])
    assert nominal_scale(cfw) == pytest.approx(NOMINAL_CAMERA_DISTANCE_M / 3.0)
    from pipeline.register.cloud import PartialMesh
    from pipeline.register.validate import ViewSet

    verts = target + np.array([[0.1, 0, 0], [0, 0.1, 0], [0, 0, 0.1]])
    masks = [np.zeros((K.height, K.width), bool)] * len(cfw)
    side = VideoSide("a", PartialMesh(verts, np.array([[0, 1, 2]])),
                     ViewSet([K] * len(cfw), cfw, masks))  # fmt: skip
    half = scaled_side(side, 0.5)
    np.testing.assert_allclose(half.mesh.vertices, 0.5 * verts)
    np.testing.assert_allclose(_pixels(half.views.cam_from_world[3], half.mesh.vertices),
                               _pixels(cfw[3], verts), atol=1e-9)  # fmt: skip
    assert nominal_scale(half.views.cam_from_world) == pytest.approx(2 * nominal_scale(cfw))
    assert half.photo_views is None and side.views.cam_from_world is cfw  # not modified


def _in_sfm_units(side: VideoSide, sfm_from_board: np.ndarray) -> VideoSide:
    """A side (metres, board frame) as SfM would give it: another frame and unit."""
    from pipeline.register.cloud import PartialMesh

    mesh = PartialMesh(transform_points(sfm_from_board, side.mesh.vertices), side.mesh.faces,
                       side.mesh.colors)  # fmt: skip
    v = side.views
    views = type(v)(v.intrinsics, cam_from_ref(v.cam_from_world, sfm_from_board), v.masks)
    return VideoSide(side.name, mesh, views)


def test_register_unscaled_recovers_the_relative_scale():
    """The demo box's true partial meshes and cameras in two made-up SfM frames: 4 and
    0.7 SfM units per metre (turned and moved). The relative scale comes back within
    0.5 % (the registered meshes' own size sigma, register.scale_sigma_floor) and the
    similarity maps the flipped video's mesh onto the upright one's."""
    gt = read_ground_truth(REPO / "data/capture/ground_truth.json")
    # a small search (one RANSAC run, few views): the test is the rounds of the scale
    p = RegisterParams(n_points=8000, seeds=[0], voxel_fractions=[0.03], table_contact=False,
                       spin_step_deg=0.0, ransac_iterations=5000)  # fmt: skip
    p = p.model_copy(update={"table_cut_m": -np.inf})  # no board frame: nothing to cut
    sides = {v: VideoSide(v, dense_colored(gt.object_mesh(v), 0.004),
                          gt_views(gt, v, p.n_views, p.render_max_side_px))
             for v in ("upright", "flipped")}  # fmt: skip
    sfm_from_board = {"upright": _similarity(40.0, [0, 1, 1], [1.0, 2.0, -0.5], 4.0),
                      "flipped": _similarity(-100.0, [1, 0, 0.3], [-3.0, 0.2, 1.0], 0.7)}
    sfm = {v: _in_sfm_units(s, sfm_from_board[v]) for v, s in sides.items()}
    t0 = time.perf_counter()
    res = register_unscaled(sfm["upright"], sfm["flipped"], p)
    wall = time.perf_counter() - t0
    truth = (sfm_from_board["upright"] @ gt.videos["upright"].world_from_object
             @ np.linalg.inv(gt.videos["flipped"].world_from_object)
             @ invert_similarity(sfm_from_board["flipped"]))  # fmt: skip
    true_scale = 4.0 / 0.7
    assert res.scale == pytest.approx(true_scale, rel=5e-3), (res.scale, res.rounds)
    assert decompose_similarity(res.ref_from_video)[0] == pytest.approx(res.scale)
    assert 2 <= len(res.rounds) <= 4 and abs(res.rounds[-1]["scale_ratio"] - 1) < 2e-3
    # the orbits' distances differ: the nominal scales alone do not give the scale
    assert res.rounds[0]["scale"] != pytest.approx(true_scale, rel=0.01)
    assert p.scale_sigma_floor <= res.scale_sigma < 0.01
    rot = rotation_angle_deg(decompose_similarity(res.ref_from_video)[1]
                             @ decompose_similarity(truth)[1].T)  # fmt: skip
    assert rot < 2.0 and res.result.best.iou_mean > 0.9
    pts = sfm["flipped"].mesh.vertices[::50]
    err_m = np.linalg.norm(transform_points(res.ref_from_video, pts)
                           - transform_points(truth, pts), axis=1) / 4.0  # fmt: skip
    assert np.median(err_m) < 0.002, np.median(err_m)
    print(f"rounds {res.rounds}, {wall:.1f} s")  # time: a benchmark's job, not a test's


def test_report_line_gives_each_videos_relative_scale():
    from pipeline.report import registration_section, scale_line

    reg = {"videos": {"a": {"method": "reference", "scale": 1.0, "scale_sigma": 0.0},
                      "b": {"method": "auto", "scale": 1.23456, "scale_sigma": 0.0051}}}
    line = scale_line({"scaled": False, "reference": "a"}, reg)
    assert "scaled: false" in line and "b 1.23456 (relative σ 0.0051)" in line
    assert "a 1" not in line and "Partial" not in line
    assert "scale_sigma" in registration_section(reg)


UNSCALED = {"scaled": False, "scale": None, "scale_rel_sigma": None, "scale_source": "none",
            "board_frame": False, "world_from_sfm": np.eye(4).tolist()}


@pytest.mark.slow  # the default search on both videos' frames, a few rounds
def test_register_stage_on_unscaled_videos(tmp_path):
    """The register stage on stage-layout inputs: the true cameras, masks and meshes of
    both videos in made-up SfM frames (3 and 0.5 units per metre), markers unscaled.
    transforms.json holds the similarity into the upright video's SfM frame, its scale
    and sigma; the mesh-size check does not apply."""
    from pipeline.io.atomic import read_json, write_json
    from pipeline.io.cameras import write_cameras_json
    from pipeline.io.field import write_ply
    from pipeline.params import ScaleParams
    from stages import register as register_stage
    from stages import scale as scale_stage
    from tests._gt_workspace import build_workspace

    gt = read_ground_truth(REPO / "data/capture/ground_truth.json")
    sfm_from_board = {"upright": _similarity(40.0, [0, 1, 1], [1.0, 2.0, -0.5], 3.0),
                      "flipped": _similarity(-100.0, [1, 0, 0.3], [-3.0, 0.2, 1.0], 0.5)}
    ins = {k: tmp_path / k for k in ("partial", "masks", "frames", "sfm", "markers")}
    for v, t in sfm_from_board.items():
        ws = build_workspace(gt, v, tmp_path / "ws" / v, max_side_px=320, every=4)
        for k in ("frames", "masks"):
            ins[k].mkdir(exist_ok=True)
            (ins[k] / v).symlink_to(ws.inputs[k])
        write_cameras_json(ins["sfm"] / v / "cameras.json", ws.cameras.transformed(t, units="sfm"))
        write_json(ins["markers"] / f"{v}.json", UNSCALED | {"video": v})
        m = dense_colored(gt.object_mesh(v), 0.003)
        write_ply(ins["partial"] / f"{v}.ply", transform_points(t, m.vertices), m.faces, m.colors)
    ins["scale"] = tmp_path / "scale.json"
    scale_stage.main({"videos": dict.fromkeys(sfm_from_board), "scale": ScaleParams()},
                     {"markers": ins["markers"]}, {"scale": ins["scale"]})  # fmt: skip
    outs = {"register": tmp_path / "t.json", "metrics": tmp_path / "m.json"}
    register_stage.main({"register": RegisterParams()}, ins, outs)
    e = read_json(outs["register"])["videos"]["flipped"]
    assert e["units"] == "sfm" and e["scale"] == pytest.approx(3.0 / 0.5, rel=5e-3), e["scale"]
    assert p_floor() <= e["scale_sigma"] < 0.01 and e["iou_mean"] > 0.9
    truth = (sfm_from_board["upright"] @ gt.videos["upright"].world_from_object
             @ np.linalg.inv(gt.videos["flipped"].world_from_object)
             @ invert_similarity(sfm_from_board["flipped"]))  # fmt: skip
    got = np.asarray(e["ref_from_video"])
    pts = transform_points(sfm_from_board["flipped"], gt.object_mesh("flipped").vertices)
    err_m = np.linalg.norm(transform_points(got, pts) - transform_points(truth, pts), 1) / 3.0
    assert err_m.max() < 0.003, err_m.max()
    assert read_json(outs["metrics"])["videos"]["flipped"]["scale"] == e["scale"]


def p_floor() -> float:
    return RegisterParams().scale_sigma_floor


# --- end to end: the demo capture with a board that is not the printed one -------------------

NO_BOARD = {"marker": {"board": {"squares_x": 10, "squares_y": 7}, "required": False},
            "field": {"steps": 1200}}  # fmt: skip


def sfm_scale_truth(root, video: str, gt) -> float:
    """Metres per SfM unit of a video: the similarity of its SfM camera centres onto the
    true ones."""
    from pipeline.io.stage_inputs import read_cameras, read_frames

    cams = read_cameras(root / "data" / "sfm" / video)
    source = {f["name"]: int(f["source_index"])
              for f in read_frames(root / "data" / "frames" / video)[1]}  # fmt: skip
    v = gt.videos[video]
    row = {int(i): k for k, i in enumerate(v.frame_index)}
    idx = [i for i, n in enumerate(cams.names) if source.get(n) in row]
    est = camera_centers(cams.cam_from_world[idx])
    true = v.world_from_cam[[row[source[cams.names[i]]] for i in idx], :3, 3]
    return decompose_similarity(umeyama(est, true))[0]


@pytest.mark.slow
def test_demo_without_a_board_end_to_end(tmp_path):
    """No board found (marker.board 10 x 7, the print is 12 x 9) and marker.required false:
    the two videos are registered at their measured relative scale, the fan-in runs in the
    upright video's SfM units, and every output says scaled: false. The capture's exact
    masks stand in for the geometric ones, which need the board's table plane."""
    from tests._dvc_project import dvc, make_project, sh

    make_project(tmp_path)
    params = yaml.safe_load((tmp_path / "params.yaml").read_text())
    params["marker"]["board"].update(NO_BOARD["marker"]["board"])
    params["marker"]["required"] = False
    params["field"].update(NO_BOARD["field"])
    for v in ("upright", "flipped"):
        params["videos"][v]["masks"] = f"data/capture/masks/{v}"
    (tmp_path / "params.yaml").write_text(yaml.safe_dump(params, sort_keys=False))
    sh(tmp_path, "git", "commit", "-qam", "no board")
    t0 = time.perf_counter()
    proc = dvc(tmp_path, "repro", check=False)
    wall = time.perf_counter() - t0
    assert proc.returncode == 0, proc.stdout[-3000:] + proc.stderr[-3000:]
    data = tmp_path / "data"
    read = lambda rel: json.loads((data / rel).read_text())  # noqa: E731
    assert read("fused/scale.json")["scaled"] is False
    dims, metrics = read("out/dimensions.json"), read("metrics/mesh.json")
    assert dims["scaled"] is False and dims["units"] == "sfm units" and "upright" not in dims
    assert metrics["scaled"] is False and metrics["units"] == "sfm" and metrics["n_videos"] == 2
    assert b"comment scaled false" in (data / "out" / "mesh.ply").read_bytes()[:400]
    report = (data / "out" / "report.html").read_text()
    assert "scaled: false" in report and "relative scale" in report
    gt = read_ground_truth(tmp_path / "data" / "capture" / "ground_truth.json")
    truth = sfm_scale_truth(tmp_path, "flipped", gt) / sfm_scale_truth(tmp_path, "upright", gt)
    reg = read("refined/transforms.json")["videos"]["flipped"]
    print(f"relative scale {reg['scale']:.5f} +- {reg['scale_sigma']:.5f}, truth {truth:.5f}, "
          f"rounds {reg['scale_rounds']}, dvc repro {wall:.0f} s")  # fmt: skip
    assert reg["scale"] == pytest.approx(truth, rel=max(3 * reg["scale_sigma"], 0.005))
    # the shape up to its scale: the sorted extents' ratios against the true box's
    ext = np.sort(dims["oriented"]["extents_sfm"])
    true_ext = np.sort(np.ptp(gt.object_mesh().vertices, axis=0))  # the object frame: its box
    np.testing.assert_allclose(ext / ext[-1], true_ext / true_ext[-1], rtol=0.04)
    ev = read("eval/metrics.json")["geometry"]
    assert ev["scale"]["videos"]["flipped"]["relative_scale_error"] == pytest.approx(
        0.0, abs=max(3 * reg["scale_sigma"], 0.005))
