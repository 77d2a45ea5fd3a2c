"""Registration of videos without a metric scale (no board, no metric cameras).

Every threshold of ``register_pair`` is in metres or a fraction of the mesh's diagonal,
so each side is first brought to *nominal metres*: its partial mesh and cameras scaled
so that its cameras' median distance to the point they look at is
``NOMINAL_CAMERA_DISTANCE_M`` (a tabletop orbit). Two videos filmed at different
distances then still differ in scale by that ratio, so the pair is registered in
rounds: after each, the ratio (reference / video) of the matched SIFT keypoints that
the fit maps together (``PairResult.feature_scale_ratio``; where they hold too few
places, the free-scale ICP's ``scale_ratio``, which the partial meshes' guessed closures
pull) is folded into the video's scale and the pair is registered again, until the ratio is
within ``SCALE_TOL`` of 1 or after ``MAX_ROUNDS``. Only the last round's fit must pass
``register.min_iou``: an early round's silhouettes disagree by the scale still missing.

The result maps the video's SfM frame into the reference's SfM frame by a similarity:
``ref_from_video = N_ref^-1 T S(s n_video)``; its scale is the video's relative scale
(reference SfM units per video SfM unit), whose sigma is the registered partial meshes'
own size uncertainty (``register.scale_sigma_floor``) and the last round's remaining
ratio, in quadrature.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, replace

import numpy as np

from pipeline.errors import ReconstructionError
from pipeline.geometry import camera_centers, look_at_point, make_transform
from pipeline.register.cloud import PartialMesh
from pipeline.register.pair import PairResult, VideoSide, register_pair
from pipeline.register.validate import ViewSet

NOMINAL_CAMERA_DISTANCE_M = 0.45  # a tabletop orbit: where the metre thresholds were tuned
SCALE_TOL = 2e-3  # a remaining ratio this small is well inside scale_sigma_floor
MAX_ROUNDS = 4


@dataclass
class UnscaledResult:
    result: PairResult  # the last round's, in nominal metres
    ref_from_video: np.ndarray  # [4, 4] similarity, reference SfM frame <- video SfM frame
    scale: float  # reference SfM units per video SfM unit
    scale_sigma: float  # relative
    nominal_m_per_sfm: dict[str, float]  # each side's scale in the last round
    rounds: list[dict]  # per round: the video's relative scale tried, the ratio, the IoU


def nominal_scale(cam_from_world: np.ndarray) -> float:
    """Nominal metres per SfM unit of cameras [N, 4, 4] (see the module doc)."""
    cfw = np.asarray(cam_from_world, float)
    dist = float(np.median(np.linalg.norm(camera_centers(cfw) - look_at_point(cfw), axis=1)))
    if not np.isfinite(dist) or dist <= 0:
        raise ReconstructionError("the cameras do not look at a common point: an unscaled "
                                  "video cannot be given a nominal scale")  # fmt: skip
    return NOMINAL_CAMERA_DISTANCE_M / dist


def scaled_views(views: ViewSet | None, factor: float) -> ViewSet | None:
    """The views with their world scaled by ``factor`` (camera translations; no pixel moves)."""
    if views is None:
        return None
    cfw = np.array(views.cam_from_world, float)
    cfw[:, :3, 3] *= factor
    return replace(views, cam_from_world=cfw, board_frame=False)


def scaled_side(side: VideoSide, factor: float) -> VideoSide:
    """A video's partial mesh and views with its world scaled by ``factor`` (its views
    marked as not in a board frame: an unscaled world has no table at z = 0)."""
    mesh = PartialMesh(np.asarray(side.mesh.vertices, float) * factor, side.mesh.faces,
                       side.mesh.colors)  # fmt: skip
    return VideoSide(side.name, mesh, scaled_views(side.views, factor),
                     scaled_views(side.photo_views, factor),
                     scaled_views(side.feature_views, factor))  # fmt: skip


def sfm_transform(nominal_ref_from_video: np.ndarray, n_ref: float, n_video: float) -> np.ndarray:
    """A fit between nominal frames as the similarity between the SfM frames."""
    return (make_transform(np.eye(3), np.zeros(3), 1.0 / n_ref)
            @ np.asarray(nominal_ref_from_video, float)
            @ make_transform(np.eye(3), np.zeros(3), n_video))  # fmt: skip


Pairs = list[tuple[np.ndarray, np.ndarray]]


def register_unscaled(ref: VideoSide, video: VideoSide, p,
                      points: Pairs | None = None) -> UnscaledResult:  # fmt: skip
    """``video`` onto ``ref``, both in their own SfM units (``p``: RegisterParams, its
    metre thresholds read as nominal metres). ``points``: SfM-unit pairs (ref, video)."""
    n_ref = nominal_scale(ref.views.cam_from_world)
    n_vid = nominal_scale(video.views.cam_from_world)
    ref_n = scaled_side(ref, n_ref)
    rel, rounds = 1.0, []  # the video's extra scale on top of its own nominal one
    for _ in range(MAX_ROUNDS):
        f_vid = n_vid * rel  # the last round's is the result's: its fit was made at it
        pairs = None if not points else [(a * n_ref, b * f_vid) for a, b in points]
        result = register_pair(ref_n, scaled_side(video, f_vid), p, pairs, check_iou=False)
        # the matched keypoints' scale where they suffice: the ICP's is biased by the closures
        feat = result.feature_scale_ratio
        ratio = float(result.scale_ratio if feat is None else feat)
        rounds.append({"scale": f_vid / n_ref, "scale_ratio": ratio,
                       "by": "icp" if feat is None else "features",
                       "icp_scale_ratio": result.scale_ratio, "iou_mean": result.best.iou_mean,
                       "wall_s": round(result.wall_s, 2)})  # fmt: skip
        if abs(ratio - 1.0) < SCALE_TOL:
            break
        rel *= ratio
    best = result.best
    if best.iou_mean < p.min_iou:
        raise ReconstructionError(
            f"registration of video {video.name!r} onto {ref.name!r} (no metric scale, "
            f"{len(rounds)} rounds of its relative scale) failed: the best fit ({best.label}) "
            f"reaches silhouette IoU {best.iou_mean:.3f} < register.min_iou {p.min_iou}: the "
            "captures do not overlap enough, show different objects, or a mask/partial mesh "
            "is bad; a board in view gives both videos a known scale",
            video=video.name)  # fmt: skip
    if abs(ratio - 1.0) >= SCALE_TOL:
        result.warnings.append(f"the relative scale did not settle in {MAX_ROUNDS} rounds (last "
                               f"ratio {ratio:.4f}): its sigma includes what is left")  # fmt: skip
    sigma = math.hypot(p.scale_sigma_floor, ratio - 1.0)
    return UnscaledResult(result, sfm_transform(best.ref_from_video, n_ref, f_vid),
                          f_vid / n_ref, sigma, {ref.name: n_ref, video.name: f_vid},
                          rounds)  # fmt: skip
