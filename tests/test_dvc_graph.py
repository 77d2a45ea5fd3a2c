"""dvc.yaml against the code: every stage's command names its module's inputs and outputs,
and its deps cover every project file the module imports (else editing that file would
not rerun the stage: a stale result that DVC calls up to date)."""

from __future__ import annotations

import ast
import importlib
import re
from pathlib import Path

import pytest
import yaml

from tests._shared import REPO

STAGES = yaml.safe_load((REPO / "dvc.yaml").read_text())["stages"]
# Plumbing that never changes a result: errors, atomic writes, argument parsing, and the
# params models (the values a stage reads are tracked through its `params:` keys).
# (a name ending in "/" is a package: all of its files)
PLUMBING = {"pipeline/errors.py", "pipeline/io/atomic.py", "pipeline/params/",
            "stages/_common.py"}  # fmt: skip


def _plumbing(path: Path) -> bool:
    rel = str(path.relative_to(REPO))
    return any(rel == p or (p.endswith("/") and rel.startswith(p)) for p in PLUMBING)


PACKAGES = ("pipeline", "stages")  # the project's code of the main dvc.yaml


def _module_file(name: str, roots: tuple[str, ...] = PACKAGES) -> Path | None:
    parts = name.split(".")
    if parts[0] not in roots:
        return None
    base = REPO.joinpath(*parts)
    if (base / "__init__.py").exists():
        return base / "__init__.py"
    return base.with_suffix(".py") if base.with_suffix(".py").exists() else None


def _imports(path: Path) -> set[str]:
    names: set[str] = set()
    for node in ast.walk(ast.parse(path.read_text())):
        if isinstance(node, ast.Import):
            names |= {a.name for a in node.names}
        elif isinstance(node, ast.ImportFrom) and node.module and node.level == 0:
            names.add(node.module)
            names |= {f"{node.module}.{a.name}" for a in node.names}  # submodules
    return names


def project_files(module: str, roots: tuple[str, ...] = PACKAGES) -> set[Path]:
    """The project's .py files (packages ``roots``) that ``module`` imports, transitively
    (itself included)."""
    todo, seen = [module], set()
    while todo:
        name = todo.pop()
        path = _module_file(name, roots)
        if path is None or path in seen:
            continue
        seen.add(path)
        parts = name.split(".")
        todo += [".".join(parts[:i]) for i in range(1, len(parts))]  # parent packages run too
        todo += sorted(_imports(path))
    return {p for p in seen if not _plumbing(p) and not _inert(p)}


def _inert(path: Path) -> bool:
    """A package file with only a docstring and constants runs no code worth a rerun."""
    body = ast.parse(path.read_text()).body
    return path.name == "__init__.py" and all(
        isinstance(n, (ast.Expr, ast.Assign)) and isinstance(n.value, ast.Constant) for n in body
    )


def _body(name: str) -> dict:
    stage = STAGES[name]
    return stage["do"] if "do" in stage else stage


@pytest.mark.parametrize("name", sorted(STAGES))
def test_stage_command_matches_entry_point(name):
    body = _body(name)
    module = importlib.import_module(f"stages.{name}")
    cmd = body["cmd"]
    assert f"python -m stages.{name} " in cmd
    assert set(re.findall(r"--in-(\w+)", cmd)) == set(module.INPUTS)
    assert set(re.findall(r"--out-(\w+)", cmd)) == set(module.OUTPUTS)


@pytest.mark.parametrize("name", sorted(STAGES))
def test_stage_deps_cover_the_code_it_imports(name):
    deps = [d for d in _body(name)["deps"] if d.startswith(("pipeline/", "stages/"))]
    for dep in deps:
        assert (REPO / dep).exists(), f"{name}: dep {dep} does not exist"
    covered = [REPO / d for d in deps]
    missing = sorted(
        str(p.relative_to(REPO)) for p in project_files(f"stages.{name}")
        if not any(p == c or c in p.parents for c in covered)
    )  # fmt: skip
    assert not missing, f"dvc.yaml stage {name} lacks deps: {missing}"


def unused_code_deps(deps: list[str], prefixes: tuple[str, ...], files: set[Path]) -> list[str]:
    """The deps under ``prefixes`` holding code (a .py file, or a folder with one) that none
    of ``files`` is or lies in. Data deps under pipeline/ (the report's viewer assets: no
    .py file) are not code."""
    return [
        d for d in deps
        if d.startswith(prefixes)
        and (d.endswith(".py") or any((REPO / d).rglob("*.py")))
        and not any(p == REPO / d or REPO / d in p.parents for p in files)
    ]  # fmt: skip


@pytest.mark.parametrize("name", sorted(STAGES))
def test_stage_code_deps_are_all_imported(name):
    """A code dep the stage never imports reruns it for nothing when that file changes
    (the synthetic renderer once rerun masks, fields and registration)."""
    files = project_files(f"stages.{name}")
    unused = unused_code_deps(_body(name)["deps"], ("pipeline/", "stages/"), files)
    assert not unused, f"dvc.yaml stage {name} depends on code it does not import: {unused}"
