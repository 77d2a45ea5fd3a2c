"""Params of the neural fields: the per-video and joint field, their bounds, the partial mesh."""

from __future__ import annotations

from typing import Literal

from pydantic import Field

from pipeline.params.base import Section


class FieldParams(Section):
    """Neural SDF field (pipeline/field): a preset plus optional overrides.

    Every override left at None takes the preset's value (pipeline/field/config.py
    lists them); ``pipeline.field.config.resolve_preset`` applies them. Generic: used
    for the per-video `field` section and again for the joint field.
    """

    preset: Literal["quick", "default", "gpu"] = Field(
        "default", description="quick: tests/previews; default: CPU; gpu: NeuS2-like"
    )
    device: Literal["auto", "cpu", "cuda"] = "auto"
    seed: int = 0
    # training
    steps: int | None = Field(None, ge=1)
    lr: float | None = Field(None, gt=0)
    lr_warmup_steps: int | None = Field(None, ge=0)
    lr_min_ratio: float | None = Field(None, gt=0, le=1)
    rgb_loss: Literal["l1", "huber"] | None = None
    huber_delta: float | None = Field(None, gt=0)
    eikonal_weight: float | None = Field(None, ge=0)
    mask_weight: float | None = Field(None, ge=0)
    diffuse_weight: float | None = Field(None, ge=0)
    appearance_dim: int | None = Field(None, ge=0)
    # hash encoding
    n_levels: int | None = Field(None, ge=1, le=32)
    features_per_level: int | None = Field(None, ge=1, le=8)
    log2_table_size: int | None = Field(None, ge=8, le=24)
    base_resolution: int | None = Field(None, ge=2)
    max_resolution: int | None = Field(None, ge=2)
    start_levels: int | None = Field(None, ge=1)
    level_every: int | None = Field(None, ge=0)
    # SDF / colour MLPs
    hidden_dim: int | None = Field(None, ge=8)
    hidden_layers: int | None = Field(None, ge=1)
    geo_feat_dim: int | None = Field(None, ge=1)
    activation: Literal["softplus", "relu"] | None = None
    init_radius: float | None = Field(None, gt=0, lt=1)
    color_hidden_dim: int | None = Field(None, ge=8)
    color_hidden_layers: int | None = Field(None, ge=1)
    dir_encoding: Literal["sh", "raw"] | None = None
    sh_degree: int | None = Field(None, ge=1, le=4)
    # rendering / sampling
    march_steps: int | None = Field(None, ge=16)
    samples_per_step: int | None = Field(None, ge=256)
    max_rays_per_step: int | None = Field(None, ge=16)
    fg_fraction: float | None = Field(None, ge=0, le=1)
    band_fraction: float | None = Field(None, ge=0, le=1)
    background_rays: Literal["if_room", "always"] | None = None
    band_px: int | None = Field(None, ge=0)
    init_variance: float | None = None
    inv_s_end: float | None = Field(None, ge=0)
    inv_s_ramp: float | None = Field(None, gt=0, le=1)
    cos_anneal_steps: int | None = Field(None, ge=0)
    occupancy_resolution: int | None = Field(None, ge=8, le=512)
    occupancy_update_every: int | None = Field(None, ge=1)
    occupancy_warmup_steps: int | None = Field(None, ge=0)
    occupancy_band: float | None = Field(None, gt=0)
    occupancy_dilate: int | None = Field(None, ge=0)
    hull_init_steps: int | None = Field(None, ge=0)
    explore_samples: int | None = Field(None, ge=0)
    pose_refine_lr: float | None = Field(None, ge=0, description="per-video pose refinement "
                                         "in a joint field (0: off)")  # fmt: skip
    pose_refine_from_step: int | None = Field(None, ge=0)
    pose_refine_min_info: float | None = Field(None, ge=0, le=1, description="directions of "
                                               "a correction the shape hardly constrains "
                                               "are damped below this (0: off)")  # fmt: skip
    pose_refine_hold_height: bool | None = Field(None, description="leave each video's "
                                                 "height as registered")  # fmt: skip
    # execution
    compile: bool | None = Field(None, description="torch.compile the field (never required)")
    autocast: Literal["off", "bf16", "fp16"] | None = Field(None, description="CUDA only")
    log_every: int | None = Field(None, ge=1)


class BoundsParams(Section):
    """The object's region for a neural field (pipeline/field/bounds.py): visual hull of the
    masks -> the unit sphere (with margin) and the occupancy grid's initial state."""

    max_object_m: float = Field(
        0.4, gt=0, description="board frame: search this far around the cameras' look-at point"
    )
    search_scale: float = Field(
        0.6, gt=0, description="no board (units unknown): search box half size / camera distance"
    )
    table_margin_m: float = Field(0.005, ge=0, description="board frame: search down to z = -this")
    coarse_resolution: int = Field(64, ge=16, le=256, description="voxels, search box long side")
    hull_resolution: int = Field(128, ge=16, le=512, description="voxels, hull box long side")
    clip_resolution: int = Field(
        128, ge=0, le=512, description="voxels along the unit cube's side of the hull saved "
        "with a field, which its partial mesh is clipped to (0: none saved)"
    )
    max_misses: int = Field(1, ge=0, description="views a hull voxel may fall outside the mask")
    min_view_fraction: float = Field(
        0.8, gt=0, le=1, description="share of the views that must see a hull voxel (the "
        "frustum intersection: the object is in view in every usable frame)"
    )
    dilate_px: int = Field(2, ge=0, description="masks dilated by this much before carving")
    margin: float = Field(0.1, ge=0, lt=1, description="sphere radius = (1 + margin) x hull half "
                          "diagonal")  # fmt: skip
    max_views: int = Field(60, ge=3, description="carve with at most this many views (evenly)")
    clip_table: bool = Field(True, description="board frame: the object ends at the table "
                             "(z = 0); the field's region and its mesh stop there")  # fmt: skip


class PartialMeshParams(Section):
    """Stage `partial_mesh`: marching cubes of a video's field (not `mesh.*`: sweeping the final
    mesh's resolution must not re-extract the per-video meshes)."""

    resolution: int = Field(192, ge=16, le=1024, description="samples along the longest side")
    color: Literal["opposite_normal", "fixed_dir"] = Field(
        "opposite_normal", description="view direction of the colour query: the paper's -normal, "
        "or fixed_dir (NeuS2-style baseline)"
    )
    fixed_dir: tuple[float, float, float] = Field(
        (0.0, 0.0, -1.0), description="world view direction for color: fixed_dir"
    )
    clip_to_hull: bool = Field(
        True, description="cut away surface outside the video's visual hull (what its masks "
        "contradict, e.g. a fin the field grew where few rays look), closed at the cut"
    )
    device: Literal["auto", "cpu", "cuda"] = "auto"


class JointFieldParams(FieldParams):
    """Stage `joint_field`: one field on every registered video (most of the time budget)."""

    warm_start: bool = Field(
        True, description="start from the reference video's field when its model has the "
        "same shape (same preset); else from the visual hull of all videos"
    )
