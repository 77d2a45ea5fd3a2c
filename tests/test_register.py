"""Fan-in stages `scale` and `register` against the demo capture's ground truth.

Partial meshes are the ground-truth object placed in each video's board frame (fine,
vertex-coloured, its face on the table included like the field's flat cut); the validation
views are the ground-truth cameras and masks. The true ref_from_video is
world_from_object(ref) @ inv(world_from_object(video)).
"""

from __future__ import annotations

import numpy as np
import open3d as o3d
import pytest

from pipeline.cameras import Intrinsics
from pipeline.errors import InputError, ParamsError, ReconstructionError
from pipeline.geometry import make_transform, rotation_angle_deg, transform_points
from pipeline.io.atomic import read_json, write_json
from pipeline.io.capture import read_ground_truth
from pipeline.io.field import write_ply
from pipeline.params import RegisterParams, ScaleParams
from pipeline.register import PartialMesh, VideoSide, register_pair
from pipeline.register.align import from_point_pairs, table_contact
from pipeline.register.pair import Hypothesis, PairResult
from pipeline.register.synthetic import dense_colored, gt_views
from pipeline.register.validate import Silhouettes, iou, silhouette_ious
from pipeline.scale import fuse_scales
from pipeline.synth.scene import make_box
from stages import register as register_stage
from stages import scale as scale_stage
from tests._gt_workspace import build_workspace
from tests._shared import REPO

P = RegisterParams()
EDGE_M = 0.003


@pytest.fixture(scope="module")
def gt():
    return read_ground_truth(REPO / "data/capture/ground_truth.json")


@pytest.fixture(scope="module")
def truth(gt):
    a, b = gt.videos["upright"], gt.videos["flipped"]
    return a.world_from_object @ np.linalg.inv(b.world_from_object)


@pytest.fixture(scope="module")
def sides(gt):
    return {v: VideoSide(v, dense_colored(gt.object_mesh(v), EDGE_M),
                         gt_views(gt, v, P.n_views, P.render_max_side_px))
            for v in gt.videos}  # fmt: skip


@pytest.fixture(scope="module")
def auto(sides):
    return register_pair(sides["upright"], sides["flipped"], P)


def errors(t: np.ndarray, truth: np.ndarray) -> tuple[float, float]:
    """(rotation deg, translation mm) between two ref_from_video."""
    rot = rotation_angle_deg(t[:3, :3] @ truth[:3, :3].T)
    return rot, 1000 * float(np.linalg.norm(t[:3, 3] - truth[:3, 3]))


def test_auto_finds_the_flip(auto, truth):
    assert rotation_angle_deg(truth[:3, :3]) > 150  # the demo really is a flip
    rot, tr = errors(auto.best.ref_from_video, truth)
    assert rot <= 2.0 and tr <= 2.0, (rot, tr, auto.best.label)
    assert auto.best.iou_mean > 0.95 and auto.method == "auto"
    # the box's sides fit turned about its axes as well: its print (colours) decides
    assert len(auto.hypotheses) >= 2
    assert auto.best.color_corr > 0.8 > max(h.color_corr or 0 for h in auto.hypotheses[1:])
    assert abs(auto.scale_ratio - 1) < 0.003


@pytest.mark.slow  # robustness beyond the flip: ~10 s
def test_upright_onto_itself_after_a_large_turn(sides):
    """A video's mesh turned 150 deg about a tilted axis (and its cameras with it)."""
    side = sides["upright"]
    axis = np.radians(150) * np.array([0.6, 0.0, 0.8])
    r = o3d.geometry.get_rotation_matrix_from_axis_angle(axis)
    moved_from_video = make_transform(r, [0.05, -0.02, 0.1])
    mesh = PartialMesh(transform_points(moved_from_video, side.mesh.vertices), side.mesh.faces,
                       side.mesh.colors)  # fmt: skip
    v = side.views
    views = type(v)(v.intrinsics, v.cam_from_world @ np.linalg.inv(moved_from_video), v.masks)
    # no table under the turned copy: only the feature matching and ICP are tested here
    p = P.model_copy(update={"table_contact": False, "table_cut_m": -1.0})
    res = register_pair(side, VideoSide("moved", mesh, views), p)
    rot, tr = errors(res.best.ref_from_video, np.linalg.inv(moved_from_video))
    assert rot <= 2.0 and tr <= 2.0, (rot, tr)


