"""Stage `mesh` (fan-in): the complete mesh from the joint field, its size and coverage.

    python -m stages.mesh --params params.yaml --in-field data/joint \\
        --in-sfm data/sfm --in-markers data/markers \\
        --in-register data/refined/transforms.json --in-scale data/fused/scale.json \\
        --out-mesh data/out/mesh.ply --out-coverage data/out/coverage.npy \\
        --out-dimensions data/out/dimensions.json --out-metrics data/metrics/mesh.json

Marching cubes at ``mesh.resolution`` over the joint field's region, largest
component, closed (checked), vertex colours by the paper's opposite-normal query, in
metres in the reference video's board frame (or its metric cameras' frame; or, unscaled,
its SfM frame and units: ``scaled`` false in dimensions.json and the metrics).
``coverage.npy``: int32 [V], how many frames (all videos, unoccluded, facing) see each
vertex, in mesh.ply's vertex order; the metrics report the surface seen by fewer than
``mesh.coverage_views`` frames and where it faces. ``dimensions.json``: extents in mm with
their sigma (the fused scale, half a voxel, and a pixel at the object for each side:
``object_dimensions``).
Only `mesh` params are read, so a resolution sweep reruns this stage and what follows.
"""

from __future__ import annotations

import sys
import time
from pathlib import Path

import numpy as np

from pipeline.dimensions import coverage_report, object_dimensions, pixel_at_object_m
from pipeline.errors import ReconstructionError
from pipeline.field.extract import extract_mesh, mesh_stats
from pipeline.field.model import NeuSField
from pipeline.field.render import OccupancyGrid
from pipeline.geometry import cam_from_ref
from pipeline.io.atomic import atomic_file, read_json, write_json
from pipeline.io.fanin import read_registration
from pipeline.io.field import read_field, write_ply
from pipeline.io.views import read_board_cameras
from pipeline.params import MeshParams, load_params
from pipeline.render.compare import view_counts
from stages._common import run_stage, split_paths, stage_parser
from stages.partial_mesh import pick_device

STAGE = "mesh"
INPUTS = ["field", "sfm", "markers", "register", "scale"]
OUTPUTS = ["mesh", "coverage", "dimensions", "metrics"]


def reference_cameras(sfm_root: Path, markers_root: Path, ref_from_video: dict) -> tuple:
    """(intrinsics list, cam_from_ref [C, 4, 4]) of every registered frame of every video."""
    intrinsics, cfw = [], []
    for video, rfv in ref_from_video.items():
        cams, _ = read_board_cameras(sfm_root / video, markers_root / f"{video}.json")
        intrinsics += [cams.intrinsics_of(i) for i in range(len(cams))]
        cfw.append(cam_from_ref(cams.cam_from_world, rfv))
    return intrinsics, np.concatenate(cfw)


