"""benchmarks/params.yaml, validated (extra keys are errors): the Table I benchmark's objects,
methods and variants (``quick``: minutes on 2 CPU cores; ``full``: the real settings).

The pipeline's own section models are reused for what they configure (``field`` is a
``JointFieldParams``, ``eval`` an ``EvalParams``, ...), so a value means here what it means
in the main params.yaml. Every stage reads ``variant`` and ``variants.<variant>`` (plus its
object's entry), which dvc.yaml lists as the stage's params.
"""

from __future__ import annotations

from pathlib import Path
from typing import Literal

import yaml
from pydantic import Field, ValidationError, model_validator

from pipeline.errors import ParamsError
from pipeline.params import (
    DecimateParams,
    EvalParams,
    JointFieldParams,
    MeshParams,
    Section,
    SynthParams,
    TextureParams,
)

SDF_METHODS = ("sdf_fixed_dir", "sdf_opposite_normal", "sdf_frames_texture")
METHODS = ("density", *SDF_METHODS)
Method = Literal["density", "sdf_fixed_dir", "sdf_opposite_normal", "sdf_frames_texture"]


class ObjectSpec(Section):
    """One benchmark object: a procedural object or a mesh under the shared data folder."""

    label: str = Field(description="column heading in the table")
    source: str = Field(description="procedural:box|procedural:can, or a path under the "
                        "shared data folder ($NM_SHARED_DATA or ../shared/data)")  # fmt: skip
    scale: float = Field(1.0, gt=0, description="mesh units to metres (HOPE: 0.01)")
    up: Literal["+x", "-x", "+y", "-y", "+z", "-z"] = "+z"
    seed: int = 0


class CaptureSettings(Section):
    """The synthetic capture (pipeline/synth) of every object: upright + flipped."""

    width_px: int = Field(320, ge=32)
    height_px: int = Field(240, ge=32)
    fps: float = Field(4.0, gt=0)
    duration_s: float = Field(6.0, gt=0)
    supersample: int = Field(1, ge=1, le=4)
    video_codec: Literal["mp4v", "vp9", "ffv1"] = "mp4v"

    def synth(self, obj: ObjectSpec, source: str) -> SynthParams:
        return SynthParams(object=source, object_scale=obj.scale, object_up=obj.up,
                           placements=["upright", "flipped"], seed=obj.seed,
                           **self.model_dump())  # fmt: skip


class Variant(Section):
    """Every key required: benchmarks/dvc.yaml lists each as a stage param, which DVC needs
    in the file (a default here would be a missing param there)."""

    capture: CaptureSettings
    field: JointFieldParams = Field(description="the SDF and the density field (no warm start)")
    mesh: MeshParams = Field(description="marching cubes (every method); color is set per method")
    decimate: DecimateParams = Field(description="sdf_frames_texture only")
    texture: TextureParams = Field(description="sdf_frames_texture only")
    eval: EvalParams = Field(description="frames, seed, border, GT samples, within_m")
    torch_threads: int = Field(ge=1, description="CPU threads per stage (reproducible)")


class BenchParams(Section):
    variant: str
    variants: dict[str, Variant]
    objects: dict[str, ObjectSpec]
    methods: list[Method] = Field(min_length=1, description="table rows, in this order")
    sdf_methods: list[Method] = Field(description="the methods that use the shared SDF field")
    digits: dict[Literal["mae", "rmse", "psnr", "chamfer_mm", "completeness_pct"], int] = Field(
        description="decimals in the table (run-to-run float noise stays below them)"
    )

    @model_validator(mode="after")
    def _consistent(self) -> BenchParams:
        if self.variant not in self.variants:
            raise ValueError(f"variant {self.variant!r} is not one of {sorted(self.variants)}")
        if len(set(self.methods)) != len(self.methods):
            raise ValueError(f"methods {self.methods} repeat a method")
        want = [m for m in self.methods if m in SDF_METHODS]
        if list(self.sdf_methods) != want:
            raise ValueError(f"sdf_methods must be the sdf_* entries of methods, in order: {want}")
        return self

    @property
    def settings(self) -> Variant:
        return self.variants[self.variant]


def load_bench_params(path: str | Path) -> BenchParams:
    path = Path(path)
    try:
        raw = yaml.safe_load(path.read_text()) or {}
        return BenchParams.model_validate(raw)
    except FileNotFoundError:
        raise ParamsError(f"benchmark params {path} not found") from None
    except (yaml.YAMLError, ValidationError) as err:
        raise ParamsError(f"{path}: {err}") from None
