"""Per-video pose refinement in a joint field (pipeline/field/poses.py): the linearised
gradient against plain autograd, the corrections' frames, resume, and (slow) a known
registration error recovered on an analytic box seen by two "videos"."""

from __future__ import annotations

import io
from dataclasses import replace

import numpy as np
import pytest
import torch
import torch.nn.functional as F  # noqa: N812

from pipeline.cameras import Intrinsics
from pipeline.field.config import PRESETS
from pipeline.field.poses import VideoPoses, linearised_sdf, reference_pose_grad
from pipeline.field.train import TrainView, train_field
from pipeline.field.views import camera_rays
from pipeline.geometry import (
    look_at_cam_from_world,
    make_transform,
    rotation_angle_deg,
    rotation_from_axis_angle,
)
from pipeline.params import FieldParams
from tests.test_field_core import assert_rel, randomised, small_params, sphere_views
from tests.test_field_core import unit_from_world as sphere_unit_from_world


def test_linearised_pose_gradient_matches_autograd():
    """The trainer's path (fast forward, SDF linearised in x) gives d loss / d delta of
    plain autograd through the hash grid and MLP."""
    cfg = replace(PRESETS["quick"], hidden_layers=2, n_levels=5, log2_table_size=12,
                  max_resolution=96)  # fmt: skip
    model = randomised(cfg)
    poses = VideoPoses(3)
    gen = torch.Generator().manual_seed(4)
    with torch.no_grad():
        poses.delta.copy_(torch.randn(2, 6, generator=gen) * 0.05)
    x = torch.rand(700, 3, generator=gen) * 1.6 - 0.8  # [n, 3] moved samples
    d = F.normalize(torch.randn(700, 3, generator=gen), dim=-1)
    video = torch.randint(0, 3, (700,), generator=gen)
    weight = torch.randn(700, generator=gen)
    ref = reference_pose_grad(model, poses, x, d, video, weight)
    poses.zero_grad(set_to_none=True)
    sdf, grad, _ = model(x, d)
    x_lifted, d_lifted = poses.lift(x, d, video)
    torch.testing.assert_close(x_lifted, x, atol=1e-5, rtol=0)  # same values
    torch.testing.assert_close(d_lifted, d, atol=1e-5, rtol=0)
    (weight * linearised_sdf(sdf, grad, x_lifted, x)).sum().backward()
    assert ref.abs().sum() > 0 and torch.all(ref[:, :] != 0)
    assert_rel(poses.delta.grad, ref)


def test_moved_rays_are_the_corrected_cameras_rays():
    """move_rays in the unit frame == the rays of world_from_cam' = C world_from_cam."""
    turn = rotation_from_axis_angle([0, 0, 1], np.radians(30))
    unit_from_world = make_transform(turn * 7.0, np.array([0.3, -0.2, 0.1]))
    poses = VideoPoses(2)
    with torch.no_grad():
        poses.delta.copy_(torch.tensor([[0.02, -0.03, 0.01, 0.04, 0.01, -0.02]]))
    c_ref, c = poses.world_corrections(unit_from_world)
    np.testing.assert_allclose(c_ref, np.eye(4), atol=1e-12)
    assert abs(np.linalg.det(c[:3, :3]) - 1) < 1e-9
    intr = Intrinsics(64, 48, 60.0, 60.0, 31.5, 23.5)
    cfw = look_at_cam_from_world(np.array([0.5, 0.1, 0.4]), np.array([0.0, 0.0, 0.05]))
    u, v = np.meshgrid(np.arange(0, 64, 7), np.arange(0, 48, 7))
    o, d = camera_rays(intr, unit_from_world @ np.linalg.inv(cfw), u.ravel(), v.ravel())
    video = torch.ones(len(d), dtype=torch.long)
    o2, d2 = poses.move_rays(torch.tensor(o).float(), torch.tensor(d).float(), video)
    corrected = c @ np.linalg.inv(cfw)  # world_from_cam'
    o3, d3 = camera_rays(intr, unit_from_world @ corrected, u.ravel(), v.ravel())
    np.testing.assert_allclose(o2.numpy(), o3, atol=1e-5)
    np.testing.assert_allclose(d2.numpy(), d3, atol=1e-5)


