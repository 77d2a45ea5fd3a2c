"""Stage `scale` (fan-in): the per-video metric scales and the reference (output) frame.

    python -m stages.scale --params params.yaml --in-markers data/markers \\
        --out-scale data/fused/scale.json

Reads data/markers/<v>.json of every video in params `videos`. The reference
(``scale.reference``, default the first video) defines the output frame: its board frame, z
up, metres; its metric cameras' frame (``scale_source: cameras``); or, when no video has a
scale (no board, ``marker.required: false``), its SfM frame and units (``scaled: false``).
Some videos scaled and some not is an error naming them. Whether the videos' scales agree
is measured by the register stage (``scale_ratio`` against the sigma computed here).
"""

from __future__ import annotations

import sys
from pathlib import Path

from pipeline.io.atomic import write_json
from pipeline.io.stage_inputs import read_stage_json
from pipeline.params import load_params
from pipeline.scale import fuse_scales
from stages._common import run_stage, split_paths, stage_parser

STAGE = "scale"
INPUTS = ["markers"]
OUTPUTS = ["scale"]


def main(params: dict, inputs: dict[str, Path], outputs: dict[str, Path], video=None) -> None:
    videos = list(params["videos"])
    markers_dir = Path(inputs["markers"])
    markers = {v: read_stage_json(markers_dir / f"{v}.json", "marker")
               for v in videos if (markers_dir / f"{v}.json").exists()}  # fmt: skip
    fused = fuse_scales(markers, videos, params["scale"].reference)
    write_json(outputs["scale"], fused.to_dict())
    if not fused.scaled:
        print(f"scale: UNSCALED (no board, no metric cameras): output in the SfM units of "
              f"{fused.reference}", file=sys.stderr)  # fmt: skip
        return
    parts = ", ".join(f"{v} {s.scale:.6g} ({s.scale_source}) +- "
                      f"{100 * (s.scale_rel_sigma or 0):.3f} %"
                      for v, s in fused.videos.items())  # fmt: skip
    print(f"scale: reference {fused.reference}; {parts}; fused +- "
          f"{100 * fused.fused_rel_sigma:.3f} %", file=sys.stderr)  # fmt: skip


def cli(argv: list[str] | None = None) -> int:
    parser = stage_parser(__doc__.splitlines()[0], INPUTS, OUTPUTS)
    args = parser.parse_args(argv)
    ins, outs = split_paths(args)

    def go() -> None:
        main(load_params(args.params, "videos", "scale"), ins, outs)

    return run_stage(STAGE, None, go)


if __name__ == "__main__":
    sys.exit(cli())
