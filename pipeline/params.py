"""params.yaml, validated: one pydantic model per section, unknown keys are errors.

Each stage loads only the sections it uses (``load_params(path, "frames", ...)``),
and dvc.yaml lists exactly those keys as the stage's params, so DVC reruns a
stage only when something it reads changed.
"""

from __future__ import annotations

import re
import warnings
from pathlib import Path
from typing import Any, Literal

import yaml
from pydantic import BaseModel, ConfigDict, Field, ValidationError, field_validator

from pipeline.errors import ParamsError

VIDEO_ID = re.compile(r"^[A-Za-z0-9_-]+$")


class Section(BaseModel):
    model_config = ConfigDict(extra="forbid", frozen=True)


class MaskBox(Section):
    """The object's box in one frame (the paper's bounding-box prompt): mask method `box`."""

    frame: str = Field(description="frame file name as in data/frames/<id>/images")
    box_px: tuple[int, int, int, int] = Field(description="x0, y0, x1, y1 in that frame's pixels")

    @field_validator("box_px")
    @classmethod
    def _ordered(cls, box: tuple[int, int, int, int]) -> tuple[int, int, int, int]:
        x0, y0, x1, y1 = box
        if x1 - x0 < 4 or y1 - y0 < 4 or x0 < 0 or y0 < 0:
            raise ValueError("box_px must be [x0, y0, x1, y1] with x1 > x0 + 3, y1 > y0 + 3, >= 0")
        return box


class VideoParams(Section):
    """One capture: a video file (mp4/mov/avi) or a folder of images."""

    path: str
    # Known cameras instead of SfM: a transforms.json (nerfstudio / instant-ngp),
    # a COLMAP model folder, or an IDR/NeuS cameras_sphere.npz. None runs SfM.
    cameras: str | None = None
    # Box prompt for the mask stage (`neuralmeshing select-box <id>` writes it).
    mask_box: MaskBox | None = None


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


class MaskParams(Section):
    """Stage `mask`: object masks per frame (pipeline/mask)."""

    method: Literal["geometric", "box", "sam2"] = Field(
        "geometric", description="geometric: from SfM points on the table; box: videos.<id>."
        "mask_box; sam2: SAM2 video predictor prompted by the box (user's or geometric)"
    )
    # geometric: the object is the cluster of SfM points standing on the table
    min_height_m: float = Field(0.004, ge=0, description="points this far above z = 0 count")
    max_radius_m: float = Field(0.35, gt=0, description="ignore points farther from the centre")
    max_point_error_px: float = Field(2.0, gt=0, description="drop SfM points above this error")
    min_track_length: int = Field(3, ge=2)
    cluster_eps_m: float = Field(0.03, gt=0, description="DBSCAN neighbour distance")
    cluster_min_points: int = Field(3, ge=2)
    search_margin_m: float = Field(
        0.06, gt=0, description="the object may reach this far past its SfM points"
    )
    margin_m: float = Field(0.01, ge=0, description="no table cue: points' hull grown by this")
    # refinement
    voxels: int = Field(
        160, ge=16, le=512, description="hull grid: at most this many voxels along its long "
        "side (they are sized to ~1.5 px in the frames)"
    )
    band_px: int = Field(10, ge=1, description="uncertain band outside the projected region")
    fg_erode_px: int = Field(4, ge=0, description="sure object: projection eroded by this much")
    grabcut_iters: int = Field(4, ge=1)
    edge_shrink_px: int = Field(1, ge=0, description="geometric: final masks eroded by this "
                                "much; GrabCut keeps the frames' mixed edge pixels (+0.55 px "
                                "on the demo, -0.34 px after one)")  # fmt: skip
    consensus_band_px: int = Field(3, ge=0, description="geometric: the outline band "
                                   "whose pixels the other views' masks must back (0: off)")
    consensus_miss_frac: float = Field(0.06, ge=0, lt=0.5, description="share of the other "
                                       "views that may disagree in the consensus cut")
    consensus_tol_px: float = Field(0.5, ge=0, description="... each by this much outside "
                                    "its mask before it counts as disagreeing")
    hull_iterations: int = Field(1, ge=0, description="carve -> reproject -> GrabCut rounds")
    hull_miss_frac: float = Field(0.1, ge=0, lt=0.5, description="views a voxel may fall out of")
    plane_cue: bool = Field(True, description="table pixels by plane parallax (needs the board)")
    plane_diff_max: float = Field(5.0, gt=0, description="table: warped colours differ less")
    plane_texture_min: float = Field(4.0, ge=0, description="table: local grey std above this")
    consistency_min: float = Field(0.9, gt=0, le=1, description="mask vs hull: redo, then flag")
    # frames excluded later (usable: false)
    out_of_view_border_frac: float = Field(
        0.05, ge=0, le=1, description="mask covering more of the image border = out of view "
        "(1 keeps cropped views, e.g. DTU)"
    )
    collapse_ratio: float = Field(0.5, gt=0, lt=1, description="area below this x neighbours'")
    min_area_frac: float = Field(0.0005, ge=0, description="smaller masks count as empty")
    # sam2
    sam2_checkpoint: str | None = Field(None, description="e.g. checkpoints/sam2.1_hiera_small.pt")
    sam2_config: str = "configs/sam2.1/sam2.1_hiera_s.yaml"
    sam2_device: Literal["auto", "cpu", "cuda"] = "auto"
    # output
    sheet_tile_px: int = Field(160, ge=32, description="contact sheet: tile width")
    sheet_max_tiles: int = Field(24, ge=1)
    n_jobs: int = Field(2, ge=1, description="frames segmented in parallel (threads)")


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


# `register` (the stage's name) shadows ABCMeta.register on the class only; fields live in
# model_fields, so the section works like any other: silence pydantic's warning about it.
warnings.filterwarnings("ignore", message='Field name "register"', category=UserWarning)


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
