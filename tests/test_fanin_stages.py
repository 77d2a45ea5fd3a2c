"""Fan-in stages joint_field and mesh on the demo capture with ground-truth cameras, masks
and registration: the joint field of both placements gives the whole object, bottom
included, in metres in the reference (upright) board frame."""

from __future__ import annotations

import numpy as np
import pytest

from pipeline.dimensions import SIDE_PX
from pipeline.field.bounds import table_of, table_planes_unit
from pipeline.geometry import transform_points
from pipeline.io.atomic import read_json, write_json
from pipeline.io.capture import read_ground_truth
from pipeline.io.fanin import load_registered_views, read_registration
from pipeline.io.field import read_field, read_ply
from pipeline.params import BoundsParams, JointFieldParams, MeshParams
from pipeline.render.compare import distances_to_mesh, surface_samples
from stages import joint_field as joint_stage
from stages import mesh as mesh_stage
from tests._gt_workspace import build_workspace, fan_in_roots
from tests._shared import REPO

DEMO = REPO / "data" / "capture" / "ground_truth.json"
VIDEOS = ("upright", "flipped")
JOINT = JointFieldParams(preset="quick", device="cpu", steps=800)


@pytest.fixture(scope="module")
def fan(tmp_path_factory):
    if not DEMO.exists():
        pytest.skip("demo capture data/capture absent")
    gt = read_ground_truth(DEMO)
    root = tmp_path_factory.mktemp("fan")
    workspaces = {v: build_workspace(gt, v, root / "ws" / v, max_side_px=320, every=2)
                  for v in VIDEOS}  # fmt: skip
    wfo = {v: gt.videos[v].world_from_object for v in VIDEOS}
    inputs = fan_in_roots(workspaces, root, {v: wfo["upright"] @ np.linalg.inv(wfo[v])
                                             for v in VIDEOS})  # fmt: skip
    (root / "fields").mkdir()  # no per-video fields: the joint field starts from the hull
    write_json(root / "scale.json", {"reference": "upright", "fused_rel_sigma": 0.002})
    inputs |= {"fields": root / "fields", "scale": root / "scale.json", "work": root / "work"}
    out = {"field": root / "joint", "log": root / "joint.csv", "metrics": root / "joint.json",
           "register": root / "refined.json"}  # fmt: skip
    joint_stage.main({"joint_field": JOINT, "bounds": BoundsParams()}, inputs, out)
    mesh_out = {"mesh": root / "out/mesh.ply", "coverage": root / "out/coverage.npy",
                "dimensions": root / "out/dimensions.json", "metrics": root / "mesh.json"}
    mesh_in = {**inputs, "field": out["field"], "register": out["register"]}
    mesh_stage.main({"mesh": MeshParams(resolution=128, device="cpu")}, mesh_in, mesh_out)
    return gt, root, inputs, out, mesh_out


def test_views_are_mapped_into_the_reference_frame(fan):
    gt, _, inputs, _, _ = fan
    views, counts = load_registered_views(inputs, read_registration(inputs["register"]))
    assert set(counts) == set(VIDEOS) and sum(counts.values()) == len(views)
    # a flipped-video camera in the reference frame = the GT pose composed with the flip
    v = next(x for x in views if x.video == "flipped")
    gt_f, gt_u = gt.videos["flipped"], gt.videos["upright"]
    i = int(v.name.split("_")[-1].split(".")[0])
    object_from_cam = np.linalg.inv(gt_f.world_from_object) @ gt_f.world_from_cam[i]
    expected = np.linalg.inv(gt_u.world_from_object @ object_from_cam)
    np.testing.assert_allclose(v.cam_from_world, expected, atol=1e-9)


def test_refined_registration_file(fan):
    """The quick preset does not refine: the refined file is the registration as given,
    with the (identity) correction recorded; the later stages read it."""
    _, _, inputs, out, _ = fan
    refined = read_json(out["register"])
    given = read_json(inputs["register"])
    assert refined["reference"] == given["reference"] == "upright"
    moved = refined["videos"]["flipped"]["refinement"]
    assert moved["rotation_deg"] == 0 and moved["center_shift_mm"] == 0
    np.testing.assert_allclose(refined["videos"]["flipped"]["ref_from_video"],
                               given["videos"]["flipped"]["ref_from_video"], atol=1e-12)
    assert read_json(out["metrics"])["refinement"] == {"flipped": {"rotation_deg": 0.0,
                                                                   "center_shift_mm": 0.0}}


