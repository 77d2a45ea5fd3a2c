"""Benchmark stage `sdf_mesh` (per object and sdf_* method): a mesh from the shared SDF field.

    python -m benchmarks.stages.sdf_mesh --params benchmarks/params.yaml --object NAME \\
        --method METHOD --in-capture benchmarks/data/NAME/capture \\
        --in-sdf benchmarks/data/NAME/sdf --out-mesh benchmarks/data/NAME/meshes/METHOD

The pipeline's stages as they are: `mesh` (marching cubes at ``mesh.resolution``, largest
component, vertex colours), and for ``sdf_frames_texture`` also `decimate` and `texture`
(xatlas atlas, texture baked from the frames of both placements). Colours:

- ``sdf_opposite_normal``: the colour MLP along the opposite of the normal (the paper's);
- ``sdf_fixed_dir``: along one fixed direction, the mean optical axis of all cameras
  (NeuS2-style export; turned into unit coordinates by pipeline/field/extract.py);
- ``sdf_frames_texture``: the decimated mesh with the frames texture.

Writes ``mesh.ply`` (vertex colours; the decimated mesh for the texture method),
``textured/mesh.obj`` (+ .mtl, .png; texture method only) and ``metrics.json``.
"""

from __future__ import annotations

import sys
from pathlib import Path

import numpy as np

from benchmarks.stages._bench import cli, fan_in_inputs, skip_reason, write_skip
from pipeline.io.atomic import atomic_dir, read_json, write_json
from pipeline.io.fanin import read_registration
from stages import decimate as decimate_stage
from stages import mesh as mesh_stage
from stages import texture as texture_stage

INPUTS = ["capture", "sdf"]
OUTPUTS = ["mesh"]


def mean_view_dir(cam_from_world: np.ndarray) -> np.ndarray:
    """Mean optical axis [3] (world, unit length) of cameras [C, 4, 4]: the fixed colour
    query direction (as benchmarks/bench_field_dtu.py)."""
    d = np.asarray(cam_from_world, float)[:, 2, :3].mean(0)
    return d / np.linalg.norm(d)


def main(params: dict, inputs: dict[str, Path], outputs: dict[str, Path]) -> None:
    bench, method = params["bench"], params["method"]
    s = bench.settings
    reason = skip_reason(inputs["sdf"])
    if reason is not None:
        write_skip(outputs["mesh"], reason)
        return
    ins = fan_in_inputs(inputs["capture"]) | {"field": Path(inputs["sdf"]) / "field"}
    mesh_params = s.mesh
    metrics: dict = {"method": method}
    if method == "sdf_fixed_dir":
        reg = read_registration(ins["register"])
        _, cfw = mesh_stage.reference_cameras(ins["sfm"], ins["markers"], reg.ref_from_video)
        d = mean_view_dir(cfw)
        mesh_params = s.mesh.model_copy(update={"color": "fixed_dir", "fixed_dir": tuple(d)})
        metrics["fixed_dir_world"] = d
    elif method != "sdf_opposite_normal" and method != "sdf_frames_texture":
        raise ValueError(f"sdf_mesh does not make {method!r}")
    with atomic_dir(outputs["mesh"]) as tmp:
        full = tmp / "mesh_stage"
        mesh_stage.main({"mesh": mesh_params}, ins,
                        {"mesh": full / "mesh.ply", "coverage": full / "coverage.npy",
                         "dimensions": full / "dimensions.json",
                         "metrics": full / "metrics.json"})  # fmt: skip
        metrics["mesh"] = read_json(full / "metrics.json")
        if method == "sdf_frames_texture":
            decimate_stage.main(
                {"decimate": s.decimate},
                {"mesh": full / "mesh.ply"},
                {"mesh": tmp / "mesh.ply", "metrics": tmp / "decimate.json"},
            )
            texture_stage.main(
                {"texture": s.texture},
                {**ins, "mesh": tmp / "mesh.ply"},
                {"textured": tmp / "textured", "metrics": tmp / "texture.json"},
            )
            metrics["decimate"] = read_json(tmp / "decimate.json")
            metrics["texture"] = read_json(tmp / "texture.json")
        else:
            (full / "mesh.ply").rename(tmp / "mesh.ply")
        write_json(tmp / "metrics.json", metrics)


if __name__ == "__main__":
    sys.exit(cli("sdf_mesh", __doc__, INPUTS, OUTPUTS, main))