def cylinder_surface(n: int, radius: float, half_h: float, center, axis, seed: int = 0):
    """Area-uniform samples x [n, 3] and outward normals of a closed cylinder (caps too)."""
    rng = np.random.default_rng(seed)
    a = np.asarray(axis, float) / np.linalg.norm(axis)
    e1 = np.cross(a, [1.0, 0.0, 0.0] if abs(a[0]) < 0.9 else [0.0, 1.0, 0.0])
    e1 /= np.linalg.norm(e1)
    e2 = np.cross(a, e1)
    side = rng.random(n) < half_h / (half_h + radius / 2)  # side area : cap area
    th = rng.uniform(0, 2 * np.pi, n)
    radial = np.cos(th)[:, None] * e1 + np.sin(th)[:, None] * e2
    cap_r = radius * np.sqrt(rng.random(n))[:, None]
    sign = np.where(rng.random(n) < 0.5, -1.0, 1.0)[:, None]
    x = np.where(side[:, None], radius * radial + rng.uniform(-half_h, half_h, (n, 1)) * a,
                 cap_r * radial + sign * half_h * a) + np.asarray(center)  # fmt: skip
    normal = np.where(side[:, None], radial, sign * a)
    return x, normal


def box_surface(n: int, half, center, seed: int = 0):
    """Samples on a box's faces (area-weighted) and their normals."""
    rng = np.random.default_rng(seed)
    half = np.asarray(half, float)
    areas = np.array([half[1] * half[2], half[0] * half[2], half[0] * half[1]])
    axis = rng.choice(3, n, p=areas / areas.sum())
    x = rng.uniform(-1, 1, (n, 3)) * half
    sign = np.where(rng.random(n) < 0.5, -1.0, 1.0)
    x[np.arange(n), axis] = sign * half[axis]
    normal = np.zeros((n, 3))
    normal[np.arange(n), axis] = sign
    return x + np.asarray(center), normal


def observed(x: np.ndarray, normal: np.ndarray, min_info: float = 0.05) -> VideoPoses:
    poses = VideoPoses(2, min_info)
    t = torch.tensor
    video = torch.cat([torch.zeros(50, dtype=torch.long), torch.ones(len(x), dtype=torch.long)])
    xx = torch.cat([torch.randn(50, 3), t(x).float()])  # the reference's samples: dropped
    grad = torch.cat([torch.randn(50, 3), 2.0 * t(normal).float()])  # |grad| is not 1
    poses.observe(xx, grad, torch.rand(len(xx)) + 0.1, video)
    return poses


def normal_motion(step: np.ndarray, x: np.ndarray, normal: np.ndarray) -> np.ndarray:
    """First-order motion of the surface along its normals under the correction step."""
    return (np.cross(step[:3], x) * normal).sum(1) + normal @ step[3:]


def test_a_turn_about_a_cylinders_axis_is_filtered_out():
    """The one direction that does not move a cylinder's surface (a turn about its own,
    off-centre axis: (w, c x w)) is removed from a step; the surface's motion is kept."""
    center, axis = np.array([0.1, -0.05, 0.02]), np.array([0.3, 0.1, 1.0])
    x, normal = cylinder_surface(20000, 0.35, 0.45, center, axis)
    poses = observed(x, normal)
    w = 0.01 * axis / np.linalg.norm(axis)
    spin = np.concatenate([w, np.cross(center, w)])
    assert np.abs(normal_motion(spin, x, normal)).max() < 1e-12  # it is a null direction
    left = poses.observable_step(torch.tensor(spin[None]).float())[0].numpy()
    assert np.linalg.norm(left) < 0.03 * np.linalg.norm(spin), left
    step = np.random.default_rng(3).normal(size=6) * 0.01 + spin
    kept = poses.observable_step(torch.tensor(step[None]).float())[0].numpy()
    np.testing.assert_allclose(normal_motion(kept, x, normal), normal_motion(step, x, normal),
                               atol=2e-5)  # fmt: skip
    assert np.linalg.norm(kept - step) > 0.9 * np.linalg.norm(spin)  # the spin is gone


