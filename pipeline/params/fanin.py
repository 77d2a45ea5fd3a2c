"""Params of the fan-in stages: scale, register, mesh, decimate, texture, evaluate."""

from __future__ import annotations

import warnings
from typing import Literal

from pydantic import Field, field_validator

from pipeline.params.base import Section


class MeshParams(Section):
    """Stage `mesh`: the final mesh from the joint field (sweep `mesh.resolution` freely)."""

    resolution: int = Field(256, ge=16, le=1024, description="samples along the longest side")
    color: Literal["opposite_normal", "fixed_dir"] = "opposite_normal"
    fixed_dir: tuple[float, float, float] = (0.0, 0.0, -1.0)
    coverage_views: int = Field(2, ge=1, description="vertices seen by fewer frames than this "
                                "count as unobserved in the report (recapture hint)")  # fmt: skip
    clip_to_sampled: bool = Field(
        True, description="cut the surface a quarter cell past the faces of the cells the "
        "joint field's training sampled (its occupancy grid's base): outside them it is "
        "never trained"
    )
    device: Literal["auto", "cpu", "cuda"] = "auto"


class DecimateParams(Section):
    """Stage `decimate`: fast-simplification of the final mesh, kept closed and metric."""

    target_faces: int = Field(20_000, ge=100, description="faces of the decimated mesh")
    ratio: float | None = Field(None, gt=0, le=1, description="fraction of the faces to keep; "
                                "when set, used instead of target_faces")  # fmt: skip


class TextureParams(Section):
    """Stage `texture`: UV atlas (xatlas) of the decimated mesh, baked from the field or frames."""

    size: int = Field(2048, ge=64, le=8192, description="texture width = height, texels")
    method: Literal["auto", "field", "frames"] = Field(
        "auto", description="field: the colour MLP along -normal (the paper); frames: the best "
        "unoccluded frames blended (sharper, keeps label text readable); auto = frames"
    )
    padding_px: int = Field(4, ge=1, le=32, description="texels between charts; charts grow "
                            "into this gutter so bilinear lookups never see the background")
    max_chart_frac: float = Field(0.02, ge=0, le=1, description="largest UV chart as a share "
                                  "of the surface area (0: no limit; unlimited is ~10x slower)")
    max_views: int = Field(48, ge=1, description="frames method: at most this many frames "
                           "(evenly over all videos)")  # fmt: skip
    blend_views: int = Field(3, ge=1, le=8, description="frames method: best views blended")
    min_cos: float = Field(0.2, ge=0, lt=1, description="frames method: grazing views "
                           "(cos of the viewing angle below this) are not used")  # fmt: skip
    mask_erode_px: int = Field(2, ge=0, description="frames method: object masks eroded by "
                               "this much (silhouette pixels mix in the background)")  # fmt: skip
    balance_videos: bool = Field(True, description="frames method: blend each video's best "
                                 "views on their own, then average the videos (weighted by "
                                 "the frames that see the texel): the placements' lighting differs")
    visibility_tol_m: float = Field(0.001, gt=0, description="frames method: a texel is "
                                    "seen when the camera ray hits the mesh this close to it")
    field_project_steps: int = Field(1, ge=0, le=5, description="field method: Newton steps "
                                     "moving texel points onto the field's zero level")  # fmt: skip
    eval_views: int = Field(8, ge=0, description="frames rerendered for the metrics (0: none)")
    device: Literal["auto", "cpu", "cuda"] = "auto"


class EvalParams(Section):
    """Stage `evaluate`: rerender scores of the final meshes at drawn frames (protocol:
    pipeline/evaluate.py), and geometry errors when a ground truth exists."""

    frames: int = Field(20, ge=1, description="frames drawn over all videos (the paper: 20)")
    seed: int = 0
    max_border_frac: float = Field(
        0.02, ge=0, le=1, description="frames whose mask covers more of the image border "
        "(the object partly out of view) are not drawn"
    )
    ground_truth: str | None = Field(
        "auto", description="auto: ground_truth.json beside the reference video's file "
        "(synthetic captures), if there; a path; null: no geometry metrics"
    )
    gt_samples: int = Field(100_000, ge=1000, description="surface samples per mesh (Chamfer)")
    within_m: float = Field(0.002, gt=0, description="completeness: GT surface this close")
    heat_max: float = Field(0.25, gt=0, le=1, description="error heat maps: this error = white")
    jpeg_quality: int = Field(90, ge=10, le=100)


class ScaleParams(Section):
    """Stage `scale`: the per-video marker scales and the output frame."""

    reference: str | None = Field(
        None, description="video whose board frame is the output frame (None: the first video)"
    )


class PointPair(Section):
    """One manual correspondence: the same surface point in both videos' board frames."""

    ref: tuple[float, float, float] = Field(description="in the reference video, metres")
    video: tuple[float, float, float] = Field(description="in this video, metres")


