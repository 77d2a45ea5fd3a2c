"""The Table I benchmark project (benchmarks/dvc.yaml): the table writer on known numbers,
the params models, the DVC graph against the code, and (slow) a tiny `dvc repro`."""

from __future__ import annotations

import ast
import os
import re
import shutil
import subprocess
import sys
from pathlib import Path
from types import SimpleNamespace

import pytest
import yaml

from benchmarks import table_layout as layout
from benchmarks.bench_params import BenchParams, load_bench_params
from pipeline.errors import ParamsError
from tests._shared import REPO
from tests.test_dvc_graph import project_files as _project_files
from tests.test_dvc_graph import unused_code_deps

BENCH = REPO / "benchmarks"
DVC_STAGES = yaml.safe_load((BENCH / "dvc.yaml").read_text())["stages"]
DIGITS = {"mae": 3, "rmse": 3, "psnr": 2, "chamfer_mm": 2, "completeness_pct": 1}


def result(mae, rmse, psnr, chamfer_mm=1.0, within=0.5):
    e = {"mae": mae, "rmse": rmse, "psnr": psnr}
    return {
        "masked": e,
        "frame": {k: v / 2 for k, v in e.items()},
        "geometry": {"surface": {"chamfer_mm": chamfer_mm, "completeness_within": within}},
    }


SKIP = {"skipped": True, "reason": "third-party data absent"}
RESULTS = {
    "sdf_opposite_normal": {"a": result(0.1, 0.2, 17.0, 0.5, 0.9),
                            "b": result(0.2, 0.3, 14.0, 1.5, 0.7), "c": SKIP},
    "density": {"a": result(0.3, 0.4, 10.0, 3.0, 0.2), "b": result(0.1, 0.2, 13.0, 2.0, 0.4),
                "c": SKIP},
}  # fmt: skip
OBJECTS = {"a": "Can", "b": "Box_1", "c": "Milk"}


def test_table_rows_columns_and_means_are_the_known_ones():
    t = layout.build(RESULTS, OBJECTS, ["density", "sdf_opposite_normal"])
    assert t.objects == ["a", "b"] and t.skipped == {"c": "third-party data absent"}
    assert list(t.rows) == ["density", "sdf_opposite_normal"]  # the given order
    assert t.means["density"]["psnr"] == pytest.approx(11.5)  # mean of PSNRs, not pooled
    assert t.means["sdf_opposite_normal"]["chamfer_mm"] == pytest.approx(1.0)
    assert t.means["sdf_opposite_normal"]["completeness_pct"] == pytest.approx(80.0)
    md = layout.markdown(t, DIGITS)
    assert md.splitlines()[0] == (
        "| Method | Can MAE | Can RMSE | Can PSNR | Box_1 MAE | Box_1 RMSE | Box_1 PSNR | "
        "Mean MAE | Mean RMSE | Mean PSNR | Chamfer mm | Compl. % |"
    )
    assert md.splitlines()[2] == (
        "| Density field (NeRF-style), vertex colours | 0.300 | 0.400 | 10.00 | 0.100 | 0.200 "
        "| 13.00 | 0.200 | 0.300 | 11.50 | 2.50 | 30.0 |"
    )
    assert md.splitlines()[3].endswith("| 0.150 | 0.250 | 15.50 | 1.00 | 80.0 |")
    frame = layout.build(RESULTS, OBJECTS, ["density"], "frame")
    assert frame.means["density"]["psnr"] == pytest.approx(5.75)


def test_latex_has_the_paper_layout():
    t = layout.build(RESULTS, OBJECTS, ["sdf_opposite_normal"])
    tex = layout.latex(t, DIGITS, "GT cameras & 2 mm, 100 %")
    lines = tex.splitlines()
    assert r"\caption{GT cameras \& 2 mm, 100 \%}" in lines
    assert r"\begin{tabular}{ l" + "c" * 11 + " }" in lines
    assert (
        r"Method & \multicolumn{3}{c}{Can} & \multicolumn{3}{c}{Box\_1} & "
        r"\multicolumn{3}{c}{Mean} & \multicolumn{2}{c}{Geometry (mean)} \\"
    ) in lines
    row = r"SDF, opposite-normal colours (NeuralMeshing) & 0.100 & 0.200 & 17.00 & 0.200 & "
    assert row + r"0.300 & 14.00 & 0.150 & 0.250 & 15.50 & 1.00 & 80.0 \\" in lines


