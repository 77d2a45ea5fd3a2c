"""Benchmark stage `train_sdf` (per object): the one SDF field the three sdf_* methods share.

    python -m benchmarks.stages.train_sdf --params benchmarks/params.yaml --object NAME \\
        --in-capture benchmarks/data/NAME/capture --out-sdf benchmarks/data/NAME/sdf

The pipeline's `joint_field` stage as is (stages/joint_field.py) on both placements with
the ground-truth registration, ``variants.<variant>.field`` settings, no warm start
(the hull of both videos is the start). Writes ``field/`` (read_field format),
``log.csv``, ``metrics.json`` and ``register.json``; checkpoints go to
benchmarks/data/work/NAME/sdf.
"""

from __future__ import annotations

import sys
from pathlib import Path

from benchmarks.stages._bench import cli, fan_in_inputs, skip_reason, write_skip
from pipeline.params import BoundsParams
from stages import joint_field as joint_stage

INPUTS = ["capture"]
OUTPUTS = ["sdf"]


def main(params: dict, inputs: dict[str, Path], outputs: dict[str, Path]) -> None:
    bench, name = params["bench"], params["object"]
    out = Path(outputs["sdf"])
    reason = skip_reason(inputs["capture"])
    if reason is not None:
        write_skip(out, reason)
        return
    work = Path(out).parent.parent / "work" / name / "sdf"  # outside DVC's outputs
    fields = work / "no_fields"  # no per-video fields: no warm start
    fields.mkdir(parents=True, exist_ok=True)
    ins = fan_in_inputs(inputs["capture"]) | {"fields": fields, "work": work}
    joint_stage.main({"joint_field": bench.settings.field, "bounds": BoundsParams()}, ins,
                     joint_outputs(out))  # fmt: skip


def joint_outputs(out: Path) -> dict[str, Path]:
    """Every output of the joint_field stage, inside ``out`` (its refined registration of
    the ground-truth one is informational here)."""
    return {"field": out / "field", "log": out / "log.csv", "metrics": out / "metrics.json",
            "register": out / "register.json"}  # fmt: skip


if __name__ == "__main__":
    sys.exit(cli("train_sdf", __doc__, INPUTS, OUTPUTS, main))
