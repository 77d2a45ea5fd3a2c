"""Stage `partial_mesh` (per video): vertex-coloured mesh of the video's field, metres.

    python -m stages.partial_mesh --params params.yaml --video upright \\
        --in-field data/fields/upright --out-mesh data/partial/upright.ply \\
        --out-metrics data/metrics/partial_mesh/upright.json

Marching cubes at ``partial_mesh.resolution`` over the field's occupied region, the
largest component, vertex colours with the view direction opposite to the normal
(``partial_mesh.color``), back in the video's world (board frame, metres). With
``partial_mesh.clip_to_hull`` the surface is cut to the video's visual hull saved with
the field (``bounds.clip_resolution``) and closed there: a fin the field grew outside
every silhouette (seen on the demo: 34 mm off a face, registration failed) goes, since
registration scores the partial meshes against the masks. Its own params section: the
final mesh's ``mesh.*`` must not re-extract these.
"""

from __future__ import annotations

import sys
import time
from pathlib import Path

import numpy as np
import torch

from pipeline.errors import InputError
from pipeline.field.extract import extract_mesh, mesh_stats
from pipeline.field.model import NeuSField
from pipeline.io.atomic import write_json
from pipeline.io.field import hull_of, read_field, write_ply
from pipeline.params import PartialMeshParams, load_params
from stages._common import run_stage, split_paths, stage_parser

STAGE = "partial_mesh"
INPUTS = ["field"]
OUTPUTS = ["mesh", "metrics"]


def pick_device(device: str) -> torch.device:
    if device == "auto":
        return torch.device("cuda" if torch.cuda.is_available() else "cpu")
    if device == "cuda" and not torch.cuda.is_available():
        raise InputError("partial_mesh.device is cuda but no CUDA device is available")
    return torch.device(device)


def main(params: dict, inputs: dict[str, Path], outputs: dict[str, Path], video: str) -> None:
    p: PartialMeshParams = params["partial_mesh"]
    t0 = time.perf_counter()
    state, info = read_field(Path(inputs["field"]))
    model = NeuSField.from_state(state).to(pick_device(p.device)).eval()
    unit_from_world = np.asarray(info["unit_from_world"], float)
    occupancy, plane = state.get("occupancy"), state.get("keep_plane_unit")
    mesh = extract_mesh(model, unit_from_world, p.resolution,
                        occupancy=None if occupancy is None else np.asarray(occupancy, bool),
                        keep_plane=None if plane is None else np.asarray(plane, float),
                        hull=hull_of(state) if p.clip_to_hull else None,
                        color=p.color, fixed_dir=np.asarray(p.fixed_dir, float))  # fmt: skip
    stats = mesh_stats(mesh)
    metrics = {"video": video, **stats, "units": info.get("units", "m"), "color": p.color,
               "resolution": p.resolution,
               "wall_s": round(time.perf_counter() - t0, 2)}  # fmt: skip
    out_mesh = Path(outputs["mesh"])
    write_ply(out_mesh, mesh.vertices_m, mesh.faces, mesh.colors, mesh.normals)
    try:
        write_json(outputs["metrics"], metrics)
    except BaseException:
        out_mesh.unlink(missing_ok=True)
        raise
    print(f"partial_mesh[{video}]: {stats['vertices']} vertices, {stats['faces']} faces, "
          f"extents {stats['extents_mm']} mm, closed {stats['closed']}",
          file=sys.stderr)  # fmt: skip


def cli(argv: list[str] | None = None) -> int:
    parser = stage_parser(__doc__.splitlines()[0], INPUTS, OUTPUTS)
    args = parser.parse_args(argv)
    ins, outs = split_paths(args)

    def go() -> None:
        main(load_params(args.params, "partial_mesh"), ins, outs, args.video)

    return run_stage(STAGE, args.video, go)


if __name__ == "__main__":
    sys.exit(cli())