def test_other_object_is_rejected(gt, sides):
    """A box of other proportions where the flipped video saw the demo box."""
    other = dense_colored(make_box((0.09, 0.045, 0.075)).transformed(
        gt.videos["flipped"].world_from_object), EDGE_M)  # fmt: skip
    with pytest.raises(ReconstructionError, match="flipped.*(overlap|failed)") as err:
        register_pair(sides["upright"], VideoSide("flipped", other, sides["flipped"].views), P)
    assert err.value.video == "flipped"


def test_sphere_is_rejected(gt, sides):
    centre = gt.videos["flipped"].world_from_object[:3, 3] + [0, 0, -0.05]
    s = o3d.geometry.TriangleMesh.create_sphere(0.05, 40).translate(centre)
    mesh = PartialMesh(np.asarray(s.vertices), np.asarray(s.triangles), None)
    with pytest.raises(ReconstructionError, match="flipped"):
        register_pair(sides["upright"], VideoSide("flipped", mesh, sides["flipped"].views), P)


def test_manual_points_agree_with_auto(gt, sides, auto, truth):
    corners = np.array([[0, 0, 0], [0.07, 0, 0.11], [0.07, 0.05, 0], [0, 0.05, 0.11]])
    corners = corners - [0.035, 0.025, 0]  # make_box is centred in x, y
    a, b = gt.videos["upright"].world_from_object, gt.videos["flipped"].world_from_object
    rng = np.random.default_rng(0)
    ref_pts = transform_points(a, corners) + rng.normal(0, 0.002, (4, 3))  # clicks: ~2 mm off
    vid_pts = transform_points(b, corners)
    pairs = list(zip(ref_pts, vid_pts, strict=True))
    res = register_pair(sides["upright"], sides["flipped"], P, pairs)
    assert res.method == "manual" and len(res.hypotheses) == 1 and res.points_rms_m < 0.006
    rot, tr = errors(res.best.ref_from_video, auto.best.ref_from_video)
    assert rot <= 0.5 and tr <= 1.0, (rot, tr)
    assert max(errors(res.best.ref_from_video, truth)) <= 2.0


def test_point_pairs_on_a_line_are_refused():
    line = np.array([[0, 0, 0], [0.01, 0, 0], [0.02, 0, 0]], float)
    with pytest.raises(ParamsError, match="line"):
        from_point_pairs(line, line)
    with pytest.raises(Exception, match="3 point pairs"):
        RegisterParams(points={"b": [{"ref": [0, 0, 0], "video": [0, 0, 0]}] * 2})


def test_table_contact_restores_the_height(sides, truth):
    pts = lambda v: transform_points(np.eye(4), sides[v].mesh.vertices)  # noqa: E731
    vid, ref = pts("flipped"), pts("upright")
    vid, ref = vid[vid[:, 2] > P.table_cut_m], ref[ref[:, 2] > P.table_cut_m]
    slid = truth.copy()
    slid[:3, 3] += [0, 0, 0.004]  # 4 mm up: what ICP cannot see on the walls
    fixed = table_contact(slid, vid, ref)
    assert errors(fixed, truth)[1] < 0.3  # mm (the dense mesh's 3 mm triangles bound it)


def test_scale_ratio_measures_a_wrong_board(gt, sides, truth):
    side = sides["flipped"]
    small = PartialMesh(side.mesh.vertices * 0.99, side.mesh.faces, side.mesh.colors)
    views = type(side.views)(side.views.intrinsics,
                             side.views.cam_from_world @ np.diag([1 / 0.99] * 3 + [1]),
                             side.views.masks)  # fmt: skip
    res = register_pair(sides["upright"], VideoSide("flipped", small, views), P)
    assert abs(res.scale_ratio - 1 / 0.99) < 0.003, res.scale_ratio


