"""Registration of a can (a solid of revolution): the turn about its axis from the print.

A procedural can, upright and flipped, each at a random yaw beside the board (the synthetic
capture's own placements and cameras, 8 rendered frames per video). Partial meshes are the
ground-truth can in each board frame; in the frames test they are uniform grey, so only
the frames' print can fix the turn. Truth: world_from_object(ref) @ inv(world_from_object).
"""

from __future__ import annotations

from types import SimpleNamespace

import numpy as np
import pytest

from pipeline.geometry import (
    make_transform,
    rotation_angle_deg,
    rotation_from_axis_angle,
    transform_points,
)
from pipeline.io.capture import load_object
from pipeline.params import BoardParams, RegisterParams, SynthParams
from pipeline.register import PartialMesh, VideoSide, ViewSet, register_pair
from pipeline.register import spin as spin_module
from pipeline.register.cloud import preprocess, sample_surface
from pipeline.register.pair import _prints, _unit_normals
from pipeline.register.spin import SpinAxis, spin, spin_axes, spin_fits
from pipeline.register.synthetic import dense_colored
from pipeline.register.validate import Silhouettes, photo_consistency
from pipeline.synth.capture import plan_capture, render_video
from pipeline.synth.scene import make_box

P = RegisterParams()
EDGE_M = 0.003
SYNTH = SynthParams(object="procedural:can", fps=2.0, duration_s=4.0, seed=3)


@pytest.fixture(scope="module")
def capture():
    board = BoardParams()
    mesh, _ = load_object(SYNTH)
    plan = plan_capture(SYNTH, board, mesh, ["upright", "flipped"])
    out = {}
    for video in plan.videos:
        frames = list(render_video(plan, video, SYNTH))
        cams = np.linalg.inv(video.world_from_cam)  # [N, 4, 4] cam_from_world
        intr = [plan.intrinsics] * len(frames)
        masks = [r.mask for _, r in frames]
        views = ViewSet.build(intr, cams, masks, P.n_views, P.render_max_side_px)
        photo = ViewSet.build(intr, cams, masks, P.n_views, P.photo_max_side_px,
                              images=[r.rgb for _, r in frames])  # fmt: skip
        placed = dense_colored(mesh.transformed(video.world_from_object), EDGE_M)
        out[video.video_id] = (placed, views, photo, video.world_from_object)
    truth = out["upright"][3] @ np.linalg.inv(out["flipped"][3])
    return out, truth


def side(capture, video: str, colors: bool, frames: bool) -> VideoSide:
    placed, views, photo, _ = capture[0][video]
    rgb = placed.colors if colors else np.full_like(placed.colors, 0.5)
    return VideoSide(video, PartialMesh(placed.vertices, placed.faces, rgb), views,
                     photo if frames else None)  # fmt: skip


def rot_err(t: np.ndarray, truth: np.ndarray) -> float:
    return rotation_angle_deg(t[:3, :3] @ truth[:3, :3].T)


def surface_err_m(t: np.ndarray, truth: np.ndarray, points: np.ndarray) -> float:
    """RMS distance between the video's points moved by ``t`` and by the truth."""
    d = transform_points(t, points) - transform_points(truth, points)
    return float(np.sqrt((d**2).sum(1).mean()))


def fine_cloud(mesh: PartialMesh):
    voxel = P.icp_voxel_fraction * mesh.diagonal_m()
    cloud, _ = preprocess(sample_surface(mesh, P.n_points, P.table_cut_m), voxel)
    return cloud, voxel


def test_spin_axis_of_a_can_and_none_of_a_box(capture):
    placed = capture[0]["upright"][0]
    cloud, voxel = fine_cloud(placed)
    axes = spin_axes(cloud, voxel)
    assert len(axes) == 1
    assert abs(axes[0].axis[2]) > np.cos(np.radians(1.0))  # upright: the axis is vertical
    centre_xy = placed.vertices[:, :2].min(0) / 2 + placed.vertices[:, :2].max(0) / 2
    assert np.linalg.norm(axes[0].centre[:2] - centre_xy) < 0.001
    box = dense_colored(make_box(), EDGE_M)
    assert spin_axes(*fine_cloud(box)) == []


@pytest.fixture(scope="module")
def grey(capture):
    """Both videos with grey meshes and frames: their fine clouds, the reference's spin
    axis, silhouettes and prints (as register_pair builds them)."""
    ref, vid = side(capture, "upright", False, True), side(capture, "flipped", False, True)
    (ref_cloud, voxel), (vid_cloud, _) = fine_cloud(ref.mesh), fine_cloud(vid.mesh)
    sils = (Silhouettes(ref.mesh), Silhouettes(vid.mesh))
    prints = _prints(ref, vid, sils, (ref_cloud, vid_cloud), 0.5 * voxel)
    return SimpleNamespace(ref=ref, vid=vid, truth=capture[1], ref_cloud=ref_cloud,
                           vid_cloud=vid_cloud, voxel=voxel, sils=sils, prints=prints,
                           axis=spin_axes(ref_cloud, voxel)[0])  # fmt: skip


