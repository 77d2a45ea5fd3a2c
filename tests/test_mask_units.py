"""Mask stage building blocks against known answers: fast paths vs their references,
GrabCut on a drawn scene, flags and video errors, mask files, the params.yaml box edit,
the select-box command without a display, and SAM2's missing-package error."""

from __future__ import annotations

import json

import cv2
import numpy as np
import pytest
import yaml
from scipy import ndimage

from pipeline import cli
from pipeline.cameras import Intrinsics
from pipeline.carve import carve_coarse_to_fine
from pipeline.errors import InputError, ParamsError
from pipeline.geometry import look_at_cam_from_world
from pipeline.hull import VoxelGrid, carve, render_silhouette
from pipeline.io.atomic import write_json
from pipeline.io.mask_box import set_mask_box_text, write_mask_box
from pipeline.io.masks import read_masks, write_masks
from pipeline.mask.geometric import ScenePoints, object_points
from pipeline.mask.quality import (
    board_cover,
    check_off_board,
    check_video,
    flag_frames,
    mask_stats,
    points_inside,
)
from pipeline.mask.refine import Seeds, fill_holes, largest_component, segment
from pipeline.mask.region import Region, regrid
from pipeline.mask.sheet import contact_sheet, encode_jpeg
from pipeline.mask.views import View, iou, scene_centre
from pipeline.params import BoardParams, MaskBox, MaskParams, load_params
from pipeline.projection import project, project_opencv
from tests._shared import REPO

K = Intrinsics(320, 240, 280.0, 280.0, 159.5, 119.5, k1=-0.06, k2=0.015, p1=4e-4, p2=-3e-4)


def ring_cameras(n: int, seed: int = 0) -> np.ndarray:
    """cam_from_world [n, 4, 4] around the origin at varied heights, looking at (0, 0, 0.05)."""
    rng = np.random.default_rng(seed)
    out = []
    for a in np.linspace(0, 2 * np.pi, n, endpoint=False):
        r, z = rng.uniform(0.35, 0.45), rng.uniform(0.1, 0.35)
        out.append(look_at_cam_from_world([r * np.cos(a), r * np.sin(a), z], [0, 0, 0.05]))
    return np.array(out)


@pytest.fixture(scope="module")
def scene():
    """A solid (ball + box) in a grid, its exact silhouettes from 12 cameras."""
    grid = VoxelGrid.from_bounds(np.array([-0.06, -0.06, 0.0]), np.array([0.06, 0.06, 0.13]), 44)
    c = grid.centers().reshape(*grid.shape, 3)
    solid = np.linalg.norm(c - [0.01, 0, 0.05], axis=-1) < 0.035
    solid |= np.all(np.abs(c - [-0.02, 0.02, 0.09]) < [0.02, 0.01, 0.03], axis=-1)
    cams = ring_cameras(12)
    masks = [render_silhouette(solid, grid, K, m) for m in cams]
    return grid, solid, cams, masks


# --- fast paths agree with their references ------------------------------------------------


def test_project_matches_opencv():
    pts = np.random.default_rng(1).normal(0, 0.1, (5000, 3)) + [0, 0, 0.5]
    cam = np.eye(4)
    a, da = project_opencv(pts, K, cam)
    b, db = project(pts, K, cam)
    assert np.array_equal(da, db) and np.abs(a - b).max() < 1e-6


@pytest.mark.parametrize("misses,dilate,min_views,abstaining",
                         [(0, 0, 1, False), (2, 1, 1, False), (1, 0, 6, False),
                          (0, 0, 6, True), (1, 1, 6, True)])  # fmt: skip
def test_coarse_to_fine_carve_equals_reference(scene, misses, dilate, min_views, abstaining):
    grid, _, cams, masks = scene
    masks = [m.copy() for m in masks]
    abstain = None
    if misses:
        masks[3][:] = False  # a lost view
        masks[5][40:120, 60:200] = True  # a leaking one
    if abstaining:
        # views that lost a part there (and pixels of nothing) abstain: the part survives
        abstain = [np.zeros_like(m) for m in masks]
        for v in (1, 4, 7):
            abstain[v][60:140, 100:220] = masks[v][60:140, 100:220]
            masks[v][60:140, 100:220] = False
        abstain[9][:30] = True
    ref = carve(grid, masks, [K], cams, max_misses=misses, dilate_px=dilate, min_views=min_views,
                abstain=abstain)  # fmt: skip
    fast = carve_coarse_to_fine(grid, masks, [K], cams, max_misses=misses, dilate_px=dilate,
                                min_views=min_views, abstain=abstain)  # fmt: skip
    assert ref.any() and np.array_equal(ref, fast)
    if abstaining:  # without abstaining the lost part goes
        plain = carve(grid, masks, [K], cams, max_misses=misses, dilate_px=dilate,
                      min_views=min_views)  # fmt: skip
        assert np.count_nonzero(ref & ~plain) > 50
    within = ndimage.binary_dilation(ref, iterations=2) & ~ndimage.binary_erosion(ref)
    strict = carve_coarse_to_fine(grid, masks, [K], cams, max_misses=misses, dilate_px=dilate,
                                  min_views=min_views, within=within, abstain=abstain)  # fmt: skip
    assert np.array_equal(strict, ref & within)


