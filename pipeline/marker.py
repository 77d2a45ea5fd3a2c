"""Metric scale and the board (gravity) frame of one video from board detections + SfM.

Main method: triangulate every board corner from all registered frames that see
it (multi-view DLT, then Gauss-Newton on reprojection error), fit the similarity
``world_from_sfm`` board-world <- SfM with Umeyama and MAD outlier rejection;
its scale factor is metres per SfM unit. A bootstrap over frames gives the
scale's uncertainty.

The paper's method, for comparison: per frame, PnP gives the metric distance from
the camera to the board, the SfM reconstruction the same distance in SfM units;
the scale is the mean ratio over frames (``pipeline.marker_pnp``, with the
camera-centres check; both are reported beside the main scale).
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from pipeline.board import (
    BoardDetection,
    board_points,
    resolve_symmetric,
    spans_plane,
)
from pipeline.cameras import CameraSet
from pipeline.errors import ReconstructionError
from pipeline.geometry import (
    similarity_scale,
    transform_points,
    umeyama,
)
from pipeline.marker_pnp import MIN_CORNERS_FIT, PaperScale, centres_scale, paper_scale
from pipeline.params import BoardParams, MarkerParams
from pipeline.triangulation import (
    Observations,
    build_observations,
    reprojection_errors_px,
    triangulate,
)

SCHEMA = "neuralmeshing.marker/1"
# Single detections closer than this to their corner's projection are never dropped:
# sub-pixel disagreement is SfM pose noise, misdetections (occlusion) are pixels off.
OBS_FLOOR_PX = 1.0


# --- similarity fit ------------------------------------------------------------------


def robust_similarity(
    source: np.ndarray, target: np.ndarray, outlier_mad: float, floor: float
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Umeyama ``target_from_source`` rejecting points whose residual exceeds
    median + outlier_mad * 1.4826 MAD (MAD floored at ``floor``, target units).

    Returns (T 4x4, inliers [N] bool, residuals [N]).
    """
    inl = np.ones(len(source), bool)
    for _ in range(20):
        t = umeyama(source[inl], target[inl])
        res = np.linalg.norm(transform_points(t, source) - target, axis=1)
        med = np.median(res[inl])
        mad = 1.4826 * np.median(np.abs(res[inl] - med))
        new = res <= med + outlier_mad * max(mad, floor)
        if new.sum() < MIN_CORNERS_FIT or np.array_equal(new, inl):
            break
        inl = new
    return t, inl, res


@dataclass
class Fit:
    world_from_sfm: np.ndarray  # 4x4
    ids: np.ndarray  # [M] corners triangulated
    points_sfm: np.ndarray  # [M, 3]
    inliers: np.ndarray  # [M] bool
    residuals_m: np.ndarray  # [M]
    n_few_views: int
    obs_used: np.ndarray  # [O] bool: observation kept by the per-observation outlier test


def observation_residuals_px(obs: Observations, points_sfm: np.ndarray) -> np.ndarray:
    """Reprojection error of each observation in ideal (undistorted) pixels. [O]

    Cheap stand-in for :func:`reprojection_errors_px` (lens distortion changes pixel
    distances by a few percent at most) used inside the outlier loop."""
    pose = obs.cam_from_sfm[obs.obs_frame]  # [O, 4, 4]
    xc = np.einsum("oij,oj->oi", pose[:, :3, :3], points_sfm[obs.obs_point]) + pose[:, :3, 3]
    focal = np.array([[k.fx, k.fy] for k in obs.intrinsics])[obs.obs_frame]  # [O, 2]
    with np.errstate(divide="ignore", invalid="ignore"):
        r = (xc[:, :2] / xc[:, 2:3] - obs.obs_xy) * focal
    return np.linalg.norm(r, axis=1)