class RegisterParams(Section):
    """Stage `register`: partial meshes onto the reference one (pipeline/register)."""

    # manual coarse registration: video id -> >= 3 pairs (`neuralmeshing pick-points VIDEO`);
    # a video listed here skips the automatic search (its result is still validated)
    points: dict[str, list[PointPair]] = Field(default_factory=dict)
    min_iou: float = Field(0.9, gt=0, le=1, description="mean silhouette IoU below = failure")
    iou_tie: float = Field(0.02, ge=0, description="IoUs this close tie: colour, fitness decide")
    max_scale_disagreement: float = Field(
        0.03, gt=0, description="|scale_ratio - 1| above = error (beyond 3 sigma: a warning)"
    )
    # The registered partial meshes' size ratio is itself this uncertain: each video's
    # partial mesh has its own few-tenths-of-a-mm bias; on correct captures of the demo box
    # and the HOPE soup it came out 0.981-1.001 (sd ~0.7 %), far beyond the markers' ~0.1 %
    scale_sigma_floor: float = Field(
        0.005, ge=0, description="relative: added in quadrature to the markers' sigma"
    )
    table_cut_m: float = Field(0.002, ge=0, description="ignore the flat table cut below this z")
    n_points: int = Field(30000, ge=1000, description="surface samples per partial mesh")
    voxel_fractions: list[float] = Field(
        [0.02, 0.03, 0.045], min_length=1, description="RANSAC voxel sizes / mesh diagonal"
    )
    seeds: list[int] = Field([0, 1, 2], min_length=1, description="RANSAC runs per voxel size")
    ransac_iterations: int = Field(
        20000, ge=100, description="max per run (a good match stops it much earlier)"
    )
    max_hypotheses: int = Field(3, ge=1, description="distinct ICP results kept (best fitness)")
    symmetry_variants: bool = Field(True, description="also try 180 deg turns about the axes")
    table_contact: bool = Field(
        True, description="after ICP, rest each object on the other video's table (fixes the "
        "height along walls that ICP lets slide)"
    )
    icp_voxel_fraction: float = Field(0.01, gt=0, description="ICP cloud voxel / diagonal")
    icp_distance_fractions: list[float] = Field(
        [0.08, 0.03, 0.01], min_length=1, description="ICP passes' max distances / diagonal"
    )
    icp_max_iterations: int = Field(60, ge=1)
    n_views: int = Field(8, ge=1, description="frames per video scored by silhouette IoU")
    render_max_side_px: int = Field(160, ge=32, description="those frames downscaled to this")
    photo_max_side_px: int = Field(
        320, ge=0, description="the same frames at this size for the photo-consistency "
        "tie-break between symmetric fits (0: off, use the partial meshes' colours)"
    )
    silhouette_refine: bool = Field(
        True, description="shift each fit (mm steps) to the best silhouette IoU after ICP"
    )
    spin_step_deg: float = Field(
        2.0, ge=0, lt=90, description="about a continuous symmetry axis (a can's), sweep the "
        "turn at this step for the best print correlation (0: off)"
    )
    photo_margin: float = Field(
        0.03, ge=0, description="a different fit tied on silhouettes whose photo-consistency "
        "is within this of the best's: an 'ambiguous registration' warning"
    )
    # SIFT keypoints of the frames, lifted onto each partial mesh and matched across the
    # videos (pipeline/register/features.py): they decide between fits tied on the
    # silhouettes when one has clearly more matched places than every other
    feature_views: int = Field(24, ge=0, description="frames per video for SIFT (0: off)")
    feature_max_side_px: int = Field(1024, ge=64, description="those frames downscaled to this")
    feature_shading_px: float = Field(
        8.0, ge=0, description="SIFT on the luminance over its local mean at this Gaussian "
        "sigma: the print without the shading (0: off)"
    )
    feature_ratio: float = Field(
        0.7, gt=0, le=1, description="ratio test against the nearest descriptor elsewhere"
    )
    feature_separation_m: float = Field(
        0.01, gt=0, description="descriptors this far apart on a mesh are different places"
    )
    feature_tol_m: float = Field(
        0.005, gt=0, description="a fit supports a match that it maps within this (and "
        "places are this far apart)"
    )
    feature_min_places: int = Field(
        6, ge=1, description="fewer supported places than this: the matches do not decide"
    )
    feature_refine: Literal["auto", "shift", "full", "off"] = Field(
        "auto", description="shift the chosen fit to where its matches' rays meet (rays.py); "
        "full: turn it too; auto: turn it too where that brings the rays much closer"
    )
    feature_refine_max_px: float = Field(
        1.0, gt=0, description="keep that move only if the rays then meet within this median"
    )
    seed: int = 0

    @field_validator("feature_refine", mode="before")
    @classmethod
    def _off_is_false(cls, v):
        return "off" if v is False else v  # YAML reads a bare `off` as false

    @field_validator("points")
    @classmethod
    def _three_pairs(cls, points: dict[str, list[PointPair]]) -> dict[str, list[PointPair]]:
        for vid, pairs in points.items():
            if len(pairs) < 3:
                raise ValueError(f"video {vid!r}: give >= 3 point pairs, got {len(pairs)}")
        return points


# `register` (the stage's name) shadows ABCMeta.register on the class only; fields live in
# model_fields, so the section works like any other: silence pydantic's warning about it.
warnings.filterwarnings("ignore", message='Field name "register"', category=UserWarning)
