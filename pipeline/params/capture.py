"""Params of the per-video front end (frames, sfm, marker, mask) and the synthetic capture."""

from __future__ import annotations

from typing import Literal

from pydantic import Field, field_validator, model_validator

from pipeline.params.base import Section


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
    # Metres per unit of the `cameras` file when its world is metric (DTU's
    # cameras_sphere.npz: 0.001, mm; a metric COLMAP model or transforms.json: 1.0): the
    # marker stage then takes the scale from the cameras and needs no board. None: not metric.
    cameras_unit_m: float | None = Field(None, gt=0)
    # Box prompt for the mask stage (`neuralmeshing select-box <id>` writes it).
    mask_box: MaskBox | None = None
    # A folder of given object masks (one image per frame, named like the source images or
    # by their index, e.g. DTU's mask/000.png): the mask stage reads them instead of segmenting.
    masks: str | None = None

    @model_validator(mode="after")
    def _unit_needs_cameras(self) -> VideoParams:
        if self.cameras_unit_m is not None and not self.cameras:
            raise ValueError("cameras_unit_m is set but cameras is null: name the cameras file "
                             "whose units it gives, or set cameras_unit_m: null")
        return self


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
    # Share of a video's frames (its declared count, plus slots in holes in time) that
    # may fail to decode and only warn: more is an error. Not 0, so a long video that
    # drops a frame or two, or a container whose count is a duration estimate, still runs.
    max_missing_frac: float = Field(0.02, ge=0, lt=1)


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
    # The scale's relative sigma when it comes from metric cameras (videos.<id>.
    # cameras_unit_m), not a board: a calibration target's own size is known to about this.
    cameras_rel_sigma: float = Field(1e-3, ge=0)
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
    video_codec: Literal["mp4v", "vp9", "ffv1", "h264"] = Field(
        "mp4v",
        description="mp4v: lossy MPEG-4, fast; vp9: smaller at the same quality, slow to "
        "encode (the committed demo); ffv1: lossless; h264: libx264 through imageio-ffmpeg's "
        "ffmpeg, as phones store video (docs/decisions.md)",
    )
    bitrate_kbps: float | None = Field(
        None, gt=0, description="h264 only: target bitrate (a phone: ~8000 at 720p, ~16000 at "
        "1080p); None: libx264's constant quality default. OpenCV's codecs ignore it"
    )
    rotate_metadata_deg: Literal[0, 90, 180, 270] = Field(
        0, description="container rotation tag (clockwise, as a phone writes it): the frames "
        "are stored turned back by it; width_px x height_px and the ground truth are those of "
        "the upright frames a player shows (portrait phone: 1080 x 1920 with 90)"
    )
    orbit_deg: float = Field(380.0, gt=0, le=720, description="azimuth swept by the orbit")
    # lighting
    light: Literal["soft", "hard", "two"] = Field(
        "soft", description="soft: one diffuse light, no cast shadows; hard: one directional "
        "light with cast shadows on table, board and object; two: two shadow-casting lights"
    )
    light_azimuth_deg: float = Field(
        0.0, description="turn of the light(s) about the vertical from the default direction"
    )
    light_turn_deg: float = Field(
        0.0, description="added to light_azimuth_deg per placement index (placements lit "
        "from other sides)"
    )
    gloss: float = Field(
        0.0, ge=0, le=1, description="Blinn-Phong specular weight on the object (0: matte)"
    )
    white_balance_drift: float = Field(
        0.0, ge=0, le=0.3, description="largest red/blue gain change along a video: gains "
        "1 + d w(t), 1, 1 - d w(t) with w a smooth drift reaching +-1"
    )
    # scene
    table: Literal["textured", "plain", "cloth"] = Field(
        "textured", description="textured: multi-scale terrazzo; plain: low-texture laminate; "
        "cloth: a gingham tablecloth"
    )
    distractors: int = Field(
        0, ge=0, le=8, description="other boxes and cans on the table near the board: in the "
        "frames, not in the ground-truth mesh or masks"
    )
    object_xy_m: tuple[float, float] | None = Field(
        None, description="object centre on the table in the board frame (over the paper's "
        "edge: the object hides part of the board; far away: board offset); None: beside "
        "the board's +x edge"
    )
    board_visible_frac: float = Field(
        1.0, gt=0, le=1, description="approximate share of frames with the whole board in "
        "view: below 1 the camera turns towards the object, away from the board, over the "
        "rest of the orbit"
    )
    seed: int = 0
