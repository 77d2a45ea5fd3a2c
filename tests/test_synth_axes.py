"""Synthetic capture axes (light, board, camera, scene): known-answer tests of the knobs."""

from __future__ import annotations

from dataclasses import replace
from pathlib import Path

import cv2
import numpy as np
import pytest
import yaml

from pipeline.board import board_points, detect_board
from pipeline.cameras import Intrinsics
from pipeline.geometry import look_at_cam_from_world
from pipeline.io.capture import load_object, read_ground_truth, write_capture
from pipeline.io.video import DecodeStats, iter_frames
from pipeline.params import BoardParams, SynthParams
from pipeline.synth.capture import plan_capture, render_video
from pipeline.synth.light import Lighting
from pipeline.synth.props import table_image
from pipeline.synth.render import Renderer
from pipeline.synth.scene import make_box, paper_rect, place_object

ROOT = Path(__file__).resolve().parents[1]
BOARD = BoardParams()
TINY = dict(width_px=160, height_px=120, fps=4.0, duration_s=1.0, placements=["upright"])
A4_CHARUCO = BoardParams(kind="charuco", squares_x=7, squares_y=5, square_m=0.035,
                         marker_m=0.026)  # fmt: skip


def project(intr: Intrinsics, cam_from_world: np.ndarray, pts: np.ndarray) -> np.ndarray:
    rvec, _ = cv2.Rodrigues(cam_from_world[:3, :3])
    uv, _ = cv2.projectPoints(pts, rvec, cam_from_world[:3, 3], intr.K, intr.dist)
    return uv.reshape(-1, 2)


def psnr(a: np.ndarray, b: np.ndarray) -> float:
    mse = np.mean((a.astype(float) - b.astype(float)) ** 2)
    return float("inf") if mse == 0 else float(10 * np.log10(255**2 / mse))


def frames_of(synth: SynthParams, board: BoardParams = BOARD, video: int = 0):
    plan = plan_capture(synth, board, load_object(synth)[0])
    return plan, [r for _, r in render_video(plan, plan.videos[video], synth)]


@pytest.fixture(scope="module")
def box():
    return make_box()


@pytest.fixture(scope="module")
def scene(box):
    """A placed box and a camera that sees it, its shadow side and the board."""
    wfo = place_object(box, "upright", BOARD, np.random.default_rng(0))
    placed = box.transformed(wfo)
    centre = placed.vertices.mean(0) * [1, 1, 0]
    cfw = look_at_cam_from_world(centre + [0.05, 0.32, 0.3], centre + [-0.06, 0, 0])
    return placed, cfw, Intrinsics(160, 120, 150.0, 150.0, 79.5, 59.5)


def lit(intr, placed, lighting: Lighting, supersample: int = 2) -> Renderer:
    return Renderer(intr, BOARD, placed, supersample=supersample, lighting=lighting)


def ray_hits_mesh(points: np.ndarray, d: np.ndarray, mesh) -> np.ndarray:
    """bool [N]: does the ray points + s d (s > 0) cross a triangle (Moller-Trumbore)?"""
    tri = mesh.vertices[mesh.triangles]  # [F, 3, 3]
    e1, e2 = tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0]
    p = np.cross(d, e2)  # [F, 3]
    det = np.einsum("fi,fi->f", e1, p)
    ok = np.abs(det) > 1e-15
    s = points[:, None] - tri[None, :, 0]  # [N, F, 3]
    u = np.einsum("nfi,fi->nf", s, p) / np.where(ok, det, 1)
    q = np.cross(s, e1[None])
    v = (q @ d) / np.where(ok, det, 1)
    t = np.einsum("nfi,fi->nf", q, e2) / np.where(ok, det, 1)
    return np.any(ok & (u >= 0) & (v >= 0) & (u + v <= 1) & (t > 1e-9), axis=1)


