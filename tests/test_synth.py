"""Synthetic capture: known-answer tests of the renderer, the ground truth and the files."""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np
import pytest

from pipeline.cameras import Intrinsics
from pipeline.geometry import look_at_cam_from_world, transform_points
from pipeline.io.capture import load_object, read_ground_truth, write_capture
from pipeline.io.mesh import read_obj, write_obj
from pipeline.params import BoardParams, SynthParams
from pipeline.render.texels import to_uint8
from pipeline.synth.capture import plan_capture, render_video, synth_intrinsics
from pipeline.synth.render import AMBIENT, DIFFUSE, LIGHT_DIR, Renderer
from pipeline.synth.scene import (
    REST_ROTATIONS,
    TexturedMesh,
    make_box,
    make_can,
    paper_rect,
    place_object,
)
from tests._shared import require_shared

BOARD = BoardParams()
SMALL = SynthParams(width_px=320, height_px=240, fps=4.0, duration_s=2.0)  # 8 frames per video
# mp4v (MPEG-4 Part 2, OpenCV's fixed quantiser) on the busy table texture measured
# 29-31 dB at 640x480 and 25-30 dB at 320x240; ffv1 is lossless.
MP4V_MIN_PSNR_DB = 23.0


def board_corners(board: BoardParams = BOARD) -> np.ndarray:  # [N, 3], id order
    nx, ny = board.inner_corners
    return np.array([[i * board.square_m, j * board.square_m, 0.0] for j in range(ny)
                     for i in range(nx)])  # fmt: skip


def project(intr: Intrinsics, cam_from_world: np.ndarray, pts: np.ndarray) -> np.ndarray:
    rvec, _ = cv2.Rodrigues(cam_from_world[:3, :3])
    uv, _ = cv2.projectPoints(pts, rvec, cam_from_world[:3, 3], intr.K, intr.dist)
    return uv.reshape(-1, 2)


def detect_board_errors(rgb: np.ndarray, expected_uv: np.ndarray, refine: bool = False):
    """Distance of every findChessboardCornersSB corner (optionally refined by
    cornerSubPix, a local saddle fit) to the nearest expected corner."""
    gray = cv2.cvtColor(rgb, cv2.COLOR_RGB2GRAY)
    flags = cv2.CALIB_CB_EXHAUSTIVE | cv2.CALIB_CB_ACCURACY
    ok, found = cv2.findChessboardCornersSB(gray, BOARD.inner_corners, flags=flags)
    assert ok, "checkerboard not found in the render"
    if refine:
        crit = (cv2.TERM_CRITERIA_EPS | cv2.TERM_CRITERIA_COUNT, 100, 1e-4)
        found = cv2.cornerSubPix(gray, found, (4, 4), (-1, -1), crit)
    found = found.reshape(-1, 2)
    assert len(found) == len(expected_uv)
    return np.linalg.norm(found[:, None] - expected_uv[None], axis=-1).min(1)


def psnr(a: np.ndarray, b: np.ndarray) -> float:
    mse = np.mean((a.astype(float) - b.astype(float)) ** 2)
    return float("inf") if mse == 0 else float(10 * np.log10(255**2 / mse))


def read_video(path: Path) -> list[np.ndarray]:
    cap = cv2.VideoCapture(str(path))
    frames = []
    while True:
        ok, frame = cap.read()
        if not ok:
            break
        frames.append(frame[..., ::-1])
    cap.release()
    return frames


def silhouette(mesh_world: TexturedMesh, intr: Intrinsics, cam_from_world) -> np.ndarray:
    """Independent mask: pixel centres inside any projected triangle (edge functions on
    the cv2.projectPoints image of the vertices; the renderer's pixel-centre definition)."""
    uv = project(intr, cam_from_world, mesh_world.vertices)
    out = np.zeros((intr.height, intr.width), bool)
    for a, b, c in uv[mesh_world.triangles]:
        lo = np.maximum(np.floor(np.min([a, b, c], 0)), 0).astype(int)
        hi = np.minimum(np.ceil(np.max([a, b, c], 0)), [intr.width - 1, intr.height - 1])
        xs, ys = np.meshgrid(np.arange(lo[0], int(hi[0]) + 1), np.arange(lo[1], int(hi[1]) + 1))
        p = np.stack([xs, ys], -1).astype(float)
        e = [(q1[0] - q0[0]) * (p[..., 1] - q0[1]) - (q1[1] - q0[1]) * (p[..., 0] - q0[0])
             for q0, q1 in ((a, b), (b, c), (c, a))]  # fmt: skip
        inside = np.all([x >= 0 for x in e], 0) | np.all([x <= 0 for x in e], 0)
        out[ys[inside], xs[inside]] = True
    return out


