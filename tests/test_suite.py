"""The capture suite (benchmarks/suite): the capture list, the summary's medians and pass
rates on hand-made records (known answers), and its DVC graph against the code."""

from __future__ import annotations

import re

import pytest
import yaml

from benchmarks.suite import score, spec, summary
from pipeline.errors import ParamsError
from pipeline.params import SynthParams
from tests._shared import REPO
from tests.test_dvc_graph import project_files, unused_code_deps

SUITE = REPO / "benchmarks" / "suite"
DVC_STAGES = yaml.safe_load((SUITE / "dvc.yaml").read_text())["stages"]
T = spec.Targets()


def test_capture_list_is_valid():
    suite = spec.load_suite()
    assert len(suite.captures) >= 16 and suite.variant == "default"
    assert {"default", "small"} <= set(suite.variants)
    for name, cap in suite.captures.items():
        settings = spec.synth_settings(suite, name)
        unknown = set(settings) - set(SynthParams.model_fields)
        reason = spec.not_renderable(settings)
        assert not unknown or reason == ("not yet renderable: unknown synth key "
                                         + ", ".join(sorted(unknown))), name  # fmt: skip
        assert reason is None or reason.startswith("not yet renderable"), (name, reason)
        spec.project_params(suite, name)  # the pipeline params overrides validate
        assert "\n" not in cap.conditions and settings["seed"] == cap.seed


def test_repeated_capture_names_are_an_error(tmp_path):
    text = (SUITE / "params.yaml").read_text()
    (tmp_path / "p.yaml").write_text(text + "  box: {conditions: again, seed: 99}\n")
    with pytest.raises(ParamsError, match="repeated key"):
        spec.load_suite(tmp_path / "p.yaml")


def test_unknown_knob_is_not_yet_renderable_and_small_fits_the_frame():
    assert spec.not_renderable({"fog_density": 1.0}) == (
        "not yet renderable: unknown synth key fog_density"
    )
    assert spec.not_renderable({"fps": -1.0}).startswith("not yet renderable: synth.fps=-1.0")
    raw = yaml.safe_load((SUITE / "params.yaml").read_text())
    small = spec.SuiteParams.model_validate({**raw, "variant": "small"})
    fit = {n: (s["width_px"], s["height_px"]) for n in ("box", "portrait_rotated", "hd_720p")
           for s in [spec.synth_settings(small, n)]}  # fmt: skip
    assert fit == {"box": (320, 240), "portrait_rotated": (180, 320), "hd_720p": (320, 180)}


def record(name, chamfer, within, psnr, *, ext=(0.5, -0.5, 3.0), sigma=1.0, scale=0.001,
           board=1.0, diag=140.0, completed=True, **kw):  # fmt: skip
    base = spec.empty_record(name, f"cond {name}", None if completed else "boom")
    if not completed:
        return base | kw
    return (
        base
        | {
            "completed": True,
            "chamfer_mm": chamfer,
            "completeness_2mm": within,
            "extent_err_mm": list(ext),
            "extent_sigma_mm": [sigma] * 3,
            "scale_err_rel": scale,
            "registration_err_deg": 0.1,
            "masked_psnr_db": psnr,
            "wall_s": 100.0,
            "gt_diagonal_mm": diag,
            "board_frames_frac": board,
        }
        | kw
    )


def known_records():
    return [record("a", 0.3, 0.99, 22.0), record("b", 0.5, 0.95, 18.0, scale=0.01, board=0.1),
            record("c", 1.2, 0.85, 25.0, diag=200.0), record("d", 0, 0, 0, completed=False),
            spec.empty_record("e", "cond e", "not yet renderable: unknown synth key x")
            | {"skipped": True}]  # fmt: skip


def test_summary_medians_and_pass_rates_are_the_known_ones():
    s = summary.summarize(known_records(), T)
    assert (s["n_captures"], s["n_run"], s["n_completed"]) == (5, 4, 3)
    assert s["medians"]["chamfer_mm"] == 0.5 and s["medians"]["masked_psnr_db"] == 22.0
    assert s["medians"]["completeness_2mm"] == 0.95
    got = {c["check"]: (c["value"], c["pass"]) for c in summary.checks(known_records(), T)}
    assert got["complete"] == (0.75, False)
    # c: 1.2 mm > max(1 mm, 1 % of 200 mm = 2 mm)? no: within its bound
    assert got["chamfer each <= bound"] == (1.0, True)
    assert got["chamfer median (mm)"] == (0.5, True)
    assert got["completeness each"] == (pytest.approx(2 / 3), False)
    assert got["extent axes within 2 sigma"] == (pytest.approx(6 / 9), False)
    assert got["scale error each (board in view)"] == (1.0, True)  # b: board in 10 % only
    assert got["masked PSNR median (dB)"] == (22.0, True)
    assert got["extent sigma <= 1 % of the extent (box, 640 px)"][0] is None  # no GT extents


