"""Mask stage on synthetic captures, scored against their exact masks.

The committed demo capture (data/capture: procedural box, upright and flipped) goes
through frames -> sfm -> marker -> mask (geometric) once per session, by `dvc repro` in
the temporary project that tests/test_pipeline_dvc.py goes on with (tests/conftest.py):
the same stages and params.yaml's frames/sfm/marker/mask sections, so the work is not
done twice. Box mode runs here on one placement. The slow tests: a HOPE soup can capture
and the Fuze bottle standing on its cap (../shared/data/meshes), through the stages' own
entry points.
"""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import cv2
import numpy as np
import pytest

from pipeline.errors import InputError
from pipeline.io.atomic import read_json, write_json
from pipeline.io.capture import read_ground_truth, write_capture
from pipeline.io.masks import read_masks
from pipeline.io.stage_inputs import read_frames
from pipeline.mask import ScenePoints, segment_video
from pipeline.mask.views import iou
from pipeline.params import (
    MarkerParams,
    MaskBox,
    MaskParams,
    SynthParams,
    VideoParams,
    load_params,
)
from stages import frames as frames_stage
from stages import marker as marker_stage
from stages import mask as mask_stage
from stages import sfm as sfm_stage
from tests._shared import REPO, require_shared

VIDEOS = ("upright", "flipped")


def front_end(capture: Path, video: str, out: Path) -> dict[str, Path]:
    """frames -> sfm -> marker of one video of a capture; -> the mask stage's inputs."""
    fr, sfm, marker = out / "frames" / video, out / "sfm" / video, out / "markers" / f"{video}.json"
    params = load_params(REPO / "params.yaml", "frames", "sfm", "marker")  # as the pipeline
    params["videos"] = {video: VideoParams(path=str(capture / f"{video}.mp4"))}
    metrics = out / "metrics"
    frames_stage.main(params, {"video": capture / f"{video}.mp4"},
                      {"frames": fr, "metrics": metrics / f"frames_{video}.json"}, video)
    sfm_stage.main(params, {"frames": fr, "work": out / "work" / video},
                   {"sfm": sfm, "metrics": metrics / f"sfm_{video}.json"}, video)
    marker_stage.main(params, {"frames": fr, "sfm": sfm},
                      {"marker": marker, "metrics": metrics / f"marker_{video}.json"}, video)
    return {"frames": fr, "sfm": sfm, "marker": marker}


def run_mask(inputs: dict, out: Path, video: str, p: MaskParams, box: MaskBox | None = None):
    outputs = {"masks": out / "masks" / video, "metrics": out / "metrics" / f"mask_{video}.json"}
    params = {"mask": p, "videos": {video: VideoParams(path="unused", mask_box=box)}}
    mask_stage.main(params, inputs, outputs, video)
    return outputs


def with_truth(gt_path: Path, inputs: dict, masks_dir: Path, video: str) -> list:
    """(mask, ground-truth mask of its video frame) for every usable mask."""
    gt = read_ground_truth(gt_path).videos[video]
    index = {f["name"]: f["source_index"] for f in read_frames(inputs["frames"])[1]}
    _, masks = read_masks(masks_dir)
    return [(m, gt.mask(index[n])) for n, m in masks.items()]


def scores(gt_path: Path, inputs: dict, masks_dir: Path, video: str) -> np.ndarray:
    """IoU of every usable mask with the ground truth of its video frame."""
    return np.array([iou(m, t) for m, t in with_truth(gt_path, inputs, masks_dir, video)])


@pytest.fixture(scope="module")
def demo(project, front_end_repro):
    """(the project's data/, each video's mask-stage inputs) after `dvc repro mask@...`."""
    data = project / "data"
    return data, {v: {"frames": data / "frames" / v, "sfm": data / "sfm" / v,
                      "marker": data / "markers" / f"{v}.json"} for v in VIDEOS}  # fmt: skip


@pytest.fixture(scope="module")
def geometric(demo):
    """The geometric masks of the upright video as the mask stage wrote them with
    params.yaml's mask section; tests/test_pipeline_dvc.py scores both videos' masks."""
    data, _ = demo
    return {"upright": {"masks": data / "masks" / "upright",
                        "metrics": data / "metrics" / "mask" / "upright.json"}}  # fmt: skip


