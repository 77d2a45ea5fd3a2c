"""params.yaml, validated: one pydantic model per section, unknown keys are errors.

Every stage validates the whole file before it does any work (``load_params``: every
section, every video id, every input path), so a typo anywhere fails the first stage
that runs, in seconds; it then uses only the sections it asks for, and dvc.yaml lists
exactly those keys as the stage's params, so DVC reruns a stage only when something it
reads changed. The sections' models live in ``capture``
(frames, sfm, marker, mask, synth), ``field`` (field, bounds, partial_mesh, joint_field)
and ``fanin`` (scale, register, mesh, decimate, texture, eval); this module holds the
whole file's model and the loaders.
"""

from __future__ import annotations

import difflib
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
    "VIDEO_ID", "VideoParams", "load_params", "missing_inputs", "parse_params", "read_raw",
    "validate_project",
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
            if not VIDEO_ID.fullmatch(vid):
                raise ValueError(f"video id {vid!r} must match {VIDEO_ID.pattern} (letters, "
                                 "digits, _ and -; it names folders and DVC stages): rename it")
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
    """Every problem on one line: the stage's error is a single line."""
    lines = []
    for e in err.errors():
        key = ".".join(str(p) for p in e["loc"])
        if e["type"] == "extra_forbidden":
            names = _allowed_at(e["loc"])
            close = difflib.get_close_matches(str(e["loc"][-1]), names, n=1)
            hint = f"did you mean '{close[0]}'? " if close else ""
            lines.append(f"{source}: unknown key '{key}' ({hint}allowed here: {', '.join(names)})")
        elif isinstance(e.get("input"), dict):  # a whole section: its message says what
            lines.append(f"{source}: '{key}': {e['msg']}")
        else:
            lines.append(f"{source}: '{key}': {e['msg']} (got {e.get('input')!r})")
    return "; ".join(lines)


def parse_params(raw: dict, *sections: str, source: str = "params.yaml") -> dict[str, Any]:
    """Validate the named sections of an already-loaded params dict (and no others)."""
    model = _model_of(raw, sections, source)
    return {s: getattr(model, s) for s in sections}


def _model_of(raw: dict, sections: tuple[str, ...], source: str) -> PipelineParams:
    """The file's model with only ``sections`` validated (a placeholder for absent videos)."""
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
        return PipelineParams.model_validate(subset)
    except ValidationError as err:
        raise ParamsError(_format(err, source)) from None


# Inputs a video entry names: each must exist before any stage works on the capture.
INPUT_FIELDS = ("path", "cameras", "masks")


def missing_inputs(videos: dict[str, VideoParams], root: Path) -> list[str]:
    """``videos.<id>.<field>: <path>`` for every named input that does not exist under ``root``."""
    missing = []
    for vid, video in videos.items():
        for name in INPUT_FIELDS:
            value = getattr(video, name)
            if isinstance(value, str) and not (root / value).exists():
                missing.append(f"videos.{vid}.{name}: {value}")
    return missing


def validate_project(raw: dict, source: str = "params.yaml",
                     root: str | Path | None = None) -> PipelineParams:  # fmt: skip
    """The whole params file: every section, every video id, every input path (under ``root``,
    default the working directory, where DVC runs the stages)."""
    if not isinstance(raw, dict):
        raise ParamsError(f"{source}: top level must be a mapping")
    if "videos" not in raw:
        raise ParamsError(f"{source}: no `videos` section: list the capture's videos (id -> "
                          "path), e.g. videos: {upright: {path: data/capture/upright.mp4}}")
    model = _model_of(raw, tuple(SECTIONS), source)
    root = Path.cwd() if root is None else Path(root)
    missing = missing_inputs(model.videos, root)
    if missing:
        raise ParamsError(f"{source}: input(s) not found (relative to {root}): "
                          f"{'; '.join(missing)}: fix the path(s) or remove the video")  # fmt: skip
    return model


def read_raw(path: str | Path) -> dict:
    path = Path(path)
    try:
        return yaml.safe_load(path.read_text()) or {}
    except FileNotFoundError:
        raise ParamsError(f"params file {path} not found") from None
    except yaml.YAMLError as err:
        where = " ".join(str(err).split())
        raise ParamsError(f"{path}: not valid YAML: {where}") from None


def load_params(path: str | Path, *sections: str) -> dict[str, Any]:
    """The named sections, after the whole file has been validated (``validate_project``)."""
    model = validate_project(read_raw(path), source=str(path))
    for s in sections:
        if s not in SECTIONS:
            raise ValueError(f"no params section {s!r}")
    return {s: getattr(model, s) for s in sections}