def test_shell_silhouette_equals_solid_silhouette(scene):
    grid, solid, cams, _ = scene
    region = Region(grid, solid, np.zeros((0, 3)))
    for cam in cams[:4]:
        view = View("v", np.zeros((K.height, K.width, 3), np.uint8), K, cam)
        ref = ndimage.binary_fill_holes(render_silhouette(solid, grid, K, cam))
        assert np.array_equal(region.silhouette(view), ref)


def test_regrid_keeps_the_shape(scene):
    grid, solid, _, _ = scene
    region = regrid(Region(grid, solid, np.zeros((0, 3))), 80)
    assert region.grid.voxel_m < grid.voxel_m
    back_idx, inside = region.grid.index_of(grid.centers()[solid.ravel()])
    assert inside.all() and region.occupied[tuple(back_idx.T)].mean() > 0.97


def test_fill_holes_matches_scipy():
    rng = np.random.default_rng(2)
    m = cv2.dilate((rng.random((90, 120)) > 0.985).astype(np.uint8), np.ones((9, 9))) > 0
    m[0, :] = True  # touching the border
    assert np.array_equal(fill_holes(m), ndimage.binary_fill_holes(m))


def test_largest_component_prefers_the_kept_one():
    m = np.zeros((50, 50), bool)
    m[5:30, 5:30] = True
    m[40:45, 40:45] = True
    keep = np.zeros_like(m)
    keep[42, 42] = True
    assert largest_component(m).sum() == 625 and largest_component(m, keep).sum() == 25


def test_scene_centre_is_where_the_cameras_look():
    cams = ring_cameras(12)
    views = [View("v", np.zeros((2, 2, 3), np.uint8), K, c) for c in cams]
    assert np.linalg.norm(scene_centre(views) - [0, 0, 0.05]) < 1e-9


# --- GrabCut from seeds -----------------------------------------------------------------


def test_grabcut_segments_a_drawn_object_from_loose_seeds():
    rng = np.random.default_rng(3)
    image = rng.integers(0, 255, (240, 320, 3), dtype=np.uint8)
    image = cv2.GaussianBlur(image, (0, 0), 3)  # busy, blotchy background
    truth = np.zeros((240, 320), np.uint8)
    cv2.ellipse(truth, (160, 120), (60, 40), 20, 0, 360, 1, -1)
    truth = truth > 0
    image[truth] = (40, 40, 200) + rng.integers(-20, 20, (int(truth.sum()), 3))
    loose = cv2.dilate(truth.astype(np.uint8), np.ones((25, 25))) > 0
    core = cv2.erode(truth.astype(np.uint8), np.ones((31, 31))) > 0
    mask = segment(image, Seeds(possible=loose, probable=loose, sure=core), iters=4)
    assert iou(mask, truth) > 0.97


# --- flags, video errors, files -------------------------------------------------------------


def test_flags_empty_border_and_collapse():
    p = MaskParams()
    frames = []
    for r in (30, 30, 30, 8, 30, 30):
        m = np.zeros((100, 100), bool)
        cv2.circle(m.view(np.uint8), (50, 50), r, 1, -1)
        frames.append(m)
    frames.append(np.zeros((100, 100), bool))
    border = np.zeros((100, 100), bool)
    border[:, :60] = True
    frames.append(border)
    flags = flag_frames([mask_stats(m) for m in frames], None, p)
    assert flags[:3] == [None] * 3 and flags[4] is None
    assert flags[3].startswith("area collapse")
    assert flags[6] == "empty mask" and flags[7].startswith("out of view")
    cut = flag_frames([mask_stats(border)], np.array([0.5]), p.model_copy(
        update={"out_of_view_border_frac": 1.0}))  # fmt: skip
    assert cut[0].startswith("inconsistent")


