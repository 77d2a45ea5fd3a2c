"""Stage `report`: the self-contained page, checked in headless Chromium (skips with the
reason when chromium / chromedriver / selenium is absent: tests/_browser.py).

Inputs are small stand-ins in the stages' formats: the GT box's GLB (trimesh), a
contact sheet, and the JSON files of the scale, register, mesh and evaluate stages.
"""

from __future__ import annotations

import html

import cv2
import numpy as np
import pytest
import trimesh
from PIL import Image

from pipeline.errors import InputError
from pipeline.io.atomic import write_json
from pipeline.synth.scene import make_box
from stages import report as report_stage
from tests._browser import load_page
from tests._shared import REPO

VIEWER = REPO / "pipeline/assets/model-viewer/model-viewer-umd.min.js"
BACKGROUND = np.array([0xEE, 0xF0, 0xF3])  # model-viewer's CSS background in the page


def box_glb() -> bytes:
    box = make_box()
    corners = box.vertices[box.triangles].reshape(-1, 3)  # one vertex per triangle corner
    tex = Image.fromarray(np.clip(box.texture * 255 + 0.5, 0, 255).astype(np.uint8))
    material = trimesh.visual.material.PBRMaterial(baseColorTexture=tex, metallicFactor=0.0,
                                                   roughnessFactor=1.0)  # fmt: skip
    visual = trimesh.visual.TextureVisuals(uv=box.triangle_uvs.reshape(-1, 2), material=material)
    mesh = trimesh.Trimesh(corners, np.arange(len(corners)).reshape(-1, 3), visual=visual,
                           process=False)  # fmt: skip
    return mesh.export(file_type="glb")


@pytest.fixture(scope="module")
def report_inputs(tmp_path_factory):
    root = tmp_path_factory.mktemp("report")
    ins = {"textured": root / "textured", "masks": root / "masks", "viewer": VIEWER}
    ins["textured"].mkdir()
    (ins["textured"] / "mesh.glb").write_bytes(box_glb())
    write_json(ins["textured"] / "unsupported.json", {  # the texture stage's, beside the GLB
        "area_frac": 0.05, "area_m2": 4.1e-4, "unseen_area_frac": 0.01, "unseen_area_m2": 8e-5,
        "vertices": 120, "patches": 2, "largest_patch_m2": 3e-4})  # fmt: skip
    for v in ("upright", "flipped"):
        (ins["masks"] / v).mkdir(parents=True)
        sheet = np.full((60, 200, 3), 80 if v == "upright" else 160, np.uint8)
        cv2.imwrite(str(ins["masks"] / v / "contact_sheet.jpg"), sheet)
    docs = {
        "scale": {"reference": "upright", "fused_rel_sigma": 4e-4, "videos": {
            v: {"scale": 0.1, "scale_rel_sigma": 5e-4, "scaled": True}
            for v in ("upright", "flipped")}},
        "register": {"reference": "upright", "videos": {
            "upright": {"ref_from_video": np.eye(4), "method": "reference"},
            "flipped": {"ref_from_video": np.eye(4), "method": "auto", "iou_mean": 0.97,
                        "warnings": ["colour correlation low"]}}},
        "dimensions": {"units": "mm", "upright": {"extents_mm": [70.0, 50.0, 110.0],
                                                  "sigma_mm": [0.3, 0.3, 0.3],
                                                  "axes": ["length", "width", "height"]},
                       "pixel_mm": 0.74},
        "mesh_metrics": {"faces": 447580, "vertices": 223786, "closed": True,
                         "self_intersecting_pairs": 0, "watertight": True,
                         "coverage": {"min_views": 2, "unobserved_area_frac": 0.001,
                                      "unobserved_by_direction": {"bottom (-z)": 0.001}}},
        "eval": {"protocol": {"frames": 20, "seed": 0, "candidates": 79},
                 "textured": {"masked": {"mae": 0.06, "rmse": 0.1, "psnr": 19.6,
                                         "psnr_min_of_views": 17.2}, "mask_iou_mean": 0.97}},
    }  # fmt: skip
    for name, doc in docs.items():
        ins[name] = root / f"{name}.json"
        write_json(ins[name], doc)
    ins["frames_metrics"] = root / "frames_metrics"  # the frames stage's, one per video
    write_json(ins["frames_metrics"] / "upright.json", {"sampled": 40, "warnings": []})
    write_json(ins["frames_metrics"] / "flipped.json", {"sampled": 39, "warnings": [
        "video flipped.mp4 stops decoding after 4.875 s: 1 of 40 frames (2.5%) missing"]})
    return root, ins


