"""The turn about a continuous symmetry axis, told by the print.

A can (any solid of revolution) fits its partial meshes and its silhouettes equally well at
every turn about its axis, so FPFH + ICP leave that turn to chance: on the HOPE soup can the
best of 11 fits was 11 deg off, and the frames' photo-consistency, sharp within +-3 deg of
the truth, saw noise at all of them and picked the upside-down twin. The label fixes the
turn. Each video's own frames give its partial mesh a high-passed luminance (its print,
``SurfacePrint``); each fit is snapped onto the axis by the video's own one
(``snap_to_axis``), then the turn about it, with a slide along it, whose prints correlate
best wins (``spin``: a full sweep, then finer steps about its best).
"""

from __future__ import annotations

import functools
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
from pipeline.register.validate import LUMA, Silhouettes, ViewSet, high_pass, seen_luminance

SPIN_TEST_DEG = (20.0, 50.0, 90.0, 135.0)  # a box maps onto itself at 90/180 only
MAX_TEST_POINTS = 4000
ACCEPT_FACTOR = 2.0  # a partial mesh is a few voxels out of round: its axis is still found
CANDIDATE_FACTOR = 3.0  # an axis this close to a symmetry one is refined, then tested
MIN_PRINT_POINTS = 50
SLIDE_M = 0.005  # the slide along the axis searched with the turn (see spin)
SLIDE_STEP_M = 0.00125
COARSE_POINTS = 3000  # of the video's print, for the coarse grid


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
        if cand is not None and residual(cand) <= ACCEPT_FACTOR * voxel_m:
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

    @functools.cached_property
    def tree(self) -> cKDTree:  # built once, queried at every turn of every fit
        return cKDTree(self.points)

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


def print_corr(ref: SurfacePrint, video: SurfacePrint, ref_from_video: np.ndarray,
               max_dist_m: float) -> float:
    """Pearson correlation of the two prints at the video's points moved by the 4x4 and
    their nearest reference points (within ``max_dist_m``); -1 without overlap."""
    moved = transform_points(ref_from_video, video.points)
    dist, idx = ref.tree.query(moved, distance_upper_bound=max_dist_m)
    ok = np.isfinite(dist)
    if ok.sum() < MIN_PRINT_POINTS:
        return -1.0
    a, b = video.values[ok], ref.values[idx[ok]]
    if a.std() < 1e-9 or b.std() < 1e-9:
        return -1.0
    return float(np.corrcoef(a, b)[0, 1])


def spin(ref: SurfacePrint, video: SurfacePrint, ref_from_video: np.ndarray, axis: SpinAxis,
         step_deg: float, max_dist_m: float, slide_m: float = SLIDE_M,
         slide_step_m: float = SLIDE_STEP_M) -> tuple[np.ndarray, float, float, float]:  # fmt: skip
    """``ref_from_video`` turned about ``axis`` and slid along it to the best print
    correlation. The slide: the table contact trusts the lowest point of a partial mesh,
    and a quick field bulges there by up to ~3 mm, which puts the label as far off (on the
    HOPE soup can the right turn then scored noise). Every ``step_deg`` round the axis x
    every ``slide_step_m`` within +-``slide_m`` on a subsample of the video's print, then
    quarter steps about the best on all of it. Returns (the 4x4, the turn in degrees, the
    slide in metres, its correlation)."""
    rng = np.random.default_rng(0)
    sub = rng.permutation(len(video.points))[:COARSE_POINTS]
    coarse_print = SurfacePrint(video.points[sub], video.values[sub])

    def moved(a: float, h: float) -> np.ndarray:
        m = axis.turn(a)
        m[:3, 3] += h * axis.axis
        return m @ ref_from_video

    def best_of(cands, vp: SurfacePrint) -> tuple[tuple[float, float], float]:
        scores = [print_corr(ref, vp, moved(a, h), max_dist_m) for a, h in cands]
        k = int(np.argmax(scores))
        return cands[k], float(scores[k])

    slides = np.arange(-slide_m, slide_m + 1e-9, slide_step_m) if slide_m > 0 else [0.0]
    (a0, h0), _ = best_of([(a, h) for a in np.arange(0.0, 360.0, step_deg) for h in slides],
                          coarse_print)  # fmt: skip
    fine_slides = h0 + np.arange(-2, 3) * slide_step_m / 4 if slide_m > 0 else [0.0]
    (angle, slide), corr = best_of([(a0 + i * step_deg / 4, h) for i in range(-4, 5)
                                    for h in fine_slides], video)  # fmt: skip
    angle = (angle + 180.0) % 360.0 - 180.0
    return moved(angle, slide), angle, float(slide), corr


SNAP_MAX_DEG = 10.0  # a fit whose axes differ more is not this axis's (left as it is)
SNAP_MAX_M = 0.01


def snap_to_axis(ref_from_video: np.ndarray, video_axis: SpinAxis,
                 ref_axis: SpinAxis) -> np.ndarray | None:  # fmt: skip
    """``ref_from_video`` corrected so that the video's symmetry axis lands on the
    reference's line (a solid of revolution has one axis): the tilt and the offset that
    ICP leaves on bulging partial meshes, which a turn about the reference axis would
    carry along (2 mm off the axis, the label no longer correlates: its peak is +-2 deg
    wide, ~2 mm at a can's radius). The shift along the axis is kept (the table contact
    set it). None when the axes are further apart than a correction."""
    r = ref_from_video[:3, :3]
    d = r @ video_axis.axis
    a = ref_axis.axis * np.sign(d @ ref_axis.axis)
    tilt = np.degrees(np.arccos(np.clip(d @ a, -1.0, 1.0)))
    p = transform_points(ref_from_video, video_axis.centre[None])[0]
    off = p - ref_axis.centre
    q = ref_axis.centre + (off @ a) * a  # p's foot on the reference line
    if tilt > SNAP_MAX_DEG or np.linalg.norm(p - q) > SNAP_MAX_M:
        return None
    k = np.cross(d, a)
    fix = (rotation_from_axis_angle(k / np.linalg.norm(k), np.radians(tilt))
           if np.linalg.norm(k) > 1e-12 else np.eye(3))  # fmt: skip
    return make_transform(fix, q - fix @ p) @ ref_from_video


def _snapped(t: np.ndarray, video_axes: list[SpinAxis], axis: SpinAxis) -> np.ndarray:
    for va in video_axes:
        snapped = snap_to_axis(t, va, axis)
        if snapped is not None:
            return snapped
    return t


def spin_fits(fits: list[tuple], axes: list[SpinAxis], video_axes: list[SpinAxis],
              ref: SurfacePrint, video: SurfacePrint, step_deg: float, max_dist_m: float,
              deg: float = 5.0, metres: float = 0.005) -> list[tuple]:  # fmt: skip
    """Every fit (label, ref_from_video, *rest) snapped onto each reference axis (by the
    video's own symmetry axes, ``video_axes`` in its board frame, where one matches) and
    turned to its best print about it. Fits that are one another turned about an axis
    give one sweep (the first of them in the order given: the best fitness first); the
    others are dropped."""
    for axis in axes:
        out: list[tuple] = []
        for label, t, *rest in fits:
            t = _snapped(t, video_axes, axis)
            if any(axis.relates(t, o[1], deg, metres) for o in out):
                continue  # the same fit but for the turn: already swept
            turned, angle, slide, _ = spin(ref, video, t, axis, step_deg, max_dist_m)
            out.append((f"{label} spun {angle:+.1f}deg {1e3 * slide:+.1f}mm", turned, *rest))
        fits = out
    return fits