def test_video_errors_name_the_cause():
    p = MaskParams()
    with pytest.raises(InputError, match="every one of the 3 masks is empty"):
        check_video(["a", "b", "c"], ["empty mask"] * 3, p)
    with pytest.raises(InputError, match="touches the image border in all 2 frames") as err:
        check_video(["a", "b"], ["out of view: x"] * 2, p)
    assert "margin" in str(err.value)
    # the object's points well inside the frames: the masks spread (a plain table)
    with pytest.raises(InputError, match="spread over the table.*textured surface"):
        check_video(["a", "b"], ["out of view: x"] * 2, p, spread=True)
    check_video(["a", "b"], ["empty mask", None], p)  # one usable frame is enough


def test_points_inside_the_frames():
    views = [View("v", np.zeros((240, 320, 3), np.uint8), K, c) for c in ring_cameras(8)]
    centre = np.array([[0.0, 0.0, 0.05]])
    assert points_inside(centre + [[0.01, 0, 0], [0, 0.01, 0.02]], views) == 1.0
    assert points_inside(centre + [[1.0, 0, 0]], views) == 0.0  # far off: out of every view
    assert points_inside(np.zeros((0, 3)), views) == 0.0


def sfm_scene(rng, top_m: float, n_top: int, n_table: int = 5000) -> ScenePoints:
    """SfM points in the board frame: a table with noisy heights (sigma 0.7 mm, a heavy
    tail) over 0.6 m and, at (0.25, 0.05), an object's 90 x 60 mm top face ``top_m`` high."""
    xy = rng.uniform([-0.1, -0.25], [0.5, 0.35], (n_table, 2))
    z = 0.0007 * rng.standard_t(3, n_table)
    top = np.c_[rng.uniform([0.205, 0.02], [0.295, 0.08], (n_top, 2)),
                top_m + 0.0007 * rng.standard_normal(n_top)]  # fmt: skip
    xyz = np.r_[np.c_[xy, z], top]
    return ScenePoints(xyz, np.full(len(xyz), 0.5), np.full(len(xyz), 5))


def test_object_points_find_a_thin_object_and_not_table_noise():
    p, centre = MaskParams(), np.array([0.25, 0.05, 0.0])
    rng = np.random.default_rng(0)
    thin = object_points(sfm_scene(rng, 0.005, 130), centre, p)  # a 5 mm thick object
    assert len(thin) >= 100 and np.allclose(np.median(thin, 0), [0.25, 0.05, 0.005], atol=0.005)
    tall = object_points(sfm_scene(rng, 0.1, 60), centre, p)
    assert np.median(tall[:, 2]) > 0.09
    with pytest.raises(InputError, match="no cluster of SfM points stands"):
        object_points(sfm_scene(rng, 0.005, 0), centre, p)  # the noise's tail alone


def test_a_region_that_takes_in_the_board_is_an_error():
    board = BoardParams(squares_x=7, squares_y=5, square_m=0.035)  # pattern -35..210 x -35..140 mm
    grid = VoxelGrid(np.array([-0.1, -0.1, 0.0]), 0.005, (80, 60, 20))
    x, y, z = np.meshgrid(*grid.axes(), indexing="ij")

    def region(lo, hi) -> Region:
        occ = (x > lo[0]) & (x < hi[0]) & (y > lo[1]) & (y < hi[1]) & (z < 0.05)
        return Region(grid, occ, np.zeros((0, 3)), table=True)

    beside = region((0.2, 0.1), (0.26, 0.17))  # a box standing over the board's corner
    sheet = region((-0.04, -0.04), (0.215, 0.145))  # the whole sheet taken in
    assert board_cover(beside, board) == pytest.approx(0.01 * 0.04 / (0.245 * 0.175), abs=0.01)
    assert board_cover(sheet, board) == pytest.approx(1.0, abs=0.03)
    check_off_board(beside, board)
    with pytest.raises(InputError, match="take in the board.*beside the board"):
        check_off_board(sheet, board)


