"""benchmarks/suite/params.yaml, validated: the variants, the plain default capture, the
issue's targets and the capture list; and each capture's synth settings and pipeline params.

A capture names only what it changes from ``base`` (synth keys) and from the committed
params.yaml (pipeline ``params`` sections). Synth keys are checked by name against
``SynthParams`` when a capture is rendered, not when the file is loaded: a knob that does
not exist yet makes that capture "not yet renderable", not the suite invalid.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import yaml
from pydantic import Field, ValidationError, model_validator

from benchmarks.bench_params import ObjectSpec
from pipeline.errors import ParamsError
from pipeline.params import Section, SynthParams, parse_params, read_raw

REPO = Path(__file__).resolve().parents[2]
PARAMS = REPO / "benchmarks" / "suite" / "params.yaml"
RECORD_KEYS = ("capture", "conditions", "completed", "error", "chamfer_mm", "completeness_2mm",
               "extent_err_mm", "extent_sigma_mm", "scale_err_rel", "registration_err_deg",
               "masked_psnr_db", "wall_s")  # fmt: skip


class RealSpec(Section):
    """Real photos under the shared data folder: one video, no ground-truth geometry."""

    path: str = Field(description="folder under the shared data, e.g. real/dtu_scan37")
    images: str = Field("images", description="image folder inside it")
    cameras: str | None = Field(None, description="an IDR/NeuS npz inside it (None: SfM)")
    cameras_unit_m: float | None = Field(None, gt=0, description="metres per camera unit")
    masks: str | None = Field(None, description="given masks folder inside it")
    mask_box: dict[str, Any] | None = Field(None, description="videos.<id>.mask_box")
    holdout_every: int | None = Field(
        None, ge=2, description="views 0, k, 2k, ... held out and scored (needs cameras)"
    )

    @model_validator(mode="after")
    def _heldout_needs_cameras(self) -> RealSpec:
        if self.holdout_every and not self.cameras:
            raise ValueError("holdout_every needs cameras (held-out views are scored in them)")
        return self


class CaptureSpec(Section):
    conditions: str = Field(min_length=1, description="one line: what differs from the default")
    seed: int = Field(description="the synth seed (fixed: the same capture on every run)")
    synth: dict[str, Any] = Field({}, description="synth keys over `base`")
    params: dict[str, dict[str, Any]] = Field(
        {}, description="pipeline params sections over params.yaml, e.g. marker.board"
    )
    mesh: str | None = Field(None, description="object mesh under the shared data folder")
    box_size_m: tuple[float, float, float] | None = Field(
        None, description="a procedural box of this size (SynthParams has no size knob)"
    )
    real: RealSpec | None = Field(None, description="real photos instead of a render")

    @model_validator(mode="after")
    def _real_alone(self) -> CaptureSpec:
        if self.real and (self.synth or self.mesh or self.box_size_m):
            raise ValueError("a real capture takes no synth, mesh or box_size_m")
        return self


class VariantSpec(Section):
    suffix: str = Field(description="summary files: benchmarks/suite<suffix>.md, ...")
    max_side_px: int | None = Field(None, ge=64, description="frames scaled to fit, aspect kept")
    synth: dict[str, Any] = Field({}, description="synth keys for every capture")
    params: dict[str, dict[str, Any]] = Field({}, description="pipeline params for every capture")


class Targets(Section):
    """The issue's targets (fractions are 0-1)."""

    complete_frac: float = 0.9
    chamfer_mm: float = 1.0
    chamfer_diag_frac: float = 0.01
    chamfer_median_mm: float = 0.5
    completeness_min: float = 0.9
    completeness_median: float = 0.97
    extent_sigmas: float = 2.0
    extent_axes_frac: float = 0.95
    sigma_extent_frac: float = 0.01  # a box-like object at 640 x 480: sigma <= 1 % of the extent
    scale_err_rel: float = 0.003
    scale_board_frac_min: float = 0.25
    psnr_median_db: float = 20.0
    real_psnr_db: float = 16.8  # real photos, held out: the paper's mean on real captures


class SuiteParams(Section):
    variant: str
    variants: dict[str, VariantSpec]
    base: dict[str, Any] = Field(description="synth keys of the plain default capture")
    targets: Targets = Targets()
    captures: dict[str, CaptureSpec] = Field(min_length=1)

    @model_validator(mode="after")
    def _consistent(self) -> SuiteParams:
        if self.variant not in self.variants:
            raise ValueError(f"variant {self.variant!r} is not one of {sorted(self.variants)}")
        bad = [n for n in self.captures if not n.replace("_", "").isalnum()]
        if bad:
            raise ValueError(f"capture names must be [A-Za-z0-9_]: {bad}")
        return self

    @property
    def settings(self) -> VariantSpec:
        return self.variants[self.variant]


