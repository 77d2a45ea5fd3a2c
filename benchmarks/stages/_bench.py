"""What the benchmark stages share: the shared-data lookup, the skip marker, the CLI.

An object whose mesh is absent (no ../shared/data) is not an error: its capture stage
writes ``skipped.json`` with the reason into its output folder instead, every later
stage passes that marker on, and the table names the object as skipped.
"""

from __future__ import annotations

import argparse
import os
from collections.abc import Callable
from pathlib import Path

from benchmarks.bench_params import BenchParams, load_bench_params
from pipeline.io.atomic import read_json, write_json
from stages._common import run_stage

REPO = Path(__file__).resolve().parents[2]
SKIP_FILE = "skipped.json"
VIDEOS = ("upright", "flipped")  # upright is the reference (output) frame
LIGHT = {"locate"}  # stages that never import torch (fast on every repro)


def shared_data() -> Path | None:
    """$NM_SHARED_DATA, else ../shared/data beside the repository (as tests/_shared.py)."""
    env = os.environ.get("NM_SHARED_DATA")
    for cand in ([Path(env)] if env else []) + [REPO.parent / "shared" / "data"]:
        if cand.is_dir():
            return cand
    return None


def skip_reason(folder: Path) -> str | None:
    """The reason an upstream stage skipped this object, or None."""
    path = Path(folder) / SKIP_FILE
    return str(read_json(path)["reason"]) if path.is_file() else None


def write_skip(out: Path, reason: str, *, as_file: bool = False) -> None:
    """The skip marker as ``out/skipped.json`` (a folder output) or as the file ``out``."""
    out = Path(out)
    write_json(out if as_file else out / SKIP_FILE, {"skipped": True, "reason": reason})


def fan_in_inputs(capture: Path) -> dict[str, Path]:
    """The fan-in stages' inputs in a capture folder (benchmarks/stages/capture.py layout)."""
    capture = Path(capture)
    return {k: capture / k for k in ("frames", "sfm", "markers", "masks")} | {
        "register": capture / "register.json", "scale": capture / "scale.json"}  # fmt: skip


def parser(doc: str, inputs: list[str], outputs: list[str]) -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(description=doc.splitlines()[0])
    p.add_argument("--params", type=Path, default=Path("benchmarks/params.yaml"))
    p.add_argument("--object", required=True, help="object key in params objects")
    p.add_argument("--method", default=None, help="method (per-method stages)")
    for name in inputs:
        p.add_argument(f"--in-{name}", dest=f"in_{name}", type=Path, required=True)
    for name in outputs:
        p.add_argument(f"--out-{name}", dest=f"out_{name}", type=Path, required=True)
    return p


def cli(stage: str, doc: str, inputs: list[str], outputs: list[str], main: Callable,
        argv: list[str] | None = None) -> int:  # fmt: skip
    """Parse the stage's arguments, pin the CPU threads, run ``main(params, ins, outs)``."""
    args = parser(doc, inputs, outputs).parse_args(argv)
    ins = {k: getattr(args, f"in_{k}") for k in inputs}
    outs = {k: getattr(args, f"out_{k}") for k in outputs}

    def go() -> None:
        params: BenchParams = load_bench_params(args.params)
        if stage not in LIGHT:  # pin the threads of every torch user (reproducible sums)
            import torch

            torch.set_num_threads(params.settings.torch_threads)
        main({"bench": params, "object": args.object, "method": args.method}, ins, outs)

    return run_stage(f"bench {stage}", args.object, go)