def test_a_missing_result_gives_no_mean():
    results = {"density": {"a": result(0.3, 0.4, 10.0), "b": None, "c": SKIP}}
    t = layout.build(results, OBJECTS, ["density"])
    assert t.objects == ["a", "b"] and t.means["density"]["psnr"] is None
    assert "| n/a | n/a | n/a |" in layout.markdown(t, DIGITS)


def test_document_is_deterministic_and_lists_skips():
    t = layout.build(RESULTS, OBJECTS, ["density"])
    doc = layout.document(t, t, DIGITS, "cap", [("variant", "quick")])
    assert doc == layout.document(t, t, DIGITS, "cap", [("variant", "quick")])
    assert "- Milk (`c`): third-party data absent" in doc and "- variant: quick" in doc


def test_committed_params_validate_and_bad_ones_fail(tmp_path):
    p = load_bench_params(BENCH / "params.yaml")
    assert p.variant == "quick" and {"quick", "full"} <= set(p.variants)
    assert len(p.objects) >= 5 and p.methods[0] == "density"
    raw = yaml.safe_load((BENCH / "params.yaml").read_text())
    no_threads = {k: v for k, v in raw["variants"]["quick"].items() if k != "torch_threads"}
    for bad in ({"variant": "nope"}, {"sdf_methods": ["sdf_fixed_dir"]}, {"typo": 1},
                {"variants": {"quick": no_threads}}):  # fmt: skip
        (tmp_path / "p.yaml").write_text(yaml.safe_dump({**raw, **bad}))
        with pytest.raises(ParamsError):
            load_bench_params(tmp_path / "p.yaml")
    with pytest.raises(ValueError):
        bad = {**raw["variants"]["quick"], "field": {"stepz": 1}}
        BenchParams.model_validate({**raw, "variants": {"quick": bad}})


# ---- the DVC graph against the code (tests/test_dvc_graph.py's resolver, with the
# `benchmarks` package) ----


# the deps that name the project's code
CODE_PREFIXES = ("pipeline/", "stages/", "benchmarks/stages", "benchmarks/b", "benchmarks/table_")


def project_files(module: str) -> set[Path]:
    return _project_files(module, ("pipeline", "stages", "benchmarks"))


def _names(path: Path) -> SimpleNamespace:
    """The module's top-level literal INPUTS and OUTPUTS."""
    found = {}
    for node in ast.parse(path.read_text()).body:
        target = getattr(node, "target", None) or (getattr(node, "targets", None) or [None])[0]
        if isinstance(target, ast.Name) and target.id in ("INPUTS", "OUTPUTS"):
            found[target.id] = ast.literal_eval(node.value)
    return SimpleNamespace(**found)


def _body(name: str) -> dict:
    return DVC_STAGES[name].get("do", DVC_STAGES[name])


@pytest.mark.parametrize("name", sorted(DVC_STAGES))
def test_bench_stage_command_matches_entry_point(name):
    body = _body(name)
    module = _names(BENCH / "stages" / f"{name}.py")  # parsed, not imported: cheap
    assert body["wdir"] == ".." and f"python -m benchmarks.stages.{name} " in body["cmd"]
    assert set(re.findall(r"--in-(\w+)", body["cmd"])) == set(module.INPUTS)
    assert set(re.findall(r"--out-(\w+)", body["cmd"])) == set(module.OUTPUTS)


@pytest.mark.parametrize("name", sorted(DVC_STAGES))
def test_bench_stage_deps_cover_the_code_it_imports(name):
    deps = [d for d in _body(name)["deps"] if d.startswith(CODE_PREFIXES)]
    for dep in deps:
        assert (REPO / dep).exists(), f"{name}: dep {dep} does not exist"
    covered = [REPO / d for d in deps]
    missing = sorted(
        str(p.relative_to(REPO)) for p in project_files(f"benchmarks.stages.{name}")
        if not any(p == c or c in p.parents for c in covered)
        and p.name != "__init__.py"  # package files of benchmarks/ hold only a docstring
    )  # fmt: skip
    assert not missing, f"benchmarks/dvc.yaml stage {name} lacks deps: {missing}"


