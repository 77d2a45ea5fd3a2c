"""What every stage entry point shares: argument parsing and error reporting."""

from __future__ import annotations

import argparse
import signal
import sys
import traceback
from collections.abc import Callable
from pathlib import Path

from pipeline.errors import NeuralMeshingError


def stage_parser(
    description: str, inputs: list[str], outputs: list[str]
) -> argparse.ArgumentParser:
    """``--params``, ``--video`` and one ``--in-NAME`` / ``--out-NAME`` path per input/output."""
    p = argparse.ArgumentParser(description=description)
    p.add_argument("--params", default="params.yaml", type=Path)
    p.add_argument("--video", default=None, help="video id (per-video stages)")
    for name in inputs:
        p.add_argument(f"--in-{name}", dest=f"in_{name}", type=Path, required=True)
    for name in outputs:
        p.add_argument(f"--out-{name}", dest=f"out_{name}", type=Path, required=True)
    return p


def split_paths(args: argparse.Namespace) -> tuple[dict[str, Path], dict[str, Path]]:
    ins = {k[3:]: v for k, v in vars(args).items() if k.startswith("in_")}
    outs = {k[4:]: v for k, v in vars(args).items() if k.startswith("out_")}
    return ins, outs


class Interrupted(BaseException):
    """SIGTERM / SIGINT, raised in the main thread so that atomic writes clean up."""

    def __init__(self, signum: int) -> None:
        super().__init__(signal.Signals(signum).name)
        self.signum = signum


def _raise_interrupted(signum: int, _frame) -> None:
    raise Interrupted(signum)


def install_signal_handlers() -> dict:
    """Python's handlers for SIGTERM and SIGINT: pycolmap's glog handler, installed when it is
    imported, would otherwise end the process with a C++ stack dump. Returns the old ones."""
    return {sig: signal.signal(sig, _raise_interrupted) for sig in (signal.SIGTERM, signal.SIGINT)}


def run_stage(stage: str, video: str | None, fn: Callable[[], None]) -> int:
    """Run ``fn``; turn failures into one clear line naming the stage and video.

    Exit codes: 0 ok, 2 a NeuralMeshingError (bad input, params, failed
    reconstruction), 1 an unexpected internal error (traceback printed),
    128 + the signal's number when interrupted (SIGINT, SIGTERM).
    """
    where = f"stage={stage}" + (f", video={video}" if video else "")
    previous = install_signal_handlers()
    try:
        fn()
    except NeuralMeshingError as err:
        err.with_context(stage=stage, video=video)
        print(f"error: {err}", file=sys.stderr)
        return 2
    except (Interrupted, KeyboardInterrupt) as err:
        signum = getattr(err, "signum", signal.SIGINT)
        name = signal.Signals(signum).name
        print(f"error: [{where}] interrupted: {name} (rerun dvc repro to resume)", file=sys.stderr)
        return 128 + int(signum)
    except Exception as err:  # noqa: BLE001 - report every crash the same way
        traceback.print_exc()
        print(f"error: [{where}] internal error: {type(err).__name__}: {err}", file=sys.stderr)
        return 1
    finally:
        for sig, handler in previous.items():  # a stage called in-process (tests) leaves none
            if handler is not None:  # None: a C library's handler, which Python cannot restore
                signal.signal(sig, handler)
    return 0
