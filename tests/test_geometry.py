"""Transforms and camera sets against analytic answers."""

from __future__ import annotations

import numpy as np
import pytest

from pipeline.cameras import GL_FROM_CV, CameraSet, Intrinsics
from pipeline.geometry import (
    invert_similarity,
    look_at_cam_from_world,
    make_transform,
    pose_errors,
    rotation_angle_deg,
    rotation_from_axis_angle,
    transform_points,
    umeyama,
)


@pytest.fixture
def rng():
    return np.random.default_rng(7)


def _random_similarity(rng, scale=2.5):
    r = rotation_from_axis_angle(rng.normal(size=3), rng.uniform(0.1, 3.0))
    return make_transform(r, rng.normal(size=3), scale)


def test_umeyama_recovers_similarity(rng):
    t = _random_similarity(rng)
    src = rng.normal(size=(20, 3))
    np.testing.assert_allclose(umeyama(src, transform_points(t, src)), t, atol=1e-10)
    np.testing.assert_allclose(invert_similarity(t) @ t, np.eye(4), atol=1e-12)


def test_umeyama_no_reflection(rng):
    src = rng.normal(size=(10, 3))
    mirrored = src * np.array([1, 1, -1])
    r = umeyama(src, mirrored)[:3, :3]
    assert np.linalg.det(r) > 0


def test_rotation_angle(rng):
    for angle in (1e-4, 0.3, 2.0, np.pi - 1e-6):
        r = rotation_from_axis_angle(rng.normal(size=3), angle)
        assert rotation_angle_deg(r) == pytest.approx(np.degrees(angle), abs=1e-6)


def test_look_at_points_camera_at_target():
    cam_from_world = look_at_cam_from_world([0.4, -0.3, 0.3], [0.01, 0.02, 0.0])
    p = transform_points(cam_from_world, np.array([[0.01, 0.02, 0.0]]))[0]
    assert p[0] == pytest.approx(0, abs=1e-12) and p[1] == pytest.approx(0, abs=1e-12)
    assert p[2] > 0
    # world up projects to image "up" (negative y in OpenCV axes)
    up = transform_points(cam_from_world, np.array([[0.01, 0.02, 0.05]]))[0]
    assert up[1] / up[2] < 0


def _cameras(rng, n=6):
    poses = np.stack(
        [look_at_cam_from_world(rng.normal(size=3) + [0, 0, 2], [0, 0, 0]) for _ in range(n)]
    )
    return CameraSet([Intrinsics(640, 480, 500, 510, 320, 240, k1=0.01)], list("abcdef"[:n]), poses)


def test_transformed_keeps_projections(rng):
    cams = _cameras(rng)
    t = _random_similarity(rng, 3.7)
    moved = cams.transformed(t, units="m")
    x = rng.normal(size=(5, 3))
    for i in range(len(cams)):
        before = transform_points(cams.cam_from_world[i], x)
        after = transform_points(moved.cam_from_world[i], transform_points(t, x))
        np.testing.assert_allclose(after, 3.7 * before, atol=1e-10)  # same rays, metric depth
    rot, centre, ref_from_est = pose_errors(moved.cam_from_world, cams.cam_from_world)
    assert rot.max() < 1e-8 and centre.max() < 1e-8
    np.testing.assert_allclose(ref_from_est, invert_similarity(t), atol=1e-9)


def test_transforms_json_is_opengl_camera_to_world(rng):
    cams = _cameras(rng)
    tj = cams.to_transforms_json("images/")
    assert tj["camera_model"] == "OPENCV" and tj["fl_y"] == 510 and tj["k1"] == 0.01
    assert tj["cx"] == 320.5  # nerfstudio / instant-ngp: pixel centres at +0.5
    c2w = np.array(tj["frames"][0]["transform_matrix"])
    np.testing.assert_allclose(c2w @ GL_FROM_CV, cams.world_from_cam[0], atol=1e-12)
    # OpenGL cameras look down -z: the camera's -z axis points at the origin target
    forward = -c2w[:3, 2]
    to_target = -c2w[:3, 3] / np.linalg.norm(c2w[:3, 3])
    assert forward @ to_target == pytest.approx(1.0, abs=1e-9)


def test_camera_set_dict_round_trip(rng):
    cams = _cameras(rng)
    back = CameraSet.from_dict(cams.to_dict())
    assert back.names == cams.names and back.intrinsics == cams.intrinsics
    np.testing.assert_allclose(back.cam_from_world, cams.cam_from_world)
    assert cams.to_dict()["intrinsics"][0]["k3"] == 0.0


def test_intrinsics_scaled_pixel_centres():
    k = Intrinsics(640, 480, 500, 500, 319.5, 239.5)
    half = k.scaled(0.5)
    assert (half.width, half.height, half.fx) == (320, 240, 250)
    assert half.cx == pytest.approx(159.5) and half.cy == pytest.approx(119.5)
