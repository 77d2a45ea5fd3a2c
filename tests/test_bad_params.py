"""Bad params, odd ids, paths with spaces and interrupted stages, as a user meets them:
`dvc repro` on a copy of the demo project must stop at the first stage that runs, with one
line naming the stage, the video and what to fix, and leave none of that stage's output."""

from __future__ import annotations

import shutil
import signal
import subprocess
import sys
from collections.abc import Callable
from pathlib import Path

import pytest
import yaml

from tests._dvc_project import dvc, make_project, ran_stages

REPO = Path(__file__).resolve().parents[1]


def project_with(tmp_path: Path, edit: Callable[[Path, dict], None]) -> Path:
    root = make_project(tmp_path / "project")
    params = yaml.safe_load((root / "params.yaml").read_text())
    edit(root, params)
    (root / "params.yaml").write_text(yaml.safe_dump(params, sort_keys=False))
    return root


def error_lines(proc: subprocess.CompletedProcess) -> list[str]:
    return [ln for ln in (proc.stdout + proc.stderr).splitlines() if ln.startswith("error:")]


def outputs_left(root: Path) -> list[Path]:
    """Everything a stage wrote under data/ (the capture is input)."""
    return [p for p in (root / "data").iterdir() if p.name != "capture"]


def check_params(root: Path) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "pipeline.cli", "check-params"], cwd=root,
                          capture_output=True, text=True)  # fmt: skip


def assert_fails_first(root: Path, *needles: str) -> str:
    """`dvc repro` fails in the first stage it runs, one error line holding ``needles``, no
    output left; `neuralmeshing check-params` rejects the same file with the same words."""
    proc = dvc(root, "repro", check=False)
    assert proc.returncode != 0
    ran = ran_stages(proc)
    (stage,) = ran  # the first stage to run is a video's frames
    assert stage.startswith("frames@"), ran
    (line,) = error_lines(proc)
    assert f"stage=frames, video={stage.split('@')[1]}" in line
    for needle in needles:
        assert needle in line, line
    assert outputs_left(root) == []
    checked = check_params(root)
    assert checked.returncode == 2 and all(n in checked.stderr for n in needles), checked.stderr
    return line


def test_typo_in_a_late_section_fails_the_first_stage(tmp_path):
    root = project_with(tmp_path, lambda _, p: p["field"].update(presett="quick"))
    line = assert_fails_first(root, "unknown key 'field.presett'", "did you mean 'preset'")
    assert "allowed here:" in line


def test_bad_value_of_the_last_sections_fails_the_first_stage(tmp_path):
    root = project_with(tmp_path, lambda _, p: p["mesh"].update(resolution="abc"))
    assert_fails_first(root, "'mesh.resolution'", "valid integer", "'abc'")


def test_missing_path_of_the_second_video_fails_the_first_video_branch(tmp_path):
    def edit(_, p):
        p["videos"]["flipped"]["path"] = "data/capture/flipped_take2.mp4"

    root = project_with(tmp_path, edit)
    assert_fails_first(root, "videos.flipped.path: data/capture/flipped_take2.mp4",
                       "not found", "fix the path")  # fmt: skip


def test_missing_known_cameras_file_is_named(tmp_path):
    root = project_with(tmp_path, lambda _, p: p["videos"]["upright"].update(cameras="cams.npz"))
    assert_fails_first(root, "videos.upright.cameras: cams.npz", "not found")


@pytest.mark.parametrize("vid", ["up right", "up/right"])
def test_odd_video_ids_are_rejected_with_the_pattern(tmp_path, vid):
    def edit(_, p):
        p["videos"] = {vid: p["videos"]["upright"], "flipped": p["videos"]["flipped"]}

    root = project_with(tmp_path, edit)
    line = assert_fails_first(root, f"video id {vid!r}", "[A-Za-z0-9_-]+", "rename it")
    assert "unrecognized arguments" not in line
    assert not (root / "data" / "frames" / "up").exists()


def test_video_path_with_spaces_runs(tmp_path):
    def edit(root, p):
        shutil.move(root / "data/capture/upright.mp4", root / "data/capture/my video.mp4")
        p["videos"]["upright"]["path"] = "data/capture/my video.mp4"

    root = project_with(tmp_path, edit)
    assert check_params(root).returncode == 0
    proc = dvc(root, "repro", "frames@upright")
    assert ran_stages(proc) == {"frames@upright"}
    manifest = yaml.safe_load((root / "data/frames/upright/manifest.json").read_text())
    assert manifest["source"] == "data/capture/my video.mp4"
    assert sum(f["kept"] for f in manifest["frames"]) >= 8


def test_check_params_accepts_the_demo():
    proc = check_params(REPO)
    assert proc.returncode == 0 and "ok (2 video(s): upright, flipped)" in proc.stdout


WAIT_THEN_SLEEP = """
import sys, time
import pycolmap  # installs glog's signal handler, which dumps a C++ stack on SIGTERM
from pipeline.io.atomic import atomic_dir
from stages._common import run_stage

def work():
    with atomic_dir(sys.argv[1]) as tmp:
        (tmp / "half.txt").write_text("partial")
        print("working", file=sys.stderr, flush=True)
        time.sleep(60)

sys.exit(run_stage("sfm", "upright", work))
"""


@pytest.mark.parametrize("sig", [signal.SIGTERM, signal.SIGINT])
def test_a_signal_ends_a_stage_with_one_line(tmp_path, sig):
    out = tmp_path / "out"
    proc = subprocess.Popen([sys.executable, "-c", WAIT_THEN_SLEEP, str(out)], cwd=REPO,
                            stderr=subprocess.PIPE, text=True)  # fmt: skip
    assert proc.stderr.readline().strip() == "working"
    proc.send_signal(sig)
    proc.wait(timeout=30)  # the 60 s sleep is interrupted, not waited out
    err = proc.stderr.read()
    assert proc.returncode == 128 + sig
    assert err.strip().splitlines() == [f"error: [stage=sfm, video=upright] interrupted: "
                                        f"{sig.name} (rerun dvc repro to resume)"]  # fmt: skip
    assert "stack trace" not in err
    assert not out.exists() and list(tmp_path.iterdir()) == []


def test_a_stage_run_in_process_leaves_the_callers_signal_handlers():
    from stages._common import run_stage

    before = signal.getsignal(signal.SIGTERM), signal.getsignal(signal.SIGINT)
    seen = []
    assert run_stage("frames", "v", lambda: seen.append(signal.getsignal(signal.SIGTERM))) == 0
    assert seen[0] not in before  # the stage's own handler while it ran
    assert (signal.getsignal(signal.SIGTERM), signal.getsignal(signal.SIGINT)) == before
