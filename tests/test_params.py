"""params.yaml validation: typos and wrong types name the key; stages read their sections."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import pytest
import yaml

from pipeline.errors import ParamsError
from pipeline.params import SECTIONS, load_params, parse_params, validate_project

REPO = Path(__file__).resolve().parents[1]


def test_repo_params_valid():
    p = load_params(REPO / "params.yaml", *SECTIONS)
    assert set(p["videos"]) == {"upright", "flipped"}
    assert p["marker"].board.inner_corners == (11, 8)


@pytest.mark.parametrize(
    ("raw", "needle"),
    [
        ({"frames": {"fsp": 3}}, "unknown key 'frames.fsp'"),
        ({"framez": {}}, "unknown section(s) 'framez'"),
        ({"marker": {"board": {"sqare_m": 0.01}}}, "unknown key 'marker.board.sqare_m'"),
        ({"frames": {"fps": "fast"}}, "'frames.fps'"),
        ({"sfm": {"mapper": "magic"}}, "'sfm.mapper'"),
    ],
)
def test_typos_name_the_key(raw, needle):
    with pytest.raises(ParamsError) as info:
        parse_params(raw, "frames", "sfm", "marker")
    assert needle in str(info.value)


def test_unknown_key_lists_allowed():
    with pytest.raises(ParamsError, match="allowed here: fps, max_frames"):
        parse_params({"frames": {"fsp": 3}}, "frames")


@pytest.mark.parametrize("vid", ["has space", "dot.name", "ü"])
def test_video_ids_validated(vid):
    with pytest.raises(ParamsError, match=r"A-Za-z0-9_-"):
        parse_params({"videos": {vid: {"path": "x.mp4"}}}, "videos")


def test_a_bare_off_in_yaml_is_the_off_choice():
    raw = yaml.safe_load("register:\n  feature_refine: off\n")  # YAML 1.1: false
    assert raw["register"]["feature_refine"] is False
    assert parse_params(raw, "register")["register"].feature_refine == "off"
    with pytest.raises(ParamsError, match="register.feature_refine"):
        parse_params({"register": {"feature_refine": True}}, "register")


def test_a_stage_validates_the_whole_file_first(tmp_path):
    # a broken sfm section stops the frames stage too, which reads only its own
    raw = yaml.safe_load((REPO / "params.yaml").read_text())
    raw["frames"]["fps"] = 2
    raw["sfm"]["matcher"] = "nope"
    path = tmp_path / "params.yaml"
    path.write_text(yaml.safe_dump(raw))
    assert parse_params(raw, "frames")["frames"].fps == 2  # a section alone still parses
    with pytest.raises(ParamsError, match="'sfm.matcher'"):
        load_params(path, "frames")
    del raw["videos"]
    path.write_text(yaml.safe_dump(raw))
    with pytest.raises(ParamsError, match="no `videos` section"):
        load_params(path, "frames")


def test_every_input_path_must_exist(tmp_path):
    raw = yaml.safe_load((REPO / "params.yaml").read_text())
    assert validate_project(raw, root=REPO).videos["upright"].path
    raw["videos"]["flipped"]["cameras"] = "cams/transforms.json"
    (tmp_path / "cams").mkdir()
    with pytest.raises(ParamsError) as info:
        validate_project(raw, root=tmp_path)
    msg = str(info.value)
    assert "videos.upright.path: data/capture/upright.mp4" in msg  # every missing one, at once
    assert "videos.flipped.cameras: cams/transforms.json" in msg
    (tmp_path / "cams" / "transforms.json").write_text("{}")
    with pytest.raises(ParamsError) as info:
        validate_project(raw, root=tmp_path)
    assert "cameras" not in str(info.value)


def test_cli_typo_exits_nonzero_naming_key(tmp_path):
    raw = yaml.safe_load((REPO / "params.yaml").read_text())
    raw["frames"]["max_frame"] = 3
    params = tmp_path / "params.yaml"
    params.write_text(yaml.safe_dump(raw))
    out = tmp_path / "out"
    proc = subprocess.run(
        [sys.executable, "-m", "stages.frames", "--params", str(params), "--video", "upright",
         "--in-video", str(REPO / "data/capture/upright.mp4"), "--out-frames", str(out),
         "--out-metrics", str(tmp_path / "m.json")],
        cwd=REPO, capture_output=True, text=True,
    )  # fmt: skip
    assert proc.returncode == 2
    assert "frames.max_frame" in proc.stderr and "stage=frames" in proc.stderr
    assert not out.exists()