def test_report_is_self_contained_and_names_every_section(report_inputs):
    root, ins = report_inputs
    out = root / "report.html"
    report_stage.main({}, ins, {"report": out})
    page = out.read_text()
    for text in ("Rerender metrics", "Dimensions", "Scale per video", "Registration",
                 "Coverage", "Mask contact sheets", "colour correlation low", "19.6",
                 "447580 faces", "no faces crossing): yes", "a pixel at the object (0.74 mm)"):
        assert text in page
    assert page.count("data:image/jpeg;base64,") == 2
    # the warnings stand right under the first line, each naming its stage and video
    head = page[page.index('id="scale-line"'):page.index("<h2>")]
    assert '<div id="warnings"><strong>WARNING</strong>' in head
    assert "frames[flipped]: video flipped.mp4 stops decoding after 4.875 s" in head
    assert "register[flipped]: colour correlation low" in head
    # 5 % of the surface unsupported: a line in its section, and a warning (above 3 %)
    line = ("Unsupported surface: 5.0 % of the area (4.1 cm²) is neither textured nor on any "
            "silhouette's rim")  # fmt: skip
    assert f'<p id="unsupported-line" class="warn">{html.escape(line)}' in page
    assert f"texture: {html.escape(line)}" in head
    # offline: nothing is fetched from elsewhere (no src/href to a URL)
    assert "src=\"http" not in page and "href=\"http" not in page and "sourceMappingURL" not in page


def test_report_needs_every_contact_sheet(report_inputs, tmp_path):
    _, ins = report_inputs
    bad = {**ins, "masks": tmp_path}
    with pytest.raises(InputError, match="contact sheet"):
        report_stage.main({}, bad, {"report": tmp_path / "r.html"})
    assert not (tmp_path / "r.html").exists()


def test_report_loads_in_headless_chromium_and_shows_the_mesh(report_inputs):
    root, ins = report_inputs
    out = root / "browser.html"
    report_stage.main({}, ins, {"report": out})
    r = load_page(out, "#viewer")
    assert r["state"] == "loaded", r["errors"]
    assert r["errors"] == []
    x, y, w, h, dpr = r["rect"]
    shot = r["screenshot"][int(y * dpr):int((y + h) * dpr), int(x * dpr):int((x + w) * dpr)]
    assert shot.shape[0] > 100 and shot.shape[1] > 100
    off = np.abs(shot.astype(int) - BACKGROUND).max(-1) > 40  # [h, w] drawn, not background
    assert 0.03 < off.mean() < 0.9  # the box covers part of the viewer
    assert len(np.unique(shot[off].reshape(-1, 3) // 16, axis=0)) > 20  # textured, not flat


def test_mesh_line_says_why_a_mesh_is_not_watertight():
    from pipeline.report import mesh_summary

    line = mesh_summary({"faces": 100, "vertices": 52, "closed": True,
                         "self_intersecting_pairs": 3, "watertight": False})  # fmt: skip
    assert "no (closed: True, crossing face pairs: 3)" in line
    assert "not checked" in mesh_summary({"faces": 100, "vertices": 52, "closed": True})
    assert mesh_summary({}) == ""


def test_unsupported_line_warns_only_above_a_few_percent():
    from pipeline.report import unsupported_line

    u = {"area_frac": 0.012, "area_m2": 2e-5, "unseen_area_frac": 0.0, "patches": 1,
         "largest_patch_m2": 2e-5}  # fmt: skip
    line = unsupported_line(u)
    assert 'class="warn"' not in line and "1.2 % of the area (0.2 cm²)" in line
    assert "no frame sees" not in line and "1 patch, the largest 0.2 cm²" in line
    assert "SfM units²" in unsupported_line(u, scaled=False)
    assert 'class="warn"' in unsupported_line({**u, "area_frac": 0.04})
