"""params.yaml, validated: one pydantic model per section, unknown keys are errors.

Each stage loads only the sections it uses (``load_params(path, "frames", ...)``),
and dvc.yaml lists exactly those keys as the stage's params, so DVC reruns a
stage only when something it reads changed.
"""

from __future__ import annotations

import re
from pathlib import Path
from typing import Any, Literal

import yaml
from pydantic import BaseModel, ConfigDict, Field, ValidationError, field_validator

from pipeline.errors import ParamsError

VIDEO_ID = re.compile(r"^[A-Za-z0-9_-]+$")


class Section(BaseModel):
    model_config = ConfigDict(extra="forbid", frozen=True)


class VideoParams(Section):
    """One capture: a video file (mp4/mov/avi) or a folder of images."""

    path: str
    # Known cameras instead of SfM: a transforms.json (nerfstudio / instant-ngp),
    # a COLMAP model folder, or an IDR/NeuS cameras_sphere.npz. None runs SfM.
    cameras: str | None = None


class FramesParams(Section):
    fps: float | None = Field(4.0, gt=0, description="sampling rate; None keeps every frame")
    max_frames: int = Field(80, ge=1)
    min_frames: int = Field(8, ge=2)
    max_side_px: int = Field(1280, ge=64)
    # A frame is blurred when its variance of Laplacian falls below this fraction
    # of the median over its neighbours (window of frames), so the test adapts to
    # scene content instead of using an absolute threshold.
    blur_window: int = Field(7, ge=3)
    blur_min_ratio: float = Field(0.6, ge=0, le=1)
    image_ext: Literal["png", "jpg"] = "png"


class SfmParams(Section):
    matcher: Literal["sequential", "exhaustive"] = "sequential"
    overlap: int = Field(6, ge=1, description="sequential: frames matched ahead of each frame")
    loop_closure_stride: int = Field(
        4, ge=0, description="sequential: also match every k-th frame exhaustively (0 = off)"
    )
    mapper: Literal["global", "incremental"] = "global"
    fallback_incremental: bool = True
    min_registered_ratio: float = Field(0.8, gt=0, le=1)
    max_num_features: int = Field(4096, ge=256)
    max_image_size_px: int = Field(1600, ge=256)
    refine_principal_point: bool = False
    num_threads: int = -1
    seed: int = 0


class BoardParams(Section):
    kind: Literal["checkerboard", "charuco"] = "checkerboard"
    squares_x: int = Field(12, ge=3, description="squares along the board's x axis")
    squares_y: int = Field(9, ge=3, description="squares along the board's y axis")
    square_m: float = Field(0.015, gt=0)
    marker_m: float = Field(0.011, gt=0, description="charuco only: marker side")
    dictionary: str = "DICT_5X5_250"
    legacy_pattern: bool = False

    @property
    def inner_corners(self) -> tuple[int, int]:
        """(nx, ny) inner corners, OpenCV's patternSize."""
        return self.squares_x - 1, self.squares_y - 1


class MarkerParams(Section):
    board: BoardParams = BoardParams()
    required: bool = True
    min_frames: int = Field(4, ge=1, description="frames in which the board must be found")
    min_views_per_corner: int = Field(3, ge=2)
    bootstrap: int = Field(200, ge=0)
    outlier_mad: float = Field(4.0, gt=0, description="reject corners past this many MADs")
    # Added (in quadrature) to the measured sigma: SfM models are not exact
    # similarities of the scene, and neither resampling frames nor comparing the
    # board-local and camera-centre scales sees all of it. 2e-4 covers the
    # errors measured on our synthetic captures (docs/benchmarks.md).
    systematic_rel_sigma: float = Field(2e-4, ge=0)
    seed: int = 0


class SynthParams(Section):
    """`neuralmeshing synth`: the synthetic casual capture (not a DVC stage)."""

    object: str = Field("procedural:box", description="procedural:box|procedural:can or an OBJ")
    object_scale: float = Field(1.0, gt=0, description="OBJ units to metres (HOPE: 0.01)")
    object_up: Literal["+x", "-x", "+y", "-y", "+z", "-z"] = Field(
        "+z", description="mesh axis that points up when upright (HOPE: +y)"
    )
    placements: list[Literal["upright", "flipped", "side"]] = ["upright", "flipped"]
    width_px: int = 640
    height_px: int = 480
    hfov_deg: float = Field(60.0, gt=10, lt=150)
    k1: float = 0.0
    k2: float = 0.0
    fps: float = Field(8.0, gt=0)
    duration_s: float = Field(6.0, gt=0)
    elevation_deg: tuple[float, float] = (20.0, 60.0)
    radius_m: tuple[float, float] = (0.38, 0.5)
    jitter_m: float = Field(0.004, ge=0)
    motion_blur: float = Field(0.0, ge=0, le=1, description="shutter fraction of frame time")
    exposure_jitter: float = Field(0.0, ge=0, le=0.5)
    supersample: int = Field(2, ge=1, le=4)
    video_codec: Literal["mp4v", "vp9", "ffv1"] = Field(
        "mp4v",
        description="mp4v: lossy MPEG-4, fast (~30 dB PSNR on the table texture); vp9: same "
        "quality at half the size, ~20x slower to encode (the committed demo); ffv1: lossless",
    )
    seed: int = 0


class PipelineParams(Section):
    """The whole file. Stages validate only their own sections (see load_params)."""

    videos: dict[str, VideoParams]
    frames: FramesParams = FramesParams()
    sfm: SfmParams = SfmParams()
    marker: MarkerParams = MarkerParams()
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
