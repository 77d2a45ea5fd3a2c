"""A temporary copy of the project and the commands the DVC tests run in it: the copy
trains the fields with the `quick` preset (FIELD_OVERRIDES) and a smaller fan-in
(FAN_IN_OVERRIDES) to keep the default test run short; tests/conftest.py holds the
session fixtures (one `dvc repro` serves every test that reads the pipeline's outputs)."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import yaml

from benchmarks.bench_demo import copy_files, git_env

VIDEOS = ("upright", "flipped")
COPY = ["pyproject.toml", "dvc.yaml", "params.yaml", "pipeline", "stages", "data/capture",
        ".dvc/config", ".dvcignore", ".gitignore"]  # fmt: skip
FIELD_OVERRIDES = {"preset": "quick"}  # the per-video fields as params.yaml (1500 steps)
# the joint field at the per-video fields' quick settings (its default preset is ~10 min),
# a coarser mesh, a small texture: the test checks the plumbing and the geometry,
# benchmarks the rest
FAN_IN_OVERRIDES = {"joint_field": {"preset": "quick", "steps": 600},
                    "mesh": {"resolution": 160},
                    "texture": {"size": 512, "max_views": 8, "eval_views": 4},
                    "eval": {"frames": 8}}  # fmt: skip
N_EVAL = 8
PER_VIDEO = ("frames", "sfm", "marker", "mask", "field", "partial_mesh")
FAN_IN = ("scale", "register", "joint_field", "mesh", "decimate", "texture", "evaluate",
          "report")  # fmt: skip


def sh(cwd: Path, *cmd: str, check: bool = True) -> subprocess.CompletedProcess:
    proc = subprocess.run(cmd, cwd=cwd, env=git_env(), capture_output=True, text=True)
    if check and proc.returncode != 0:
        tail = f"{proc.stdout[-3000:]}\n{proc.stderr[-3000:]}"
        raise AssertionError(f"{' '.join(cmd)} failed:\n{tail}")
    return proc


def dvc(cwd: Path, *args: str, check: bool = True) -> subprocess.CompletedProcess:
    return sh(cwd, sys.executable, "-m", "dvc", *args, check=check)


def ran_stages(proc: subprocess.CompletedProcess) -> set[str]:
    out = proc.stdout + proc.stderr
    return {line.split("'")[1] for line in out.splitlines() if line.startswith("Running stage '")}


def make_project(root: Path) -> Path:
    """Copy the project's code, params and demo capture to ``root`` with the test
    overrides; commit it to a fresh git repository (DVC experiments need one)."""
    copy_files(root, COPY)
    params = yaml.safe_load((root / "params.yaml").read_text())
    params["field"].update(FIELD_OVERRIDES)
    for section, values in FAN_IN_OVERRIDES.items():
        params[section].update(values)
    (root / "params.yaml").write_text(yaml.safe_dump(params, sort_keys=False))
    sh(root, "git", "init", "-q")
    sh(root, "git", "add", "-A")
    sh(root, "git", "commit", "-qm", "copy")
    return root