@pytest.mark.slow
def test_default_preset_keeps_an_exact_registration(fan, tmp_path):
    """Ground-truth cameras and registration, 320 x 240: what the default preset's
    refinement corrects is its drift (measured 0.38 deg / 0.92 mm at 800 steps)."""
    _, root, inputs, _, _ = fan
    out = {"field": tmp_path / "joint", "log": tmp_path / "joint.csv",
           "metrics": tmp_path / "joint.json", "register": tmp_path / "refined.json"}
    params = JointFieldParams(preset="default", device="cpu", steps=800)
    joint_stage.main({"joint_field": params, "bounds": BoundsParams()},
                     {**inputs, "work": tmp_path / "work"}, out)  # fmt: skip
    moved = read_json(out["register"])["videos"]["flipped"]["refinement"]
    assert 0 < moved["rotation_deg"] < 0.6 and moved["center_shift_mm"] < 1.5, moved
    c = np.asarray(moved["correction"])
    given = read_json(inputs["register"])["videos"]["flipped"]["ref_from_video"]
    np.testing.assert_allclose(read_json(out["register"])["videos"]["flipped"]["ref_from_video"],
                               c @ np.asarray(given), atol=1e-12)  # fmt: skip


def test_mesh_is_cut_at_the_refined_tables(fan, tmp_path):
    """With pose refinement on, the field's cut planes (the mesh ends there) are the other
    video's table where the refined registration puts it, not the given one."""
    _, _, inputs, _, _ = fan
    out = {"field": tmp_path / "joint", "log": tmp_path / "joint.csv",
           "metrics": tmp_path / "joint.json", "register": tmp_path / "refined.json"}
    params = JointFieldParams(preset="quick", device="cpu", steps=60, pose_refine_lr=2e-3,
                              pose_refine_from_step=10)  # fmt: skip
    joint_stage.main({"joint_field": params, "bounds": BoundsParams()},
                     {**inputs, "work": tmp_path / "work"}, out)  # fmt: skip
    state, info = read_field(out["field"])
    refined = read_json(out["register"])["videos"]["flipped"]
    assert refined["refinement"]["rotation_deg"] > 0.01, refined["refinement"]
    unit_from_world = np.asarray(info["unit_from_world"])
    radius = 1.0 / unit_from_world[0, 0]
    centre = -unit_from_world[:3, 3] * radius
    given = read_json(inputs["register"])["videos"]["flipped"]["ref_from_video"]
    planes = {k: table_planes_unit(table_of(np.asarray(t)), centre, radius)
              for k, t in (("refined", refined["ref_from_video"]), ("given", given))}
    np.testing.assert_allclose(np.asarray(state["keep_plane_unit"]), planes["refined"], atol=1e-9)
    assert np.abs(planes["refined"] - planes["given"]).max() > 1e-4


def test_joint_mesh_is_the_whole_object_in_metres(fan):
    gt, root, _, out, mesh_out = fan
    verts, faces, colors = read_ply(mesh_out["mesh"])
    truth = gt.object_mesh("upright")
    pts, _ = surface_samples(truth.vertices, truth.triangles, 20000)
    completeness = distances_to_mesh(pts, verts, faces)  # [N] m, GT surface -> mesh
    accuracy = distances_to_mesh(verts, truth.vertices, truth.triangles)
    # quick preset at 320 x 240 (1000 steps gave 0.6 mm each way, 400 steps 1.3 mm)
    assert accuracy.mean() < 0.0015 and completeness.mean() < 0.0015
    # both placements together: the bottom, never seen upright, is there
    bottom = pts[:, 2] < 1e-4
    assert bottom.sum() > 1000 and (completeness[bottom] < 0.002).mean() > 0.85
    m = read_json(mesh_out["metrics"])
    assert m["closed"] and m["watertight"] and colors is not None
    state, info = read_field(out["field"])
    assert info["reference"] == "upright" and set(info["views_per_video"]) == set(VIDEOS)
    # the object stands on the reference table: the joint field ends there too, and at
    # the flipped video's table, where the box's top stood: z = 0.11 m in this frame
    planes = np.asarray(state["keep_plane_unit"])  # [K, 4] unit coordinates
    assert planes.shape == (len(VIDEOS), 4)
    unit = transform_points(np.asarray(state["unit_from_world"]), verts)
    assert ((unit @ planes[:, :3].T + planes[:, 3]).min(0) > -1e-5).all()  # cut by both
    u = np.asarray(state["unit_from_world"])  # scale s, shift t: n.x_w + (n.t + d) / s
    top_world = np.r_[planes[1, :3], (planes[1, :3] @ u[:3, 3] + planes[1, 3]) / u[0, 0]]
    np.testing.assert_allclose(top_world[:3] / np.linalg.norm(top_world[:3]), [0, 0, -1],
                               atol=0.01)  # fmt: skip
    assert abs(top_world[3] / np.linalg.norm(top_world[:3]) - 0.11) < 1.5e-3