@pytest.mark.parametrize("name", sorted(DVC_STAGES))
def test_bench_stage_code_deps_are_all_imported(name):
    """A code dep the stage never imports reruns it, and the stages after it, for nothing
    when that file changes (tests/test_dvc_graph.py checks the same of the main graph)."""
    files = project_files(f"benchmarks.stages.{name}")
    unused = unused_code_deps(_body(name)["deps"], CODE_PREFIXES, files)
    assert not unused, f"benchmarks/dvc.yaml stage {name} depends on unimported code: {unused}"


# ---- end to end ----

TINY = {"capture": {"width_px": 160, "height_px": 120, "fps": 2.0, "duration_s": 5.0,
                    "supersample": 1},
        # 400 steps: fewer leave the density baseline without a surface (150 did)
        "field": {"preset": "quick", "steps": 400, "device": "cpu", "warm_start": False},
        "mesh": {"resolution": 48, "device": "cpu"}, "decimate": {"target_faces": 1000},
        "texture": {"size": 128, "method": "frames", "eval_views": 0, "device": "cpu"},
        "eval": {"frames": 6, "seed": 0, "ground_truth": None, "gt_samples": 2000},
        "torch_threads": 1}  # fmt: skip


def test_train_sdf_gives_the_joint_field_stage_every_output(tmp_path):
    # the joint_field stage gained an output (its refined registration) and the bench
    # stage, run only by the slow test below, failed with a KeyError
    from benchmarks.stages.train_sdf import joint_outputs
    from stages import joint_field

    outs = joint_outputs(tmp_path)
    assert set(outs) == set(joint_field.OUTPUTS)
    assert all(tmp_path in Path(v).parents for v in outs.values())


@pytest.mark.slow
def test_dvc_repro_of_a_tiny_variant_writes_the_table(tmp_path):
    dvc = Path(sys.executable).with_name("dvc")
    repo = tmp_path / "repo"
    shutil.copytree(
        REPO,
        repo,
        ignore=shutil.ignore_patterns(
            ".venv", ".git", ".dvc", "data", "__pycache__", "*.egg-info", ".pytest_cache"
        ),
    )
    raw = yaml.safe_load((BENCH / "params.yaml").read_text())
    methods = [
        m for m in raw["methods"] if m != "density" or (REPO / "pipeline/field/density.py").exists()
    ]
    raw |= {
        "variant": "tiny",
        "variants": {**raw["variants"], "tiny": TINY},
        "objects": {
            "procedural_box": raw["objects"]["procedural_box"],
            "absent": {"label": "Absent", "source": "meshes/none/x.obj"},
        },
        "methods": methods,
        "sdf_methods": [m for m in methods if m.startswith("sdf_")],
    }
    (repo / "benchmarks" / "params.yaml").write_text(yaml.safe_dump(raw, sort_keys=False))
    env = {
        **os.environ,
        "PATH": f"{dvc.parent}{os.pathsep}{os.environ['PATH']}",
        "NM_SHARED_DATA": str(tmp_path / "no_shared"),
        "OMP_NUM_THREADS": "1",
    }
    (tmp_path / "no_shared").mkdir()
    for cmd in (["git", "init", "-q"], [str(dvc), "init", "-q"]):
        subprocess.run(cmd, cwd=repo, check=True, env=env)
    run = subprocess.run(
        [str(dvc), "repro"], cwd=repo / "benchmarks", env=env, capture_output=True, text=True
    )
    assert run.returncode == 0, run.stdout[-3000:] + run.stderr[-3000:]
    md = (repo / "benchmarks" / "table.md").read_text()
    for m in methods:
        assert f"| {layout.METHOD_NAMES[m]} |" in md
    assert "- Absent (`absent`): mesh meshes/none/x.obj not in" in md
    tex = (repo / "benchmarks" / "table.tex").read_text()
    assert r"\multicolumn{3}{c}{Box (procedural)}" in tex