def triangulate_robust(
    obs: Observations,
    frame_weights: np.ndarray | None,
    min_views: int,
    outlier_mad: float,
    floor_px: float = OBS_FLOOR_PX,
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """:func:`triangulate`, dropping single observations whose reprojection error is past
    max(median + outlier_mad * 1.4826 MAD, floor_px) over all used observations, and again.

    A corner the detector misplaces in a few frames (the object occluding its
    neighbourhood) keeps its good views instead of being lost as a whole.
    Returns (points_sfm [P, 3], valid [P], obs_used [O] bool).
    """
    w0 = np.ones(len(obs.obs_point)) if frame_weights is None else frame_weights[obs.obs_frame]
    used = w0 > 0
    pts, valid = triangulate(obs, w0, min_views)
    for _ in range(3):
        res = observation_residuals_px(obs, pts)
        ok = used & valid[obs.obs_point]
        if ok.sum() < 2:
            break
        med = np.median(res[ok])
        mad = 1.4826 * np.median(np.abs(res[ok] - med))
        new = (w0 > 0) & (res <= max(med + outlier_mad * mad, floor_px))
        if np.array_equal(new, used):
            break
        used = new
        pts, valid = triangulate(obs, w0 * used, min_views)
    return pts, valid, used & valid[obs.obs_point]


def fit_world_from_sfm(
    obs: Observations,
    board: BoardParams,
    params: MarkerParams,
    weights: np.ndarray | None = None,
    obs_used: np.ndarray | None = None,
) -> Fit | None:
    """Triangulate (frame ``weights`` [F]) and fit the board. ``obs_used`` [O]: keep
    this observation selection instead of running the per-observation outlier test."""
    if obs_used is None:
        pts, valid, obs_used = triangulate_robust(
            obs, weights, params.min_views_per_corner, params.outlier_mad
        )
    else:
        w = obs_used * (1.0 if weights is None else weights[obs.obs_frame])
        pts, valid = triangulate(obs, w, params.min_views_per_corner)
    ids = obs.point_ids[valid]
    if len(ids) < MIN_CORNERS_FIT or not spans_plane(board, ids):
        return None
    # floor: a residual spread below 0.1 % of a square is noise-free data, not a signal
    t, inl, res = robust_similarity(
        pts[valid], board_points(board)[ids], params.outlier_mad, 1e-3 * board.square_m
    )
    return Fit(t, ids, pts[valid], inl, res, int((~valid).sum()), obs_used)


def bootstrap_scales(
    obs: Observations, board: BoardParams, params: MarkerParams, obs_used: np.ndarray
) -> np.ndarray:
    """Scale of the fit on frames resampled with replacement, keeping the observation
    selection ``obs_used`` [O] of the full fit. [<= params.bootstrap]"""
    rng = np.random.default_rng(params.seed)
    n = len(obs.frames)
    out = []
    for _ in range(params.bootstrap):
        weights = np.bincount(rng.integers(0, n, n), minlength=n).astype(float)
        fit = fit_world_from_sfm(obs, board, params, weights, obs_used)
        if fit is not None:
            out.append(similarity_scale(fit.world_from_sfm))
    return np.array(out)


# --- the result ----------------------------------------------------------------------


def _stats(x: np.ndarray, *keys: str) -> dict:
    x = np.asarray(x, float)
    funcs = {"median": np.median, "rms": lambda v: np.sqrt(np.mean(v**2)), "max": np.max}
    return {k: (float(funcs[k](x)) if len(x) else None) for k in keys}


@dataclass
class MarkerResult:
    video: str
    scaled: bool
    board: BoardParams
    world_from_sfm: np.ndarray  # 4x4; identity when unscaled
    frames_detected: list[str]
    n_frames_searched: int
    scale: float | None = None  # metres per SfM unit
    scale_sigma_bootstrap: float | None = None  # std over frames resampled: noise only
    scale_sigma_systematic: float | None = None  # params.systematic_rel_sigma * scale
    centres_scale: float | None = None  # see centres_scale()
    n_corners_used: int = 0
    n_corners_rejected: int = 0  # by the outlier test
    n_corners_few_views: int = 0  # seen in fewer than min_views_per_corner frames
    n_observations_rejected: int = 0  # single corner detections past the outlier test
    fit_residuals_m: np.ndarray = field(default_factory=lambda: np.zeros(0))  # [n_used]
    reprojection_px: np.ndarray = field(default_factory=lambda: np.zeros(0))  # [O used]
    paper: PaperScale | None = None
    reason: str | None = None  # why unscaled
    warnings: list[str] = field(default_factory=list)
    scale_source: str = "board"  # board | cameras (metric camera file) | none (unscaled)

    @property
    def board_frame(self) -> bool:
        """World = the board frame (z up, table z = 0): only a board gives one."""
        return self.scaled and self.scale_source == "board"

    @property
    def scale_sigma(self) -> float | None:
        """sqrt(bootstrap^2 + model^2 + systematic^2), metres per SfM unit."""
        parts = [self.scale_sigma_bootstrap, self.scale_sigma_model, self.scale_sigma_systematic]
        parts = [x for x in parts if x is not None]
        return float(np.sqrt(sum(x * x for x in parts))) if parts else None

    @property
    def scale_rel_sigma(self) -> float | None:
        return None if self.scale_sigma is None else self.scale_sigma / self.scale

    @property
    def scale_sigma_model(self) -> float | None:
        """|board-local scale - camera-centres scale| (see centres_scale)."""
        return None if self.centres_scale is None else abs(self.centres_scale - self.scale)

    @property
    def disagreement_rel(self) -> float | None:
        """(paper - main) / main."""
        return None if self.paper is None else (self.paper.scale - self.scale) / self.scale

    def to_dict(self) -> dict:
        paper = self.paper
        return {
            "schema": SCHEMA,
            "video": self.video,
            "scaled": self.scaled,
            "scale_source": self.scale_source,
            "board_frame": self.board_frame,
            "reason": self.reason,
            "board": self.board.model_dump(),
            "world_from_sfm": np.asarray(self.world_from_sfm).tolist(),
            "scale": self.scale,
            "scale_sigma": self.scale_sigma,
            "scale_rel_sigma": self.scale_rel_sigma,
            "scale_sigma_bootstrap": self.scale_sigma_bootstrap,
            "scale_sigma_model": self.scale_sigma_model,
            "scale_sigma_systematic": self.scale_sigma_systematic,
            "camera_centres_scale": self.centres_scale,
            "n_frames_searched": self.n_frames_searched,
            "n_frames_detected": len(self.frames_detected),
            "frames_detected": list(self.frames_detected),
            "n_corners_used": self.n_corners_used,
            "n_corners_rejected": self.n_corners_rejected,
            "n_corners_few_views": self.n_corners_few_views,
            "n_observations_rejected": self.n_observations_rejected,
            "fit_residual_m": _stats(self.fit_residuals_m, "median", "rms", "max"),
            "reprojection_px": _stats(self.reprojection_px, "median", "rms"),
            "paper_method": {
                "scale": paper.scale if paper else None,
                "n_frames": len(paper.ratios) if paper else 0,
                "std": paper.std if paper else None,
            },
            "disagreement_rel": self.disagreement_rel,
            "warnings": list(self.warnings),
        }

    def metrics(self) -> dict:
        """Flat numbers for ``dvc metrics``."""
        d = self.to_dict()
        return {
            "scaled": self.scaled,
            "scale_source": self.scale_source,
            "scale": self.scale,
            "scale_rel_sigma": self.scale_rel_sigma,
            "disagreement_rel": self.disagreement_rel,
            "fit_residual_rms_m": d["fit_residual_m"]["rms"],
            "reprojection_rms_px": d["reprojection_px"]["rms"],
            "n_frames_detected": len(self.frames_detected),
            "n_corners_used": self.n_corners_used,
        }


def estimate_marker(
    detections: dict[str, BoardDetection],
    cameras: CameraSet,
    params: MarkerParams,
    video: str = "",
) -> MarkerResult:
    """``world_from_sfm`` from board detections in the registered frames of ``cameras``.

    ``detections``: frame name -> detection, for every frame where the board was
    found (frames not in ``cameras`` are ignored). Raises ReconstructionError when
    the board is not usable, unless ``params.required`` is false: then the result
    is explicitly unscaled.
    """
    board = params.board
    detections = {n: d for n, d in detections.items() if n in cameras.names}
    frames = [n for n in cameras.names if n in detections]
    base = {"video": video, "board": board, "frames_detected": frames,
            "n_frames_searched": len(cameras)}  # fmt: skip
    warnings = []
    if any(d.ambiguous for d in detections.values()):
        detections = resolve_symmetric(detections, cameras, board)
        warnings.append(
            f"board {board.squares_x}x{board.squares_y} squares is 180-degree symmetric "
            "(squares_x + squares_y even): the world frame is fixed only up to that rotation; "
            "use an odd+even board or a ChArUco board"
        )
    fit = None
    if len(frames) >= params.min_frames:
        obs = build_observations(detections, cameras)
        fit = fit_world_from_sfm(obs, board, params)
    if fit is None:
        what = (
            f"board found in {len(frames)} of {len(cameras)} registered frames "
            f"(marker.min_frames = {params.min_frames})"
            if len(frames) < params.min_frames
            else f"fewer than {MIN_CORNERS_FIT} board corners were seen in "
            f">= {params.min_views_per_corner} frames ({len(frames)} frames with a board)"
        )
        reason = (
            f"{what}: check marker.board (kind {board.kind!r}; squares_x/squares_y count "
            "squares, not inner corners; for ChArUco also dictionary, marker_m and "
            "legacy_pattern, true for boards with an even number of rows printed by OpenCV "
            "< 4.6 or calib.io) and that the board is visible (a checkerboard: all of it), "
            "sharp and not too oblique in enough frames"
        )
        if params.required:
            raise ReconstructionError(
                reason + "; or give metric cameras (videos.<id>.cameras, cameras_unit_m), or "
                "set marker.required: false to go on unscaled (a mesh in the reference video's "
                "SfM units; without the board's table the masks need mask.method: box with "
                "videos.<id>.mask_box, or given masks in videos.<id>.masks)")
        return MarkerResult(scaled=False, world_from_sfm=np.eye(4), reason=reason,
                            warnings=warnings, scale_source="none", **base)  # fmt: skip
    scale = similarity_scale(fit.world_from_sfm)
    boots = bootstrap_scales(obs, board, params, fit.obs_used) if params.bootstrap else np.zeros(0)
    used = np.isin(obs.point_ids, fit.ids[fit.inliers])[obs.obs_point]  # [O]
    reproj = reprojection_errors_px(obs, _points_by_index(obs, fit))[used & fit.obs_used]
    fitted = np.isin(obs.point_ids, fit.ids)[obs.obs_point]
    point_world = board_points(board)[fit.ids[fit.inliers]].mean(0)
    point_sfm = fit.points_sfm[fit.inliers].mean(0)
    paper = paper_scale(obs, detections, board, point_world, point_sfm)
    return MarkerResult(
        scaled=True,
        world_from_sfm=fit.world_from_sfm,
        scale=scale,
        scale_sigma_bootstrap=float(boots.std(ddof=1)) if len(boots) > 1 else None,
        scale_sigma_systematic=params.systematic_rel_sigma * scale,
        centres_scale=centres_scale(obs, detections, board),
        n_corners_used=int(fit.inliers.sum()),
        n_corners_rejected=int((~fit.inliers).sum()),
        n_corners_few_views=fit.n_few_views,
        n_observations_rejected=int((fitted & ~fit.obs_used).sum()),
        fit_residuals_m=fit.residuals_m[fit.inliers],
        reprojection_px=reproj,
        paper=paper,
        warnings=warnings,
        **base,
    )


def camera_marker(
    cameras: CameraSet, unit_m: float, params: MarkerParams, video: str = ""
) -> MarkerResult:
    """The marker result of metric cameras (``unit_m`` metres per camera-file unit): the
    scale from the file, sigma ``params.cameras_rel_sigma``; no board, so the world keeps
    the file's axes (no z-up table frame)."""
    world_from_sfm = np.diag([unit_m, unit_m, unit_m, 1.0])
    return MarkerResult(
        video=video, scaled=True, board=params.board, world_from_sfm=world_from_sfm,
        frames_detected=[], n_frames_searched=len(cameras), scale=float(unit_m),
        scale_sigma_systematic=params.cameras_rel_sigma * unit_m, scale_source="cameras",
    )  # fmt: skip


def _points_by_index(obs: Observations, fit: Fit) -> np.ndarray:
    """Triangulated points laid out like obs.point_ids (zeros where not triangulated)."""
    out = np.zeros((len(obs.point_ids), 3))
    out[np.searchsorted(obs.point_ids, fit.ids)] = fit.points_sfm
    return out