@pytest.fixture(scope="module")
def box() -> TexturedMesh:
    return make_box()


@pytest.fixture(scope="module")
def capture(tmp_path_factory) -> Path:
    return write_capture(SMALL, BOARD, tmp_path_factory.mktemp("cap") / "synth", progress=False)


@pytest.fixture(scope="module")
def plan640(box):
    return plan_capture(SynthParams(), BOARD, box)


def placed_renderer(plan, video) -> Renderer:
    return Renderer(plan.intrinsics, BOARD, plan.mesh.transformed(video.world_from_object))


def unoccluded_frames(plan, video, n: int) -> list[int]:
    """Frames where the whole square grid is in view, clear of the object, and its
    squares are at least 8 px wide (so findChessboardCornersSB can work)."""
    mesh = plan.mesh.transformed(video.world_from_object)
    s, nx, ny = BOARD.square_m, BOARD.squares_x, BOARD.squares_y
    grid = np.array([[i * s, j * s, 0.0] for j in range(-1, ny) for i in range(-1, nx)])
    size = np.array([plan.intrinsics.width, plan.intrinsics.height])
    out = []
    for i, wfc in enumerate(video.world_from_cam):
        cfw = np.linalg.inv(wfc)
        uv = project(plan.intrinsics, cfw, grid)
        if not np.all((uv > 10) & (uv < size - 10)):
            continue
        step = np.linalg.norm(np.diff(uv.reshape(ny + 1, nx + 1, 2), axis=1), axis=-1)
        squares = np.zeros(size[::-1], np.uint8)
        cv2.fillConvexPoly(squares, cv2.convexHull(uv.astype(np.float32)).astype(np.int32), 1)
        near = cv2.dilate(silhouette(mesh, plan.intrinsics, cfw).astype(np.uint8), np.ones((9, 9)))
        if step.min() > 8 and not (squares & near).any():
            out.append(i)
    return out[:: max(1, len(out) // n)][:n]


# --- renderer known answers --------------------------------------------------------
def test_board_corners_land_on_projected_gt_corners(plan640):
    """GT cameras project the board's inner corners onto the rendered corners."""
    video = plan640.videos[0]
    renderer = placed_renderer(plan640, video)
    frames = unoccluded_frames(plan640, video, 3)
    assert len(frames) == 3
    for i in frames:
        cfw = np.linalg.inv(video.world_from_cam[i])
        rgb, uv = renderer.render(cfw).rgb, project(plan640.intrinsics, cfw, board_corners())
        err = detect_board_errors(rgb, uv)
        assert np.mean(err) < 0.15 and np.max(err) < 0.3, (i, np.mean(err), np.max(err))
        err = detect_board_errors(rgb, uv, refine=True)
        assert np.mean(err) < 0.08 and np.max(err) < 0.2, (i, np.mean(err), np.max(err))


def test_board_colour_convention(plan640):
    """The square over x, y in [-s, 0] is black, its x and y neighbours white; the far
    corner square is white too (squares_x + squares_y odd: no 180-degree ambiguity)."""
    video = plan640.videos[0]
    renderer = placed_renderer(plan640, video)
    i = unoccluded_frames(plan640, video, 1)[0]
    cfw = np.linalg.inv(video.world_from_cam[i])
    gray = cv2.cvtColor(renderer.render(cfw).rgb, cv2.COLOR_RGB2GRAY)
    s, nx, ny = BOARD.square_m, BOARD.squares_x, BOARD.squares_y
    centres = np.array([[-s / 2, -s / 2, 0], [s / 2, -s / 2, 0], [-s / 2, s / 2, 0],
                        [(nx - 1.5) * s, (ny - 1.5) * s, 0]])  # fmt: skip
    uv = np.round(project(plan640.intrinsics, cfw, centres)).astype(int)
    values = gray[uv[:, 1], uv[:, 0]]
    assert values[0] < 60 and np.all(values[1:] > 150), values


def test_distorted_render_matches_projectpoints(box):
    """With k1, k2 the rendered corners follow cv2.projectPoints with the distortion."""
    synth = SynthParams(k1=-0.12, k2=0.05)
    intr = synth_intrinsics(synth)
    world_from_object = place_object(box, "upright", BOARD, np.random.default_rng(1))
    renderer = Renderer(intr, BOARD, box.transformed(world_from_object))
    board_centre = np.array([5 * BOARD.square_m, 3.5 * BOARD.square_m, 0])
    cfw = look_at_cam_from_world(board_centre + [0.08, -0.2, 0.24], board_centre + [0.03, 0, 0])
    uv = project(intr, cfw, board_corners())
    err = detect_board_errors(renderer.render(cfw).rgb, uv, refine=True)
    assert np.mean(err) < 0.1 and np.max(err) < 0.3, (np.mean(err), np.max(err))
    pinhole = project(Intrinsics(**{**intr.__dict__, "k1": 0.0, "k2": 0.0}), cfw, board_corners())
    assert np.max(np.linalg.norm(pinhole - uv, axis=1)) > 3  # the distortion really shows


def test_uv_barycentric_convention():
    """A textured quad (two triangles, texture R = u, G = v) seen from above shows, at
    the projection of each surface point, exactly the texel of its (u, v)."""
    h = w = 64
    cols, rows = np.meshgrid((np.arange(w) + 0.5) / w, (np.arange(h) + 0.5) / h)
    texture = np.stack([cols, 1 - rows, np.full_like(cols, 0.5)], -1).astype(np.float32)
    c, e = np.array([0.3, 0.2, 0.05]), 0.1  # corner and side of the quad (above the table)
    verts = np.array([c, c + [e, 0, 0], c + [e, e, 0], c + [0, e, 0]])
    uvs = np.array([[0, 0], [1, 0], [1, 1], [0, 1]], np.float32)
    tris = np.array([[0, 1, 2], [0, 2, 3]])
    quad = TexturedMesh(verts, tris.astype(np.int32), uvs[tris], texture)
    intr = Intrinsics(320, 240, 400.0, 400.0, 159.5, 119.5)
    renderer = Renderer(intr, BOARD, quad, supersample=1)
    cfw = look_at_cam_from_world(c + [e / 2, e / 2, 0.3], c + [e / 2, e / 2, 0], up=(0, 1, 0))
    res = renderer.render(cfw)
    rng = np.random.default_rng(0)
    st = rng.uniform(0.1, 0.9, (40, 2))  # (u, v) samples, both triangles
    uv_px = project(intr, cfw, c + np.c_[st * e, np.zeros(len(st))])
    rgb = np.array([cv2.getRectSubPix(res.rgb.astype(np.float32), (1, 1), tuple(p))[0, 0]
                    for p in uv_px.astype(np.float32)])  # fmt: skip
    shade = AMBIENT + DIFFUSE * LIGHT_DIR[2]
    np.testing.assert_allclose(rgb[:, 0] / 255, shade * st[:, 0], atol=0.02)
    np.testing.assert_allclose(rgb[:, 1] / 255, shade * st[:, 1], atol=0.02)
    assert res.mask[tuple(np.round(uv_px[:, ::-1]).astype(int).T)].all()


def test_fast_path_matches_reference(plan640):
    """Analytic planes + cropped ray casting == casting every ray through the scene."""
    video = plan640.videos[1]
    renderer = placed_renderer(plan640, video)
    heights = video.world_from_cam[:, 2, 3]
    for i, sees_beyond_table in ((np.argmin(heights), True), (np.argmax(heights), False)):
        cfw = np.linalg.inv(video.world_from_cam[i])
        fast_rgb, fast_mask, fast_depth = renderer.render_linear(cfw)
        ref_rgb, ref_mask, ref_depth = renderer.render_linear(cfw, reference=True)
        assert np.isinf(ref_depth).any() == sees_beyond_table  # both plane code paths run
        diff = np.abs(to_uint8(fast_rgb).astype(int) - to_uint8(ref_rgb))
        # rounding: a level here and there; float32 vs ray caster on the paper's edge: a
        # subsample may flip between paper and table (measured: at most 1 pixel per frame)
        assert np.mean(diff > 0) < 0.01 and np.sum(diff.max(-1) > 2) <= 5
        assert np.mean(fast_mask != ref_mask) < 1e-4
        finite = np.isfinite(ref_depth)
        assert np.array_equal(finite, np.isfinite(fast_depth))
        assert np.median(np.abs(fast_depth[finite] - ref_depth[finite])) < 1e-6


def test_mask_equals_projected_mesh(capture):
    """GT masks (from disk) == the silhouette of the GT mesh drawn independently."""
    gt = read_ground_truth(capture)
    for vid, video in gt.videos.items():
        mesh = gt.object_mesh(vid)
        for i in video.frame_index[::3]:
            ref = silhouette(mesh, gt.intrinsics, video.cam_from_world[i])
            mask = video.mask(int(i))
            iou = (mask & ref).sum() / (mask | ref).sum()
            assert iou > 0.995, (vid, i, iou)  # measured: 1.0 (pixel-centre rule on both sides)


# --- the written capture -------------------------------------------------------------
def test_ground_truth_round_trip(capture, box):
    """ground_truth.json holds what the planner made, and the plan is deterministic."""
    gt = read_ground_truth(capture)
    assert gt.intrinsics == synth_intrinsics(SMALL) and gt.board == BOARD
    assert gt.synth == SMALL and gt.object_source == "procedural:box"
    np.testing.assert_allclose(gt.object_from_mesh, np.eye(4))
    plan = plan_capture(SMALL, BOARD, load_object(SMALL)[0])
    assert list(gt.videos) == ["upright", "flipped"]
    for video, pv in zip(gt.videos.values(), plan.videos, strict=True):
        assert video.placement == pv.placement and video.fps == SMALL.fps
        np.testing.assert_allclose(video.world_from_cam, pv.world_from_cam, atol=1e-12)
        np.testing.assert_allclose(video.world_from_object, pv.world_from_object, atol=1e-12)
        np.testing.assert_allclose(video.times_s, np.arange(8) / SMALL.fps)
        np.testing.assert_array_equal(video.exposure_gain, np.ones(8))
        assert len(list(video.masks_dir.glob("frame_*.png"))) == len(video.frame_index) == 8
        r = video.world_from_cam[:, :3, :3]
        np.testing.assert_allclose(r @ r.transpose(0, 2, 1), np.tile(np.eye(3), (8, 1, 1)),
                                   atol=1e-9)  # fmt: skip
    mesh = gt.object_mesh()
    np.testing.assert_allclose(mesh.vertices, box.vertices, atol=1e-9)
    np.testing.assert_array_equal(mesh.triangles, box.triangles)
    np.testing.assert_allclose(mesh.triangle_uvs, box.triangle_uvs, atol=1e-6)
    np.testing.assert_allclose(mesh.texture, box.texture, atol=1e-6)
    cams = gt.camera_set("upright")
    assert cams.units == "m" and cams.names[0] == "frame_000000.png"


def test_object_in_view_and_on_table(capture):
    """Every placement rests exactly on the table beside the paper, fully in view."""
    gt = read_ground_truth(capture)
    x0, y0, x1, y1 = paper_rect(BOARD)
    for vid, video in gt.videos.items():
        verts = gt.object_mesh(vid).vertices
        assert abs(verts[:, 2].min()) < 1e-9
        assert verts[:, 0].min() > x1  # beside the paper, on the +x side
        for i in video.frame_index:
            uv = project(gt.intrinsics, video.cam_from_world[i], verts)
            assert np.all(uv >= 0) and np.all(uv <= [gt.intrinsics.width - 1,
                                                      gt.intrinsics.height - 1])  # fmt: skip
            mask = video.mask(int(i))
            assert mask.any() and not (mask[0].any() or mask[-1].any())


def test_video_decodes_close_to_render(capture):
    gt = read_ground_truth(capture)
    plan = plan_capture(SMALL, BOARD, load_object(SMALL)[0])
    for video, pv in zip(gt.videos.values(), plan.videos, strict=True):
        decoded = read_video(video.file)
        assert len(decoded) == len(video.frame_index)
        raw = [res.rgb for _, res in render_video(plan, pv, SMALL)]
        values = [psnr(a, b) for a, b in zip(raw, decoded, strict=True)]
        assert min(values) > MP4V_MIN_PSNR_DB, values


def test_lossless_codec(tmp_path):
    synth = SynthParams(width_px=160, height_px=120, fps=2.0, duration_s=1.0,
                        placements=["side"], video_codec="ffv1")  # fmt: skip
    gt = read_ground_truth(write_capture(synth, BOARD, tmp_path / "c", progress=False))
    plan = plan_capture(synth, BOARD, load_object(synth)[0])
    raw = [res.rgb for _, res in render_video(plan, plan.videos[0], synth)]
    decoded = read_video(gt.videos["side"].file)
    assert len(decoded) == 2
    assert all(np.array_equal(a, b) for a, b in zip(raw, decoded, strict=True))


def test_motion_blur_and_exposure_keep_gt(box):
    """Blur and exposure change the pixels, never the GT pose or the mask."""
    base = SynthParams(width_px=160, height_px=120, fps=4.0, duration_s=1.0, placements=["upright"])
    effects = base.model_copy(update={"motion_blur": 0.8, "exposure_jitter": 0.3})
    plans = [plan_capture(s, BOARD, box) for s in (base, effects)]
    np.testing.assert_array_equal(plans[0].videos[0].world_from_cam,
                                  plans[1].videos[0].world_from_cam)  # fmt: skip
    gains = [[v.gain(i) for i in range(4)] for v in (plans[0].videos[0], plans[1].videos[0])]
    assert gains[0] == [1.0] * 4 and np.ptp(gains[1]) > 0.01
    a = [r for _, r in render_video(plans[0], plans[0].videos[0], base)]
    b = [r for _, r in render_video(plans[1], plans[1].videos[0], effects)]
    for ra, rb in zip(a, b, strict=True):
        assert np.array_equal(ra.mask, rb.mask)
        assert np.abs(ra.rgb.astype(int) - rb.rgb).mean() > 1


def test_write_refuses_foreign_folder(tmp_path):
    (tmp_path / "notes.txt").write_text("mine")
    from pipeline.errors import InputError

    with pytest.raises(InputError, match="not a synthetic capture"):
        write_capture(SMALL, BOARD, tmp_path, progress=False)
    assert (tmp_path / "notes.txt").exists()


# --- objects and meshes ----------------------------------------------------------------
@pytest.mark.parametrize("make, size", [(make_box, (0.07, 0.05, 0.11)),
                                        (make_can, (0.066, 0.066, 0.12))])  # fmt: skip
def test_procedural_objects(make, size):
    mesh = make()
    lo, hi = mesh.bounds
    np.testing.assert_allclose(hi - lo, size, atol=1e-3)
    assert abs(lo[2]) < 1e-12 and np.allclose((lo + hi)[:2], 0, atol=1e-3)
    v, f = mesh.vertices, mesh.triangles
    n = np.cross(v[f[:, 1]] - v[f[:, 0]], v[f[:, 2]] - v[f[:, 0]])
    outward = np.einsum("ij,ij->i", n, v[f].mean(1) - [0, 0, size[2] / 2])
    assert np.all(outward > 0)  # consistent outward winding
    assert mesh.texture.std() > 0.1
    assert mesh.triangle_uvs.min() >= 0 and mesh.triangle_uvs.max() <= 1


@pytest.mark.parametrize("placement", sorted(REST_ROTATIONS))
def test_placements_rest_on_table(box, placement):
    wfo = place_object(box, placement, BOARD, np.random.default_rng(3))
    z = transform_points(wfo, box.vertices)[:, 2]
    assert abs(z.min()) < 1e-12
    up = wfo[:3, 2] @ [0, 0, 1]  # object z axis in the world
    assert {"upright": up > 0.99, "flipped": up < -0.99, "side": abs(up) < 1e-6}[placement]


def test_obj_round_trip(tmp_path, box):
    path = write_obj(box, tmp_path / "m" / "object.obj")
    back = read_obj(path)
    np.testing.assert_allclose(back.vertices, box.vertices, atol=1e-9)
    np.testing.assert_array_equal(back.triangles, box.triangles)
    np.testing.assert_allclose(back.triangle_uvs, box.triangle_uvs, atol=1e-7)
    np.testing.assert_allclose(back.texture, box.texture, atol=1e-6)


@pytest.mark.shared_data
def test_hope_mesh_in_centimetres_with_y_up():
    path = require_shared("meshes", "hope_milk", "textured.obj")
    synth = SynthParams(object=str(path), object_scale=0.01, object_up="+y")
    mesh, object_from_mesh = load_object(synth)
    lo, hi = mesh.bounds
    assert abs(lo[2]) < 1e-12 and np.allclose((lo + hi)[:2], 0, atol=1e-9)
    assert 0.18 < hi[2] < 0.2 and np.all(hi[:2] - lo[:2] < 0.08)  # a 19 cm tall carton
    src = read_obj(path).vertices
    np.testing.assert_allclose(transform_points(object_from_mesh, src), mesh.vertices, atol=1e-12)
    assert mesh.texture.shape[0] == 2048 and len(mesh.vertices) == 7309  # file's own vertices
