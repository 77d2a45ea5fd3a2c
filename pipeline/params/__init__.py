"""params.yaml, validated: one pydantic model per section, unknown keys are errors.

Each stage loads only the sections it uses (``load_params(path, "frames", ...)``),
and dvc.yaml lists exactly those keys as the stage's params, so DVC reruns a
stage only when something it reads changed. The sections' models live in ``capture``
(frames, sfm, marker, mask, synth), ``field`` (field, bounds, partial_mesh, joint_field)
and ``fanin`` (scale, register, mesh, decimate, texture, eval); this module holds the
whole file's model and the loaders.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import yaml
from pydantic import BaseModel, ValidationError, field_validator

from pipeline.errors import ParamsError
from pipeline.params.base import VIDEO_ID, Section
from pipeline.params.capture import (
    BoardParams,
    FramesParams,
    MarkerParams,
    MaskBox,
    MaskParams,
    SfmParams,
    SynthParams,
    VideoParams,
)
from pipeline.params.fanin import (
    DecimateParams,
    EvalParams,
    MeshParams,
    PointPair,
    RegisterParams,
    ScaleParams,
    TextureParams,
)
from pipeline.params.field import (
    BoundsParams,
    FieldParams,
    JointFieldParams,
    PartialMeshParams,
)

__all__ = [
    "BoardParams", "BoundsParams", "DecimateParams", "EvalParams", "FieldParams",
    "FramesParams", "JointFieldParams", "MarkerParams", "MaskBox", "MaskParams",
    "MeshParams", "PartialMeshParams", "PipelineParams", "PointPair", "RegisterParams",
    "SECTIONS", "ScaleParams", "Section", "SfmParams", "SynthParams", "TextureParams",
    "VIDEO_ID", "VideoParams", "load_params", "parse_params",
]  # fmt: skip


class PipelineParams(Section):
    """The whole file. Stages validate only their own sections (see load_params)."""

    videos: dict[str, VideoParams]
    frames: FramesParams = FramesParams()
    sfm: SfmParams = SfmParams()
    marker: MarkerParams = MarkerParams()
    mask: MaskParams = MaskParams()
    field: FieldParams = FieldParams()
    bounds: BoundsParams = BoundsParams()
    partial_mesh: PartialMeshParams = PartialMeshParams()
    scale: ScaleParams = ScaleParams()
    register: RegisterParams = RegisterParams()
    joint_field: JointFieldParams = JointFieldParams()
    mesh: MeshParams = MeshParams()
    decimate: DecimateParams = DecimateParams()
    texture: TextureParams = TextureParams()
    eval: EvalParams = EvalParams()
    synth: SynthParams = SynthParams()

    @field_validator("videos")
    @classmethod
    def _video_ids(cls, videos: dict[str, VideoParams]) -> dict[str, VideoParams]:
        if not videos:
            raise ValueError("list at least one video")
        for vid in videos:
            if not VIDEO_ID.match(vid):
                raise ValueError(f"video id {vid!r} must match [A-Za-z0-9_-]+")
        return videos


SECTIONS: dict[str, Any] = {
    name: field.annotation for name, field in PipelineParams.model_fields.items()
}


def _allowed_at(loc: tuple) -> list[str]:
    """Field names allowed at the parent of a pydantic error location."""
    model: Any = PipelineParams
    for part in loc[:-1]:
        if isinstance(model, type) and issubclass(model, BaseModel):
            field = model.model_fields.get(str(part))
            model = field.annotation if field else None
        elif model is not None and getattr(model, "__origin__", None) is dict:
            model = model.__args__[1]
        else:
            return []
    if isinstance(model, type) and issubclass(model, BaseModel):
        return list(model.model_fields)
    return []


def _format(err: ValidationError, source: str) -> str:
    lines = []
    for e in err.errors():
        key = ".".join(str(p) for p in e["loc"])
        if e["type"] == "extra_forbidden":
            allowed = ", ".join(_allowed_at(e["loc"]))
            lines.append(f"{source}: unknown key '{key}' (allowed here: {allowed})")
        else:
            lines.append(f"{source}: '{key}': {e['msg']} (got {e.get('input')!r})")
    return "\n".join(lines)


def parse_params(raw: dict, *sections: str, source: str = "params.yaml") -> dict[str, Any]:
    """Validate the named sections of an already-loaded params dict."""
    if not isinstance(raw, dict):
        raise ParamsError(f"{source}: top level must be a mapping")
    unknown = sorted(set(raw) - set(SECTIONS))
    if unknown:
        raise ParamsError(
            f"{source}: unknown section(s) {', '.join(map(repr, unknown))} "
            f"(allowed: {', '.join(SECTIONS)})"
        )
    for s in sections:
        if s not in SECTIONS:
            raise ValueError(f"no params section {s!r}")
    subset = {s: raw[s] for s in sections if s in raw}
    if "videos" not in sections:
        subset["videos"] = {"_": {"path": "_"}}  # placeholder: videos not requested
    try:
        model = PipelineParams.model_validate(subset)
    except ValidationError as err:
        raise ParamsError(_format(err, source)) from None
    return {s: getattr(model, s) for s in sections}


def load_params(path: str | Path, *sections: str) -> dict[str, Any]:
    path = Path(path)
    try:
        raw = yaml.safe_load(path.read_text()) or {}
    except FileNotFoundError:
        raise ParamsError(f"params file {path} not found") from None
    except yaml.YAMLError as err:
        raise ParamsError(f"{path}: not valid YAML: {err}") from None
    return parse_params(raw, *sections, source=str(path))