@pytest.mark.parametrize("scale", [1.0, 0.3])
def test_a_box_keeps_every_direction_at_any_unit_scale(scale):
    """The demo box's proportions (70 x 50 x 110): every direction is constrained (its
    weakest, the turn about the long axis, has 0.11 of the largest information) - also
    when the unit frame makes it small (rotation is measured in its RMS radius)."""
    x, normal = box_surface(20000, scale * np.array([0.35, 0.25, 0.55]), [0.02, 0.0, -0.03])
    poses = observed(x, normal)
    step = torch.tensor(np.random.default_rng(5).normal(size=(1, 6)) * 0.01).float()
    torch.testing.assert_close(poses.observable_step(step), step, atol=1e-7, rtol=1e-5)
    off = observed(x, normal, min_info=0.0)
    assert torch.equal(off.observable_step(step), step)


def test_the_height_is_held_and_the_rest_moves():
    x, normal = box_surface(20000, np.array([0.35, 0.25, 0.55]), [0.02, 0.0, -0.03])
    for hold in (True, False):
        poses = observed(x, normal)
        poses.hold_height = hold
        before = poses.delta.detach().clone()
        step = torch.tensor(np.random.default_rng(6).normal(size=(1, 6)) * 0.01).float()
        with torch.no_grad():
            poses.delta.add_(step)
        poses.keep_observable(before)
        moved = (poses.delta - before)[0]
        assert (float(moved[5]) == 0.0) == hold
        torch.testing.assert_close(moved[:5], step[0, :5], atol=1e-7, rtol=1e-5)


def test_nothing_observed_leaves_the_step():
    poses = VideoPoses(3, 0.05)
    step = torch.randn(2, 6)
    assert torch.equal(poses.observable_step(step), step)


def two_videos(views: list[TrainView], error: np.ndarray) -> list[TrainView]:
    """Alternate views as videos a / b; b's cameras carry the registration error ``error``
    (world [4, 4]: its cameras are given as cam_from_world @ error)."""
    out = []
    for i, v in enumerate(views):
        cfw = v.cam_from_world @ error if i % 2 else v.cam_from_world
        out.append(replace(v, video="ab"[i % 2], cam_from_world=cfw))
    return [v for v in out if v.video == "a"] + [v for v in out if v.video == "b"]


def test_resume_with_pose_refinement_gives_identical_poses():
    views = two_videos(sphere_views(n=12), make_transform(np.eye(3), [0.002, 0.0, -0.001]))
    cfg = small_params(steps=24, pose_refine_lr=5e-4, pose_refine_from_step=4)
    full = train_field(views, sphere_unit_from_world(), cfg, progress=False)
    assert set(full.video_corrections) == {"a", "b"}
    np.testing.assert_array_equal(full.video_corrections["a"], np.eye(4))
    assert not np.allclose(full.video_corrections["b"], np.eye(4))  # it moved
    saved = {}

    def keep(state):
        buf = io.BytesIO()
        torch.save(state, buf)
        saved.setdefault("bytes", buf.getvalue())

    train_field(views, sphere_unit_from_world(), cfg, checkpoint_every=10, on_checkpoint=keep,
                progress=False)  # fmt: skip
    state = torch.load(io.BytesIO(saved["bytes"]), weights_only=False)
    assert state["step"] == 10
    resumed = train_field(views, sphere_unit_from_world(), cfg, resume=state, progress=False)
    np.testing.assert_array_equal(resumed.video_corrections["b"], full.video_corrections["b"])
    for k, p in full.model.state_dict().items():
        assert torch.equal(p, resumed.model.state_dict()[k]), k


def test_no_refinement_for_one_video_or_when_off():
    views = sphere_views(n=6)
    on = small_params(steps=3, pose_refine_lr=5e-4)
    assert train_field(views, sphere_unit_from_world(), on,
                       progress=False).video_corrections == {}  # fmt: skip
    two = two_videos(views, np.eye(4))
    assert PRESETS["quick"].pose_refine_lr == 0 < PRESETS["default"].pose_refine_lr
    off = small_params(steps=3)  # the quick preset: off
    assert train_field(two, sphere_unit_from_world(), off, progress=False).video_corrections == {}


# ---------------------------------------------------------------- slow: a known error
BOX_CENTER = np.array([0.01, -0.02, 0.04])
BOX_HALF = np.array([0.035, 0.025, 0.04])


