"""Fan-in inputs: the registration (data/register/transforms.json) and every video's
training views with their cameras mapped into the reference video's board frame."""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

from pipeline.errors import InputError
from pipeline.field.views import TrainView
from pipeline.geometry import cam_from_ref
from pipeline.io.stage_inputs import read_stage_json
from pipeline.io.views import board_frame_of, load_views


@dataclass
class Registration:
    reference: str
    # video -> [4, 4] (reference first): rigid in metres; a similarity between unscaled videos
    ref_from_video: dict[str, np.ndarray]
    scores: dict[str, dict]

    @property
    def videos(self) -> list[str]:
        return list(self.ref_from_video)


def read_registration(path: str | Path) -> Registration:
    data = read_stage_json(Path(path), "register")
    try:
        ref = str(data["reference"])
        videos = data["videos"]
        order = [ref] + [v for v in videos if v != ref]
        transforms = {v: np.asarray(videos[v]["ref_from_video"], float).reshape(4, 4)
                      for v in order}  # fmt: skip
    except (KeyError, TypeError, ValueError) as err:
        raise InputError(
            f"{path}: not a registration file ({err}); rerun the register stage"
        ) from None
    scores = {v: {k: x for k, x in videos[v].items() if k != "ref_from_video"} for v in order}
    return Registration(ref, transforms, scores)


def load_registered_views(
    roots: dict[str, Path], registration: Registration
) -> tuple[list[TrainView], dict[str, int]]:
    """Views of every registered video, cameras in the reference frame (rigid, by
    ``geometry.cam_from_ref``: ``ref_from_video`` is a similarity between unscaled videos),
    ``video`` set; and the number of views per video.

    roots: "frames", "sfm", "markers", "masks" folders holding one entry per video. The
    videos are all metric or all in SfM units (the scale stage's check)."""
    views: list[TrainView] = []
    counts: dict[str, int] = {}
    kinds: dict[str, bool] = {}
    for video, ref_from_video in registration.ref_from_video.items():
        vs, _, scaled = load_views(roots["frames"] / video, roots["sfm"] / video,
                                   roots["markers"] / f"{video}.json",
                                   roots["masks"] / video)  # fmt: skip
        kinds[video] = scaled
        if len(set(kinds.values())) > 1:
            raise InputError(f"videos {', '.join(v for v, s in kinds.items() if not s)} have no "
                             "metric scale, the others do: rerun the scale stage, which names "
                             "the problem")  # fmt: skip
        for v in vs:
            v.cam_from_world = cam_from_ref(v.cam_from_world, ref_from_video)
            v.video = video
        views += vs
        counts[video] = len(vs)
    return views, counts


def reference_frame(markers_dir: Path, registration: Registration) -> tuple[bool, bool]:
    """(scaled, board_frame) of the output world: the reference video's marker result."""
    path = Path(markers_dir) / f"{registration.reference}.json"
    marker = read_stage_json(path, "marker")
    return bool(marker.get("scaled", False)), board_frame_of(marker)
