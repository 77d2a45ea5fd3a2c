"""Suite stage `capture` (per capture): render it with the variant's settings, fixed seed.

    python -m benchmarks.suite.capture --capture NAME \\
        --in-source benchmarks/suite/data/sources/NAME.json \\
        --out-capture benchmarks/suite/data/VARIANT/NAME

Writes the `neuralmeshing synth` layout (videos, exact masks, object/, ground_truth.json)
with the board of the committed params.yaml's ``marker.board`` and the capture's own
``params.marker`` over it (the pipeline will look for that board). Instead, ``skipped.json``
with the reason when the capture cannot be rendered here: its shared mesh is absent, or
a synth knob it needs does not exist in this checkout ("not yet renderable: ...").
"""

from __future__ import annotations

import sys
import tempfile
from pathlib import Path

from benchmarks.stages._bench import shared_data, write_skip
from benchmarks.stages.locate import resolve_source
from benchmarks.suite._stage import cli, log
from benchmarks.suite.real import write_real_capture
from benchmarks.suite.spec import (
    RealSpec,
    SuiteParams,
    not_renderable,
    object_spec,
    project_params,
    synth_settings,
)
from pipeline.io.atomic import read_json
from pipeline.io.capture import write_capture
from pipeline.io.mesh import write_obj
from pipeline.params import MarkerParams, SynthParams
from pipeline.synth import make_box


def render(settings: dict, board_raw: dict, box_size_m, seed: int, out: Path) -> None:
    with tempfile.TemporaryDirectory(prefix="nm_suite_box_") as tmp:
        if box_size_m is not None:  # a box of another shape: SynthParams scales uniformly only
            settings = {**settings, "object": str(write_obj(make_box(box_size_m, seed=seed),
                                                            Path(tmp) / "box.obj"))}  # fmt: skip
        board = MarkerParams.model_validate(board_raw).board
        write_capture(SynthParams.model_validate(settings), board, out, progress=False)


def real_capture(spec: RealSpec, name: str, located: dict, out: Path) -> None:
    """Real photos: the training and held-out parts (benchmarks/suite/real.py), or a skip."""
    if not located["available"]:
        write_skip(out, located["reason"])
        log(f"capture[{name}]: skipped ({located['reason']})")
        return
    info = write_real_capture(spec, shared_data() / spec.path, name, out)
    log(f"capture[{name}]: {len(info['train'])} views, {len(info['heldout'])} held out")


def main(suite: SuiteParams, name: str, inputs: dict[str, Path], outputs: dict[str, Path]) -> None:
    cap = suite.captures[name]
    located = read_json(inputs["source"])
    if cap.real:
        real_capture(cap.real, name, located, outputs["capture"])
        return
    settings = synth_settings(suite, name)
    path, _ = resolve_source(object_spec(suite, name))
    if path is not None:
        settings["object"] = str(path)
    reason = None if located["available"] else located["reason"]
    reason = reason or not_renderable(settings)
    if reason:
        write_skip(outputs["capture"], reason)
        log(f"capture[{name}]: skipped ({reason})")
        return
    marker = project_params(suite, name)["marker"]
    render(settings, marker, cap.box_size_m, cap.seed, outputs["capture"])
    log(f"capture[{name}]: {settings['width_px']}x{settings['height_px']} ({cap.conditions})")


if __name__ == "__main__":
    sys.exit(cli("capture", __doc__, ["source"], ["capture"], main))