def test_silhouette_of_a_sphere_is_its_disc():
    k = Intrinsics(200, 160, 150.0, 150.0, 99.5, 79.5)
    s = o3d.geometry.TriangleMesh.create_sphere(0.1, 80)
    sil = Silhouettes(PartialMesh(np.asarray(s.vertices), np.asarray(s.triangles)))
    img = sil.render(k, make_transform(np.eye(3), [0, 0, 1.0]))
    # apparent radius of a sphere r at distance d: f * r / sqrt(d^2 - r^2)
    expected = np.pi * (150 * 0.1 / np.sqrt(1 - 0.01)) ** 2
    assert abs(img.sum() / expected - 1) < 0.02
    assert img[80, 100] and not img[0, 0]


# --- scale -----------------------------------------------------------------------------
MARK = {"scaled": True, "scale": 0.5, "scale_rel_sigma": 3e-4}


def test_fuse_scales():
    f = fuse_scales({"a": MARK, "b": MARK | {"scale_rel_sigma": 4e-4}}, ["b", "a"], None)
    assert f.reference == "b" and list(f.videos) == ["b", "a"]
    assert f.fused_rel_sigma == pytest.approx(1 / np.sqrt(1 / 9e-8 + 1 / 16e-8))
    assert f.max_rel_sigma == pytest.approx(4e-4)
    assert fuse_scales({"a": MARK, "b": MARK}, ["b", "a"], "a").reference == "a"
    with pytest.raises(ParamsError, match="'c'"):
        fuse_scales({"a": MARK}, ["a"], "c")


def test_scale_stage_errors_on_an_unscaled_video(tmp_path):
    markers = tmp_path / "markers"
    write_json(markers / "up.json", MARK)
    write_json(markers / "down.json", {"scaled": False, "reason": "board not found"})
    out = tmp_path / "fused" / "scale.json"
    params = {"videos": {"up": None, "down": None}, "scale": ScaleParams()}
    with pytest.raises(InputError, match="down.*board not found"):
        scale_stage.main(params, {"markers": markers}, {"scale": out})
    assert not out.exists()
    write_json(markers / "down.json", MARK)
    scale_stage.main(params, {"markers": markers}, {"scale": out})
    assert read_json(out)["reference"] == "up"


# --- the register stage end to end on stage-layout inputs ------------------------------
@pytest.fixture(scope="module")
def stage_inputs(gt, sides, tmp_path_factory):
    root = tmp_path_factory.mktemp("register")
    ins = {k: root / k for k in ("partial", "masks", "frames", "sfm", "markers")}
    for v in gt.videos:
        ws = build_workspace(gt, v, root / "ws" / v, max_side_px=320, every=4)
        for k in ("frames", "sfm", "masks"):
            ins[k].mkdir(exist_ok=True)
            (ins[k] / v).symlink_to(ws.inputs[k])
        write_json(ins["markers"] / f"{v}.json", read_json(ws.inputs["marker"]) | MARK
                   | {"world_from_sfm": np.eye(4)})  # fmt: skip
        m = sides[v].mesh
        write_ply(ins["partial"] / f"{v}.ply", m.vertices, m.faces, m.colors)
    ins["scale"] = root / "fused" / "scale.json"
    scale_stage.main({"videos": {"upright": None, "flipped": None}, "scale": ScaleParams()},
                     {"markers": ins["markers"]}, {"scale": ins["scale"]})  # fmt: skip
    return ins


def test_register_stage(stage_inputs, truth, tmp_path):
    outs = {"register": tmp_path / "register/transforms.json",
            "metrics": tmp_path / "metrics/register.json"}  # fmt: skip
    register_stage.main({"register": P}, stage_inputs, outs)
    data = read_json(outs["register"])
    assert data["reference"] == "upright"
    assert data["videos"]["upright"]["method"] == "reference"
    e = data["videos"]["flipped"]
    assert max(errors(np.array(e["ref_from_video"]), truth)) <= 2.0
    assert e["iou_mean"] > 0.9 and e["scale_ratio_sigma"] == pytest.approx(np.sqrt(2) * 3e-4)
    # the frames' SIFT matches pick the fit: the box's print has one place per pattern
    assert e["feature_places"] >= P.feature_min_places
    assert all(h["feature_places"] < e["feature_places"] / 4 for h in e["hypotheses"]
               if max(errors(np.array(h["ref_from_video"]), truth)) > 10.0)  # fmt: skip
    assert read_json(outs["metrics"])["videos"]["flipped"]["iou_mean"] == e["iou_mean"]
    # the matches' rays (exact cameras here) shift the fit, and it is recorded
    fit = e["ray_fit"]
    assert fit["kept"] and fit["n_pairs"] >= 12 and fit["median_px"] < 0.5
    assert e["hypothesis"].endswith("+ rays")


