"""Synthetic casual captures with exact ground truth (scene, camera path, renderer).

File output lives in :mod:`pipeline.io.capture` (``write_capture``, ``read_ground_truth``).

Axes a capture suite varies (``synth:`` params, each default keeps the demo's frames):
light (``light``: soft / hard / two, ``light_azimuth_deg``, ``light_turn_deg``, ``gloss``,
``exposure_jitter``, ``white_balance_drift``), board (``marker.board``, ``object_xy_m``,
``board_visible_frac``), camera (``width_px`` / ``height_px``, ``rotate_metadata_deg``,
``k1`` / ``k2``, ``video_codec`` with ``bitrate_kbps``, ``fps`` / ``duration_s``,
``motion_blur``, ``orbit_deg``, ``elevation_deg``) and scene (``table``, ``distractors``).

Not rendered faithfully with the kept packages (numpy, OpenCV, open3d ray casting):
soft shadows and interreflection (no area lights or global illumination: ``soft`` casts
no shadow at all, ``hard`` / ``two`` cast sharp ones); a phone's auto-exposure dynamics,
tone curve, sensor noise, rolling shutter and vignetting (only a smooth gain and
white-balance drift); depth of field; a highlight that follows a smooth surface (gloss
uses the flat triangle normals, so a faceted can shows bands); cloth folds and table
relief (the table is a textured plane); a phone encoder's own rate control (libx264's).
"""

from pipeline.synth.capture import (
    CapturePlan,
    VideoPlan,
    plan_capture,
    render_video,
    synth_intrinsics,
)
from pipeline.synth.render import Renderer, RenderResult
from pipeline.synth.scene import TexturedMesh, make_box, make_can

__all__ = [
    "CapturePlan", "VideoPlan", "plan_capture", "render_video", "synth_intrinsics",
    "Renderer", "RenderResult", "TexturedMesh", "make_box", "make_can",
]  # fmt: skip
