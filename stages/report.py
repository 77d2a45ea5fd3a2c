"""Stage `report` (fan-in): data/out/report.html, one self-contained page for the user.

    python -m stages.report --params params.yaml \\
        --in-textured data/out/textured --in-eval data/eval/metrics.json \\
        --in-dimensions data/out/dimensions.json --in-scale data/fused/scale.json \\
        --in-register data/refined/transforms.json --in-mesh_metrics data/metrics/mesh.json \\
        --in-masks data/masks --in-frames_metrics data/metrics/frames \\
        --in-viewer pipeline/assets/model-viewer/model-viewer-umd.min.js \\
        --out-report data/out/report.html

The textured GLB in an offline 3D viewer, the evaluation, dimensions, per-video scale
and sigma, registration scores, unobserved surface, the surface neither texture nor
silhouettes pin (``unsupported.json`` beside the exports, when the texture stage wrote
it) and the mask contact sheets (pipeline/report.py); under its first line, every
warning the stages recorded (a video that decoded only in part, an ambiguous
registration, much unsupported surface). Every video of the registration must have its
contact sheet.
"""

from __future__ import annotations

import sys
from pathlib import Path

from pipeline.errors import InputError
from pipeline.io.atomic import atomic_file
from pipeline.io.stage_inputs import read_stage_json
from pipeline.report import ReportData, build_report
from stages._common import run_stage, split_paths, stage_parser

STAGE = "report"
INPUTS = ["textured", "eval", "dimensions", "scale", "register", "mesh_metrics", "masks",
          "frames_metrics", "viewer"]  # fmt: skip
OUTPUTS = ["report"]
SUPPORT_JSON = "unsupported.json"  # in the textured folder (pipeline/io/export.py writes it)


def _read_bytes(path: Path, what: str) -> bytes:
    if not path.is_file():
        raise InputError(f"{what} {path} not found: run the stage that writes it")
    return path.read_bytes()


def stage_warnings(frames_metrics: Path, register: dict, videos: list[str]) -> list[str]:
    """Every video's frames warnings (a video decoded in part) and the registration's."""
    out = []
    for v in videos:
        path = frames_metrics / f"{v}.json"
        metrics = read_stage_json(path, "frames metrics") if path.is_file() else {}
        out += [f"frames[{v}]: {w}" for w in metrics.get("warnings") or []]
    for v, rec in register["videos"].items():
        out += [f"register[{v}]: {w}" for w in rec.get("warnings") or []]
    return out


def main(params: dict, inputs: dict[str, Path], outputs: dict[str, Path], video=None) -> None:
    register = read_stage_json(Path(inputs["register"]), "registration")
    videos = [register["reference"]] + [v for v in register["videos"] if v != register["reference"]]
    sheets = {v: _read_bytes(Path(inputs["masks"]) / v / "contact_sheet.jpg", "contact sheet")
              for v in videos}  # fmt: skip
    support = Path(inputs["textured"]) / SUPPORT_JSON
    data = ReportData(
        glb=_read_bytes(Path(inputs["textured"]) / "mesh.glb", "textured mesh"),
        viewer_js=_read_bytes(Path(inputs["viewer"]), "3D viewer script").decode("utf-8"),
        evaluation=read_stage_json(Path(inputs["eval"]), "evaluation metrics"),
        dimensions=read_stage_json(Path(inputs["dimensions"]), "dimensions"),
        scale=read_stage_json(Path(inputs["scale"]), "scale"),
        registration=register,
        mesh=read_stage_json(Path(inputs["mesh_metrics"]), "mesh metrics"),
        unsupported=read_stage_json(support, "unsupported surface") if support.is_file() else None,
        contact_sheets=sheets,
        warnings=stage_warnings(Path(inputs["frames_metrics"]), register, videos),
    )
    page = build_report(data)
    with atomic_file(outputs["report"]) as f:
        f.write(page)
    print(f"report: {outputs['report']} ({len(page) / 1e6:.1f} MB)", file=sys.stderr)


def cli(argv: list[str] | None = None) -> int:
    parser = stage_parser(__doc__.splitlines()[0], INPUTS, OUTPUTS)
    args = parser.parse_args(argv)
    ins, outs = split_paths(args)
    return run_stage(STAGE, None, lambda: main({}, ins, outs))


if __name__ == "__main__":
    sys.exit(cli())
