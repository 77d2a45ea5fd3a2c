"""Resolved neural-field settings: a preset with the user's overrides applied.

``FieldParams`` (pipeline/params/field.py) holds a preset name plus optional overrides
(None = the preset's value); ``resolve_preset`` turns it into a ``FieldConfig``
whose every value is concrete. No torch import here: pipeline/params may use it.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass, fields, replace
from typing import TYPE_CHECKING, Literal

if TYPE_CHECKING:
    from pipeline.params import FieldParams


@dataclass(frozen=True)
class FieldConfig:
    # training
    steps: int = 2000
    lr: float = 1e-2
    lr_warmup_steps: int = 100
    lr_min_ratio: float = 0.1  # cosine decay to lr * lr_min_ratio at the last step
    rgb_loss: Literal["l1", "huber"] = "l1"
    huber_delta: float = 0.1
    eikonal_weight: float = 0.1
    mask_weight: float = 0.1
    # the colour seen along a ray vs the colour along the opposite normal (what the mesh is
    # coloured with), L1 at the surface: view dependence costs this much (0: off). Free
    # view dependence explains away what the geometry should (bumps on flat sides): 0.1
    # took the demo box's upright field (GT cameras) from 1.56 to 1.02 mm side maxima and
    # DTU 37 from 13.3 to 15.0 dB held out; 0.3 broke DTU (8.9 dB, floaters). A joint field
    # needs appearance_dim with it (its placements are lit differently): without codes
    # the demo's joint Chamfer went 0.19 -> 0.26 mm, with 8 it is 0.22 (and 0.34 -> 0.20
    # on a second run). Off in the quick preset (its per-video fields only register).
    diffuse_weight: float = 0.1
    # a learned code per video fed to the colour MLP (NeRF-W's appearance embedding; 0:
    # off): the placements of a capture are lit differently (the object is turned over
    # under a fixed light), which otherwise only the view dependence can absorb. The mesh
    # is coloured with the mean code (an average lighting: on the demo's frames of both
    # videos its vertex colours score 21.2 dB masked, the reference's code 19.8 dB).
    appearance_dim: int = 8
    # hash encoding
    n_levels: int = 12
    features_per_level: int = 2
    log2_table_size: int = 17
    base_resolution: int = 16
    max_resolution: int = 1024
    start_levels: int = 4  # progressive levels: active at step 0 ...
    level_every: int = 150  # ... one more every this many steps (0: all from the start)
    # SDF MLP
    hidden_dim: int = 64
    hidden_layers: int = 1
    geo_feat_dim: int = 15
    activation: Literal["softplus", "relu"] = "softplus"
    init_radius: float = 0.5  # geometric init: the SDF starts as this sphere
    # colour MLP
    color_hidden_dim: int = 64
    color_hidden_layers: int = 2
    dir_encoding: Literal["sh", "raw"] = "sh"
    sh_degree: int = 4  # bands of the view direction's SH (4: 16 values, as NeuS2)
    # rendering / sampling
    march_steps: int = 256  # candidate samples across the unit sphere's diameter
    samples_per_step: int = 2**15  # fixed sample bucket per step
    max_rays_per_step: int = 8192
    fg_fraction: float = 0.5  # share of rays drawn from mask pixels (rest: any pixel)
    # share of the other rays drawn from the background within band_px of the masks (the
    # silhouette's outside; the rest: anywhere)
    band_fraction: float = 0.75
    band_px: int = 16
    # How the ray batch is sized to the bucket. "if_room": by the samples kept, so the
    # mask rays (drawn first, the most samples each) fill it and the background rays
    # behind them are cut once the surface gets thin enough to leave no room (on the
    # demo, from step ~450). "always": by every ray's samples, so all fit and the
    # background rays are trained every step (fewer rays). The quick per-video fields
    # need "always": without background rays one grew a fin 34 mm outside the masks and
    # bloated 1-3 mm, and registration failed (IoU 0.889). With it and a 0.75 share of
    # mask rays (fewer mask rays made the colours too poor to tell the print's turns:
    # colour agreement 0.57 -> -0.04) the same inputs register at IoU 0.971, colour 0.52,
    # 0.31 deg. The default preset's joint field measured better with "if_room" (demo
    # Chamfer 0.19-0.22 vs 0.28 mm, extents +2.0/2.6 vs +2.9/4.1 %): its sharpness s
    # grew freely, with background rays it stayed at the floor.
    background_rays: Literal["if_room", "always"] = "if_room"
    init_variance: float = 0.3  # NeuS: inv-sharpness s = exp(10 * variance)
    # floor under the learned s, log-linear from 1 at step 0 to this (by inv_s_ramp)
    # (0: off). A short CPU run never gets sharp on its own; a sharp density puts the
    # colour where the mesh will be (the mesh is coloured at its vertices).
    inv_s_end: float = 1000.0
    # share of the steps the floor takes to reach inv_s_end; the rest train at it. The
    # learned s stays on the floor, and a soft s bloats the surface: a ray just inside a
    # silhouette only gets opacity ~ sigmoid(s * depth), so the mask loss pushes the
    # surface out by a few 1/s. Ramped over all steps (1.0), the demo's joint field came
    # out a median 0.15 mm outside the box (Chamfer 0.227 mm); over 0.7 of them, -0.02 mm
    # and 0.168 mm (0.5: 0.163 mm, but one 1.5 mm bump; inv_s_end 2000: 0.187 mm)
    inv_s_ramp: float = 1.0
    cos_anneal_steps: int = 500
    occupancy_resolution: int = 64
    occupancy_update_every: int = 100
    occupancy_warmup_steps: int = 300  # no SDF-based pruning before this step
    occupancy_band: float = 1.5  # occupied: |sdf| < band * max(half cell diagonal, 3 / s)
    occupancy_dilate: int = 1  # cells added around occupancy_init (visual hull)
    hull_init_steps: int = 200  # SDF regression to the hull before rendering (0: off)
    explore_samples: int = 32  # mask rays that find no surface: this many hull samples
    # per-video rigid corrections of every video but the first (pipeline/field/poses.py;
    # only with several videos): Adam lr (radians / unit lengths per step; 0: off), and
    # the step they start at (the shape has to be roughly there first). Off in the quick
    # preset: on exact cameras at 320 x 240 its ~1 mm soft surface let the corrections
    # drift 2 deg / 3 mm; the default preset drifted 0.4 deg / 0.9 mm there, and took the
    # demo's registration from 0.74 deg / 0.64 mm to 0.11 deg / 0.17 mm at 640 x 480
    pose_refine_lr: float = 5e-4
    pose_refine_from_step: int = 200
    # a correction's directions whose surface information is under this share of the
    # strongest's are slowed in proportion (poses.py; 0: off). Measured in training: the
    # HOPE soup can's turn about its axis ~0.02 (10x slower; it drifted 3 deg unfiltered)
    pose_refine_min_info: float = 0.2
    # the corrections leave each video's height (shift along the reference's up axis) as
    # the registration set it: the masks' feet at the tables bias it (poses.py)
    pose_refine_hold_height: bool = True
    # execution
    compile: bool = False
    autocast: Literal["off", "bf16", "fp16"] = "off"  # only ever used on CUDA
    log_every: int = 25


PRESETS: dict[str, FieldConfig] = {
    # tests and previews: seconds to a minute on 2 CPU cores for a small scene
    "quick": FieldConfig(
        steps=600, lr_warmup_steps=30, n_levels=6, log2_table_size=14, base_resolution=8,
        max_resolution=128, start_levels=3, level_every=50, hidden_dim=32, geo_feat_dim=7,
        color_hidden_dim=32, color_hidden_layers=1, march_steps=192, samples_per_step=2**13,
        max_rays_per_step=2048, cos_anneal_steps=100, occupancy_resolution=32,
        occupancy_update_every=50, occupancy_warmup_steps=100, hull_init_steps=60,
        inv_s_end=500.0, pose_refine_lr=0.0,  # a quick field's surface is too soft to pose by
        diffuse_weight=0.0, appearance_dim=0,  # the per-video fields: registration only
        background_rays="always", fg_fraction=0.75, band_fraction=0.8,  # see background_rays
        log_every=20,
    ),  # fmt: skip
    # CPU: DTU at 800x600 in <= 20 min on 2 cores. The occupancy grid stays at 64: at 128
    # the bucket holds ~2x the rays (DTU held out +0.33 dB), but three fresh demos grew
    # 2-4 mm bumps on the box's sides (width +5.4 / +9.9 / +7.3 %). One measured: a fin
    # 1-2.3 mm outside a side, in sampled cells (not hidden between the centres: a jittered
    # occupancy test added 0.01 % cells), background in 22 of 79 masks, while the cut
    # left the band rays 0.6 % of a late step (docs/benchmarks.md, twenty-third session)
    "default": FieldConfig(inv_s_ramp=0.7),
    # NeuS2-like on a GPU
    "gpu": FieldConfig(
        steps=20000, lr_warmup_steps=500, n_levels=16, log2_table_size=19,
        max_resolution=2048, start_levels=8, level_every=500, march_steps=1024,
        hull_init_steps=500, inv_s_end=2000.0, pose_refine_lr=2e-4, pose_refine_from_step=1000,
        samples_per_step=2**18, max_rays_per_step=2**16, cos_anneal_steps=2000,
        occupancy_resolution=128, occupancy_update_every=16, occupancy_warmup_steps=500,
        autocast="bf16", log_every=100,
    ),  # fmt: skip
}

OVERRIDABLE: tuple[str, ...] = tuple(f.name for f in fields(FieldConfig))


def resolve_preset(cfg: FieldParams) -> FieldConfig:
    """The preset named by ``cfg.preset`` with every non-None override applied."""
    base = PRESETS[cfg.preset]
    overrides = {k: getattr(cfg, k) for k in OVERRIDABLE if getattr(cfg, k) is not None}
    return replace(base, **overrides)


def config_dict(cfg: FieldConfig) -> dict:
    return asdict(cfg)
