"""Captures without a board (issue 34, defect 4): metric cameras (``cameras_unit_m``), an
unscaled capture (``scaled: false`` everywhere) and a single video, in the scale fusion, the
marker, given masks, the dimensions and the report; and end to end on DTU scan 37 (slow)."""

from __future__ import annotations

import json

import cv2
import numpy as np
import pytest
import yaml

from pipeline.cameras import CameraSet, Intrinsics
from pipeline.dimensions import object_dimensions
from pipeline.errors import InputError
from pipeline.io.masks import match_given_masks
from pipeline.marker import camera_marker
from pipeline.params import MarkerParams, VideoParams
from pipeline.report import scale_line
from pipeline.scale import fuse_scales
from tests._shared import require_shared

BOARD = {"scaled": True, "scale": 0.02, "scale_rel_sigma": 1e-3, "scale_source": "board",
         "board_frame": True}  # fmt: skip
UNSCALED = {"scaled": False, "scale": None, "scale_rel_sigma": None, "scale_source": "none",
            "board_frame": False, "reason": "board found in 0 of 30 registered frames"}


def _cameras(n: int = 3) -> CameraSet:
    k = Intrinsics(64, 48, 50.0, 50.0, 32.0, 24.0)
    return CameraSet([k], [f"f{i}.png" for i in range(n)], np.stack([np.eye(4)] * n),
                     source="idr_npz:x")  # fmt: skip


def test_camera_marker_is_metric_without_a_board_frame():
    p = MarkerParams(cameras_rel_sigma=2e-3)
    m = camera_marker(_cameras(), 0.001, p, video="dtu").to_dict()
    assert m["scaled"] and m["scale_source"] == "cameras" and not m["board_frame"]
    assert m["scale"] == 0.001 and m["scale_rel_sigma"] == pytest.approx(2e-3)
    assert np.allclose(np.asarray(m["world_from_sfm"]), np.diag([1e-3] * 3 + [1.0]))


def test_fuse_cameras_and_board_scales():
    cams = camera_marker(_cameras(), 0.001, MarkerParams(), video="b").to_dict()
    fused = fuse_scales({"a": cams, "b": cams}, ["a", "b"], None).to_dict()
    assert fused["scaled"] and fused["units"] == "m" and fused["scale_source"] == "cameras"
    assert not fused["board_frame"]  # the table clip and upright box need a board
    assert fused["fused_rel_sigma"] == pytest.approx(1e-3 / np.sqrt(2))
    fused = fuse_scales({"a": BOARD, "b": cams}, ["a", "b"], None).to_dict()
    assert fused["scale_source"] == "board" and fused["board_frame"]
    assert fused["videos"]["b"]["scale_source"] == "cameras"


def test_fuse_unscaled_runs_in_sfm_units_and_a_mix_is_an_error():
    fused = fuse_scales({"a": UNSCALED}, ["a"], None).to_dict()
    assert not fused["scaled"] and fused["units"] == "sfm" and fused["scale_source"] == "none"
    assert fused["fused_rel_sigma"] == 0.0 and fused["reference"] == "a"
    with pytest.raises(InputError, match=r"video\(s\) b have no metric scale.*a have one"):
        fuse_scales({"a": BOARD, "b": UNSCALED}, ["a", "b"], None)
    old = {"scaled": True, "scale": 0.02, "scale_rel_sigma": 1e-3}  # before scale_source
    assert fuse_scales({"a": old}, ["a"], None).to_dict()["scale_source"] == "board"


def test_cameras_unit_needs_cameras():
    with pytest.raises(ValueError, match="cameras_unit_m is set but cameras is null"):
        VideoParams(path="x", cameras_unit_m=0.001)
    assert VideoParams(path="x", cameras="c.npz", cameras_unit_m=0.001).cameras_unit_m == 0.001


def test_given_masks_match_by_source_name_then_index():
    frames = [{"name": "000000.png", "source_name": "000000.jpg", "source_index": 0},
              {"name": "000002.png", "source_name": "000002.jpg", "source_index": 2}]
    assert match_given_masks(["000.png", "001.png", "002.png"], frames) == {
        "000000.png": "000.png", "000002.png": "002.png"}  # DTU: by index
    assert match_given_masks(["000002.png", "7.png"], frames) == {"000002.png": "000002.png"}
    assert match_given_masks(["a.png", "b.png"], frames) == {}  # never by position


