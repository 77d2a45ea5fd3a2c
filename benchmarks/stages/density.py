"""Benchmark stage `density` (per object): the NeRF-style baseline, its own field and mesh.

    python -m benchmarks.stages.density --params benchmarks/params.yaml --object NAME \\
        --in-capture benchmarks/data/NAME/capture --out-mesh benchmarks/data/NAME/meshes/density

A density field (pipeline/field/density.py) trained on both placements with the same
``variants.<variant>.field`` preset and steps as the SDF field, over the same region
(the visual hull of all masks, as the `joint_field` stage computes it), meshed at
``mesh.resolution`` with vertex colours. Writes ``mesh.ply`` and ``metrics.json``; a
skip marker when the object is skipped or ``density`` is not among the ``methods``.
"""

from __future__ import annotations

import sys
import time
from pathlib import Path

import numpy as np

from benchmarks.stages._bench import cli, fan_in_inputs, skip_reason, write_skip
from pipeline.errors import ReconstructionError
from pipeline.field.bounds import object_bounds
from pipeline.field.config import resolve_preset
from pipeline.io.atomic import atomic_dir, write_json
from pipeline.io.fanin import load_registered_views, read_registration
from pipeline.io.field import write_ply
from pipeline.params import BoundsParams

INPUTS = ["capture"]
OUTPUTS = ["mesh"]


def density_api():
    """(train_density_field, extract_density_mesh), or a clear error while they are missing
    (the trainer may live in pipeline/field/density_train.py beside the model)."""
    try:
        from pipeline.field.density import extract_density_mesh

        try:
            from pipeline.field.density import train_density_field
        except ImportError:
            from pipeline.field.density_train import train_density_field
    except ImportError as err:
        raise ReconstructionError(
            f"the density baseline is not available ({err}): drop "
            "`density` from benchmarks/params.yaml methods"
        ) from None
    return train_density_field, extract_density_mesh


def main(params: dict, inputs: dict[str, Path], outputs: dict[str, Path]) -> None:
    bench = params["bench"]
    s = bench.settings
    reason = skip_reason(inputs["capture"])
    if reason is None and "density" not in bench.methods:
        reason = "density is not in benchmarks/params.yaml methods"
    if reason is not None:
        write_skip(outputs["mesh"], reason)
        return
    train, extract = density_api()
    t0 = time.perf_counter()
    ins = fan_in_inputs(inputs["capture"])
    views, counts = load_registered_views(ins, read_registration(ins["register"]))
    cfg = resolve_preset(s.field)
    bounds = object_bounds(
        [v.mask for v in views], [v.intrinsics for v in views],
        np.stack([v.cam_from_world for v in views]), BoundsParams(clip_table=False),
        board_frame=True, occupancy_resolution=cfg.occupancy_resolution,
    )  # fmt: skip
    result = train(views, bounds.unit_from_world, s.field, occupancy_init=bounds.occupancy,
                   device=s.field.device, progress=True)  # fmt: skip
    train_s = time.perf_counter() - t0
    mesh = extract(result.model, bounds.unit_from_world, s.mesh.resolution,
                   occupancy=bounds.occupancy)  # fmt: skip
    with atomic_dir(outputs["mesh"]) as tmp:
        write_ply(tmp / "mesh.ply", mesh.vertices_m, mesh.faces, mesh.colors, mesh.normals)
        write_json(tmp / "metrics.json", {
            "method": "density", "views_per_video": counts, "steps": cfg.steps,
            "preset": s.field.preset, "faces": len(mesh.faces), "train_s": round(train_s, 2),
            "stage_s": round(time.perf_counter() - t0, 2)})  # fmt: skip


if __name__ == "__main__":
    sys.exit(cli("density", __doc__, INPUTS, OUTPUTS, main))
