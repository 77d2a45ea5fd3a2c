"""Fine registration by the frames' SIFT matches as rays: the last step of ``register``.

A matched pair is the same print seen by a camera of each video. Its two rays (each in its
video's metric board frame) meet only where ``ref_from_video`` is right, so the fit that
makes all rays meet is found without the partial meshes, whose faces stand a few tenths of
a millimetre out and whose ends are guessed by the field. ICP, the table contact and the
silhouettes all go through those meshes and the masks, and on nine kept projects they
placed the flipped video up to 1.2 mm too high (|z| 0.55 mm on average against the truth);
after the rays' shift |z| is 0.23 mm on average (docs/benchmarks.md).

Each pair gives the midpoint of its rays' closest points; its residual is that point's
distance from each ray over its depth, times the frame's focal length: pixels. The fit
is a shift (and with ``turn`` a rotation about the matches' centroid), by Huber-robust
least squares (scipy), from the chosen hypothesis; pairs off by more than ``outlier_px``
are dropped and the fit repeated.

The shift alone is the default's first choice (``register.feature_refine: auto``; it
turns too only where the shift leaves the rays far apart, ``fit_by_rays``). Each pair pins one
direction only (across its epipolar plane), and the turn came out 0.4-1.0 deg off on the
Fuze bottle and the HOPE soup, 5-6 times its own standard error, where the shapes had it
within 0.2-0.46 deg: the videos' cameras carry small systematic errors that a turn absorbs.
The shift with the shape's turn moved the object's points closer to the truth on all nine
kept projects with matches (rms 0.90 -> 0.52 mm on average), the full fit on four of five.

Only the directions the rays pin move: those whose standard error (from the residuals'
Jacobian and RMS, ``pinned_directions``) is at most ``max_std_m``. The HOPE cream cheese
is seen almost face-on on its two large sides, its rays pinned one direction to 0.42 mm
only, and the fit shifted 2.9 mm along it (silhouette IoU 0.95 -> 0.87, a registration
error); with the cut it shifts 0.58 mm and the points come 1.01 -> 0.60 mm rms closer.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.optimize import least_squares
from scipy.spatial.transform import Rotation

from pipeline.geometry import rotation_angle_deg, transform_points
from pipeline.register.features import FeatureCloud

# auto: the turn too where it brings the rays' median under this share of the shift's.
# The fresh demo's 1.71 deg ICP turn: 0.08 vs 0.30 px (the turn then 0.15 deg off); on the
# nine kept projects 0.69-1.1 of it, and on the soup and Fuze, where the full fit's turn
# was the worse one, 1.08-1.1
AUTO_TURN_RATIO = 0.5


@dataclass
class RayFit:
    ref_from_video: np.ndarray  # [4, 4] rigid
    n_pairs: int  # kept after the outlier cut
    median_px_before: float  # at the given fit
    median_px: float  # at this one
    moved_deg: float  # from the given fit
    moved_m: float  # the matches' centroid moved by
    std_m: list[float] | None = None  # standard errors of its directions (pinned_directions)

    def to_dict(self) -> dict:
        return {"n_pairs": self.n_pairs, "median_px_before": round(self.median_px_before, 3),
                "median_px": round(self.median_px, 3), "moved_deg": round(self.moved_deg, 4),
                "moved_mm": round(self.moved_m * 1e3, 3),
                "std_mm": None if self.std_m is None else [round(v * 1e3, 4)
                                                           for v in self.std_m]}  # fmt: skip


def midpoints(oa: np.ndarray, da: np.ndarray, ob: np.ndarray, db: np.ndarray) -> np.ndarray:
    """Midpoints [N, 3] of the closest points of rays o + s d (unit d, [N, 3] each)."""
    w = oa - ob
    b = (da * db).sum(1)
    d, e = (da * w).sum(1), (db * w).sum(1)
    den = np.maximum(1.0 - b * b, 1e-12)  # parallel rays: no depth, a huge residual
    s, u = (b * e - d) / den, (e - b * d) / den
    return 0.5 * (oa + s[:, None] * da + ob + u[:, None] * db)


def ray_error_px(x: np.ndarray, o: np.ndarray, d: np.ndarray, focal_px: np.ndarray) -> np.ndarray:
    """How far points ``x`` [N, 3] lie off rays (o, unit d) as seen from o: pixels [N]."""
    r = x - o
    depth = (r * d).sum(1)
    off = np.linalg.norm(r - depth[:, None] * d, axis=1)
    return off / np.maximum(depth, 1e-6) * focal_px


def _moved(x: np.ndarray, start: np.ndarray, centre: np.ndarray) -> np.ndarray:
    """``start`` turned by rotation vector x[:3] about ``centre`` and shifted by x[3:]."""
    r = Rotation.from_rotvec(x[:3]).as_matrix()
    out = np.eye(4)
    out[:3, :3] = r @ start[:3, :3]
    out[:3, 3] = r @ (start[:3, 3] - centre) + centre + x[3:]
    return out


def pair_residuals_px(ref_from_video: np.ndarray, a: tuple, b: tuple) -> np.ndarray:
    """[2N] pixel residuals of pairs (``a``: reference rays (origins, unit directions,
    focal px), ``b``: the video's, in its own frame) under ``ref_from_video``."""
    r, t = ref_from_video[:3, :3], ref_from_video[:3, 3]
    ob, db = b[0] @ r.T + t, b[1] @ r.T
    x = midpoints(a[0], a[1], ob, db)
    return np.concatenate([ray_error_px(x, a[0], a[1], a[2]), ray_error_px(x, ob, db, b[2])])


def _rays(cloud: FeatureCloud, idx: np.ndarray) -> tuple:
    return cloud.origins[idx], cloud.directions[idx], cloud.focal_px[idx]


def refine_by_rays(
    ref: FeatureCloud, video: FeatureCloud, pairs: np.ndarray, ref_from_video: np.ndarray,
    tol_m: float, turn: bool = False, max_std_m: float = 2.5e-4, huber_px: float = 1.0,
    outlier_px: float = 3.0, min_pairs: int = 12,
) -> RayFit | None:
    """The shift (``turn``: and rotation) of ``ref_from_video`` that makes the matched rays
    meet; the pairs are those it maps within ``tol_m`` on the partial meshes (its support).
    None with fewer than ``min_pairs`` of them or without rays."""
    start = np.asarray(ref_from_video, float)
    if not len(pairs) or ref.origins is None or video.origins is None:
        return None
    near = ref.points[pairs[:, 0]]
    moved = video.points[pairs[:, 1]] @ start[:3, :3].T + start[:3, 3]
    keep = pairs[np.linalg.norm(moved - near, axis=1) < tol_m]
    if len(keep) < min_pairs:
        return None
    centre = ref.points[keep[:, 0]].mean(0)
    before = float(np.median(pair_residuals_px(start, _rays(ref, keep[:, 0]),
                                               _rays(video, keep[:, 1]))))  # fmt: skip
    best = start

    def full(x: np.ndarray) -> np.ndarray:  # [6] rotation vector (rad), shift (m)
        return x if turn else np.concatenate([np.zeros(3), x])

    for _ in range(2):  # fit, drop the pairs it leaves far off, fit again
        a, b = _rays(ref, keep[:, 0]), _rays(video, keep[:, 1])
        sol = least_squares(lambda x, a=a, b=b, t=best: pair_residuals_px(
            _moved(full(x), t, centre), a, b), np.zeros(6 if turn else 3), loss="huber",
            f_scale=huber_px, x_scale=1e-3)  # fmt: skip
        best = _moved(full(sol.x), best, centre)
        res = pair_residuals_px(best, a, b).reshape(2, -1).max(0)  # [N] the worse of both
        inliers = res < outlier_px
        if inliers.all() or inliers.sum() < min_pairs:
            break
        keep = keep[inliers]
    a, b = _rays(ref, keep[:, 0]), _rays(video, keep[:, 1])
    # the step from the start, in the pinned directions only
    x_fit = _params_between(start, best, centre, turn)
    scale = np.array(([_rms_radius(ref.points[keep[:, 0]], centre)] * 3 if turn else [])
                     + [1.0] * 3)  # rotation in metres at the matches' RMS radius  # fmt: skip
    std_m, basis = pinned_directions(lambda x: pair_residuals_px(_moved(full(x), start, centre),
                                                                 a, b), x_fit, scale)  # fmt: skip
    kept = basis[:, std_m <= max_std_m]
    x_kept = scale**-1 * (kept @ (kept.T @ (scale * x_fit)))
    best = _moved(full(x_kept), start, centre)
    final = pair_residuals_px(best, a, b)
    shift = transform_points(best @ np.linalg.inv(start), centre[None])[0] - centre
    return RayFit(best, len(keep), before, float(np.median(final)),
                  rotation_angle_deg(best[:3, :3] @ start[:3, :3].T),
                  float(np.linalg.norm(shift)), std_m.tolist())  # fmt: skip


def _rms_radius(points: np.ndarray, centre: np.ndarray) -> float:
    return float(np.sqrt(((points - centre) ** 2).sum(1).mean()))


def _params_between(start: np.ndarray, end: np.ndarray, centre: np.ndarray, turn: bool):
    """x with ``_moved(x, start, centre) == end`` (rotation vector, shift; shift only)."""
    r = end[:3, :3] @ start[:3, :3].T
    w = Rotation.from_matrix(r).as_rotvec()
    t = end[:3, 3] - (r @ (start[:3, 3] - centre) + centre)
    return np.concatenate([w, t]) if turn else t


def pinned_directions(residuals, x: np.ndarray, scale: np.ndarray, h: float = 1e-6):
    """Standard errors [K] (metres: rotations at ``scale``) of the fit's eigen-directions
    and those directions [K, K] (columns, in scaled units ``scale * x``): from the
    residuals' Jacobian at x (finite differences) and their RMS."""
    r0 = residuals(x)
    steps = np.eye(len(x)) * h / scale  # [K, K] rows: h in each scaled coordinate
    jac = np.stack([(residuals(x + dx) - r0) / h for dx in steps], 1)  # [2N, K]
    sigma2 = float(np.mean(r0**2))
    lam, vec = np.linalg.eigh(jac.T @ jac)
    return np.sqrt(sigma2 / np.maximum(lam, 1e-300)), vec


def fit_by_rays(ref: FeatureCloud, video: FeatureCloud, pairs: np.ndarray,
                ref_from_video: np.ndarray, tol_m: float,
                mode: str) -> tuple[RayFit | None, RayFit | None]:  # fmt: skip
    """``mode`` shift | full | auto -> (the fit, the other one auto tried and did not take).
    auto: the shift, or the full fit where its median is under ``AUTO_TURN_RATIO`` of the
    shift's (the shape's turn was off, and only a turn brings the rays together)."""
    fit = refine_by_rays(ref, video, pairs, ref_from_video, tol_m, turn=mode == "full")
    if mode != "auto" or fit is None:
        return fit, None
    turned = refine_by_rays(ref, video, pairs, ref_from_video, tol_m, turn=True)
    if turned is not None and turned.median_px < AUTO_TURN_RATIO * fit.median_px:
        return turned, fit
    return fit, turned
