"""Board detection, metric scale and the board frame against known answers.

The synthetic views (tests/_board_views.py) are made without the renderer: the exact
printed board mapped into known, lens-distorted cameras. The SfM frame is a known
similarity of the true one plus pose noise.
"""

from __future__ import annotations

import json
import subprocess
import sys

import cv2
import numpy as np
import pytest
from scipy.optimize import least_squares

from pipeline.board import (
    BoardDetection,
    board_center,
    board_points,
    board_pose,
    detect_board,
)
from pipeline.cameras import CameraSet, Intrinsics
from pipeline.errors import InputError, ReconstructionError
from pipeline.geometry import camera_centers, transform_points
from pipeline.io.atomic import dumps_json, write_json
from pipeline.marker import estimate_marker
from pipeline.params import BoardParams, MarkerParams
from pipeline.triangulation import Observations, build_observations, triangulate
from stages import marker as stage
from tests._board_views import CHARUCO, K_DIST, SFM_SCALE, Scene, sfm_cameras
from tests._shared import REPO, require_shared


@pytest.fixture(scope="module")
def checker() -> Scene:
    return Scene(BoardParams(), 24)  # the default board: 12 x 9 squares of 15 mm


@pytest.fixture(scope="module")
def charuco() -> Scene:
    return Scene(CHARUCO, 12, seed=3)


@pytest.fixture(scope="module")
def charuco_legacy() -> Scene:
    """Even number of rows: OpenCV < 4.6 (and calib.io) print a different pattern."""
    board = BoardParams(kind="charuco", squares_x=7, squares_y=6, square_m=0.022,
                        marker_m=0.016, legacy_pattern=True)  # fmt: skip
    return Scene(board, 6, seed=2)


def triangulate_reference(obs: Observations, point: int) -> np.ndarray:
    """Slow obvious reference for one corner: SVD DLT + scipy least squares. [3]"""
    sel = np.flatnonzero(obs.obs_point == point)
    ps = [obs.cam_from_sfm[obs.obs_frame[o]][:3] for o in sel]
    a = []
    for o, pm in zip(sel, ps, strict=True):
        x, y = obs.obs_xy[o]
        a += [x * pm[2] - pm[0], y * pm[2] - pm[1]]
    h = np.linalg.svd(np.array(a))[2][-1]

    def resid(xw):
        out = []
        for o, pm in zip(sel, ps, strict=True):
            xc = pm[:, :3] @ xw + pm[:, 3]
            out += list(xc[:2] / xc[2] - obs.obs_xy[o])
        return out

    return least_squares(resid, h[:3] / h[3], xtol=1e-15, ftol=1e-15, gtol=1e-15).x


# --- 1. real ChArUco photos -------------------------------------------------------------


@pytest.mark.shared_data
@pytest.mark.parametrize("legacy", [False, True])
def test_real_charuco_pose(legacy):
    root = require_shared("real", "charuco_photos")
    fs = cv2.FileStorage(str(root / "tutorial_camera_charuco.yml"), cv2.FILE_STORAGE_READ)
    kmat, dist = fs.getNode("camera_matrix").mat(), fs.getNode("distortion_coefficients").mat()
    k = Intrinsics(640, 480, kmat[0, 0], kmat[1, 1], kmat[0, 2], kmat[1, 2], *dist.ravel())
    # 7 rows is odd: the legacy pattern (OpenCV < 4.6) is the same board, both must work
    board = BoardParams(kind="charuco", squares_x=5, squares_y=7, square_m=0.04, marker_m=0.02,
                        dictionary="DICT_6X6_250", legacy_pattern=legacy)  # fmt: skip
    for i in range(4):
        image = cv2.imread(str(root / f"img_0{i}.jpg"))
        det = detect_board(image, board)
        assert det is not None and len(det) >= 20, f"img_0{i}"
        assert len(set(det.ids.tolist())) == len(det)
        cam_from_world, rms_px = board_pose(det, board, k)
        assert rms_px < 1.0, f"img_0{i}: reprojection RMS {rms_px:.3f} px"
        centre = camera_centers(cam_from_world[None])[0]
        assert centre[2] > 0.1, "camera must be above the board (world z up towards it)"
        assert 0.2 < np.linalg.norm(centre - board_center(board)) < 1.0  # a desk photo


# --- 2. synthetic known answer ----------------------------------------------------------


