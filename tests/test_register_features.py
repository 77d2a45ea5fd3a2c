"""SIFT evidence for registration (pipeline/register/features.py).

A procedural box, upright and flipped (the synthetic capture's placements and cameras,
12 rendered frames per video at 640 x 480); partial meshes are the ground-truth box in
each board frame. Truth: world_from_object(ref) @ inv(world_from_object(video)). The box
and its 180 deg turns have the same silhouettes; only its print tells them apart.
"""

from __future__ import annotations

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
from pipeline.register import Hypothesis, PartialMesh, ViewSet
from pipeline.register.features import (
    FeatureCloud,
    distinct_nearest,
    feature_cloud,
    match_features,
    supported_places,
)
from pipeline.register.pair import ambiguity, choose
from pipeline.register.rays import refine_by_rays
from pipeline.register.synthetic import dense_colored
from pipeline.register.validate import Silhouettes
from pipeline.synth.capture import plan_capture, render_video

P = RegisterParams()
SYNTH = SynthParams(object="procedural:box", fps=2.0, duration_s=6.0, seed=5)


@pytest.fixture(scope="module")
def box():
    mesh, _ = load_object(SYNTH)
    plan = plan_capture(SYNTH, BoardParams(), mesh, ["upright", "flipped"])
    clouds, placed = {}, {}
    for video in plan.videos:
        frames = list(render_video(plan, video, SYNTH))
        views = ViewSet.build([plan.intrinsics] * len(frames), np.linalg.inv(video.world_from_cam),
                              [r.mask for _, r in frames], P.feature_views, P.feature_max_side_px,
                              images=[r.rgb for _, r in frames])  # fmt: skip
        placed[video.video_id] = video.world_from_object
        m = dense_colored(mesh.transformed(video.world_from_object), 0.003)
        clouds[video.video_id] = feature_cloud(Silhouettes(PartialMesh(m.vertices, m.faces)),
                                               views)  # fmt: skip
    truth = placed["upright"] @ np.linalg.inv(placed["flipped"])
    centre = transform_points(placed["upright"], mesh.vertices).mean(0)
    return clouds["upright"], clouds["flipped"], truth, centre


def turned_about(centre: np.ndarray, axis: np.ndarray) -> np.ndarray:
    """180 deg about ``axis`` through ``centre`` (a twin of the box in the reference)."""
    r = rotation_from_axis_angle(np.asarray(axis, float), np.pi)
    return make_transform(r, centre - r @ centre)


def test_matches_land_together_under_the_truth(box):
    ref, vid, truth, _ = box
    assert len(ref) > 500 and len(vid) > 500
    pairs = match_features(ref, vid, P.feature_ratio, P.feature_separation_m)
    gap = np.linalg.norm(transform_points(truth, vid.points[pairs[:, 1]])
                         - ref.points[pairs[:, 0]], axis=1)  # fmt: skip
    # a wrong pixel convention, camera or lift puts them millimetres apart
    assert len(pairs) > 50 and np.mean(gap < 0.002) > 0.8


def test_the_truth_has_the_places_and_the_turned_twins_none(box):
    ref, vid, truth, centre = box
    pairs = match_features(ref, vid, P.feature_ratio, P.feature_separation_m)
    right = supported_places(ref, vid, pairs, truth, P.feature_tol_m)
    assert right >= 40
    for axis in np.eye(3):
        twin = turned_about(centre, axis) @ truth
        assert supported_places(ref, vid, pairs, twin, P.feature_tol_m) <= 0.05 * right