def test_dimensions_unscaled_and_without_board_frame():
    v = np.array([[x, y, z] for x in (0, 2) for y in (0, 1) for z in (0, 3)], float)
    d = object_dimensions(v, 0.0, scaled=False, board_frame=False)
    assert d["units"] == "sfm units" and not d["scaled"] and "upright" not in d
    assert sorted(d["oriented"]["extents_sfm"]) == pytest.approx([1, 2, 3])
    assert "extents_mm" not in d["oriented"]
    d = object_dimensions(v * 0.01, 1e-3, scaled=True, board_frame=False)
    assert sorted(d["oriented"]["extents_mm"]) == pytest.approx([10, 20, 30])


def test_report_first_line_says_scaled_and_partial():
    one = {"videos": {"a": {}}}
    line = scale_line({"scaled": False, "reference": "a"}, one)
    assert "scaled: false" in line and "SfM units" in line and "Partial capture" in line
    line = scale_line({"scaled": True, "scale_source": "cameras", "fused_rel_sigma": 1e-3},
                      {"videos": {"a": {}, "b": {}}})  # fmt: skip
    assert "scaled: true" in line and "metric cameras" in line and "Partial" not in line


# --- end to end on DTU scan 37 (real photos, its own cameras and masks, no board) -------------

# small and coarse: the test checks that the path completes and is metric, not the quality
DTU_OVERRIDES = {
    "frames": {"fps": None, "max_frames": 25, "min_frames": 8, "max_side_px": 320,
               "blur_min_ratio": 0.0},
    "mask": {"out_of_view_border_frac": 1.0},  # every DTU view crops the object
    "field": {"preset": "quick", "steps": 600},
    "joint_field": {"preset": "quick", "steps": 300},
    "mesh": {"resolution": 96},
    "decimate": {"target_faces": 5000},
    "texture": {"size": 256, "max_views": 6, "eval_views": 2},
    "eval": {"frames": 4, "max_border_frac": 1.0},
}  # fmt: skip


def dtu_project(root, unit_m: float | None):
    """A project copy whose one video is DTU scan 37 with its cameras and masks."""
    from tests._dvc_project import make_project

    scan = require_shared("real", "dtu_scan37")
    make_project(root)
    params = yaml.safe_load((root / "params.yaml").read_text())
    params["videos"] = {"dtu": {"path": str(scan / "image_jpg"),
                                "cameras": str(scan / "cameras_sphere.npz"),
                                "cameras_unit_m": unit_m, "mask_box": None,
                                "masks": str(scan / "mask")}}  # fmt: skip
    for section, values in DTU_OVERRIDES.items():
        params[section].update(values)
    (root / "params.yaml").write_text(yaml.safe_dump(params, sort_keys=False))
    return scan


def _repro(root):
    from tests._dvc_project import dvc, sh

    sh(root, "git", "commit", "-qam", "dtu")
    proc = dvc(root, "repro", check=False)
    assert proc.returncode == 0, proc.stdout[-3000:] + proc.stderr[-3000:]


def _read_mesh(path):
    from pipeline.io.field import read_ply

    verts, faces, _ = read_ply(path)
    return verts, faces


def _mask_iou(verts, faces, scan, unit_m: float, step: int = 6) -> float:
    """Mean IoU of the mesh's silhouette (projected triangles) with DTU's masks."""
    from pipeline.io.cameras import read_cameras_npz

    cams = read_cameras_npz(scan / "cameras_sphere.npz", (1600, 1200))
    ious = []
    for i in range(0, len(cams), step):
        k, cfw = cams.intrinsics_of(i).scaled(0.25), cams.cam_from_world[i]
        xc = (verts / unit_m) @ cfw[:3, :3].T + cfw[:3, 3]
        uv = np.stack([k.fx * xc[:, 0] / xc[:, 2] + k.cx, k.fy * xc[:, 1] / xc[:, 2] + k.cy], 1)
        sil = np.zeros((k.height, k.width), np.uint8)
        cv2.fillPoly(sil, list(np.round(uv[faces]).astype(np.int32)), 1)
        given = cv2.imread(str(scan / "mask" / f"{i:03d}.png"), cv2.IMREAD_GRAYSCALE)
        given = cv2.resize(given, (k.width, k.height), interpolation=cv2.INTER_AREA) > 127
        ious.append((sil.astype(bool) & given).sum() / max((sil.astype(bool) | given).sum(), 1))
    return float(np.mean(ious))


