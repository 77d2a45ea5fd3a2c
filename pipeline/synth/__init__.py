"""Synthetic casual captures with exact ground truth (scene, camera path, renderer).

File output lives in :mod:`pipeline.io.capture` (``write_capture``, ``read_ground_truth``).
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