def test_the_rays_of_the_matches_pin_the_fit(box):
    ref, vid, truth, centre = box
    pairs = match_features(ref, vid, P.feature_ratio, P.feature_separation_m)
    start = make_transform(rotation_from_axis_angle([0.2, 1.0, 0.4], np.radians(1.0)),
                           np.zeros(3)) @ truth  # fmt: skip
    start[:3, 3] += [0.001, 0.0, 0.0015]  # as ICP on bulging meshes leaves it

    def off(t):
        moved = t[:3, :3] @ np.linalg.inv(truth[:3, :3]) @ (centre - truth[:3, 3]) + t[:3, 3]
        return rotation_angle_deg(t[:3, :3] @ truth[:3, :3].T), np.linalg.norm(moved - centre)

    fit = refine_by_rays(ref, vid, pairs, start, P.feature_tol_m, turn=True)
    deg, m = off(fit.ref_from_video)
    # measured 0.06 deg and 0.03 mm; SIFT's keypoints +0.25 px off (no precise upscale)
    # leave the shift 0.4 mm low
    assert deg < 0.15 and m < 1e-4, (deg, m)
    assert fit.median_px < 0.3 and fit.n_pairs > 40
    shifted = truth.copy()
    shifted[:3, 3] += [0.001, 0.0, 0.0015]
    deg, m = off(refine_by_rays(ref, vid, pairs, shifted, P.feature_tol_m).ref_from_video)
    assert deg < 1e-6 and m < 1e-4, m


def _cloud(points, descriptors) -> FeatureCloud:
    d = np.abs(np.asarray(descriptors, np.float32))
    return FeatureCloud(np.asarray(points, float), d / np.linalg.norm(d, axis=1, keepdims=True))


def test_a_print_seen_in_two_places_matches_neither():
    """Ten unique patterns and a logo printed on two sides, each seen in two frames (1 mm
    and a little noise apart): the logo's matches go, the unique ones stay, and a fit is
    supported by one place per pattern, not one per frame."""
    rng = np.random.default_rng(0)
    unique = rng.random((10, 128))
    logo = rng.random(128)
    ref_pts = np.stack([np.linspace(-0.045, 0.045, 10), np.full(10, 0.03), np.zeros(10)], 1)
    logo_a, logo_b = np.array([0.04, 0, 0]), np.array([-0.04, 0, 0])

    def seen_twice(points, desc):
        jitter = np.array([0.001, 0, 0])
        noise = rng.normal(0, 0.01, (2, *np.shape(desc)))
        return (np.concatenate([points, points + jitter]),
                np.concatenate([desc + noise[0], desc + noise[1]]))

    shift = np.array([0.3, 0.0, 0.0])  # the video's frame: the object 30 cm along x
    rp, rd = seen_twice(np.vstack([ref_pts, logo_a]), np.vstack([unique, logo]))
    vp, vd = seen_twice(np.vstack([ref_pts + shift, logo_a + shift, logo_b + shift]),
                        np.vstack([unique, logo, logo]))  # fmt: skip
    ref, vid = _cloud(rp, rd), _cloud(vp, vd)
    pairs = match_features(ref, vid, P.feature_ratio, P.feature_separation_m)
    matched = {int(i) % 11 for i in pairs[:, 0]}
    assert matched == set(range(10))  # every unique pattern, not the logo (index 10)
    truth = make_transform(np.eye(3), -shift)
    assert supported_places(ref, vid, pairs, truth, P.feature_tol_m) == 10
    assert supported_places(ref, vid, pairs, make_transform(np.eye(3), -shift + 0.02),
                            P.feature_tol_m) == 0  # fmt: skip
    # the same print without its copy on the other side matches too
    vid_one = _cloud(vp[[*range(11), *range(12, 23)]], vd[[*range(11), *range(12, 23)]])
    pairs_one = match_features(ref, vid_one, P.feature_ratio, P.feature_separation_m)
    assert {int(i) % 11 for i in pairs_one[:, 0]} == set(range(11))


