"""Stage `texture` end to end on the demo capture's upright video (ground-truth cameras).

Inputs in the fan-in layout (frames/<v>, sfm/<v>, markers/<v>.json, masks/<v>,
register transforms.json with the reference's identity) come from the real frames
stage (tests/_gt_workspace.py); the mesh is the decimated, vertex-coloured GT box and
the field a (randomly initialised) quick-preset NeuSField in the field stage's format:
it only colours texels no frame sees.
"""

from __future__ import annotations

import numpy as np
import pytest
import torch
import trimesh

from pipeline.field.config import resolve_preset
from pipeline.field.model import NeuSField
from pipeline.io.atomic import read_json
from pipeline.io.capture import read_ground_truth
from pipeline.io.field import write_field, write_ply
from pipeline.params import FieldParams, TextureParams
from stages import texture as texture_stage
from tests._gt_workspace import build_workspace, fan_in_roots
from tests._shared import REPO
from tests.test_texture_frames import box_reconstruction

VIDEO = "upright"


@pytest.fixture(scope="module")
def fan_in(tmp_path_factory):
    root = tmp_path_factory.mktemp("texture_stage")
    gt = read_ground_truth(REPO / "data/capture/ground_truth.json")
    ws = build_workspace(gt, VIDEO, root / "ws", max_side_px=320, every=3)
    ins = fan_in_roots({VIDEO: ws}, root, {VIDEO: np.eye(4)})
    dec = box_reconstruction(gt.object_mesh(VIDEO), 800)
    ins["mesh"] = root / "mesh.ply"
    write_ply(ins["mesh"], dec.vertices_m, dec.faces, dec.colors)
    torch.manual_seed(0)
    model = NeuSField(resolve_preset(FieldParams(preset="quick")))
    centre = dec.vertices_m.mean(0)
    unit_from_world = np.eye(4) * 8.0
    unit_from_world[:3, 3], unit_from_world[3, 3] = -8.0 * centre, 1.0
    ins["field"] = root / "joint"
    write_field(ins["field"], {"config": model.config_dict(), "model": model.state_dict()},
                {"unit_from_world": unit_from_world})  # fmt: skip
    return root, ins, dec


@pytest.mark.parametrize("method", ["auto", "field"])
def test_texture_stage_writes_textured_exports(fan_in, method):
    root, ins, dec = fan_in
    outs = {"textured": root / f"out_{method}", "metrics": root / f"m_{method}.json"}
    cfg = TextureParams(size=256, method=method, eval_views=4, max_views=12)
    texture_stage.main({"texture": cfg}, ins, outs)
    m = read_json(outs["metrics"])
    assert m["method"] == ("frames" if method == "auto" else "field")
    for name in ("mesh.obj", "mesh.mtl", "mesh.png", "mesh.glb", "unsupported.ply"):
        assert (outs["textured"] / name).is_file()
    u = m["unsupported"]  # the report reads the copy beside the exports
    assert u == read_json(outs["textured"] / "unsupported.json")
    # the printed faces are textured: only the bottom (10.5 % of the area, on the table, no
    # frame sees it) is flagged, less its band along the edges, which lie on silhouettes' rims
    assert u["unseen_area_frac"] == u["area_frac"] and 0.05 < u["area_frac"] < 0.105, u
    assert u["patches"] == 1
    glb = trimesh.load(outs["textured"] / "mesh.glb", force="mesh", process=False)
    assert np.asarray(glb.visual.material.baseColorTexture).shape[:2] == (256, 256)
    np.testing.assert_allclose(glb.bounds, [dec.vertices_m.min(0), dec.vertices_m.max(0)],
                               atol=1e-6)  # metres, output frame  # fmt: skip
    if method == "auto":
        assert m["views_used"] == 12 and 0.6 < m["seen_fraction"] < 0.95
        assert m["eval"]["textured_psnr"] > m["eval"]["vertex_colors_psnr"] + 3
