"""Evaluation protocol (pipeline/evaluate.py) and stage `evaluate` against known answers.

Unit cases: the GT box rerendered against frames rendered from itself (exact up to
uint8 rounding) and against a shifted copy; frame drawing; surface / extents / scale
errors of known distortions. Stage: the demo capture's upright video with GT cameras
and masks (tests/_gt_workspace.py), the GT mesh as both the textured OBJ and the
vertex-coloured PLY, so the geometry errors are ~0 and the truth is found by `auto`.
"""

from __future__ import annotations

import csv

import numpy as np
import pytest

from pipeline.cameras import Intrinsics
from pipeline.errors import InputError
from pipeline.evaluate import (
    Candidate,
    candidates_from_manifest,
    check_mesh_fits_masks,
    extents_error,
    outline_offsets,
    scale_error,
    score_frame,
    select_frames,
    surface_metrics,
)
from pipeline.geometry import look_at_cam_from_world, make_transform, transform_points
from pipeline.io.atomic import read_json
from pipeline.io.capture import read_ground_truth
from pipeline.io.field import write_ply
from pipeline.io.mesh import write_obj
from pipeline.params import EvalParams, VideoParams
from pipeline.render.evaluate import EvalView
from pipeline.render.mesh_render import MeshRenderer
from pipeline.render.metrics import boundary_offsets_px
from pipeline.synth.scene import make_box
from stages import evaluate as evaluate_stage
from tests._gt_workspace import build_workspace, fan_in_roots
from tests._shared import REPO

INTR = Intrinsics(240, 180, 200.0, 200.0, 119.5, 89.5, k1=-0.05)
VIDEO = "upright"


@pytest.fixture(scope="module")
def box_views():
    box = make_box()
    eyes = [(0.3, 0.1, 0.2), (-0.2, 0.3, 0.25), (0.1, -0.35, 0.1)]
    cams = [look_at_cam_from_world(np.array(e), np.array([0, 0, 0.055])) for e in eyes]
    r = MeshRenderer.from_textured(box)
    views = []
    for i, c in enumerate(cams):
        out = r.render(INTR, c)
        img = np.clip(out.rgb * 255 + 0.5, 0, 255).astype(np.uint8)
        views.append(EvalView(f"f{i}", img, out.mask, INTR, c))
    return box, views


