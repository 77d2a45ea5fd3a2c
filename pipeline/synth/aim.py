"""Keep the board out of view over part of a video (``synth.board_visible_frac``).

The first ``board_visible_frac`` of the frames keep the planned aim; after a short ease-in
the camera turns about its own centre, away from the board and towards the object, by
the smallest angle that takes a board corner out of the image (plus a little), never so
far that the object leaves it. Where no such turn exists the board stays in view, so the
share of frames with the board in view is approximate.
"""

from __future__ import annotations

import numpy as np

from pipeline.board import board_center, board_points
from pipeline.cameras import Intrinsics
from pipeline.geometry import make_transform, rotation_from_axis_angle
from pipeline.params import BoardParams
from pipeline.projection import project

RAMP_FRAC = 0.08  # share of the video over which the turn eases in
TURNS_DEG = np.arange(0.0, 60.0, 1.0)  # candidate turns, smallest first
EXTRA_DEG = 3.0  # past the turn that first hides a corner: off the edge, not on it
OBJECT_POINTS = 400  # object vertices checked for staying in view


def inside(intr: Intrinsics, cam_from_world, pts, margin_px: float, min_z_m: float) -> bool:
    uv, z = project(pts, intr, cam_from_world)
    lim = np.array([intr.width - 1, intr.height - 1]) - margin_px
    return bool(np.all(z > min_z_m) and np.all(uv >= margin_px) and np.all(uv <= lim))


def corners_in_view(intr: Intrinsics, cam_from_world: np.ndarray, corners: np.ndarray) -> bool:
    """Every inner corner of the board [K, 3] projects inside the image (occlusion aside)."""
    return inside(intr, cam_from_world, corners, 0.0, 1e-3)


def _turned(cam_from_world: np.ndarray, axis_cam: np.ndarray, deg: float) -> np.ndarray:
    return make_transform(rotation_from_axis_angle(axis_cam, -np.radians(deg)),
                          np.zeros(3)) @ cam_from_world  # fmt: skip


def _turn_deg(intr, cfw, board, object_pts, margin_px, weight) -> tuple[np.ndarray, float]:
    """(axis in camera coordinates, turn) for one frame; weight in (0, 1] eases it in."""
    b = cfw[:3, :3] @ board_center(board) + cfw[:3, 3]
    corners = board_points(board)  # [K, 3], once for every candidate turn
    o = cfw[:3, :3] @ object_pts.mean(0) + cfw[:3, 3]
    axis = np.cross(b / np.linalg.norm(b), o / np.linalg.norm(o))
    if np.linalg.norm(axis) < 1e-9:
        return np.array([1.0, 0, 0]), 0.0
    need, limit = None, 0.0
    for deg in TURNS_DEG:
        c = _turned(cfw, axis, deg)
        if not inside(intr, c, object_pts, margin_px, 0.05):
            break
        limit = deg
        if need is None and not corners_in_view(intr, c, corners):
            need = deg
    goal = limit if need is None else need + EXTRA_DEG
    return axis, min(weight * goal, limit)


def hide_board(
    cam_from_world: np.ndarray, intr: Intrinsics, board: BoardParams,
    object_world_pts: np.ndarray, visible_frac: float, margin_px: float,
) -> np.ndarray:
    """cam_from_world [N, 4, 4] turned away from the board after ``visible_frac``."""
    out = cam_from_world.copy()
    n = len(out)
    if visible_frac >= 1 or n < 2:
        return out
    step = max(1, len(object_world_pts) // OBJECT_POINTS)
    pts = np.asarray(object_world_pts, float)[::step]
    s = np.arange(n) / (n - 1)
    ramp = np.clip((s - visible_frac) / RAMP_FRAC, 0, 1)
    weight = ramp * ramp * (3 - 2 * ramp)  # smoothstep
    for i in np.flatnonzero(weight > 0):
        axis, deg = _turn_deg(intr, out[i], board, pts, margin_px, weight[i])
        out[i] = _turned(out[i], axis, deg)
    return out
