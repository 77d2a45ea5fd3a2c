"""Fan-in inputs: the registration (data/register/transforms.json) and every video's
training views with their cameras mapped into the reference video's board frame."""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

from pipeline.errors import InputError
from pipeline.field.views import TrainView
from pipeline.io.stage_inputs import read_stage_json
from pipeline.io.views import load_views


@dataclass
class Registration:
    reference: str
    ref_from_video: dict[str, np.ndarray]  # video -> [4, 4] rigid, metres (reference first)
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
    """Views of every registered video, cameras in the reference frame (cam_from_ref =
    cam_from_video @ video_from_ref), ``video`` set; and the number of views per video.

    roots: "frames", "sfm", "markers", "masks" folders holding one entry per video."""
    views: list[TrainView] = []
    counts: dict[str, int] = {}
    for video, ref_from_video in registration.ref_from_video.items():
        vs, _, scaled = load_views(roots["frames"] / video, roots["sfm"] / video,
                                   roots["markers"] / f"{video}.json",
                                   roots["masks"] / video)  # fmt: skip
        if not scaled:
            raise InputError(f"video {video} has no metric scale (no board found): the fan-in "
                             "needs every video in metres")  # fmt: skip
        video_from_ref = np.linalg.inv(ref_from_video)
        for v in vs:
            v.cam_from_world = np.asarray(v.cam_from_world, float) @ video_from_ref
            v.video = video
        views += vs
        counts[video] = len(vs)
    return views, counts
