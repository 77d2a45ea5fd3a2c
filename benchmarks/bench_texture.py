"""Texture bake: time at 2048 and rerender PSNR of the texture methods on a synthetic object.

    python benchmarks/bench_texture.py [--size 2048] [--faces 20000] [--scale 1.0]

Object: the demo capture's ground-truth box (data/capture), frames rendered from its
ground-truth cameras (``--scale`` x 640x480), every other frame used for the bake and
the rest held out. The "reconstruction" is the box subdivided, vertex-coloured from
the truth and decimated to ``--faces`` (what mesh + decimate give for a perfect field).

Scored at the held-out frames (masked PSNR, pipeline/render/metrics.py):
- ``frames``: the frames method (pipeline/texture/frames.py), unseen texels from the
  vertex colours;
- ``vertex_colors``: the decimated mesh's vertex colours (the mesh.ply export);
- ``field_oracle``: texel colour = the true surface colour at the texel point, i.e. the
  field method with a *perfect* colour field: an upper bound of ``field``, not a
  measurement of a trained field (the stage's metrics score the real one).
Times: unwrap (xatlas), rasterise, frames bake, and the field bake's throughput with
a quick-preset NeuSField (random weights: the cost of the MLP queries only).
Writes benchmarks/results/texture.json.
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import numpy as np
import torch

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

from pipeline.field.config import resolve_preset  # noqa: E402
from pipeline.field.model import NeuSField  # noqa: E402
from pipeline.field.views import TrainView  # noqa: E402
from pipeline.io.atomic import write_json  # noqa: E402
from pipeline.io.capture import read_ground_truth  # noqa: E402
from pipeline.params import FieldParams  # noqa: E402
from pipeline.render.compare import surface_colors  # noqa: E402
from pipeline.render.mesh_render import MeshRenderer  # noqa: E402
from pipeline.render.texels import to_uint8  # noqa: E402
from pipeline.texture.atlas import interpolate_vertex_colors, texel_surface, unwrap  # noqa: E402
from pipeline.texture.field_color import field_texel_colors  # noqa: E402
from pipeline.texture.frames import FramesBakeConfig, bake_frames  # noqa: E402
from tests.test_texture_frames import _psnr as psnr  # noqa: E402
from tests.test_texture_frames import box_reconstruction  # noqa: E402


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--size", type=int, default=2048)
    ap.add_argument("--faces", type=int, default=20000)
    ap.add_argument("--scale", type=float, default=1.0, help="frame size x 640x480")
    ap.add_argument("--video", default="upright")
    ap.add_argument("--field-points", type=int, default=200_000)
    ap.add_argument("--out", type=Path, default=REPO / "benchmarks/results/texture.json")
    args = ap.parse_args()
    gt = read_ground_truth(REPO / "data/capture/ground_truth.json")
    truth = gt.object_mesh(args.video)
    intr = gt.intrinsics.scaled(args.scale)
    cams = gt.camera_set(args.video)
    render = MeshRenderer.from_textured(truth)
    train, test = [], []
    for i in range(len(cams)):
        r = render.render(intr, cams.cam_from_world[i])
        v = TrainView(cams.names[i], to_uint8(r.rgb), r.mask, intr, cams.cam_from_world[i])
        (train if i % 2 == 0 else test).append(v)
    dec = box_reconstruction(truth, args.faces)
    v, f = dec.vertices_m, dec.faces
    t = {}
    t0 = time.perf_counter()
    atlas = unwrap(v, f, args.size)
    t["unwrap_s"] = time.perf_counter() - t0
    t0 = time.perf_counter()
    surface = texel_surface(v, f, atlas, grow_px=2)
    t["rasterize_s"] = time.perf_counter() - t0
    t0 = time.perf_counter()
    bake = bake_frames(surface, v, f, train, FramesBakeConfig())
    t["frames_bake_s"] = time.perf_counter() - t0
    seen = bake.weight > 0
    vc = interpolate_vertex_colors(surface, f, dec.colors)
    oracle, _, _ = surface_colors(truth, surface.points, shaded=False)
    uvs = atlas.triangle_uvs()
    scores = {}
    for name, colors in {"frames": np.where(seen[:, None], bake.colors, vc),
                         "field_oracle": oracle}.items():  # fmt: skip
        tex = surface.image(colors)
        scores[name] = psnr(MeshRenderer(v, f, triangle_uvs=uvs, texture=tex), test)
    scores["vertex_colors"] = psnr(MeshRenderer(v, f, dec.colors), test)
    # field bake throughput (random quick-preset field: MLP cost only)
    torch.manual_seed(0)
    model = NeuSField(resolve_preset(FieldParams(preset="quick"))).eval()
    centre = v.mean(0)
    unit_from_world = np.diag([8.0, 8.0, 8.0, 1.0])
    unit_from_world[:3, 3] = -8.0 * centre
    pts = surface.points[: args.field_points]
    t0 = time.perf_counter()
    field_texel_colors(model, unit_from_world, pts, project_steps=1)
    per_pt = (time.perf_counter() - t0) / len(pts)
    t["field_bake_s_per_mtexel"] = per_pt * 1e6
    t["field_bake_s_estimate"] = per_pt * len(surface.points)
    report = {
        "size": args.size, "faces": len(f), "frame_px": [intr.width, intr.height],
        "train_views": len(train), "test_views": len(test), "texels": len(surface.points),
        "seen_fraction": float(seen.mean()), "psnr_masked_db": scores,
        "times": {k: round(x, 3) for k, x in t.items()},
        "torch_threads": torch.get_num_threads(),
        "note": "field_oracle = the field method with an exact colour field (upper bound)",
    }  # fmt: skip
    write_json(args.out, report)
    print(report)


if __name__ == "__main__":
    main()