@pytest.mark.parametrize("scene", ["checker", "charuco", "charuco_legacy"])
def test_ids_follow_world_convention(scene, request):
    """Corner id j*nx+i is at (i s, j s, 0) in every view, whichever side the camera is on."""
    sc: Scene = request.getfixturevalue(scene)
    azimuths = []
    for i, name in enumerate(sc.names):
        det = sc.detections.get(name)
        assert det is not None, f"board not found in view {i}"
        err = np.linalg.norm(det.corners_px - sc.projected(i, det.ids), axis=1)
        # a wrong id is off by a square (>= 10 px here); detector noise is sub-pixel
        assert err.max() < 2.0 and np.median(err) < 0.15, f"view {i}: ids off by {err.max():.2f} px"
        c = sc.true.centers[i] - board_center(sc.board)
        azimuths.append(np.degrees(np.arctan2(c[1], c[0])))
    assert np.ptp(azimuths) > 240  # cameras on all sides, opposite ones included


def test_subpixel_refinement_helps(checker):
    """cv2.cornerSubPix after the SB detector must reduce corner error (why it is on):
    SB alone leaves a tail of 0.2-0.4 px errors in oblique views."""
    raw, refined = [], []
    for i in range(0, len(checker.names), 2):
        for out, refine in ((raw, False), (refined, True)):
            det = detect_board(checker.images[i], checker.board, refine=refine)
            out.append(np.linalg.norm(det.corners_px - checker.projected(i, det.ids), axis=1))
    rms = [float(np.sqrt(np.mean(np.concatenate(e) ** 2))) for e in (raw, refined)]
    p90 = [float(np.percentile(np.concatenate(e), 90)) for e in (raw, refined)]
    msg = (
        f"corner error px: SB rms {rms[0]:.3f} p90 {p90[0]:.3f}, refined {rms[1]:.3f} {p90[1]:.3f}"
    )
    assert rms[1] < 0.7 * rms[0] and p90[1] < 0.75 * p90[0], msg  # measured: 0.52, 0.60
    assert rms[1] < 0.1, msg


def test_triangulation_matches_reference(checker):
    noisy, _, _ = sfm_cameras(checker.true, seed=1)
    obs = build_observations(checker.detections, noisy)
    pts, valid = triangulate(obs, min_views=3)
    assert valid.all()
    spread = np.ptp(pts, axis=0).max()
    for p in (0, 10, 45, 87):
        ref = triangulate_reference(obs, p)
        assert np.linalg.norm(pts[p] - ref) < 1e-7 * spread


@pytest.mark.parametrize("scene,seed", [("checker", 1), ("checker", 2), ("charuco", 4)])
def test_scale_and_frame_known_answer(scene, seed, request):
    sc: Scene = request.getfixturevalue(scene)
    noisy, exact, _ = sfm_cameras(sc.true, seed)
    res = estimate_marker(sc.detections, noisy, MarkerParams(board=sc.board), video="synth")
    truth = 1.0 / SFM_SCALE
    err = res.scale - truth
    assert res.scaled and abs(err) / truth < 3e-3
    assert abs(err) <= 3 * res.scale_sigma + 1e-5 * truth, (err, res.scale_sigma)
    assert res.scale_rel_sigma < 2e-3
    # the fitted frame maps the (noise-free) SfM camera centres onto the true ones
    centres = transform_points(res.world_from_sfm, exact.centers)
    assert np.linalg.norm(centres - sc.true.centers, axis=1).max() < 1e-3
    assert abs(res.paper.scale - truth) / truth < 3e-3
    assert abs(res.disagreement_rel) < 3e-3 and len(res.paper.ratios) == len(sc.names)
    d = json.loads(dumps_json(res.to_dict()))
    assert d["n_corners_used"] == len(board_points(sc.board)) and d["n_corners_rejected"] == 0
    assert d["fit_residual_m"]["rms"] < 1e-4 and d["reprojection_px"]["rms"] < 1.0
    assert d["n_frames_detected"] == len(sc.names) and d["warnings"] == []


def test_misdetected_corner_views_dropped(checker):
    """Corner 40 misplaced by 4 px in three frames (the object occluding it, say): those
    observations are dropped, the corner is kept from its other views."""
    bad = dict(checker.detections)
    for n in checker.names[:3]:
        d = bad[n]
        bad[n] = BoardDetection(d.ids, d.corners_px + (d.ids == 40)[:, None] * [4.0, 0.0])
    noisy, _, _ = sfm_cameras(checker.true, seed=1)
    res = estimate_marker(bad, noisy, MarkerParams(board=checker.board, bootstrap=20))
    assert res.n_observations_rejected == 3 and res.n_corners_used >= 87
    assert abs(res.scale * SFM_SCALE - 1) < 3e-3 and res.reprojection_px.max() < 2.0