@pytest.mark.slow
@pytest.mark.shared_data
def test_dtu_metric_cameras_end_to_end(tmp_path):
    """DTU's cameras_sphere.npz is in mm: cameras_unit_m 0.001 gives a metric mesh, the
    scale from the cameras, with no board; one video, so a partial capture."""
    scan = dtu_project(tmp_path, 0.001)
    _repro(tmp_path)
    out = tmp_path / "data" / "out"
    verts, faces = _read_mesh(out / "mesh.ply")
    extent_m = verts.max(0) - verts.min(0)
    # the brick is 10-20 cm; its cropped views leave it open towards the image borders
    assert 0.05 < extent_m.max() < 0.5, extent_m
    assert _mask_iou(verts, faces, scan, 0.001) > 0.7
    dims = json.loads((out / "dimensions.json").read_text())
    assert dims["scaled"] and dims["scale_source"] == "cameras" and dims["units"] == "mm"
    assert dims["partial_capture"] and "upright" not in dims  # no board: z is not up
    metrics = json.loads((tmp_path / "data" / "metrics" / "mesh.json").read_text())
    assert metrics["scaled"] and metrics["scale_source"] == "cameras"
    assert b"comment scaled true" in (out / "mesh.ply").read_bytes()[:400]
    report = (out / "report.html").read_text()
    assert "scaled: true: metres, scale from the known metric cameras" in report
    assert "Partial capture" in report


@pytest.mark.slow
@pytest.mark.shared_data
def test_dtu_unscaled_end_to_end(tmp_path):
    """The same cameras without cameras_unit_m: no board and no metric cameras, so the run
    goes on in the cameras' own units (marker.required: false) and says scaled: false."""
    dtu_project(tmp_path, None)
    params = yaml.safe_load((tmp_path / "params.yaml").read_text())
    params["marker"]["required"] = False
    (tmp_path / "params.yaml").write_text(yaml.safe_dump(params, sort_keys=False))
    _repro(tmp_path)
    out = tmp_path / "data" / "out"
    dims = json.loads((out / "dimensions.json").read_text())
    assert not dims["scaled"] and dims["units"] == "sfm units" and dims["scale_source"] == "none"
    verts, _ = _read_mesh(out / "mesh.ply")
    assert 50 < (verts.max(0) - verts.min(0)).max() < 500  # the file's units: mm
    metrics = json.loads((tmp_path / "data" / "metrics" / "mesh.json").read_text())
    assert metrics["scaled"] is False and metrics["units"] == "sfm"
    assert b"comment scaled false" in (out / "mesh.ply").read_bytes()[:400]
    assert "scaled: false" in (out / "report.html").read_text()


def test_scale_and_register_stages_on_one_unscaled_video(tmp_path):
    from pipeline.io.atomic import read_json, write_json
    from pipeline.params import RegisterParams, ScaleParams
    from stages import register as register_stage
    from stages import scale as scale_stage

    write_json(tmp_path / "markers" / "a.json", UNSCALED)
    ins = {"markers": tmp_path / "markers", "scale": tmp_path / "scale.json"}
    scale_stage.main({"videos": {"a": None}, "scale": ScaleParams()}, ins,
                     {"scale": ins["scale"]})  # fmt: skip
    assert read_json(ins["scale"])["scaled"] is False
    outs = {"register": tmp_path / "t.json", "metrics": tmp_path / "m.json"}
    register_stage.main({"register": RegisterParams()}, ins, outs)  # needs no other input
    reg = read_json(outs["register"])
    assert reg["single_video"] and np.allclose(reg["videos"]["a"]["ref_from_video"], np.eye(4))
    # two unscaled videos: tests/test_register_unscaled.py