def main(params: dict, inputs: dict[str, Path], outputs: dict[str, Path], video=None) -> None:
    p: MeshParams = params["mesh"]
    t0 = time.perf_counter()
    state, info = read_field(Path(inputs["field"]))
    model = NeuSField.from_state(state).to(pick_device(p.device)).eval()
    occ, plane = state.get("occupancy"), state.get("keep_plane_unit")
    sampled = OccupancyGrid.sampled_cells(state) if p.clip_to_sampled else None
    mesh = extract_mesh(model, np.asarray(info["unit_from_world"], float), p.resolution,
                        occupancy=None if occ is None else np.asarray(occ, bool),
                        keep_plane=None if plane is None else np.asarray(plane, float),
                        color=p.color, fixed_dir=np.asarray(p.fixed_dir, float),
                        sampled=sampled)  # fmt: skip
    stats = mesh_stats(mesh, self_intersection=True)  # open3d's watertight: ~7 s at 450k faces
    if not stats["closed"]:
        raise ReconstructionError(
            "the joint field's mesh is not closed (marching cubes gave non-manifold edges): "
            "retrain the joint field or change mesh.resolution"
        )
    t_mesh = time.perf_counter() - t0
    reg = read_registration(Path(inputs["register"]))
    intrinsics, cfw = reference_cameras(Path(inputs["sfm"]), Path(inputs["markers"]),
                                        reg.ref_from_video)  # fmt: skip
    counts = view_counts(mesh.vertices_m, mesh.normals, mesh.vertices_m, mesh.faces,
                         intrinsics, cfw, offset=0.5 * mesh.voxel_m)  # fmt: skip
    coverage = coverage_report(mesh.vertices_m, mesh.faces, mesh.normals, counts,
                               p.coverage_views)  # fmt: skip
    scale = read_json(Path(inputs["scale"]))
    pixel_m = pixel_at_object_m(mesh.vertices_m.mean(0), intrinsics, cfw)
    scaled, board_frame = bool(scale.get("scaled", True)), bool(scale.get("board_frame", True))
    dims = object_dimensions(mesh.vertices_m, float(scale["fused_rel_sigma"]), mesh.voxel_m,
                             pixel_m, scaled=scaled, board_frame=board_frame,
                             faces=mesh.faces)  # fmt: skip
    dims["scale_source"] = scale.get("scale_source", "board")
    box = dims.get("upright") or dims["oriented"]  # no board frame: no upright box
    suffix = "mm" if scaled else "sfm"
    single = len(reg.ref_from_video) == 1
    dims["partial_capture"] = single  # one placement: the underside was never seen
    metrics = {**stats, "resolution": p.resolution, "color": p.color,
               "clip_to_sampled": p.clip_to_sampled, "reference": reg.reference,
               "n_cameras": len(cfw), "coverage": coverage,
               "scaled": scaled, "units": "m" if scaled else "sfm",
               "scale_source": dims["scale_source"], "n_videos": len(reg.ref_from_video),
               "partial_capture": single, f"dimensions_{suffix}": box[f"extents_{suffix}"],
               "mesh_s": round(t_mesh, 2),
               "wall_s": round(time.perf_counter() - t0, 2)}  # fmt: skip
    write_all(outputs, mesh, counts, dims, metrics)
    print(f"mesh: {stats['faces']} faces, closed {stats['closed']}, crossing face pairs "
          f"{stats['self_intersecting_pairs']}, {'upright' if board_frame else 'oriented'} "
          f"extents {box[f'extents_{suffix}']} {dims['units']} (+- {box[f'sigma_{suffix}']}, "
          f"scale from {dims['scale_source']}), unobserved "
          f"{100 * coverage['unobserved_area_frac']:.1f} % of the area"
          + ("; one video: a partial capture" if single else ""), file=sys.stderr)  # fmt: skip


def write_all(outputs: dict[str, Path], mesh, counts: np.ndarray, dims: dict, metrics: dict):
    """Every output or none (a failure removes what was written)."""
    paths = [Path(outputs[k]) for k in OUTPUTS]
    try:
        write_ply(outputs["mesh"], mesh.vertices_m, mesh.faces, mesh.colors, mesh.normals,
                  comments=[f"scaled {str(metrics['scaled']).lower()}",
                            f"units {metrics['units']}",
                            f"scale_source {metrics['scale_source']}"])  # fmt: skip
        with atomic_file(outputs["coverage"], "wb") as f:
            np.save(f, counts.astype(np.int32))
        write_json(outputs["dimensions"], dims)
        write_json(outputs["metrics"], metrics)
    except BaseException:
        for path in paths:
            path.unlink(missing_ok=True)
        raise


def cli(argv: list[str] | None = None) -> int:
    parser = stage_parser(__doc__.splitlines()[0], INPUTS, OUTPUTS)
    args = parser.parse_args(argv)
    ins, outs = split_paths(args)
    return run_stage(STAGE, None, lambda: main(load_params(args.params, "mesh"), ins, outs))


if __name__ == "__main__":
    sys.exit(cli())