def test_coverage_and_dimensions(fan):
    gt, _, _, _, mesh_out = fan
    verts, _, _ = read_ply(mesh_out["mesh"])
    counts = np.load(mesh_out["coverage"])
    assert counts.shape == (len(verts),) and counts.dtype == np.int32
    m = read_json(mesh_out["metrics"])["coverage"]
    assert m["unobserved_area_frac"] < 0.05  # two placements see nearly everything
    assert np.median(counts) >= 5
    dims = read_json(mesh_out["dimensions"])
    got = np.array(dims["upright"]["extents_mm"]) / 1000
    # the demo box: 70 x 50 x 110 mm, turned about z in the board frame; a quick field's
    # few stray vertices make the bounding boxes a little larger
    np.testing.assert_allclose(got, [0.070, 0.050, 0.110], atol=0.012)
    sigma = np.array(dims["upright"]["sigma_mm"]) / 1000
    assert np.all(sigma >= got * 0.002 - 1e-9)  # at least the scale's share
    # a pixel at the object: the true cameras' depth of the true object's centre over
    # the focal length of these 320 px frames (half the capture's), median of all frames
    per_frame = []
    for v in VIDEOS:
        g = gt.object_mesh(v).vertices
        centre = (g.min(0) + g.max(0)) / 2
        cfw = gt.videos[v].cam_from_world
        per_frame += list((cfw[:, 2, :3] @ centre + cfw[:, 2, 3]) / (gt.intrinsics.fx / 2))
    assert dims["pixel_mm"] == pytest.approx(1e3 * np.median(per_frame), rel=0.03)
    # a share of a pixel per side, between the mesh's faces
    assert np.all(sigma * 1e3 >= np.sqrt(2) * SIDE_PX * dims["pixel_mm"] - 1e-3)
    assert np.all(sigma * 1e3 < np.sqrt(2) * dims["pixel_mm"])  # less than calipers


def test_dimensions_of_a_turned_box_are_exact():
    from pipeline.dimensions import object_dimensions
    from pipeline.geometry import rotation_from_axis_angle

    corners = np.array([[x, y, z] for x in (0, 0.07) for y in (0, 0.05) for z in (0, 0.11)])
    rot = rotation_from_axis_angle([0, 0, 1], 0.7)
    d = object_dimensions(corners @ rot.T + [0.2, 0.03, 0.0], rel_sigma=0.01)
    np.testing.assert_allclose(d["upright"]["extents_mm"], [70, 50, 110], atol=1e-3)
    np.testing.assert_allclose(sorted(d["oriented"]["extents_mm"]), [50, 70, 110], atol=1e-3)
    np.testing.assert_allclose(d["upright"]["sigma_mm"], [0.7, 0.5, 1.1], atol=1e-3)
    # a 0.8 mm pixel at the object, one per side, in quadrature with the scale's share
    d = object_dimensions(corners @ rot.T, rel_sigma=0.01, pixel_m=0.0008)
    np.testing.assert_allclose(d["upright"]["sigma_mm"],
                               np.sqrt(np.array([0.7, 0.5, 1.1]) ** 2 + 2 * 0.8**2), atol=1e-3)
    assert d["pixel_mm"] == 0.8


def test_pixel_at_object_is_depth_over_focal():
    from pipeline.cameras import Intrinsics
    from pipeline.dimensions import pixel_at_object_m
    from pipeline.geometry import look_at_cam_from_world

    centre = np.array([0.1, 0.05, 0.04])
    up = np.array([0.0, 0.0, 1.0])
    cams = [look_at_cam_from_world(centre + r * np.array([np.cos(a), np.sin(a), 0.5]), centre, up)
            for r, a in ((0.3, 0.0), (0.4, 1.0), (0.6, 2.0))]  # fmt: skip
    k = [Intrinsics(640, 480, 500.0, 500.0, 320.0, 240.0)] * 3
    # depths 0.3, 0.4, 0.6 m * sqrt(1.25): the median camera's, over 500 px
    got = pixel_at_object_m(centre, k, np.stack(cams))
    assert got == pytest.approx(0.4 * np.sqrt(1.25) / 500, rel=1e-6)
    behind = np.stack([np.diag([1.0, 1.0, -1.0, 1.0]) @ c for c in cams])  # turned away
    assert pixel_at_object_m(centre, k, behind) == 0.0
