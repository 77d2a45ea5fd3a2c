"""The turn about a continuous symmetry axis, told by the print.

A can (any solid of revolution) fits its partial meshes and its silhouettes equally well at
every turn about its axis, so FPFH + ICP leave that turn to chance: on the HOPE soup can the
best of 11 fits was 11 deg off, and the frames' photo-consistency, sharp within +-3 deg of
the truth, saw noise at all of them and picked the upside-down twin. The label fixes the
turn. Each video's own frames give its partial mesh a high-passed luminance (its print,
``SurfacePrint``); the turn about the axis whose prints correlate best wins (``spin``: a
full sweep, then finer steps about its best).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import open3d as o3d
from scipy.spatial import cKDTree

from pipeline.geometry import (
    make_transform,
    rotation_angle_deg,
    rotation_from_axis_angle,
    transform_points,
)
from pipeline.register.align import icp
from pipeline.register.validate import Silhouettes, ViewSet, high_pass, seen_luminance

SPIN_TEST_DEG = (20.0, 50.0, 90.0, 135.0)  # a box maps onto itself at 90/180 only
MAX_TEST_POINTS = 4000
CANDIDATE_FACTOR = 3.0  # an axis this close to a symmetry one is refined, then tested
MIN_PRINT_POINTS = 50
LUMA = np.array([0.299, 0.587, 0.114])


@dataclass
class SpinAxis:
    axis: np.ndarray  # [3] unit, reference frame
    centre: np.ndarray  # [3] a point on it

    def turn(self, angle_deg: float) -> np.ndarray:
        """[4, 4] rotation by ``angle_deg`` about the axis line."""
        r = rotation_from_axis_angle(self.axis, np.radians(angle_deg))
        return make_transform(r, self.centre - r @ self.centre)

    def relates(self, a: np.ndarray, b: np.ndarray, deg: float, metres: float) -> bool:
        """Whether ref_from_video ``b`` is ``a`` turned about this axis (then spinning one
        reaches the other: one sweep serves both)."""
        d = b @ np.linalg.inv(a)
        axis_kept = np.degrees(np.arccos(np.clip(d[:3, :3] @ self.axis @ self.axis, -1, 1)))
        centre_kept = np.linalg.norm(d[:3, :3] @ self.centre + d[:3, 3] - self.centre)
        return bool(axis_kept <= deg and centre_kept <= metres)


def spin_axes(cloud: o3d.geometry.PointCloud, voxel_m: float, seed: int = 0) -> list[SpinAxis]:
    """Axes about which the reference's cloud (with normals) maps onto itself at every test
    angle (mean nearest-neighbour distance within ``voxel_m``, the cloud's own spacing):
    the axis of a can or a bottle; none for a box. Candidates are its principal axes,
    each made exact by ICP of the cloud turned 90 deg onto itself (``_refine_axis``): the
    centroid and principal axes of a partial cloud are a few degrees and mm off it."""
    points = np.asarray(cloud.points)
    rng = np.random.default_rng(seed)
    pts = points[rng.permutation(len(points))[:MAX_TEST_POINTS]]
    centre = pts.mean(0)
    _, _, axes = np.linalg.svd(pts - centre, full_matrices=False)
    tree = cKDTree(points)

    def residual(a: SpinAxis) -> float:
        return max(tree.query(transform_points(a.turn(d), pts))[0].mean() for d in SPIN_TEST_DEG)

    out = []
    for axis in axes:
        cand = SpinAxis(axis / np.linalg.norm(axis), centre)
        if residual(cand) > CANDIDATE_FACTOR * voxel_m:
            continue
        cand = _refine_axis(cand, cloud, voxel_m)
        if cand is not None and residual(cand) <= voxel_m:
            out.append(cand)
    return out


def _refine_axis(cand: SpinAxis, cloud: o3d.geometry.PointCloud,
                 voxel_m: float) -> SpinAxis | None:  # fmt: skip
    """The screw axis of the cloud turned 90 deg about ``cand`` and ICP'd back onto itself:
    about a true symmetry axis ICP keeps the turn (nothing pulls it back) and corrects the
    axis; a box snaps back to 0 (None) or to 90 deg about its own axis."""
    turn = cand.turn(90.0)
    fit, *_ = icp(cloud, cloud, turn, [3 * voxel_m, voxel_m], 30)  # cloud -> itself
    r, t = fit[:3, :3], fit[:3, 3]
    if rotation_angle_deg(r) < 10.0:
        return None
    w, v = np.linalg.eig(r)
    axis = np.real(v[:, int(np.argmin(np.abs(w - 1.0)))])
    axis = axis / np.linalg.norm(axis) * np.sign(axis @ cand.axis)
    # points on the axis: (I - R) c = t; the one nearest the candidate's centre
    c, *_ = np.linalg.lstsq(np.eye(3) - r, t, rcond=1e-6)
    c = c + ((cand.centre - c) @ axis) * axis
    return SpinAxis(axis, c)


@dataclass
class SurfacePrint:
    """A partial mesh's print: its points [N, 3] (own board frame) and their high-passed
    luminance [N] (shading and exposure removed, see validate.high_pass)."""

    points: np.ndarray
    values: np.ndarray

    @classmethod
    def from_frames(cls, sil: Silhouettes, points: np.ndarray, normals: np.ndarray,
                    views: ViewSet, offset_m: float) -> SurfacePrint | None:  # fmt: skip
        """What the video's own frames (with images) show at its mesh's points."""
        lum, count = seen_luminance(sil, points, normals, views, np.eye(4), offset_m)
        return cls._of(points[count > 0], lum[count > 0])

    @classmethod
    def from_colors(cls, points: np.ndarray, rgb: np.ndarray | None) -> SurfacePrint | None:
        """The partial mesh's own colours (blurrier than the frames): without frames."""
        return None if rgb is None else cls._of(points, np.asarray(rgb) @ LUMA)

    @classmethod
    def _of(cls, points: np.ndarray, lum: np.ndarray) -> SurfacePrint | None:
        if len(points) < MIN_PRINT_POINTS:
            return None
        values = high_pass(points, lum)
        return cls(points, values) if values.std() > 1e-6 else None


def print_corr(ref: SurfacePrint, ref_tree: cKDTree, video: SurfacePrint,
               ref_from_video: np.ndarray, max_dist_m: float) -> float:  # fmt: skip
    """Pearson correlation of the two prints at the video's points moved by the 4x4 and
    their nearest reference points (within ``max_dist_m``); -1 without overlap."""
    moved = video.points @ ref_from_video[:3, :3].T + ref_from_video[:3, 3]
    dist, idx = ref_tree.query(moved, distance_upper_bound=max_dist_m)
    ok = np.isfinite(dist)
    if ok.sum() < MIN_PRINT_POINTS:
        return -1.0
    a, b = video.values[ok], ref.values[idx[ok]]
    if a.std() < 1e-9 or b.std() < 1e-9:
        return -1.0
    return float(np.corrcoef(a, b)[0, 1])


def spin(ref: SurfacePrint, video: SurfacePrint, ref_from_video: np.ndarray, axis: SpinAxis,
         step_deg: float, max_dist_m: float) -> tuple[np.ndarray, float, float]:  # fmt: skip
    """``ref_from_video`` turned about ``axis`` to the best print correlation: every
    ``step_deg`` round the axis, then quarter steps about the best. Returns (the turned
    4x4, the turn in degrees, its correlation)."""
    tree = cKDTree(ref.points)

    def score(a: float) -> float:
        return print_corr(ref, tree, video, axis.turn(a) @ ref_from_video, max_dist_m)

    coarse = np.arange(0.0, 360.0, step_deg)
    best = float(coarse[int(np.argmax([score(a) for a in coarse]))])
    fine = best + np.arange(-4, 5) * step_deg / 4
    scores = [score(a) for a in fine]
    angle = float(fine[int(np.argmax(scores))])
    angle = (angle + 180.0) % 360.0 - 180.0
    return axis.turn(angle) @ ref_from_video, angle, float(max(scores))


def spin_fits(fits: list[tuple], axes: list[SpinAxis], ref: SurfacePrint, video: SurfacePrint,
              step_deg: float, max_dist_m: float, deg: float = 5.0,
              metres: float = 0.005) -> list[tuple]:  # fmt: skip
    """Every fit (label, ref_from_video, *rest) turned to its best print about each axis.
    Fits that are one another turned about an axis give one sweep (the first of them in
    the order given: the best fitness first); the others are dropped."""
    for axis in axes:
        out: list[tuple] = []
        for label, t, *rest in fits:
            if any(axis.relates(t, o[1], deg, metres) for o in out):
                continue  # the same fit but for the turn: already swept
            turned, angle, _ = spin(ref, video, t, axis, step_deg, max_dist_m)
            out.append((f"{label} spun {angle:+.1f}deg", turned, *rest))
        fits = out
    return fits