def test_mask_files_round_trip_and_errors(tmp_path):
    masks = {"frame_000000.png": np.eye(8, dtype=bool), "frame_000001.png": np.zeros((8, 8), bool)}
    frames = [{"name": n, **mask_stats(m), "usable": bool(m.any()), "flag": None if m.any()
               else "empty mask"} for n, m in masks.items()]  # fmt: skip
    write_masks(tmp_path / "m", masks, {"video": "v", "method": "geometric", "frames": frames},
                extra_files={"contact_sheet.jpg": b"\xff\xd8"})  # fmt: skip
    png = cv2.imread(str(tmp_path / "m" / "frame_000000.png"), cv2.IMREAD_UNCHANGED)
    assert png.dtype == np.uint8 and png.ndim == 2 and set(np.unique(png)) == {0, 255}
    manifest, usable = read_masks(tmp_path / "m")
    assert list(usable) == ["frame_000000.png"] and np.array_equal(usable["frame_000000.png"],
                                                                     np.eye(8, dtype=bool))
    assert len(read_masks(tmp_path / "m", usable_only=False)[1]) == 2
    (tmp_path / "m" / "frame_000000.png").unlink()
    with pytest.raises(InputError, match="missing or unreadable"):
        read_masks(tmp_path / "m")
    with pytest.raises(InputError, match="not found"):
        read_masks(tmp_path / "nothing")
    frames[0]["usable"] = False
    write_json(tmp_path / "m" / "manifest.json", {"video": "v", "frames": frames})
    with pytest.raises(InputError, match="no usable mask"):
        read_masks(tmp_path / "m")


def test_contact_sheet_is_small():
    images = [np.full((480, 640, 3), i * 5, np.uint8) for i in range(40)]
    masks = [np.pad(np.ones((100, 100), bool), 150)[:480, :640] for _ in range(40)]
    sheet = contact_sheet(images, masks, [str(i) for i in range(40)], [i == 3 for i in range(40)])
    assert sheet.shape[1] % 160 == 0 and sheet.shape[0] % 120 == 0
    assert 2_000 < len(encode_jpeg(sheet)) < 100_000


# --- params and the box prompt ------------------------------------------------------------


def test_params_yaml_mirrors_mask_defaults():
    p = load_params(REPO / "params.yaml", "mask", "videos")
    assert p["mask"] == MaskParams()
    assert all(v.mask_box is None for v in p["videos"].values())
    with pytest.raises(ValueError, match="box_px"):
        MaskBox(frame="f.png", box_px=(10, 10, 5, 20))


def test_box_edit_keeps_the_rest_of_params_yaml(tmp_path):
    text = (REPO / "params.yaml").read_text()
    new = set_mask_box_text(text, "flipped", "frame_000003.png", (1, 2, 30, 40))
    changed = [ln for ln in new.splitlines() if ln not in text.splitlines()]
    assert changed == [ln for ln in new.splitlines() if "frame_000003.png" in ln]
    assert len(new.splitlines()) == len(text.splitlines())  # replaced in place
    raw = yaml.safe_load(new)
    assert raw["videos"]["flipped"]["mask_box"] == {"frame": "frame_000003.png",
                                                    "box_px": [1, 2, 30, 40]}  # fmt: skip
    assert raw["videos"]["upright"]["mask_box"] is None and "# NeuralMeshing" in new
    # added where absent, block-style values replaced
    bare = "videos:\n  a:\n    path: x.mp4\n  b:\n    path: y.mp4\n\nframes:\n  fps: 2\n"
    added = yaml.safe_load(set_mask_box_text(bare, "b", "f.png", (1, 2, 3, 4)))
    assert added["videos"]["b"]["mask_box"]["box_px"] == [1, 2, 3, 4] and added["frames"]
    block = "videos:\n  a:\n    mask_box:\n      frame: g.png\n      box_px: [1, 2, 3, 4]\n"
    block += "    path: x\n"
    again = yaml.safe_load(set_mask_box_text(block, "a", "f.png", (5, 6, 7, 8)))
    assert again == {"videos": {"a": {"mask_box": {"frame": "f.png", "box_px": [5, 6, 7, 8]},
                                      "path": "x"}}}  # fmt: skip
    with pytest.raises(ParamsError, match="not listed"):
        set_mask_box_text(text, "nope", "f.png", (1, 2, 3, 4))
    path = tmp_path / "params.yaml"
    path.write_text(text)
    write_mask_box(path, "upright", "frame_000001.png", (3, 4, 50, 60))
    assert load_params(path, "videos")["videos"]["upright"].mask_box.box_px == (3, 4, 50, 60)


@pytest.fixture()
def frames_dir(tmp_path):
    d = tmp_path / "frames" / "upright"
    (d / "images").mkdir(parents=True)
    names = [f"frame_{i:06d}.png" for i in range(3)]
    for n in names:
        cv2.imwrite(str(d / "images" / n), np.zeros((24, 32, 3), np.uint8))
    write_json(d / "manifest.json", {"frames": [{"name": n, "kept": True} for n in names]})
    return d