def test_off_board_corner_rejected_by_fit(checker):
    """Corner 40 seen consistently 3 mm above the board in every view (a bump in the print):
    it triangulates fine but does not fit the board, so the similarity fit rejects it."""
    bad = {}
    for i, n in enumerate(checker.names):
        d = checker.detections[n]
        pose = checker.true.cam_from_world[i]
        lifted, _ = cv2.projectPoints(board_points(checker.board)[40] + [0, 0, 0.003],
                                      cv2.Rodrigues(pose[:3, :3])[0], pose[:3, 3], K_DIST.K,
                                      K_DIST.dist)  # fmt: skip
        px = d.corners_px.copy()
        px[d.ids == 40] += lifted.reshape(2) - checker.projected(i, np.array([40]))[0]
        bad[n] = BoardDetection(d.ids, px)
    noisy, _, _ = sfm_cameras(checker.true, seed=1)
    res = estimate_marker(bad, noisy, MarkerParams(board=checker.board, bootstrap=20))
    assert res.n_corners_rejected == 1 and res.n_observations_rejected <= 3
    assert abs(res.scale * SFM_SCALE - 1) < 3e-3


def test_symmetric_board_ordered_consistently():
    """8 x 6 squares (even sum): the image cannot fix the 180 degree ordering; frames are
    ordered consistently from the SfM cameras and the scale is still right."""
    board = BoardParams(squares_x=8, squares_y=6, square_m=0.02)
    sc = Scene(board, 10, seed=5)
    assert len(sc.detections) == 10 and all(d.ambiguous for d in sc.detections.values())
    noisy, exact, _ = sfm_cameras(sc.true, seed=6)
    res = estimate_marker(sc.detections, noisy, MarkerParams(board=board, bootstrap=30))
    assert abs(res.scale * SFM_SCALE - 1) < 3e-3 and res.n_corners_rejected == 0
    assert "symmetric" in res.warnings[0]
    # the frame is the true one or the true one turned 180 degrees about the board centre
    centres = transform_points(res.world_from_sfm, exact.centers)
    c = board_center(board)
    turned = (sc.true.centers - c) * [-1, -1, 1] + c
    err = min(np.abs(centres - t).max() for t in (sc.true.centers, turned))
    assert err < 1e-3


def test_rendered_capture_known_answer():
    """Frames of the project's synthetic renderer (object occluding the board in some):
    scale and frame from the ground-truth cameras in a random SfM frame."""
    from pipeline.io.capture import load_object
    from pipeline.params import SynthParams
    from pipeline.synth.capture import plan_capture, render_video

    synth = SynthParams(fps=2.0, duration_s=6.0, placements=["flipped"])
    board = BoardParams()
    plan = plan_capture(synth, board, load_object(synth)[0])
    video = plan.videos[0]
    names = [f"frame_{i:06d}.png" for i in range(len(video.times_s))]
    dets = {}
    for i, frame in render_video(plan, video, synth):
        if (d := detect_board(cv2.cvtColor(frame.rgb, cv2.COLOR_RGB2BGR), board)) is not None:
            dets[names[i]] = d
    true = CameraSet([plan.intrinsics], names, np.linalg.inv(video.world_from_cam), units="m")
    noisy, exact, _ = sfm_cameras(true, seed=3)
    res = estimate_marker(dets, noisy, MarkerParams(board=board))
    assert len(dets) >= 7 and abs(res.scale * SFM_SCALE - 1) < 1e-3
    assert abs(res.scale * SFM_SCALE - 1) <= 3 * res.scale_rel_sigma + 1e-5
    centres = transform_points(res.world_from_sfm, exact.centers)
    assert np.linalg.norm(centres - true.centers, axis=1).max() < 1e-3
    assert abs(res.disagreement_rel) < 2e-3


# --- 3. bad input -----------------------------------------------------------------------


def test_no_board_is_an_error_unless_not_required(checker):
    few = {n: checker.detections[n] for n in checker.names[:2]}
    with pytest.raises(ReconstructionError, match="board found in 2 of 24 registered frames"):
        estimate_marker(few, checker.true, MarkerParams(board=checker.board))
    blank = np.full((480, 640), 128, np.uint8)
    assert detect_board(blank, checker.board) is None
    assert detect_board(blank, CHARUCO) is None
    with pytest.raises(ReconstructionError, match="0 of 24"):
        estimate_marker({}, checker.true, MarkerParams(board=checker.board))
    res = estimate_marker({}, checker.true, MarkerParams(board=checker.board, required=False))
    d = json.loads(dumps_json(res.to_dict()))
    assert d["scaled"] is False and d["scale"] is None and "0 of 24" in d["reason"]
    assert np.array_equal(d["world_from_sfm"], np.eye(4))