@pytest.mark.parametrize("video", ["upright"])
def test_geometric_masks_match_ground_truth(demo, geometric, video):
    ious = scores(REPO / "data/capture/ground_truth.json", demo[1][video],
                  geometric[video]["masks"], video)  # fmt: skip
    assert len(ious) >= 38  # (nearly) every frame usable
    assert ious.mean() >= 0.95 and ious.min() >= 0.85, np.round(ious, 3)


def test_geometric_masks_have_no_outward_edge_bias(demo, geometric):
    """(area - true area) / true perimeter: +0.55 px before mask.edge_shrink_px (GrabCut
    keeps the frames' mixed edge pixels), which made the fields' box edges flare; -0.34 px
    after it, -0.62 px with the consensus cut before it (which takes 1-2 px leaks, and
    mixed pixels the other views do not back). Not outward, and not a pixel inward."""
    bias = []
    for m, true in with_truth(REPO / "data/capture/ground_truth.json", demo[1]["upright"],
                              geometric["upright"]["masks"], "upright"):  # fmt: skip
        contours, _ = cv2.findContours(true.astype(np.uint8), cv2.RETR_EXTERNAL,
                                       cv2.CHAIN_APPROX_NONE)  # fmt: skip
        perimeter = sum(cv2.arcLength(c, True) for c in contours)
        bias.append((int(m.sum()) - int(true.sum())) / perimeter)
    assert -0.8 < float(np.mean(bias)) < 0.2, np.mean(bias)


def test_geometric_masks_leak_little(demo, geometric):
    """The outlines against the truth's (pipeline.render.metrics.boundary_offsets_px): 1-2 px
    leaks where the backdrop looks like the object made a p99 of +2.6 px (upright) before
    the consensus cut (pipeline/mask/consensus.py) took them."""
    from pipeline.render.metrics import boundary_offsets_px, offset_stats

    pairs = with_truth(REPO / "data/capture/ground_truth.json", demo[1]["upright"],
                       geometric["upright"]["masks"], "upright")  # fmt: skip
    stats = offset_stats(np.concatenate([boundary_offsets_px(m, t) for m, t in pairs]))
    assert stats["p99"] <= 2.0 and stats["p90"] <= 1.0, stats


def test_outputs_follow_the_interface(demo, geometric):
    _, inputs = demo
    masks_dir = geometric["upright"]["masks"]
    _, kept = read_frames(inputs["upright"]["frames"])
    manifest = read_json(masks_dir / "manifest.json")
    assert [f["name"] for f in manifest["frames"]] == [f["name"] for f in kept]
    assert manifest["video"] == "upright" and manifest["method"] == "geometric"
    for f in manifest["frames"][:5]:
        png = cv2.imread(str(masks_dir / f["name"]), cv2.IMREAD_UNCHANGED)
        frame = cv2.imread(str(inputs["upright"]["frames"] / "images" / f["name"]))
        assert png.dtype == np.uint8 and png.shape == frame.shape[:2]
        assert set(np.unique(png)) == {0, 255} and int((png > 0).sum()) == f["area_px"]
        assert {"bbox_px", "touches_border", "usable", "flag", "area_frac"} <= set(f)
    sheet = masks_dir / "contact_sheet.jpg"
    assert 5_000 < sheet.stat().st_size < 120_000 and cv2.imread(str(sheet)) is not None
    metrics = read_json(geometric["upright"]["metrics"])
    assert metrics["n_frames"] == len(kept) and len(metrics["area_frac_over_time"]) == len(kept)
    assert metrics["method"] == "geometric" and metrics["n_out_of_view"] == 0
    assert 0.01 < metrics["mean_area_frac"] < 0.2


def test_box_mode_follows_a_box_in_one_frame(demo):
    """Box mode from the ground truth's box in one frame, on every other frame (speed)."""
    _, inputs = demo
    gt = read_ground_truth(REPO / "data/capture/ground_truth.json").videos["flipped"]
    ys, xs = np.nonzero(gt.mask(20))
    box = MaskBox(frame="frame_000020.png", box_px=(int(xs.min()) - 4, int(ys.min()) - 4,
                                                     int(xs.max()) + 4, int(ys.max()) + 4))
    views, points = board_frame_views(inputs["flipped"], step=2)
    res = segment_video(views, MaskParams(method="box"), points=points, table=True, box=box)
    index = {f["name"]: f["source_index"] for f in read_frames(inputs["flipped"]["frames"])[1]}
    ious = np.array([iou(m, gt.mask(index[n])) for n, m in zip(res.names, res.masks, strict=True)])
    assert ious.mean() >= 0.93 and np.mean(res.usable) >= 0.9, np.round(ious, 3)
    assert res.manifest("flipped")["prompt"]["frame"] == "frame_000020.png"


