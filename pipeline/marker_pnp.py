"""Scale cross-checks of the marker stage by board PnP, independent of the corner
triangulation that sets the scale (``pipeline.marker``).

- ``paper_scale``: the paper's method, the mean over frames of the camera-to-board
  distance by PnP over the same distance in SfM units.
- ``centres_scale``: the similarity taking the SfM camera centres onto metric PnP
  centres with intrinsics calibrated on the board alone, so that a bent SfM depth
  scale (a slightly wrong focal length) shows as a gap to the triangulated scale.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

from pipeline.board import BoardDetection, board_pose, calibrate_from_board, spans_plane
from pipeline.cameras import Intrinsics
from pipeline.errors import ReconstructionError
from pipeline.geometry import camera_centers, similarity_scale, umeyama
from pipeline.params import BoardParams
from pipeline.triangulation import Observations

# Fewer (coplanar) corners fix neither a pose worth using nor a similarity worth
# reporting (the marker fit uses the same floor).
MIN_CORNERS_FIT = 6


@dataclass
class PaperScale:
    scale: float  # mean per-frame ratio, metres per SfM unit
    std: float  # of the per-frame ratios
    ratios: np.ndarray  # [F used]


def pnp_centres(
    obs: Observations,
    detections: dict[str, BoardDetection],
    board: BoardParams,
    intrinsics: list[Intrinsics],
) -> tuple[np.ndarray, np.ndarray]:
    """Metric camera centres by PnP in the frames whose corners fix a pose (enough of
    them, not on one line): (frame indices into obs.frames [M], centres_world [M, 3])."""
    frames, centres = [], []
    for f, name in enumerate(obs.frames):
        det = detections[name]
        if len(det) < MIN_CORNERS_FIT or not spans_plane(board, det.ids):
            continue
        try:
            cam_from_world, _ = board_pose(det, board, intrinsics[f])
        except (ReconstructionError, cv2.error):
            continue
        frames.append(f)
        centres.append(camera_centers(cam_from_world[None])[0])
    return np.array(frames, int), np.array(centres).reshape(-1, 3)


def paper_scale(
    obs: Observations,
    detections: dict[str, BoardDetection],
    board: BoardParams,
    point_world: np.ndarray,
    point_sfm: np.ndarray,
) -> PaperScale | None:
    """S = |P| / |P_sfm| per frame (camera-to-board-point distance, metric by PnP with
    the SfM intrinsics, over SfM), averaged over frames. ``point_*``: the same board
    point in both frames."""
    frames, c_world = pnp_centres(obs, detections, board, obs.intrinsics)
    if not len(frames):
        return None
    c_sfm = camera_centers(obs.cam_from_sfm)[frames]
    ratios = np.linalg.norm(c_world - point_world, axis=1) / np.linalg.norm(
        c_sfm - point_sfm, axis=1
    )
    std = float(ratios.std(ddof=1)) if len(ratios) > 1 else 0.0
    return PaperScale(float(ratios.mean()), std, ratios)


def centres_scale(
    obs: Observations, detections: dict[str, BoardDetection], board: BoardParams
) -> float | None:
    """Scale of the similarity taking the SfM camera centres onto metric ones from
    PnP with intrinsics calibrated on the board alone (not SfM's).

    A global estimate independent of the SfM intrinsics, where the triangulation
    is local to the board: their gap shows how far the SfM model is from a
    similarity of the scene (a slightly wrong focal length or distortion bends
    its depth scale), which resampling frames cannot see.
    """
    k_board = calibrate_from_board([detections[n] for n in obs.frames], board, obs.intrinsics[0])
    if k_board is None:
        return None
    frames, c_world = pnp_centres(obs, detections, board, [k_board] * len(obs.frames))
    if len(frames) < 3:
        return None
    return similarity_scale(umeyama(camera_centers(obs.cam_from_sfm)[frames], c_world))