def test_spin_finds_the_turn_and_agrees_with_the_slow_photo_sweep(grey):
    g = grey
    start = g.axis.turn(40.0) @ g.truth  # the can 40 deg off about its own axis
    turned, angle, slide, corr = spin(*g.prints, start, g.axis, P.spin_step_deg, g.voxel)
    assert rot_err(turned, g.truth) < 1.0
    assert abs(angle + 40.0) < 1.0
    # the slow reference: photo-consistency of the frames at the reference's points
    sweep = np.arange(-50.0, -29.0, 1.0)
    pts, normals = np.asarray(g.ref_cloud.points), _unit_normals(g.ref_cloud)
    photo = [photo_consistency(g.sils[0], pts, normals, g.ref.photo_views, g.vid.photo_views,
                               g.axis.turn(a) @ start, 0.5 * g.voxel) for a in sweep]  # fmt: skip
    assert abs(sweep[int(np.argmax(photo))] - angle) <= 1.0
    assert corr > 0.2 and max(photo) > 0.2  # the same print (unrelated ones: ~0)


@pytest.mark.parametrize("colors,frames", [
    (False, True), pytest.param(True, False, marks=pytest.mark.slow)],
    ids=["frames' print", "mesh colours"])  # fmt: skip
def test_auto_registration_of_a_can_finds_the_flip_and_the_turn(capture, colors, frames):
    ref, vid = side(capture, "upright", colors, frames), side(capture, "flipped", colors, frames)
    truth = capture[1]
    result = register_pair(ref, vid, P)
    assert rot_err(result.best.ref_from_video, truth) <= 2.0
    assert surface_err_m(result.best.ref_from_video, truth, vid.mesh.vertices) < 0.002
    assert "spun" in result.best.label
    assert result.warnings == []


@pytest.mark.slow  # the fast tests keep the same check on the spin itself (test below)
def test_without_the_spin_the_turn_is_left_to_chance(capture):
    ref, vid = side(capture, "upright", False, True), side(capture, "flipped", False, True)
    result = register_pair(ref, vid, P.model_copy(update={"spin_step_deg": 0.0}))
    assert rot_err(result.best.ref_from_video, capture[1]) > 2.0


def test_spin_axis_turn_is_a_rotation_about_the_line():
    a = SpinAxis(np.array([0.0, 0.0, 1.0]), np.array([0.1, 0.2, 0.0]))
    t = a.turn(90.0)
    assert np.allclose(t[:3, :3] @ a.centre + t[:3, 3], a.centre)
    assert np.allclose(t[:3, :3] @ [1.0, 0, 0], [0, 1.0, 0], atol=1e-12)
    assert a.relates(np.eye(4), t, 1.0, 1e-6)
    assert not a.relates(np.eye(4), SpinAxis(np.array([1.0, 0, 0]), a.centre).turn(90.0),
                         1.0, 1e-6)  # fmt: skip


def test_spin_fits_undo_a_tilt_an_offset_a_slide_and_a_turn(grey):
    # what ICP and the table contact leave on bulging partial meshes: the can's axis 1.5 deg
    # tilted and 1.5 mm off, 3 mm too high, turned 40 deg
    g = grey
    tilt = rotation_from_axis_angle(np.array([1.0, 0, 0]), np.radians(1.5))
    off = make_transform(tilt, g.axis.centre - tilt @ g.axis.centre + [0.0015, 0, 0.003])
    start = off @ g.axis.turn(40.0) @ g.truth
    video_axes = spin_axes(g.vid_cloud, g.voxel)
    (label, fixed, *_), = spin_fits([("start", start)], [g.axis], video_axes, *g.prints,
                                    P.spin_step_deg, g.voxel)  # fmt: skip
    assert "spun" in label
    assert rot_err(fixed, g.truth) < 1.0
    assert surface_err_m(fixed, g.truth, g.vid.mesh.vertices) < 0.0015
    # without the snap and the slide the same start is not recovered
    (_, plain, *_), = spin_fits([("start", start)], [g.axis], [], *g.prints, P.spin_step_deg,
                                g.voxel)  # fmt: skip
    assert surface_err_m(plain, g.truth, g.vid.mesh.vertices) > 0.0025


def test_spin_axis_of_a_can_a_little_out_of_round(capture, monkeypatch):
    """A video's field can bulge a partial mesh on one side (the HOPE soup can's upright
    one came out a few mm out of round): its axis is still found, so the print picks
    the turn; at a perfect circle's tolerance it is not; a box still has none."""
    placed = capture[0]["upright"][0]
    c = placed.vertices.mean(0)
    d = placed.vertices[:, :2] - c[:2]
    r = np.linalg.norm(d, axis=1, keepdims=True)
    u = d / np.maximum(r, 1e-9)
    bulge = u * np.clip(u[:, :1], 0, 1) ** 4 * 0.006 * (r > 0.02)  # up to 6 mm towards +x
    verts = placed.vertices.copy()
    verts[:, :2] += bulge
    cloud, voxel = fine_cloud(PartialMesh(verts, placed.faces, placed.colors))
    axes = spin_axes(cloud, voxel)
    assert len(axes) == 1 and abs(axes[0].axis[2]) > np.cos(np.radians(2.0))
    monkeypatch.setattr(spin_module, "ACCEPT_FACTOR", 1.0)
    assert spin_axes(cloud, voxel) == []
    monkeypatch.undo()
    box = dense_colored(make_box(), EDGE_M)
    assert spin_axes(*fine_cloud(box)) == []
