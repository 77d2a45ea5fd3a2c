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

import json
import os
import shutil
import subprocess
import sys
import tempfile
import time
from functools import partial
from pathlib import Path

import yaml

from benchmarks.bench_demo import COPY, copy_files, git_env, make_project, timed_repro
from benchmarks.stages._bench import skip_reason
from benchmarks.suite._stage import cli, log
from benchmarks.suite.real import INFO, video_params
from benchmarks.suite.score import first_error, score, score_real
from benchmarks.suite.spec import (
    REPO,
    RealSpec,
    SuiteParams,
    empty_record,
    project_params,
    synth_settings,
)
from pipeline.io.atomic import write_json


def run_capture(suite: SuiteParams, name: str, capture: Path) -> dict:
    """The capture's record: the project copy's `dvc repro`, timed, and its score."""
    conditions = suite.captures[name].conditions
    code = code_version()  # the checkout the copy below is made of
    with tempfile.TemporaryDirectory(prefix=f"nm_suite_{name}_") as tmp:
        keep = os.environ.get("NM_SUITE_KEEP")  # a folder: keep the copy there (diagnosis)
        root = Path(keep) / name if keep else Path(tmp) / "project"
        real = suite.captures[name].real
        if real:
            make_real_project(root, capture, project_params(suite, name), real)
        else:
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
        elif real:
            rec = score_real(root, capture, name, conditions)
        else:
            rec = score(root, capture, name, conditions)
    rec |= {"wall_s": round(wall_s, 1), "stage_s": stage_s, "code": code}
    return rec | ({"real": True} if real else {})


def make_real_project(root: Path, capture: Path, params: dict, spec: RealSpec) -> None:
    """A project copy whose one video is the real capture, committed (as make_project)."""
    copy_files(root, COPY)
    shutil.copytree(capture, root / "data" / "capture")
    params = {**params, "videos": video_params(spec, capture)}
    (root / "params.yaml").write_text(yaml.safe_dump(params, sort_keys=False))
    for cmd in (["git", "init", "-q"], ["git", "add", "-A"], ["git", "commit", "-qm", "copy"]):
        subprocess.run(cmd, cwd=root, env=git_env(), check=True, capture_output=True)


# the suite's own bookkeeping, not the code under test: DVC rewrites the lock and deletes
# a capture's record before its run
BOOKKEEPING = ("benchmarks/suite/dvc.lock", "benchmarks/results/suite")


def code_version(repo: Path = REPO) -> str | None:
    """The checkout the capture ran with (``git describe --always``, ``-dirty`` when a
    tracked file outside the suite's BOOKKEEPING differs), or None outside git."""
    run = partial(subprocess.run, cwd=repo, text=True, capture_output=True)
    rev = run(["git", "describe", "--always"]).stdout.strip()
    if not rev:
        return None
    changed = run(["git", "status", "--porcelain", "--untracked-files=no", "--", ".",
                   *[f":(exclude){p}" for p in BOOKKEEPING]]).stdout.strip()  # fmt: skip
    return f"{rev}-dirty" if changed else rev


def size_px(suite: SuiteParams, name: str, capture: Path) -> list[int] | None:
    """The capture's frame size as rendered (a real capture: its photos')."""
    if suite.captures[name].real:
        info = capture / INFO
        return json.loads(info.read_text())["size_px"] if info.is_file() else None
    settings = synth_settings(suite, name)
    return [settings["width_px"], settings["height_px"]]


def main(suite: SuiteParams, name: str, inputs: dict[str, Path], outputs: dict[str, Path]) -> None:
    t0 = time.perf_counter()
    reason = skip_reason(inputs["capture"])
    if reason:
        rec = empty_record(name, suite.captures[name].conditions, reason) | {"skipped": True}
    else:
        rec = run_capture(suite, name, Path(inputs["capture"]))
    rec |= {"variant": suite.variant, "size_px": size_px(suite, name, Path(inputs["capture"]))}
    write_json(outputs["record"], rec)
    state = "completed" if rec["completed"] else f"not completed: {rec['error']}"
    log(f"run[{name}]: {state} ({time.perf_counter() - t0:.0f} s)")


if __name__ == "__main__":
    sys.exit(cli("run", __doc__, ["capture"], ["record"], main))