def empty_record(name: str, conditions: str, error: str | None) -> dict:
    """A record with no figures: not completed (``error`` says why)."""
    return {k: None for k in RECORD_KEYS} | {"capture": name, "conditions": conditions,
                                              "completed": False, "error": error}  # fmt: skip


class _UniqueKeys(yaml.SafeLoader):
    """safe_load would keep the last of two captures with one name: an error instead."""


def _mapping(loader: _UniqueKeys, node: yaml.MappingNode) -> dict:
    keys = [loader.construct_object(k) for k, _ in node.value]
    dup = sorted({k for k in keys if keys.count(k) > 1})
    if dup:
        raise ParamsError(f"line {node.start_mark.line + 1}: repeated key(s) {dup}")
    return loader.construct_mapping(node)


_UniqueKeys.add_constructor(yaml.resolver.BaseResolver.DEFAULT_MAPPING_TAG, _mapping)


def load_suite(path: str | Path = PARAMS) -> SuiteParams:
    path = Path(path)
    try:
        return SuiteParams.model_validate(yaml.load(path.read_text(), Loader=_UniqueKeys) or {})
    except FileNotFoundError:
        raise ParamsError(f"suite params {path} not found") from None
    except (yaml.YAMLError, ValidationError) as err:
        raise ParamsError(f"{path}: {err}") from None


def deep_merge(a: dict, b: dict) -> dict:
    """``a`` with ``b``'s values over it, nested mappings merged key by key."""
    out = dict(a)
    for k, v in b.items():
        both = isinstance(v, dict) and isinstance(out.get(k), dict)
        out[k] = deep_merge(out[k], v) if both else v
    return out


def _fit(size: tuple[int, int], max_side_px: int | None) -> tuple[int, int]:
    """(width, height) scaled down to ``max_side_px`` on the long side, even (codecs)."""
    w, h = size
    if max_side_px is None or max(w, h) <= max_side_px:
        return w, h
    f = max_side_px / max(w, h)
    return 2 * round(w * f / 2), 2 * round(h * f / 2)


def synth_settings(suite: SuiteParams, name: str) -> dict[str, Any]:
    """The capture's synth keys (not validated): base, then the capture's, then the
    variant's, the frame size fitted to the variant, the capture's seed."""
    cap, var = suite.captures[name], suite.settings
    out = {**suite.base, **cap.synth, **var.synth, "seed": cap.seed}
    default = SynthParams()
    size = (out.get("width_px", default.width_px), out.get("height_px", default.height_px))
    out["width_px"], out["height_px"] = _fit(size, var.max_side_px)
    return out


def not_renderable(settings: dict[str, Any]) -> str | None:
    """Why these synth settings cannot be rendered by this checkout's synth, or None."""
    unknown = sorted(set(settings) - set(SynthParams.model_fields))
    if unknown:
        return f"not yet renderable: unknown synth key {', '.join(unknown)}"
    try:
        SynthParams.model_validate(settings)
    except ValidationError as err:
        first = err.errors()[0]
        where = ".".join(map(str, first["loc"]))
        return f"not yet renderable: synth.{where}={first.get('input')!r}: {first['msg']}"
    return None


def pipeline_overrides(suite: SuiteParams, name: str) -> dict[str, dict]:
    """The pipeline params sections the capture's run changes (variant's, then capture's)."""
    return deep_merge(suite.settings.params, suite.captures[name].params)


def project_params(suite: SuiteParams, name: str, base: Path = REPO / "params.yaml") -> dict:
    """The committed params.yaml with the capture's overrides, validated (an error names
    the key: the capture list is wrong, not the run)."""
    raw = deep_merge(read_raw(base), pipeline_overrides(suite, name))
    parse_params(raw, *[s for s in raw if s != "videos"], source=f"suite capture {name}")
    return raw


def object_spec(suite: SuiteParams, name: str) -> ObjectSpec:
    """The capture's object as the Table I benchmark names one (its locate stage's input)."""
    cap = suite.captures[name]
    if cap.real:
        return ObjectSpec(label=name, source=cap.real.path)
    source = cap.mesh or {**suite.base, **cap.synth}.get("object", "procedural:box")
    return ObjectSpec(label=name, source=source)


def box_like(suite: SuiteParams, name: str) -> bool:
    """The σ target's captures: the procedural carton (any scale), 640 px on the long side."""
    if suite.captures[name].box_size_m or object_spec(suite, name).source != "procedural:box":
        return False
    settings = synth_settings(suite, name)
    return max(settings["width_px"], settings["height_px"]) == 640