def box_texture(p: np.ndarray) -> np.ndarray:
    q = (p - BOX_CENTER) / BOX_HALF
    return np.clip(np.stack([0.5 + 0.4 * np.sin(6 * q[:, 0] + 2 * q[:, 2]),
                             0.5 + 0.4 * np.sin(5 * q[:, 1] + 1), 0.5 + 0.4 * np.cos(4 * q[:, 2])],
                            -1), 0, 1)  # fmt: skip


def orbit_views(trace, texture, center, n: int = 32, w: int = 160, h: int = 120,
                dist: float = 0.32) -> list[TrainView]:  # fmt: skip
    """Analytic renders all around ``center``: ``trace(o, d)`` -> (hit [R], point [R, 3])
    of the unit rays, coloured by ``texture``; exact masks."""
    rng = np.random.default_rng(1)
    f = w / (2 * np.tan(np.radians(40.0) / 2))
    intr = Intrinsics(w, h, f, f, (w - 1) / 2, (h - 1) / 2)
    uu, vv = np.meshgrid(np.arange(w), np.arange(h))
    views = []
    for i in range(n):
        z = 0.85 - 1.6 * (i + 0.5) / n
        phi = np.pi * (3 - np.sqrt(5)) * i
        eye = center + dist * np.array([np.sqrt(1 - z * z) * np.cos(phi),
                                        np.sqrt(1 - z * z) * np.sin(phi), z])  # fmt: skip
        cfw = look_at_cam_from_world(eye, center)
        o, d = camera_rays(intr, np.linalg.inv(cfw), uu.ravel(), vv.ravel())
        hit, p = trace(o, d)
        img = np.where(hit[:, None], texture(p), 0.3 + 0.2 * rng.random((len(d), 3)))
        views.append(TrainView(f"v{i:02d}", (img.reshape(h, w, 3) * 255 + 0.5).astype(np.uint8),
                               hit.reshape(h, w), intr, cfw))  # fmt: skip
    return views


def trace_box(o: np.ndarray, d: np.ndarray):
    with np.errstate(divide="ignore", invalid="ignore"):
        t0 = (BOX_CENTER - BOX_HALF - o) / d
        t1 = (BOX_CENTER + BOX_HALF - o) / d
    near = np.minimum(t0, t1).max(1)
    far = np.maximum(t0, t1).min(1)
    return far > np.maximum(near, 0), o + near[:, None] * d


def box_views(n: int = 32) -> list[TrainView]:
    return orbit_views(trace_box, box_texture, BOX_CENTER, n)


@pytest.mark.slow
def test_refinement_recovers_a_known_registration_error():
    """Video b's cameras are off by 1.5 deg and ~2 mm (a registration error); the joint
    field's correction undoes most of it (measured: 0.50 deg left)."""
    turn = rotation_from_axis_angle([1, 2, 0.5], np.radians(1.5))
    error = make_transform(turn, np.array([0.0015, -0.001, 0.001]))
    # rotate about the box centre so the test reads in object terms
    about = make_transform(np.eye(3), BOX_CENTER)
    error = about @ error @ np.linalg.inv(about)
    views = two_videos(box_views(), error)
    s = 1 / 0.075
    unit_from_world = make_transform(np.eye(3) * s, -s * BOX_CENTER)
    # the quick preset has refinement off (too soft a surface on exact cameras); its
    # settings with refinement on recover an error this large all the same
    # the error has a height too: the registration's (rays) is trusted by default, not here
    params = FieldParams(preset="quick", steps=600, pose_refine_lr=5e-4, pose_refine_from_step=100,
                         pose_refine_hold_height=False)  # fmt: skip
    result = train_field(views, unit_from_world, params, progress=False)
    left = result.video_corrections["b"] @ np.linalg.inv(error)  # identity if recovered
    corners = BOX_CENTER + BOX_HALF * np.array(np.meshgrid(*[[-1, 1]] * 3)).reshape(3, -1).T
    moved = corners @ left[:3, :3].T + left[:3, 3] - corners
    before = corners @ np.linalg.inv(error)[:3, :3].T + np.linalg.inv(error)[:3, 3] - corners
    rms_left, rms_before = (float(np.sqrt((m**2).sum(1).mean())) for m in (moved, before))
    # at 160 x 120 px a pixel is ~1.5 mm on the box: 0.5 deg is a quarter of one there
    left_deg = rotation_angle_deg(left[:3, :3])
    assert left_deg < 0.5 * rotation_angle_deg(error[:3, :3]), left_deg
    assert rms_left < 0.5 * rms_before, (rms_left, rms_before)


