"""Suite stage `locate` (per capture, always run): is the capture's shared mesh there?

    python -m benchmarks.suite.locate --capture NAME \\
        --out-source benchmarks/suite/data/sources/NAME.json

The Table I benchmark's locate (benchmarks/stages/locate.py) on the capture's object: the
source, whether it is available (else the reason) and its files' SHA-256, so the capture
reruns when the shared data appears, vanishes or changes, and only then.
"""

from __future__ import annotations

import sys
from pathlib import Path

from benchmarks.stages.locate import describe
from benchmarks.suite._stage import cli, log
from benchmarks.suite.spec import SuiteParams, object_spec
from pipeline.io.atomic import write_json


def main(suite: SuiteParams, name: str, inputs: dict[str, Path], outputs: dict[str, Path]) -> None:
    info = describe(object_spec(suite, name))
    write_json(outputs["source"], info)
    log(f"locate[{name}]: {info['source']} {'available' if info['available'] else info['reason']}")


if __name__ == "__main__":
    sys.exit(cli("locate", __doc__, [], ["source"], main))
