"""The fine fit by the matches' rays (pipeline/register/rays.py), on analytic rays.

Points on a 70 x 50 x 110 mm box, seen by a ring of cameras of each video (the flipped
one's in its own frame); each pair's rays are exact up to 0.3 px of noise. The known
answer is the transform that made the video's frame.
"""

from __future__ import annotations

import numpy as np

from pipeline.geometry import make_transform, rotation_angle_deg, rotation_from_axis_angle
from pipeline.register.features import FeatureCloud
from pipeline.register.rays import fit_by_rays, midpoints, pair_residuals_px, refine_by_rays

FOCAL_PX = 550.0


def _box_points(rng, n: int) -> np.ndarray:
    """n points on the surface of a 70 x 50 x 110 mm box standing on z = 0 (metres)."""
    half = np.array([0.035, 0.025, 0.055])
    p = rng.uniform(-1, 1, (n, 3)) * half
    axis = rng.integers(0, 3, n)
    p[np.arange(n), axis] = np.sign(rng.uniform(-1, 1, n)) * half[axis]
    return p + [0.0, 0.0, 0.055]


def _cameras(rng, n: int, spread_deg: float = 360.0, el_deg=(20, 50)) -> np.ndarray:
    """Camera centres [n, 3] on a ring 0.45 m out, ``el_deg`` above the box's middle
    (``spread_deg`` of it, about +x)."""
    az = np.radians(rng.uniform(-spread_deg / 2, spread_deg / 2, n))
    el = np.radians(rng.uniform(*el_deg, n))
    return 0.45 * np.stack([np.cos(el) * np.cos(az), np.cos(el) * np.sin(az), np.sin(el)], 1)


def _seen(points, centres, rng, noise_px, lift_bias_m=0.0) -> FeatureCloud:
    """Each point seen by a random camera: its ray with ``noise_px`` of angular noise; the
    lifted point sits ``lift_bias_m`` short along the ray, as on a mesh that bulges."""
    o = centres[rng.integers(0, len(centres), len(points))]
    d = points - o
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    d += rng.normal(0, noise_px / FOCAL_PX, d.shape)
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    lifted = points - lift_bias_m * d
    return FeatureCloud(lifted, np.zeros((len(points), 128), np.float32), o, d,
                        np.full(len(points), FOCAL_PX))  # fmt: skip


def _scene(rng, n=300, noise_px=0.3, lift_bias_m=0.0005, outliers=0, spread_deg=360.0,
           el_deg=(20, 50), below=True):
    truth = make_transform(rotation_from_axis_angle([1, 0.2, 0], np.pi), [0.01, -0.02, 0.11])
    pts_ref = _box_points(rng, n)
    pts_vid = (pts_ref - truth[:3, 3]) @ truth[:3, :3]  # the same points in the video's frame
    cams_ref = _cameras(rng, 20, spread_deg, el_deg) + [0, 0, 0.055]
    # the video's cameras, below the object in the reference's frame (it was flipped),
    # given in the video's frame
    side = [1, 1, -1] if below else [1, 1, 1]
    cams_vid = (_cameras(rng, 20, spread_deg, el_deg) * side + [0, 0, 0.055] - truth[:3, 3]) \
        @ truth[:3, :3]
    ref = _seen(pts_ref, cams_ref, rng, noise_px, lift_bias_m)
    vid = _seen(pts_vid, cams_vid, rng, noise_px, lift_bias_m)
    pairs = np.stack([np.arange(n), np.arange(n)], 1)
    if outliers:  # wrong matches: pairs of nearby but different points
        pairs[:outliers, 1] = np.roll(pairs[:outliers, 1], 1)
    return ref, vid, pairs, truth


def _off(t, truth, centre):
    moved = t[:3, :3] @ np.linalg.inv(truth[:3, :3]) @ (centre - truth[:3, 3]) + t[:3, 3]
    return rotation_angle_deg(t[:3, :3] @ truth[:3, :3].T), float(np.linalg.norm(moved - centre))


def test_midpoints_agree_with_a_least_squares_triangulation():
    rng = np.random.default_rng(0)
    oa, ob = rng.normal(size=(50, 3)), rng.normal(size=(50, 3))
    da, db = rng.normal(size=(50, 3)), rng.normal(size=(50, 3))
    da /= np.linalg.norm(da, axis=1, keepdims=True)
    db /= np.linalg.norm(db, axis=1, keepdims=True)
    fast = midpoints(oa, da, ob, db)
    for k in range(50):  # the obvious way: oa + s da = ob + u db in the least-squares sense
        (s, u), *_ = np.linalg.lstsq(np.stack([da[k], -db[k]], 1), ob[k] - oa[k], rcond=None)
        np.testing.assert_allclose(fast[k], 0.5 * (oa[k] + s * da[k] + ob[k] + u * db[k]),
                                   atol=1e-9)  # fmt: skip


def test_residuals_vanish_at_the_truth_and_grow_off_it():
    rng = np.random.default_rng(1)
    ref, vid, pairs, truth = _scene(rng, noise_px=0.0)
    a = (ref.origins, ref.directions, ref.focal_px)
    b = (vid.origins, vid.directions, vid.focal_px)
    assert pair_residuals_px(truth, a, b).max() < 1e-6
    off = truth.copy()
    off[2, 3] += 0.001  # 1 mm at ~0.45 m is ~1.2 px at 550 px focal, seen across the rays
    assert np.median(pair_residuals_px(off, a, b)) > 0.2