# --- light ---------------------------------------------------------------------------
def test_hard_shadow_where_the_object_blocks_the_light(scene):
    """Table / paper pixels are darker by ambient / lit exactly where the ray to the
    light crosses the object mesh (computed here independently)."""
    placed, cfw, intr = scene
    hard = Lighting.make("hard")
    lit_only = replace(hard, shadows=False)
    rgb, mask, depth = lit(intr, placed, hard, 1).render_linear(cfw)
    ref, _, _ = lit(intr, placed, lit_only, 1).render_linear(cfw)
    plane = ~mask & np.isfinite(depth)
    v, u = np.nonzero(plane)
    rays = np.c_[(u - intr.cx) / intr.fx, (v - intr.cy) / intr.fy, np.ones(len(u))]
    wfc = np.linalg.inv(cfw)
    points = wfc[:3, 3] + (depth[v, u, None] * rays) @ wfc[:3, :3].T
    geometric = ray_hits_mesh(points, hard.directions[0], placed)
    ratio = rgb[v, u].sum(1) / np.maximum(ref[v, u].sum(1), 1e-6)
    dark = ratio < 0.6
    assert geometric.sum() > 300  # the view holds a real shadow
    assert np.sum(dark != geometric) <= 3, np.sum(dark != geometric)  # float edge cases
    bright = ref[v, u].sum(1) > 0.9  # 8-bit levels of dark texels: ratios too coarse
    np.testing.assert_allclose(ratio[geometric & bright], hard.ambient / hard.plane_shade,
                               atol=0.02)  # fmt: skip
    np.testing.assert_allclose(ratio[~geometric], 1, atol=0.02)


def test_lit_fast_path_matches_reference(scene, box):
    """Shadows, gloss and props: the cropped fast path == casting every ray."""
    placed, cfw, intr = scene
    props = [box.transformed(place_object(box, "side", BOARD, np.random.default_rng(5)))]
    props[0].vertices[:, 0] -= 0.3  # to the board's -x side
    for kind in ("hard", "two"):
        r = Renderer(intr, BOARD, placed, lighting=Lighting.make(kind, 30.0, 0.5), props=props)
        fast, fmask, _ = r.render_linear(cfw)
        ref, rmask, _ = r.render_linear(cfw, reference=True)
        diff = np.abs(fast - ref).max(-1) * 255
        assert np.mean(diff > 1.5) < 0.01 and np.array_equal(fmask, rmask)


def test_light_turns_between_placements():
    synth = SynthParams(**{**TINY, "placements": ["upright", "flipped"]}, light="two",
                        light_azimuth_deg=20.0, light_turn_deg=90.0)  # fmt: skip
    a, b = (v.lighting.directions for v in plan_capture(synth, BOARD, make_box()).videos)
    az = np.degrees(np.arctan2(b[:, 1], b[:, 0]) - np.arctan2(a[:, 1], a[:, 0])) % 360
    np.testing.assert_allclose(az, 90.0, atol=1e-9)
    np.testing.assert_allclose(a[:, 2], b[:, 2])


def test_gloss_brightens_only_the_object(scene):
    placed, cfw, intr = scene
    matte, mask, _ = lit(intr, placed, Lighting.make("hard")).render_linear(cfw)
    shiny, _, _ = lit(intr, placed, Lighting.make("hard", gloss=1.0)).render_linear(cfw)
    gain = (shiny - matte).max(-1)
    assert np.all(gain >= -1e-6) and gain[mask].max() > 0.1
    assert gain[~cv2.dilate(mask.astype(np.uint8), np.ones((3, 3))).astype(bool)].max() == 0


def test_white_balance_drift_sets_channel_ratios():
    base = SynthParams(**TINY)
    plan, a = frames_of(base)
    drifted, b = frames_of(base.model_copy(update={"white_balance_drift": 0.2}))
    wb = drifted.videos[0].white_balance
    assert np.abs(wb[:, 0] - 1).max() == pytest.approx(0.2) and np.all(wb[:, 1] == 1)
    np.testing.assert_allclose(wb[:, 0] - 1, 1 - wb[:, 2])
    for i, (ra, rb) in enumerate(zip(a, b, strict=True)):
        ok = (ra.rgb.max(-1) < 200) & (ra.rgb.min(-1) > 30)  # no clipping, little rounding
        gains = rb.rgb[ok].astype(float).sum(0) / ra.rgb[ok].astype(float).sum(0)
        np.testing.assert_allclose(gains, wb[i], atol=0.01)
        assert np.array_equal(ra.mask, rb.mask)