def test_wrong_board_params_find_nothing(charuco, charuco_legacy):
    wrong = BoardParams(**{**CHARUCO.model_dump(), "dictionary": "DICT_4X4_50"})
    assert detect_board(charuco.images[0], wrong) is None
    not_legacy = BoardParams(**{**charuco_legacy.board.model_dump(), "legacy_pattern": False})
    assert detect_board(charuco_legacy.images[0], not_legacy) is None
    assert detect_board(charuco.images[0], BoardParams()) is None  # checkerboard params


# --- 4. the stage -----------------------------------------------------------------------


def _stage_dirs(tmp_path, sc: Scene, images: list[np.ndarray], n: int = 8):
    frames, sfm = tmp_path / "frames", tmp_path / "sfm"
    (frames / "images").mkdir(parents=True)
    entries = [{"name": nm, "kept": True} for nm in sc.names[:n]]
    entries.append({"name": "frame_999999.png", "kept": False})  # dropped frame: no file
    for nm, im in zip(sc.names[:n], images, strict=False):
        cv2.imwrite(str(frames / "images" / nm), im)
    cv2.imwrite(str(frames / "images" / "frame_888888.png"), images[0])  # unregistered
    entries.append({"name": "frame_888888.png", "kept": True})
    write_json(frames / "manifest.json", {"video": "v", "frames": entries})
    noisy, _, _ = sfm_cameras(sc.true.subset(sc.names[:n]), seed=1)
    write_json(sfm / "cameras.json", noisy.to_dict())
    outs = {"marker": tmp_path / "out" / "m.json", "metrics": tmp_path / "met" / "m.json"}
    return {"frames": frames, "sfm": sfm}, outs


def _leftovers(outs) -> list:
    return [p for o in outs.values() if o.parent.exists() for p in o.parent.iterdir()]


def test_stage_writes_outputs(tmp_path, checker):
    ins, outs = _stage_dirs(tmp_path, checker, checker.images)
    params = {"marker": MarkerParams(board=checker.board, bootstrap=20)}
    stage.main(params, ins, outs, "v")
    d = json.loads(outs["marker"].read_text())
    assert d["schema"] == "neuralmeshing.marker/1" and d["video"] == "v" and d["scaled"]
    assert d["n_frames_detected"] == 8 and "frame_888888.png" not in d["frames_detected"]
    assert abs(d["scale"] * SFM_SCALE - 1) < 3e-3
    m = json.loads(outs["metrics"].read_text())
    assert m["scale"] == d["scale"] and m["n_frames_detected"] == 8
    assert sorted(p.name for p in _leftovers(outs)) == ["m.json", "m.json"]
    # metrics cannot be written (its folder is a file): the marker file goes too
    (tmp_path / "blocker").write_text("")
    outs2 = {"marker": tmp_path / "out2" / "m.json", "metrics": tmp_path / "blocker" / "m.json"}
    with pytest.raises(OSError):
        stage.main(params, ins, outs2, "v")
    assert list((tmp_path / "out2").iterdir()) == []


def test_stage_failure_leaves_no_outputs(tmp_path, checker):
    blank = [np.full((480, 640), 128, np.uint8)] * 8
    ins, outs = _stage_dirs(tmp_path, checker, blank)
    with pytest.raises(ReconstructionError, match="0 of 8"):
        stage.main({"marker": MarkerParams(board=checker.board)}, ins, outs, "v")
    assert _leftovers(outs) == []
    (ins["frames"] / "images" / checker.names[3]).write_bytes(b"not a png")
    with pytest.raises(InputError, match="cannot read frame image"):
        stage.main({"marker": MarkerParams(board=checker.board)}, ins, outs, "v")
    assert _leftovers(outs) == []
    # the command line: one clear error line naming stage and video, exit code 2
    (tmp_path / "params.yaml").write_text("videos: {v: {path: data/capture/upright.mp4}}\n"
                                          "marker:\n  min_frames: 4\n")  # fmt: skip
    cmd = [sys.executable, "-m", "stages.marker", "--params", str(tmp_path / "params.yaml"),
           "--video", "v", "--in-frames", str(ins["frames"]), "--in-sfm", str(ins["sfm"]),
           "--out-marker", str(outs["marker"]), "--out-metrics", str(outs["metrics"])]  # fmt: skip
    proc = subprocess.run(cmd, cwd=REPO, capture_output=True, text=True, timeout=120)
    assert proc.returncode == 2, proc.stderr
    assert "stage=marker, video=v" in proc.stderr and "cannot read frame image" in proc.stderr
    assert _leftovers(outs) == []