def test_rerender_of_the_mesh_itself_is_near_exact_and_a_shift_is_not(box_views):
    box, views = box_views
    same = MeshRenderer.from_textured(box)
    shifted = MeshRenderer.from_textured(box.transformed(make_transform(np.eye(3),
                                                                        [0.004, 0, 0])))
    for v in views:
        s = score_frame(same, v)
        assert s.errors["masked"].psnr > 50  # uint8 rounding only: ~59 dB
        assert s.mask_iou == 1.0
        d = score_frame(shifted, v)
        assert d.errors["masked"].psnr < 25 and d.mask_iou < 0.97
        # outside silhouette ∪ mask both are black: the frame figure is the diluted one
        assert d.errors["frame"].psnr > d.errors["masked"].psnr
        n_union = (d.errors["masked"].n // 3)
        assert n_union > max(v.mask.sum(), 1)


def test_a_mesh_that_does_not_fit_its_masks_is_an_error(box_views):
    """The box's own masks against the box, and against a mesh the size of the scene's
    other half (what a field fitted to masks that spread over the wall gives)."""
    box, views = box_views
    fits = MeshRenderer.from_textured(box)
    wrong = MeshRenderer.from_textured(box.transformed(make_transform(np.eye(3) * 2.5,
                                                                      [0.0, 0.0, -0.1])))
    for renderer, ok in ((fits, True), (wrong, False)):
        ious = {"upright": [score_frame(renderer, v).mask_iou for v in views], "flipped": [0.97]}
        if ok:
            check_mesh_fits_masks(ious)
        else:
            with pytest.raises(InputError, match="does not fit the masks of video 'upright'"):
                check_mesh_fits_masks(ious)


def test_boundary_offsets_of_grown_and_shrunk_masks():
    truth = np.zeros((120, 160), bool)
    truth[30:90, 40:120] = True
    for k in (-2, -1, 0, 1, 3):
        grown = np.zeros_like(truth)
        grown[30 - k:90 + k, 40 - k:120 + k] = True
        o = boundary_offsets_px(grown, truth)
        assert len(o) == 2 * (60 + 80) - 4 and np.median(o) == k, k  # every outline pixel
        # grown: k at every one; shrunk: the corners are further (Euclidean) from the rest
        assert np.all(o == k) if k >= 0 else np.all((o <= k) & (o >= k * np.sqrt(2))), k
    leak = truth.copy()
    leak[50:60, 120:122] = True  # a 2 px leak along 10 rows of one side
    o = boundary_offsets_px(leak, truth)
    assert np.sum(o > 0) == 10 and o.max() == 2 and np.median(o) == 0
    yy, xx = np.mgrid[:200, :200]
    disc = (yy - 100.0) ** 2 + (xx - 100.3) ** 2 < 50.2**2
    for dr in (-3, 2):
        other = (yy - 100.0) ** 2 + (xx - 100.3) ** 2 < (50.2 + dr) ** 2
        assert abs(np.median(boundary_offsets_px(other, disc)) - dr) <= 0.4, dr
    assert len(boundary_offsets_px(truth, np.zeros_like(truth))) == 0


def test_outline_offsets_see_a_grown_mesh_and_a_leaking_mask(box_views):
    box, views = box_views
    c = box.vertices.mean(0)
    grown = (box.vertices - c) * 1.06 + c  # 2-3 mm wider each side: 1-2 px here
    leaky, wide = [], MeshRenderer(grown, box.triangles)
    for v in views:
        m = v.mask.copy()
        m[:, :-2] |= v.mask[:, 2:]  # every left edge 2 px further out
        ev = EvalView(v.name, v.image, m, v.intrinsics, v.cam_from_world)
        leaky.append(("upright", ev, score_frame(wide, ev).silhouette))
    truth = MeshRenderer.from_textured(box)
    out = outline_offsets(leaky, truth)
    assert out["all"]["mesh"]["median"] >= 1.0 and out["all"]["mesh"]["p10"] >= 0
    assert out["upright"]["masks"]["p90"] == 2.0 and out["all"]["masks"]["median"] == 0.0
    same = outline_offsets([("v", v, score_frame(truth, v).silhouette) for v in views], truth)
    assert same["v"]["mesh"]["p99"] == 0 and same["v"]["masks"]["p99"] == 0


def test_frame_selection_is_deterministic_and_skips_border_and_unusable_frames():
    manifest = {"frames": [{"name": f"frame_{i:06d}.png", "border_frac": 0.3 if i % 5 == 0
                            else 0.0, "usable": i != 7} for i in range(40)]}  # fmt: skip
    names = [f["name"] for f in manifest["frames"]]
    cands = candidates_from_manifest("b", manifest, names) + [Candidate("a", "x.png", 0.01)]
    a = select_frames(cands, 10, seed=3, max_border_frac=0.02)
    assert a == select_frames(list(reversed(cands)), 10, seed=3, max_border_frac=0.02)
    assert a != select_frames(cands, 10, seed=4, max_border_frac=0.02)
    assert len(a) == 10 and a == sorted(a, key=lambda c: (c.video, c.name))
    assert all(c.border_frac <= 0.02 and c.usable for c in a)
    everything = select_frames(cands, 100, seed=0, max_border_frac=0.02)
    assert len(everything) == 40 - 8 - 1 + 1  # 8 border frames, frame 7 unusable, + "a"
    old = candidates_from_manifest("c", {"frames": [{"name": "n", "touches_border": True}]},
                                   ["n"])  # fmt: skip
    with pytest.raises(InputError, match="max_border_frac"):
        select_frames(old, 5, seed=0, max_border_frac=0.5)


def test_geometry_errors_of_known_distortions():
    box = make_box()
    v, f = box.vertices, box.triangles
    exact = surface_metrics(v, f, v, f, 4000, 0, 0.002)
    assert exact["chamfer_mm"] < 1e-3 and exact["completeness_within"] == 1.0
    centre = np.array([0, 0, 0.055])
    grown = (v - centre) * 1.02 + centre  # faces move out by 1 % of 50..110 mm: 0.5..1.1 mm
    g = surface_metrics(grown, f, v, f, 4000, 0, 0.002)
    assert 0.5 < g["chamfer_mm"] < 1.1 and g["completeness_within"] == 1.0
    assert surface_metrics(grown, f, v, f, 4000, 0, 0.0004)["completeness_within"] < 0.5
    # signed: the grown box stands 0.5..1.1 mm out of the truth, the shrunk one as far in;
    # the triangles' winding does not matter
    out = g["outward_mm"]
    assert 0.5 < out["median"] < 1.1 and 1.0 < out["max"] < 1.4  # corner: (0.7, 0.5, 1.1) mm
    shrunk = surface_metrics((v - centre) / 1.02 + centre, f, v, f[:, ::-1], 4000, 0, 0.002)
    assert -1.1 < shrunk["outward_mm"]["median"] < -0.5 and shrunk["outward_mm"]["max"] < 0
    assert abs(exact["outward_mm"]["max"]) < 1e-3
    e = extents_error(grown, v)
    np.testing.assert_allclose(e["rel_error"], 0.02, atol=1e-4)
    rng = np.random.default_rng(0)
    true = rng.normal(size=(30, 3)) * 0.3
    rot = make_transform(np.linalg.qr(rng.normal(size=(3, 3)))[0] * [1, 1, 1], [0.1, 0, 0])
    if np.linalg.det(rot[:3, :3]) < 0:
        rot[:3, 2] *= -1
    est = transform_points(rot, true * 1.03)  # the reconstruction 3 % too large
    s = scale_error(est, true)
    assert s["scale_error"] == pytest.approx(0.03, abs=1e-9) and s["camera_rmse_mm"] < 1e-6


@pytest.fixture(scope="module")
def fan_in(tmp_path_factory):
    root = tmp_path_factory.mktemp("evaluate_stage")
    gt = read_ground_truth(REPO / "data/capture/ground_truth.json")
    ws = build_workspace(gt, VIDEO, root / "ws", max_side_px=240, every=4)
    ins = fan_in_roots({VIDEO: ws}, root, {VIDEO: np.eye(4)})
    mesh = gt.object_mesh(VIDEO)
    ins["textured"] = root / "textured"
    write_obj(mesh, ins["textured"] / "mesh.obj")
    ins["mesh"] = root / "mesh.ply"
    write_ply(ins["mesh"], mesh.vertices, mesh.triangles,
              np.full((len(mesh.vertices), 3), 0.5))  # fmt: skip
    params = {"eval": EvalParams(frames=6, gt_samples=5000),
              "videos": {VIDEO: VideoParams(path=str(gt.videos[VIDEO].file))}}
    return root, ins, params, len(ws.cameras)


def outputs_in(root, name):
    d = root / name
    return {"metrics": d / "metrics.json", "csv": d / "frames.csv", "images": d / "side_by_side"}


def test_evaluate_stage_writes_metrics_csv_images_and_truth_errors(fan_in):
    root, ins, params, n_frames = fan_in
    outs = outputs_in(root, "eval")
    evaluate_stage.main(params, ins, outs)
    m = read_json(outs["metrics"])
    assert m["protocol"]["frames"] == 6 and m["protocol"]["candidates"] == n_frames
    rows = list(csv.DictReader(outs["csv"].open()))
    assert len(rows) == 6 and all(r["video"] == VIDEO for r in rows)
    names = sorted(p.name for p in outs["images"].iterdir())
    assert names == sorted(f"{VIDEO}_{r['frame'][:-4]}.jpg" for r in rows)
    # the true shape at the true cameras: silhouettes match the GT masks (the colours do
    # not: the frames are Lambert-shaded, the renders unlit; see the unit test above)
    for k in ("textured", "vertex_colors"):
        assert m[k]["mask_iou_mean"] > 0.95
        assert m[k]["masked"]["n_px"] < m[k]["frame"]["n_px"] == 6 * 240 * 180
    g = m["geometry"]
    assert g["vertex_colors"]["chamfer_mm"] < 0.01 and g["textured"]["completeness_within"] == 1
    assert max(map(abs, g["extents"]["error_mm"])) < 0.01
    assert abs(g["scale"]["scale_error"]) < 1e-6  # GT cameras
    # GT masks and the GT mesh at GT cameras: both outlines on the true one
    for k in ("masks", "mesh"):
        got = g["outlines_px"][VIDEO][k]
        assert got["n"] > 100 and got["median"] == 0, (k, got)
    again = outputs_in(root, "again")
    evaluate_stage.main(params, ins, again)
    assert again["csv"].read_text() == outs["csv"].read_text()  # same frames, same numbers


def test_evaluate_stage_writes_all_outputs_or_none(fan_in):
    root, ins, params, _ = fan_in
    (root / "blocker").write_text("a file where the metrics folder should be")
    outs = outputs_in(root, "partial") | {"metrics": root / "blocker" / "metrics.json"}
    with pytest.raises(OSError):
        evaluate_stage.main(params, ins, outs)
    assert not outs["images"].exists() and not outs["csv"].exists()
    no_truth = {**params, "eval": EvalParams(frames=2, ground_truth=str(root / "none.json"))}
    with pytest.raises(InputError, match="eval.ground_truth"):
        evaluate_stage.main(no_truth, ins, outputs_in(root, "nogt"))
    assert not (root / "nogt").exists()