def test_sigma_check_and_real_photos_stand_apart():
    box = record("box", 0.2, 0.99, 22.0) | {"gt_extents_mm": [70.0, 50.0, 110.0],
                                            "box_like": True}  # fmt: skip
    thin = record("thin", 0.2, 0.99, 22.0) | {"gt_extents_mm": [90.0, 60.0, 5.0]}
    real = spec.empty_record("dtu", "real", None) | {"completed": True, "real": True,
                                                   "masked_psnr_db": 15.0}  # fmt: skip
    got = {c["check"]: (c["value"], c["pass"]) for c in summary.checks([box, thin, real], T)}
    # sigma 1 mm: within 1 % of the 110 mm height only; the thin box is not box-like
    assert got["extent sigma <= 1 % of the extent (box, 640 px)"] == (pytest.approx(1 / 3), False)
    assert got["real photos: held-out masked PSNR each"] == (0.0, False)  # 15 < 16.8 dB
    assert got["chamfer each <= bound"] == (1.0, True)  # the real row has no Chamfer to judge
    assert summary.summarize([box, real], T)["medians"]["masked_psnr_db"] == 22.0
    suite = spec.load_suite()
    assert spec.box_like(suite, "box") and spec.box_like(suite, "hard_light")
    assert not any(spec.box_like(suite, n) for n in ("can", "thin_flat", "hd_720p", "dtu37"))


def test_table_has_a_row_per_capture_with_reasons(tmp_path):
    recs = known_records()
    md = summary.markdown(recs, summary.summarize(recs, T), "small")
    rows = [ln for ln in md.splitlines() if re.match(r"\| [a-e] \|", ln)]
    assert [r.split(" | ")[0] for r in rows] == ["| a", "| b", "| c", "| d", "| e"]
    assert "skipped: not yet renderable: unknown synth key x" in rows[4]
    assert "no: boom" in rows[3] and "+0.50 ± 1.00" in rows[0]
    suite = spec.load_suite()
    loaded = summary.load_records(suite, tmp_path)  # no records: every capture not run
    assert len(loaded) == len(suite.captures) and all(r["error"] == "not run" for r in loaded)


def test_first_error_line_is_the_stage_message():
    tail = ["Running stage 'sfm@upright':", "error: [stage=sfm] too few frames", "ERROR: failed"]
    assert score.first_error(tail, 2) == "[stage=sfm] too few frames"
    assert score.first_error(["ERROR: x"], 255) == "x"
    assert score.first_error(["Killed"], 137) == "dvc repro exited with code 137"


# ---- the DVC graph against the code ----
CODE = ("pipeline/", "stages/", "benchmarks/")


def _body(name: str) -> dict:
    return DVC_STAGES[name].get("do", DVC_STAGES[name])


@pytest.mark.parametrize("name", sorted(DVC_STAGES))
def test_suite_stage_command_and_deps_match_the_code(name):
    body = _body(name)
    assert body["wdir"] == "../.." and f"python -m benchmarks.suite.{name} " in body["cmd"]
    deps = [d for d in body["deps"] if f"{d}/".startswith(CODE) and "$" not in d]  # code, not data
    assert all((REPO / d).exists() for d in deps), deps
    files = project_files(f"benchmarks.suite.{name}", ("pipeline", "stages", "benchmarks"))
    missing = sorted(str(p.relative_to(REPO)) for p in files if p.name != "__init__.py"
                     and not any(p == REPO / d or REPO / d in p.parents for d in deps))  # fmt: skip
    assert not missing, f"benchmarks/suite/dvc.yaml stage {name} lacks deps: {missing}"
    if name != "run":  # run's pipeline/ and stages/ deps are the project copy's `dvc repro`
        assert not unused_code_deps(body["deps"], CODE, files)


def test_code_version_is_dirty_for_code_not_for_the_suite_lock(tmp_path):
    import subprocess

    from benchmarks.bench_demo import git_env
    from benchmarks.suite.run import BOOKKEEPING, code_version

    def git(*args):
        subprocess.run(["git", *args], cwd=tmp_path, env=git_env(), check=True,
                       capture_output=True)  # fmt: skip

    lock, record = tmp_path / BOOKKEEPING[0], tmp_path / BOOKKEEPING[1] / "default" / "box.json"
    for path in (lock, record):
        path.parent.mkdir(parents=True)
        path.write_text("{}\n")
    (tmp_path / "code.py").write_text("x = 1\n")
    git("init", "-q")
    git("add", "-A")
    git("commit", "-qm", "first")
    rev = code_version(tmp_path)
    assert rev and not rev.endswith("-dirty")
    lock.write_text("stages: {run@box: {}}\n")  # a capture's stage finished
    record.unlink()  # DVC deletes the record it is about to rerun
    (tmp_path / "untracked.txt").write_text("")
    assert code_version(tmp_path) == rev
    (tmp_path / "code.py").write_text("x = 2\n")
    assert code_version(tmp_path) == f"{rev}-dirty"
