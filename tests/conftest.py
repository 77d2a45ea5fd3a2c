"""Session fixtures shared by several test files: one `dvc repro` of the embedded demo
capture in a temporary copy of the project (tests/_dvc_project.py)."""

from __future__ import annotations

import subprocess
from pathlib import Path

import pytest

from tests._dvc_project import VIDEOS, dvc, make_project, sh


@pytest.fixture(scope="session")
def project(tmp_path_factory) -> Path:
    return make_project(tmp_path_factory.mktemp("project"))


@pytest.fixture(scope="session")
def front_end_repro(project) -> subprocess.CompletedProcess:
    """`dvc repro` up to the masks (frames, sfm, marker, mask of every video): the mask
    tests (tests/test_mask_capture.py) read these; the full repro goes on from them."""
    return dvc(project, "repro", *(f"mask@{v}" for v in VIDEOS))


@pytest.fixture(scope="session")
def repro(project, front_end_repro) -> subprocess.CompletedProcess:
    proc = dvc(project, "repro")
    sh(project, "git", "add", "-A")  # dvc.lock and the .gitignore files DVC wrote
    sh(project, "git", "commit", "-qm", "repro")  # what a user commits; experiments need it
    return proc