def test_the_rays_find_the_fit_the_bulging_meshes_miss():
    rng = np.random.default_rng(2)
    ref, vid, pairs, truth = _scene(rng, outliers=30)
    start = make_transform(rotation_from_axis_angle([0.3, 1, 0.2], np.radians(1.5)),
                           np.zeros(3)) @ truth  # fmt: skip
    start[:3, 3] += [0.0015, -0.001, 0.002]
    centre = np.array([0.0, 0.0, 0.055])
    fit = refine_by_rays(ref, vid, pairs, start, tol_m=0.01, turn=True)
    deg, m = _off(fit.ref_from_video, truth, centre)
    # each pair pins one direction (its epipolar line): 0.3 px of noise leaves ~0.1 deg of
    # turn (exact at no noise, linear in it) but only ~0.06 mm of shift
    assert deg < 0.2 and m < 1e-4, (deg, m)
    assert fit.median_px < 0.5 < fit.median_px_before
    assert fit.n_pairs <= 300 - 25  # the wrong matches are dropped
    assert abs(fit.moved_deg - 1.5) < 0.15


def test_the_shift_alone_keeps_the_turn():
    rng = np.random.default_rng(4)
    ref, vid, pairs, truth = _scene(rng, outliers=30)
    start = truth.copy()
    start[:3, 3] += [0.0, 0.001, 0.0015]  # as the table contact and silhouettes left it
    fit = refine_by_rays(ref, vid, pairs, start, tol_m=0.01)
    np.testing.assert_allclose(fit.ref_from_video[:3, :3], start[:3, :3], atol=1e-12)
    deg, m = _off(fit.ref_from_video, truth, np.array([0.0, 0.0, 0.055]))
    assert m < 2.5e-4, m  # measured 0.14 mm, from 1.8 mm
    assert abs(fit.moved_m - 0.0018) < 1e-4 and fit.moved_deg < 1e-6


def test_a_direction_the_rays_do_not_pin_is_left_alone():
    """All cameras of both videos within a few degrees of one direction (+x, 30 deg up):
    the pairs' rays are nearly parallel, their depth is not pinned; across it they are.
    The shift moves only across (the HOPE cream cheese: 0.42 mm standard error on one
    direction, and a 2.9 mm wrong shift along it before this)."""
    rng = np.random.default_rng(5)
    ref, vid, pairs, truth = _scene(rng, n=60, spread_deg=4.0, el_deg=(28, 32), below=False)
    view = np.array([np.cos(np.radians(30)), 0.0, np.sin(np.radians(30))])  # the depth
    start = truth.copy()
    start[:3, 3] += 0.003 * view + [0.0, 0.001, 0.0]
    fit = refine_by_rays(ref, vid, pairs, start, tol_m=0.01)
    assert max(fit.std_m) > 2.5e-4 > min(fit.std_m)
    left = fit.ref_from_video[:3, 3] - truth[:3, 3]
    assert abs(left @ view - 0.003) < 3e-4, left  # the depth is left where it was
    assert np.linalg.norm(left - (left @ view) * view) < 2e-4, left  # across it: fixed
    full = refine_by_rays(ref, vid, pairs, start, tol_m=0.01, max_std_m=1.0)
    assert np.linalg.norm(full.ref_from_video[:3, 3] - fit.ref_from_video[:3, 3]) > 5e-4


def test_auto_turns_only_where_the_shift_leaves_the_rays_apart():
    rng = np.random.default_rng(6)
    ref, vid, pairs, truth = _scene(rng)
    centre = np.array([0.0, 0.0, 0.055])
    turned = make_transform(rotation_from_axis_angle([0.3, 1, 0.2], np.radians(1.5)),
                            np.zeros(3)) @ truth  # an ICP turn 1.5 deg off  # fmt: skip
    fit, other = fit_by_rays(ref, vid, pairs, turned, 0.01, "auto")
    assert fit.moved_deg > 1.3 and other.moved_deg == 0.0  # the turn, not the shift
    assert _off(fit.ref_from_video, truth, centre)[0] < 0.2
    shifted = truth.copy()
    shifted[:3, 3] += [0.0, 0.001, 0.0015]  # a turn already right: the shift is enough
    fit, other = fit_by_rays(ref, vid, pairs, shifted, 0.01, "auto")
    assert fit.moved_deg == 0.0 and other.moved_deg > 0.0
    assert fit_by_rays(ref, vid, pairs, turned, 0.01, "shift")[0].moved_deg == 0.0


def test_too_few_supported_pairs_fit_nothing():
    rng = np.random.default_rng(3)
    ref, vid, pairs, truth = _scene(rng, n=10)
    assert refine_by_rays(ref, vid, pairs, truth, tol_m=0.01) is None
    far = truth.copy()
    far[0, 3] += 0.05  # no pair is within tol_m on the meshes: no support, no fit
    ref, vid, pairs, truth = _scene(rng)
    assert refine_by_rays(ref, vid, pairs, far, tol_m=0.005) is None