def test_what_lies_under_the_viewing_videos_table_is_hidden(gt, sides, truth):
    """A partial mesh is closed with a bulge over the face its video never saw (the one the
    other video's table stands on). In the other video that bulge lies under the table,
    which hides it: the right fit keeps its IoU."""
    flipped = sides["flipped"].mesh
    top = flipped.vertices[:, 2].max()
    centre = flipped.vertices[:, :2].mean(0)
    slab = make_box((0.08, 0.06, 0.02))  # on its own table: z in [0, 0.02]
    slab = dense_colored(slab, EDGE_M)
    offset = np.r_[centre, top + 0.0015]  # all of it under the other table, by >= 1.5 mm
    bulged = PartialMesh(np.vstack([flipped.vertices, slab.vertices + offset]),
                         np.vstack([flipped.faces, slab.faces + len(flipped.vertices)]),
                         np.vstack([flipped.colors, slab.colors]))  # fmt: skip
    assert (bulged.vertices @ truth[:3, :3].T + truth[:3, 3])[:, 2].min() < -0.015
    ref_views = sides["upright"].views
    plain = silhouette_ious(Silhouettes(flipped), ref_views, truth)
    hidden = silhouette_ious(Silhouettes(bulged), ref_views, truth)
    seen = np.array([iou(Silhouettes(bulged).render(k, c @ truth), m) for k, c, m in zip(
        ref_views.intrinsics, ref_views.cam_from_world, ref_views.masks, strict=True)])
    assert hidden.mean() > plain.mean() - 0.005, (hidden.mean(), plain.mean())
    assert seen.mean() < plain.mean() - 0.03, (seen.mean(), plain.mean())  # the test can fail


def _pair(scale_ratio: float) -> PairResult:
    h = Hypothesis("fit", np.eye(4), 0.9, 0.001, 0.95, 0.95, 0.95, 0.9, 0.9, 0.5)
    return PairResult("flipped", "auto", h, [h], scale_ratio)


@pytest.mark.parametrize(("ratio", "warns"), [(0.981, True), (0.989, False), (1.012, False),
                                              (1.016, True)])  # fmt: skip
def test_scale_warning_allows_for_the_meshes_own_sigma(ratio, warns):
    # the markers' sigma (0.09 %) alone would flag every correct box capture (0.981-0.994);
    # with the 0.5 % floor, 3 sigma is 1.52 %: the fresh-clone demo's 0.989 passes quietly
    e = register_stage.entry(_pair(ratio), 9e-4, P)
    assert e["scale_check_sigma"] == pytest.approx(np.hypot(9e-4, P.scale_sigma_floor))
    assert any("scale ratio" in w for w in e["warnings"]) == warns


def test_scale_disagreement_past_the_limit_is_an_error():
    with pytest.raises(ReconstructionError, match="max_scale_disagreement"):
        register_stage.entry(_pair(1 / 0.965), 9e-4, P)


def test_register_stage_writes_nothing_on_failure(gt, stage_inputs, tmp_path):
    ins = dict(stage_inputs)
    ins["partial"] = tmp_path / "partial"
    (ins["partial"]).mkdir()
    (ins["partial"] / "upright.ply").symlink_to(stage_inputs["partial"] / "upright.ply")
    other = dense_colored(make_box((0.09, 0.045, 0.075)).transformed(
        gt.videos["flipped"].world_from_object), EDGE_M)  # fmt: skip
    write_ply(ins["partial"] / "flipped.ply", other.vertices, other.faces, other.colors)
    outs = {"register": tmp_path / "out/transforms.json", "metrics": tmp_path / "out/m.json"}
    with pytest.raises(ReconstructionError, match="flipped"):
        register_stage.main({"register": P}, ins, outs)
    assert not outs["register"].exists() and not outs["metrics"].exists()