def test_distinct_nearest_agrees_with_the_obvious_loop():
    """The chunked matrices against one query at a time, on clouds with places seen several
    times (points 2 mm apart) and a separation that splits some and joins others."""
    rng = np.random.default_rng(1)
    centres = rng.uniform(0.2, 0.4, (60, 3))
    base = _cloud(np.repeat(centres, 3, 0) + rng.normal(0, 0.002, (180, 3)),
                  np.repeat(rng.random((60, 128)), 3, 0) + rng.normal(0, 0.05, (180, 128)))
    query = _cloud(np.zeros((50, 3)), rng.random((50, 128))).descriptors
    best, ratio = distinct_nearest(query, base, 0.005, chunk=7)
    for i, q in enumerate(query):
        dist = np.linalg.norm(base.descriptors - q, axis=1)
        j = int(dist.argmin())
        elsewhere = np.linalg.norm(base.points - base.points[j], axis=1) >= 0.005
        assert best[i] == j
        assert ratio[i] == pytest.approx(dist[j] / dist[elsewhere].min(), rel=1e-4)


def _turned(deg: float) -> np.ndarray:
    return make_transform(rotation_from_axis_angle(np.array([0, 0, 1.0]), np.radians(deg)),
                          np.zeros(3))  # fmt: skip


def _fits(measured):
    return [Hypothesis(lab, _turned(deg), 0.8, 1e-3, iou, iou, iou, iou, None, photo, places)
            for lab, deg, iou, photo, places in measured]  # fmt: skip


def test_the_milk_cartons_twin_loses_on_the_matches():
    """The HOPE milk carton (a quick run, measured): its four sides carry the same logo, and
    the frames' print at 320 px preferred the twin turned 180 deg about the vertical."""
    measured = [("twin", 180.0, 0.9467, 0.258, 22), ("right", 0.0, 0.9464, 0.205, 41),
                ("off", 180.0, 0.7345, 0.037, 0)]  # fmt: skip
    fits = _fits(measured)
    assert choose(fits, P.iou_tie, P.photo_margin)[0].label == "twin"  # the print alone
    ranked = choose(fits, P.iou_tie, P.photo_margin, P.feature_min_places)
    assert ranked[0].label == "right"
    assert ambiguity(ranked, P.iou_tie, P.photo_margin, P.feature_min_places) is None
    # outside the silhouettes' tie, places do not matter
    fits[1].iou_mean = 0.9
    assert choose(fits, P.iou_tie, P.photo_margin, P.feature_min_places)[0].label == "twin"


def test_places_that_barely_differ_choose_but_warn():
    """The HOPE cream cheese box (a quick run, measured): the same print on its two large
    sides; the photo-consistency preferred a twin, the places the truth, not clearly."""
    measured = [("twin", 180.0, 0.9488, 0.293, 22), ("twin2", 180.0, 0.9525, 0.276, 1),
                ("right", 0.0, 0.9501, 0.208, 30), ("off", 90.0, 0.9449, 0.054, 1)]  # fmt: skip
    ranked = choose(_fits(measured), P.iou_tie, P.photo_margin, P.feature_min_places)
    assert ranked[0].label == "right"
    warning = ambiguity(ranked, P.iou_tie, P.photo_margin, P.feature_min_places)
    assert warning is not None and "'twin'" in warning and "SIFT" in warning


def test_few_places_leave_the_choice_to_the_print():
    """A plain object: a handful of matches decide nothing; the print does, and warns."""
    fits = _fits([("a", 0.0, 0.95, 0.30, 2), ("b", 180.0, 0.95, 0.10, 5)])
    ranked = choose(fits, P.iou_tie, P.photo_margin, P.feature_min_places)
    assert ranked[0].label == "a"
    assert ambiguity(ranked, P.iou_tie, P.photo_margin, P.feature_min_places) is None
    fits[1].photo_corr = 0.29
    ranked = choose(fits, P.iou_tie, P.photo_margin, P.feature_min_places)
    warning = ambiguity(ranked, P.iou_tie, P.photo_margin, P.feature_min_places)
    assert ranked[0].label == "a" and "photo-consistency" in warning
