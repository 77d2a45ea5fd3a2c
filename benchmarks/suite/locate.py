"""Suite stage `locate` (per capture, always run): is the capture's shared mesh there?

    python -m benchmarks.suite.locate --capture NAME \\
        --out-source benchmarks/suite/data/sources/NAME.json

The Table I benchmark's locate (benchmarks/stages/locate.py) on the capture's object: the
source, whether it is available (else the reason) and its files' SHA-256, so the capture
reruns when the shared data appears, vanishes or changes, and only then.
"""

from __future__ import annotations

import hashlib
import sys
from pathlib import Path

from benchmarks.stages._bench import shared_data
from benchmarks.stages.locate import describe
from benchmarks.suite._stage import cli, log
from benchmarks.suite.spec import SuiteParams, object_spec
from pipeline.io.atomic import write_json


def describe_real(path: str) -> dict:
    """A real capture's folder: present or not, and the SHA-256 of every file in it."""
    root = shared_data()
    folder = root / path if root is not None else None
    if folder is None or not folder.is_dir():
        why = "third-party data absent: set NM_SHARED_DATA or place it in ../shared/data"
        return {"source": path, "available": False,
                "reason": why if root is None else f"{path} not in {root}"}  # fmt: skip
    files = {str(p.relative_to(folder)): hashlib.sha256(p.read_bytes()).hexdigest()
             for p in sorted(folder.rglob("*")) if p.is_file()}  # fmt: skip
    return {"source": path, "available": True, "files": files}


def main(suite: SuiteParams, name: str, inputs: dict[str, Path], outputs: dict[str, Path]) -> None:
    real = suite.captures[name].real
    info = describe_real(real.path) if real else describe(object_spec(suite, name))
    write_json(outputs["source"], info)
    log(f"locate[{name}]: {info['source']} {'available' if info['available'] else info['reason']}")


if __name__ == "__main__":
    sys.exit(cli("locate", __doc__, [], ["source"], main))