def test_select_box_without_display_says_how(tmp_path, frames_dir, capsys, monkeypatch):
    params = tmp_path / "params.yaml"
    params.write_text((REPO / "params.yaml").read_text())
    monkeypatch.delenv("DISPLAY", raising=False)
    monkeypatch.delenv("WAYLAND_DISPLAY", raising=False)
    argv = ["--params", str(params), "select-box", "upright", "--frames-dir", str(frames_dir)]
    with pytest.raises(SystemExit) as exit_:
        cli.main(argv)
    err = capsys.readouterr().err
    assert exit_.value.code == 1 and "cannot open a window" in err
    assert "frame_000001.png" in err and "mask_box: {frame: frame_000001.png" in err
    assert params.read_text() == (REPO / "params.yaml").read_text()  # untouched
    assert cli.main(argv + ["--box", "2,3,20,21"]) == 0
    box = load_params(params, "videos")["videos"]["upright"].mask_box
    assert box.frame == "frame_000001.png" and box.box_px == (2, 3, 20, 21)
    assert cli.main(argv[:-2] + ["--frames-dir", str(tmp_path / "none"), "--box", "1,1,9,9"]) == 2


def test_sam2_missing_is_a_clear_error():
    from pipeline.mask.sam2 import check_available

    p = MaskParams(method="sam2")
    try:
        import sam2  # noqa: F401
    except ImportError:
        with pytest.raises(InputError, match="`sam2` package is not installed.*pip install sam2"):
            check_available(p)
    else:
        with pytest.raises(InputError, match="sam2_checkpoint is not set"):
            check_available(p)
    assert json.dumps(p.model_dump())  # params stay serialisable for dvc


def test_sam2_propagates_a_box_when_installed():
    """Real SAM2 run: needs the package and NM_SAM2_CHECKPOINT (and NM_SAM2_CONFIG if not the
    sam2.1 small one): a disc moving over a busy background, boxed in the first frame."""
    import importlib.util
    import os

    from pipeline.mask.sam2 import segment_sam2

    if importlib.util.find_spec("sam2") is None:
        pytest.skip("the optional `sam2` package is not installed")
    ckpt = os.environ.get("NM_SAM2_CHECKPOINT")
    if not ckpt:
        pytest.skip("set NM_SAM2_CHECKPOINT to a SAM2 checkpoint file to run SAM2")
    p = MaskParams(method="sam2", sam2_checkpoint=ckpt,
                   sam2_config=os.environ.get("NM_SAM2_CONFIG", MaskParams().sam2_config))
    rng = np.random.default_rng(4)
    background = cv2.GaussianBlur(rng.integers(0, 255, (240, 320, 3), dtype=np.uint8), (0, 0), 2)
    images, truth = [], []
    for i in range(6):
        image, m = background.copy(), np.zeros((240, 320), np.uint8)
        cv2.circle(m, (100 + 15 * i, 120), 45, 1, -1)
        image[m > 0] = (30, 200, 60)
        images.append(image)
        truth.append(m > 0)
    masks = segment_sam2(images, 0, (55, 75, 145, 165), p)
    assert min(iou(m, t) for m, t in zip(masks, truth, strict=True)) > 0.8


def test_shrink_edges_takes_one_pixel_off_every_side():
    from pipeline.mask import shrink_edges

    m = np.zeros((40, 50), bool)
    m[10:30, 5:45] = True
    one = shrink_edges(m, 1)
    expect = np.zeros_like(m)
    expect[11:29, 6:44] = True
    np.testing.assert_array_equal(one, expect)
    np.testing.assert_array_equal(shrink_edges(m, 0), m)
    assert shrink_edges(m, 2).sum() == 16 * 36
    cut = np.zeros((40, 50), bool)
    cut[10:30, :20] = True  # the object leaves the frame on the left
    assert shrink_edges(cut, 1)[11:29, 0].all()  # it still touches the border there


def test_stand_on_table_fills_a_foot_not_the_space_under_an_overhang():
    """A column whose lowest voxel is 2 mm up is filled to the table (the cut foot of an
    object standing there); under a bar 6 mm up (a banana's belly lying on its side)
    nothing is."""
    from pipeline.mask.region import stand_on_table

    grid = VoxelGrid(np.zeros(3), 0.001, (10, 4, 20))  # 1 mm voxels
    occ = np.zeros(grid.shape, bool)
    occ[0:3, :, 2:12] = True  # a foot that starts 2 mm up
    occ[3:10, :, 6:12] = True  # the bar beside it, 6 mm up
    out = stand_on_table(occ, grid)
    assert out[0:3, :, 0:12].all()  # filled down to the table
    assert not out[3:10, :, 0:6].any()  # nothing under the overhang
    np.testing.assert_array_equal(out[:, :, 6:], occ[:, :, 6:])