def board_frame_views(inputs: dict, step: int = 1, first: int | None = None):
    """Views (every ``step``-th frame, or the first ``first``) in the board frame, with the
    SfM points, as the stage builds them."""
    from pipeline.geometry import transform_points
    from pipeline.io.stage_inputs import read_cameras
    from pipeline.mask.views import views_from_cameras

    world_from_sfm = np.array(read_json(inputs["marker"])["world_from_sfm"])
    cams = read_cameras(inputs["sfm"]).transformed(world_from_sfm, units="m")
    names = cams.names[::step][:first]
    images = {n: cv2.imread(str(inputs["frames"] / "images" / n)) for n in names}
    pts = mask_stage.read_points(inputs["sfm"] / "colmap")
    pts = ScenePoints(transform_points(world_from_sfm, pts.xyz), pts.error_px, pts.track_length)
    return views_from_cameras(cams.subset(names), images), pts


def test_table_cue_marks_table_not_object(demo, monkeypatch):
    """Plane parallax on rendered frames: the table pixels it confirms are (nearly) never
    the object's, and they cover much of the textured table around it. The coarse-grid warp
    (the fast path) matches warping every pixel."""
    from pipeline.mask import plane
    from pipeline.mask.views import dilate, scene_centre

    _, inputs = demo
    gt = read_ground_truth(REPO / "data/capture/ground_truth.json").videos["upright"]
    index = {f["name"]: f["source_index"] for f in read_frames(inputs["upright"]["frames"])[1]}
    views, _ = board_frame_views(inputs["upright"])
    p = MaskParams()
    cue = plane.TableCue(views, scene_centre(views), p.plane_diff_max, p.plane_texture_min)
    box = (slice(0, 480), slice(0, 640))
    for i in (3, 17, 31):
        truth = gt.mask(index[views[i].name])
        table = cue.table(i, box)
        ring = dilate(truth, 25) & ~truth
        # a few % at most, at the object's foot (no parallax there: the stage keeps the
        # projection of the region's base out of it)
        assert table[truth].mean() < 0.04 and table[ring].mean() > 0.3
    others = [views[j] for j in cue.neighbours[3]]
    crop = (slice(100, 300), slice(150, 450))
    fast = plane.plane_difference(views[3], others, crop, {})
    monkeypatch.setattr(plane, "GRID_STEP_PX", 1)
    slow = plane.plane_difference(views[3], others, crop, {})
    both = np.isfinite(fast) & np.isfinite(slow)
    assert both.mean() > 0.95 and np.percentile(np.abs(fast - slow)[both], 99) < 0.5


def test_first_region_grows_past_points_found_low_on_the_object(demo):
    """SfM may find points on part of an object only (a bottle standing on its cap: none
    above 6 cm of its 22). Keep only the demo box's points below 2 cm of its 11: the first
    region's box (points + 6 cm + 20 %) then ends at ~9.5 cm, and it must grow to the top."""
    _, inputs = demo
    gt = read_ground_truth(REPO / "data/capture/ground_truth.json").videos["upright"]
    views, points = board_frame_views(inputs["upright"], step=3)
    low = points.xyz[:, 2] < 0.02
    assert low.sum() >= 10 and (points.xyz[:, 2] > 0.08).any()
    points = ScenePoints(points.xyz[low], points.error_px[low], points.track_length[low])
    res = segment_video(views, MaskParams(), points=points, table=True)
    index = {f["name"]: f["source_index"] for f in read_frames(inputs["upright"]["frames"])[1]}
    ious = np.array([iou(m, gt.mask(index[n])) for n, m in zip(res.names, res.masks, strict=True)])
    assert ious.mean() >= 0.94, np.round(ious, 3)  # 0.968; without growing 0.928


# --- bad input --------------------------------------------------------------------------