# (iou_mean, photo_corr, color_corr, fitness) of the hypotheses of two demo runs as
# measured (the register stage's transforms.json), the right one first: the box and its
# turned twins tie on silhouettes; the frames' print tells them apart, not the fitness
# nor the best IoU
MEASURED_TIES = [
    [(0.9693, 0.182, 0.624, 0.671), (0.9716, 0.077, 0.361, 0.848),
     (0.9700, 0.015, 0.394, 0.863), (0.9700, 0.007, 0.583, 0.681)],
    [(0.9709, 0.231, 0.554, 0.680), (0.9703, 0.077, 0.298, 0.834),
     (0.9707, 0.041, 0.367, 0.839), (0.9700, 0.031, 0.559, 0.644)],
]  # fmt: skip


@pytest.mark.parametrize("run", range(len(MEASURED_TIES)))
def test_symmetric_twins_are_told_apart_by_the_print(run):
    from pipeline.register.pair import Hypothesis, choose

    hyps = [Hypothesis(f"h{i}", np.eye(4), fit, 1e-3, iou, iou, iou, iou, color, photo)
            for i, (iou, photo, color, fit) in enumerate(MEASURED_TIES[run])]  # fmt: skip
    assert choose(hyps, iou_tie=0.02)[0].label == "h0"
    # outside the tie, the silhouettes decide whatever the print says
    hyps[1].iou_mean = hyps[0].iou_mean + 0.05
    assert choose(hyps, iou_tie=0.02)[0].label == "h1"


def _turned(deg: float) -> np.ndarray:
    from pipeline.geometry import rotation_from_axis_angle

    return make_transform(rotation_from_axis_angle(np.array([1.0, 0, 0]), np.radians(deg)),
                          np.zeros(3))  # fmt: skip


def test_a_near_tie_prefers_the_fit_that_turns_the_object_over():
    """The fresh-clone demo's box (measured): the unflipped RANSAC fit won the print by
    noise; within photo_margin the turned fit goes first, and the near tie still warns."""
    from pipeline.register.pair import Hypothesis, ambiguity, choose

    measured = [("ransac", _turned(0.0), 0.9681, 0.069), ("turn180", _turned(180.0), 0.9658,
                0.047), ("ransac1", _turned(0.0), 0.9687, 0.021)]  # fmt: skip
    fits = [Hypothesis(lab, t, 0.9, 1e-3, iou, iou, iou, iou, None, ph)
            for lab, t, iou, ph in measured]  # fmt: skip
    assert choose(fits, 0.02)[0].label == "ransac"  # the print alone
    ranked = choose(fits, 0.02, P.photo_margin)
    assert ranked[0].label == "turn180" and {h.label for h in ranked} == {"ransac", "turn180",
                                                                           "ransac1"}
    assert ambiguity(ranked, 0.02, P.photo_margin) is not None
    fits[1].photo_corr = 0.069 - P.photo_margin - 0.01  # a clear print win stays a win
    assert choose(fits, 0.02, P.photo_margin)[0].label == "ransac"
    fits[1].photo_corr, fits[1].iou_mean = 0.047, 0.9681 - 0.05  # outside the IoU tie
    assert choose(fits, 0.02, P.photo_margin)[0].label == "ransac"


def test_a_near_tie_on_the_print_is_a_warning():
    from pipeline.register.pair import Hypothesis, ambiguity, choose

    def hyps(photos):  # distinct fits (the upside-down twins) that tie on the silhouettes
        fits = [Hypothesis(f"h{i}", _turned(180.0 * i), 0.7, 1e-3, 0.94, 0.94, 0.94, 0.88,
                           None, ph) for i, ph in enumerate(photos)]  # fmt: skip
        return choose(fits, 0.02)

    # the HOPE soup can's fits as measured before the spin (twins) and after (spin.py)
    warning = ambiguity(hyps([0.095, 0.072]), 0.02, P.photo_margin)
    assert warning is not None and "'h0'" in warning and "'h1'" in warning
    assert ambiguity(hyps([0.259, 0.120]), 0.02, P.photo_margin) is None
    # the same fit twice is no ambiguity, nor a fit the silhouettes rule out
    same = hyps([0.095, 0.072])
    same[1].ref_from_video = same[0].ref_from_video
    assert ambiguity(same, 0.02, P.photo_margin) is None
    apart = hyps([0.095, 0.072])
    apart[1].iou_mean = 0.90
    assert ambiguity(apart, 0.02, P.photo_margin) is None