# --- board and scene -------------------------------------------------------------------
def test_board_in_view_about_the_asked_share():
    """GT cameras see every inner corner in about board_visible_frac of the frames."""
    synth = SynthParams(**{**TINY, "duration_s": 6.0}, board_visible_frac=0.25)
    nx_ny = board_points(BOARD)
    for frac, lo, hi in ((1.0, 0.9, 1.0), (0.25, 0.1, 0.4)):
        plan = plan_capture(synth.model_copy(update={"board_visible_frac": frac}), BOARD,
                            make_box())  # fmt: skip
        video, intr = plan.videos[0], plan.intrinsics
        seen = []
        for wfc in video.world_from_cam:
            uv = project(intr, np.linalg.inv(wfc), nx_ny)
            seen.append(np.all((uv >= 0) & (uv <= [intr.width - 1, intr.height - 1])))
            obj = project(intr, np.linalg.inv(wfc), plan.mesh.transformed(
                video.world_from_object).vertices)  # fmt: skip
            assert np.all((obj >= 0) & (obj <= [intr.width - 1, intr.height - 1]))
        assert lo <= np.mean(seen) <= hi, (frac, np.mean(seen))


def test_object_xy_over_the_board_edge():
    x0, y0, x1, y1 = paper_rect(BOARD)
    synth = SynthParams(**TINY, object_xy_m=(x1 - 0.01, (y0 + y1) / 2))
    plan = plan_capture(synth, BOARD, make_box())
    verts = plan.mesh.transformed(plan.videos[0].world_from_object).vertices
    np.testing.assert_allclose((verts.min(0) + verts.max(0))[:2] / 2, synth.object_xy_m, atol=1e-9)
    assert verts[:, 0].min() < x1  # it stands on the paper


def test_distractors_in_frames_not_in_masks():
    base = SynthParams(**TINY)
    plan, a = frames_of(base)
    busy, b = frames_of(base.model_copy(update={"distractors": 3}))
    assert len(busy.videos[0].props) == 3 and not plan.videos[0].props
    for ra, rb in zip(a, b, strict=True):
        assert not (rb.mask & ~ra.mask).any()  # a prop may hide some object, never add to it
        assert np.mean(np.abs(ra.rgb.astype(int) - rb.rgb).max(-1) > 20) > 0.02


def test_table_kinds():
    """plain: far less texture than the terrazzo; cloth: red and white checks."""
    def texture(img):
        return np.std(cv2.Laplacian(cv2.cvtColor(img, cv2.COLOR_RGB2GRAY), cv2.CV_32F))

    assert texture(table_image("plain", 0)) < 0.1 * texture(table_image("textured", 0))
    cloth = table_image("cloth", 0)
    assert (cloth[..., 0] - cloth[..., 1]).max() > 0.4 and cloth.min(-1).max() > 0.6


def test_charuco_renders_and_is_detected(box):
    """A ChArUco board on A4 renders where the GT camera projects its corners."""
    intr = Intrinsics(640, 480, 520.0, 520.0, 319.5, 239.5)
    wfo = place_object(box, "upright", A4_CHARUCO, np.random.default_rng(0))
    renderer = Renderer(intr, A4_CHARUCO, box.transformed(wfo))
    centre = board_points(A4_CHARUCO).mean(0)
    cfw = look_at_cam_from_world(centre + [0.05, -0.22, 0.3], centre)
    det = detect_board(renderer.render(cfw).rgb[..., ::-1], A4_CHARUCO)
    assert det is not None and len(det) >= 20
    err = np.linalg.norm(det.corners_px - project(intr, cfw, board_points(A4_CHARUCO)[det.ids]),
                         axis=1)  # fmt: skip
    assert np.median(err) < 0.2 and err.max() < 0.6, err