CYL_CENTER = np.array([0.01, -0.02, 0.04])
CYL_RADIUS, CYL_HALF_H = 0.03, 0.04  # a can, axis along z


def trace_cylinder(o: np.ndarray, d: np.ndarray):
    q = o - CYL_CENTER
    a = (d[:, :2] ** 2).sum(1)
    b = 2 * (q[:, :2] * d[:, :2]).sum(1)
    c = (q[:, :2] ** 2).sum(1) - CYL_RADIUS**2
    disc = b * b - 4 * a * c
    with np.errstate(divide="ignore", invalid="ignore"):
        t_side = np.where(disc >= 0, (-b - np.sqrt(np.maximum(disc, 0))) / (2 * a), np.inf)
        t_side = np.where(np.abs(q[:, 2] + t_side * d[:, 2]) <= CYL_HALF_H, t_side, np.inf)
        t_caps = np.stack([(s * CYL_HALF_H - q[:, 2]) / d[:, 2] for s in (-1, 1)], 1)
    on_cap = (((q[:, None, :2] + t_caps[..., None] * d[:, None, :2]) ** 2).sum(-1)
              <= CYL_RADIUS**2) & (t_caps > 0)  # fmt: skip
    t = np.minimum(t_side, np.where(on_cap, t_caps, np.inf).min(1))
    hit = np.isfinite(t) & (t > 0)
    return hit, o + np.where(hit, t, 0)[:, None] * d


def can_texture(p: np.ndarray) -> np.ndarray:
    """A label that changes around the axis (the colour cannot see the turn either:
    only the SDF carries gradients to the corrections)."""
    q = p - CYL_CENTER
    th = np.arctan2(q[:, 1], q[:, 0])
    return np.clip(np.stack([0.5 + 0.4 * np.sin(3 * th), 0.5 + 0.4 * np.cos(2 * th + 40 * q[:, 2]),
                             0.5 + 0.3 * np.sin(50 * q[:, 2])], -1), 0, 1)  # fmt: skip


def rotvec_deg(r: np.ndarray) -> np.ndarray:
    import cv2

    return np.degrees(cv2.Rodrigues(np.asarray(r, float))[0].ravel())


@pytest.mark.slow
def test_refinement_leaves_a_cans_spin_and_fixes_its_tilt():
    """Video b of a can is off by a 3 deg tilt and a 3 deg turn about the can's axis.
    The silhouettes fix the tilt. The turn changes neither silhouettes nor SDF, so the
    correction must leave it to the registration (its colour check). Measured here with
    the filter off (pose_refine_min_info 0): the correction turned the can -4.35 deg,
    the wrong way, after 1200 steps, and +2.8 deg after 600 at lr 2e-3; with it: -0.13."""
    tilt = rotation_from_axis_angle([1, 0.4, 0], np.radians(3.0))
    spin = rotation_from_axis_angle([0, 0, 1], np.radians(3.0))
    about = make_transform(np.eye(3), CYL_CENTER)
    error = about @ make_transform(tilt @ spin, np.zeros(3)) @ np.linalg.inv(about)
    views = two_videos(orbit_views(trace_cylinder, can_texture, CYL_CENTER), error)
    s = 1 / 0.065
    unit_from_world = make_transform(np.eye(3) * s, -s * CYL_CENTER)
    params = FieldParams(preset="quick", steps=1200, pose_refine_lr=5e-4, pose_refine_from_step=100)
    assert PRESETS["quick"].pose_refine_min_info == 0.2
    result = train_field(views, unit_from_world, params, progress=False)
    correction = rotvec_deg(result.video_corrections["b"][:3, :3])
    left = rotvec_deg((result.video_corrections["b"] @ np.linalg.inv(error))[:3, :3])
    assert abs(correction[2]) < 0.3, correction  # no turn about the axis
    assert np.linalg.norm(left[:2]) < 0.25 * 3.0, left  # the tilt is mostly undone
