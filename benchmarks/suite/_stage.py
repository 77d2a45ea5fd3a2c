"""What the suite's stages share: the command line (params file, capture, inputs, outputs)."""

from __future__ import annotations

import argparse
import sys
from collections.abc import Callable
from pathlib import Path

from benchmarks.suite.spec import PARAMS, load_suite
from stages._common import run_stage


def cli(stage: str, doc: str, inputs: list[str], outputs: list[str], main: Callable,
        argv: list[str] | None = None, per_capture: bool = True) -> int:  # fmt: skip
    """Parse ``--params [--capture] --in-X --out-Y``, run ``main(suite, name, ins, outs)``."""
    p = argparse.ArgumentParser(description=doc.splitlines()[0])
    p.add_argument("--params", type=Path, default=PARAMS)
    p.add_argument("--capture" if per_capture else "--variant", required=True)
    for kind, names in (("in", inputs), ("out", outputs)):
        for name in names:
            p.add_argument(f"--{kind}-{name}", dest=f"{kind}_{name}", type=Path, required=True)
    args = p.parse_args(argv)
    ins = {k: getattr(args, f"in_{k}") for k in inputs}
    outs = {k: getattr(args, f"out_{k}") for k in outputs}
    key = args.capture if per_capture else args.variant
    return run_stage(f"suite {stage}", key, lambda: main(load_suite(args.params), key, ins, outs))


def log(msg: str) -> None:
    print(msg, file=sys.stderr, flush=True)