def test_no_points_above_the_table_is_an_error_naming_the_box(demo):
    _, inputs = demo
    flat = ScenePoints(np.random.default_rng(0).uniform(-0.2, 0.4, (500, 3)) * [1, 1, 0],
                       np.zeros(500), np.full(500, 5))  # fmt: skip
    views, _ = board_frame_views(inputs["upright"], first=6)
    with pytest.raises(InputError, match="no cluster of SfM points stands above the table.*box"):
        segment_video(views, MaskParams(), points=flat, table=True)
    with pytest.raises(InputError, match="needs the table plane"):
        segment_video(views, MaskParams(), points=flat, table=False)
    with pytest.raises(InputError, match="no box"):
        segment_video(views, MaskParams(method="box"), points=flat, table=True)
    with pytest.raises(InputError, match="not one of the video's 6 registered frames"):
        segment_video(views, MaskParams(method="box"), table=True,
                      box=MaskBox(frame="frame_000039.png", box_px=(0, 0, 50, 50)))  # fmt: skip


def test_stage_cli_error_names_stage_and_leaves_nothing(demo, tmp_path):
    _, inputs = demo
    bad_marker = tmp_path / "marker.json"
    write_json(bad_marker, {"scaled": False, "world_from_sfm": None})
    out = tmp_path / "masks"
    cmd = [sys.executable, "-m", "stages.mask", "--params", str(REPO / "params.yaml"),
           "--video", "upright", "--in-frames", str(inputs["upright"]["frames"]),
           "--in-sfm", str(inputs["upright"]["sfm"]), "--in-marker", str(bad_marker),
           "--out-masks", str(out), "--out-metrics", str(tmp_path / "m.json")]  # fmt: skip
    proc = subprocess.run(cmd, cwd=REPO, capture_output=True, text=True)
    assert proc.returncode == 2, proc.stderr[-2000:]
    assert "[stage=mask, video=upright]" in proc.stderr and "mask_box" in proc.stderr
    assert not out.exists() and not (tmp_path / "m.json").exists()


# --- a real object's mesh (slow) ----------------------------------------------------------


@pytest.mark.slow
@pytest.mark.parametrize("video", VIDEOS)
def test_geometric_on_hope_soup_can(tmp_path_factory, video):
    mesh = require_shared("meshes", "hope_alphabet_soup", "textured.obj")
    out = tmp_path_factory.mktemp(f"hope_{video}")
    synth = SynthParams(object=str(mesh), object_scale=0.01, object_up="+y", duration_s=5.0,
                        placements=[video])  # fmt: skip
    gt = write_capture(synth, MarkerParams().board, out / "capture", progress=False)
    inputs = front_end(out / "capture", video, out)
    outputs = run_mask(inputs, out, video, MaskParams())
    ious = scores(gt, inputs, outputs["masks"], video)
    assert ious.mean() >= 0.95 and ious.min() >= 0.85, np.round(ious, 3)


@pytest.mark.slow
def test_geometric_on_a_bottle_standing_on_its_cap(tmp_path_factory):
    """The Fuze bottle flipped: 22 cm tall, SfM points only on its lowest 6 cm, so the
    first region grows upward; it must stop at what half the frames see (it grew 36 cm
    over the bottle, and the masks' mean IoU was 0.69). Its plain grey base, on top, is
    seen against the even backdrop from half-way up: there the smooth pixels abstain."""
    mesh = require_shared("meshes", "fuze_bottle", "fuze.obj")
    out = tmp_path_factory.mktemp("fuze")
    # as `neuralmeshing synth -S synth.object=... -S synth.seed=6`: params.yaml's synth
    # section (vp9), both placements (the flipped video's trajectory is seeded by its index)
    synth = load_params(REPO / "params.yaml", "synth")["synth"]
    synth = synth.model_copy(update={"object": str(mesh), "seed": 6})
    gt = write_capture(synth, MarkerParams().board, out / "capture", progress=False)
    inputs = front_end(out / "capture", "flipped", out)
    outputs = run_mask(inputs, out, "flipped", MaskParams())
    ious = scores(gt, inputs, outputs["masks"], "flipped")
    # 0.968 (min 0.93). 0.935 (min 0.84) before smooth pixels abstained where the colours
    # agree (mask/abstain.py): the grey base was lost where it is seen against the even
    # backdrop. 0.690 before the first region kept only what half the frames see.
    assert ious.mean() >= 0.95, np.round(ious, 3)
