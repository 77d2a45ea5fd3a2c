"""Suite stage `run` (per capture): the whole automatic pipeline on it, then its score.

    python -m benchmarks.suite.run --capture NAME --in-capture benchmarks/suite/data/VARIANT/NAME \\
        --out-record benchmarks/results/suite/VARIANT/NAME.json

A copy of the project with the capture as data/capture (bench_demo.make_project), the
committed params.yaml with the variant's and the capture's ``params`` over it, then
`dvc repro` from nothing: frames, SfM, markers, masks, registration, fields, mesh,
texture, evaluate. No ground truth enters before the evaluate stage. The record
(benchmarks/suite/spec.py RECORD_KEYS, plus the stage times and the GT diagonal) is
written whether the run completed or not: a failure is ``completed: false`` with the
first ``error:`` line of its output; a capture that could not be rendered, its reason.
"""

from __future__ import annotations

import os
import sys
import tempfile
import time
from pathlib import Path

import yaml

from benchmarks.bench_demo import make_project, timed_repro
from benchmarks.stages._bench import skip_reason
from benchmarks.suite._stage import cli, log
from benchmarks.suite.score import first_error, score
from benchmarks.suite.spec import SuiteParams, empty_record, project_params, synth_settings
from pipeline.io.atomic import write_json


def run_capture(suite: SuiteParams, name: str, capture: Path) -> dict:
    """The capture's record: the project copy's `dvc repro`, timed, and its score."""
    conditions = suite.captures[name].conditions
    with tempfile.TemporaryDirectory(prefix=f"nm_suite_{name}_") as tmp:
        keep = os.environ.get("NM_SUITE_KEEP")  # a folder: keep the copy there (diagnosis)
        root = Path(keep) / name if keep else Path(tmp) / "project"
        make_project(root, "default", capture)
        params = yaml.safe_load((root / "params.yaml").read_text())  # its videos: the capture's
        params = {**project_params(suite, name), "videos": params["videos"]}
        (root / "params.yaml").write_text(yaml.safe_dump(params, sort_keys=False))
        for var in ("DVC_ROOT", "DVC_STAGE"):  # this stage's, not the copy's
            os.environ.pop(var, None)
        stage_s, wall_s, rc, tail = timed_repro(root)
        if rc != 0:
            log("\n".join(tail))
            rec = empty_record(name, conditions, first_error(tail, rc))
        else:
            rec = score(root, capture, name, conditions)
    return rec | {"wall_s": round(wall_s, 1), "stage_s": stage_s}


def main(suite: SuiteParams, name: str, inputs: dict[str, Path], outputs: dict[str, Path]) -> None:
    t0 = time.perf_counter()
    reason = skip_reason(inputs["capture"])
    if reason:
        rec = empty_record(name, suite.captures[name].conditions, reason) | {"skipped": True}
    else:
        rec = run_capture(suite, name, Path(inputs["capture"]))
    settings = synth_settings(suite, name)
    rec |= {"variant": suite.variant, "size_px": [settings["width_px"], settings["height_px"]]}
    write_json(outputs["record"], rec)
    state = "completed" if rec["completed"] else f"not completed: {rec['error']}"
    log(f"run[{name}]: {state} ({time.perf_counter() - t0:.0f} s)")


if __name__ == "__main__":
    sys.exit(cli("run", __doc__, ["capture"], ["record"], main))