# --- camera and files ------------------------------------------------------------------
def test_orbit_deg_sweeps_that_azimuth():
    for deg in (270.0, 380.0):
        plan = plan_capture(SynthParams(**{**TINY, "duration_s": 4.0}, orbit_deg=deg), BOARD,
                            make_box())  # fmt: skip
        path, t = plan.videos[0].path, np.linspace(0, 4.0, 200)
        d = path.eye(t)[:, :2] - path.center[:2]
        swept = np.degrees(np.abs(np.unwrap(np.arctan2(d[:, 1], d[:, 0]))[-1] -
                                  np.arctan2(d[0, 1], d[0, 0])))  # fmt: skip
        assert abs(swept - deg) < 10, (deg, swept)


def test_portrait_phone_video_decodes_upright(tmp_path):
    """1080 x 1920 portrait as a phone stores it (landscape pixels + rotation tag), small:
    the pipeline's decoder hands back upright frames matching the upright GT render."""
    synth = SynthParams(**{**TINY, "width_px": 120, "height_px": 160}, rotate_metadata_deg=90)
    gt = read_ground_truth(write_capture(synth, BOARD, tmp_path / "c", progress=False))
    file = gt.videos["upright"].file
    cap = cv2.VideoCapture(str(file))
    cap.set(cv2.CAP_PROP_ORIENTATION_AUTO, 0)
    ok, stored = cap.read()
    meta = cap.get(cv2.CAP_PROP_ORIENTATION_META)
    cap.release()
    assert ok and stored.shape[:2] == (120, 160) and meta == 90  # landscape pixels, tag
    decoded = [f.image[..., ::-1] for f in iter_frames(file)]
    _, raw = frames_of(synth)
    assert len(decoded) == len(raw) == 4 and decoded[0].shape == (160, 120, 3)
    assert gt.intrinsics.width == 120 and gt.intrinsics.height == 160
    assert min(psnr(a.rgb, b) for a, b in zip(raw, decoded, strict=True)) > 23


def test_h264_decodes_with_declared_frame_count(tmp_path):
    synth = SynthParams(**{**TINY, "duration_s": 2.0}, video_codec="h264", bitrate_kbps=600)
    gt = read_ground_truth(write_capture(synth, BOARD, tmp_path / "c", progress=False))
    stats = DecodeStats()
    decoded = [f.image[..., ::-1] for f in iter_frames(gt.videos["upright"].file, stats=stats)]
    assert stats.declared_frames == stats.decoded_frames == len(decoded) == 8
    assert stats.missing_frames == 0 and not stats.gaps_s
    _, raw = frames_of(synth)
    assert min(psnr(a.rgb, b) for a, b in zip(raw, decoded, strict=True)) > 23


def test_default_render_matches_the_committed_demo():
    """The new knobs at their defaults keep the demo: params.yaml's synth section renders
    frame 0 of data/capture/upright.mp4 again (up to its vp9 coding)."""
    video = ROOT / "data" / "capture" / "upright.mp4"
    if not video.exists():
        pytest.skip("data/capture not present")
    synth = SynthParams.model_validate(yaml.safe_load((ROOT / "params.yaml").read_text())["synth"])
    plan = plan_capture(synth, BOARD, load_object(synth)[0])
    gt = read_ground_truth(video.parent / "ground_truth.json")
    np.testing.assert_allclose(plan.videos[0].world_from_cam, gt.videos["upright"].world_from_cam,
                               atol=1e-9)  # fmt: skip
    video_plan = replace(plan.videos[0], times_s=plan.videos[0].times_s[:1])
    first = next(render_video(plan, video_plan, synth))[1].rgb
    stored = next(iter_frames(video)).image[..., ::-1]
    assert psnr(first, stored) > 30
