"""What a user reads off a metric mesh: its size in mm with the scale's uncertainty, and
which parts of the surface no frame saw (where to film again)."""

from __future__ import annotations

import cv2
import numpy as np
import open3d as o3d

from pipeline.cameras import Intrinsics
from pipeline.geometry import triangle_areas

DIRECTIONS = {"+x": (1, 0, 0), "-x": (-1, 0, 0), "+y": (0, 1, 0), "-y": (0, -1, 0),
              "top (+z)": (0, 0, 1), "bottom (-z)": (0, 0, -1)}  # fmt: skip


def upright_box(vertices_m: np.ndarray) -> dict:
    """The upright box of vertices [V, 3] (board frame, z up), in metres: z from the table
    up, x/y the smallest rectangle around the footprint (cv2.minAreaRect; length >=
    width). Cheap: the minimal oriented box of a dense mesh takes seconds (8 s for a
    can's 100k vertices), so evaluation compares upright boxes only."""
    v = np.asarray(vertices_m, float)
    # in mm: OpenCV's rectangle fit rounds tiny coordinates
    (cx, cy), (a, b), yaw = cv2.minAreaRect((v[:, :2] * 1e3).astype(np.float32))
    return {"length": max(a, b) / 1e3, "width": min(a, b) / 1e3,
            "height": float(v[:, 2].max() - v[:, 2].min()),
            "yaw_deg": float(yaw if a >= b else yaw + 90.0), "center": (cx / 1e3, cy / 1e3)}


def pixel_at_object_m(
    center_m: np.ndarray, intrinsics: list[Intrinsics], cam_from_world: np.ndarray
) -> float:
    """Median over the frames (cam_from_world [C, 4, 4]) of what one pixel spans at the
    object's centre [3]: its depth over the focal length (0 without a camera in front)."""
    depth = cam_from_world[:, 2, :3] @ np.asarray(center_m, float) + cam_from_world[:, 2, 3]
    focal = np.array([(k.fx + k.fy) / 2 for k in intrinsics], float)
    ok = depth > 0
    return float(np.median(depth[ok] / focal[ok])) if ok.any() else 0.0


def object_dimensions(
    vertices_m: np.ndarray, rel_sigma: float, voxel_m: float = 0.0, pixel_m: float = 0.0,
    scaled: bool = True, board_frame: bool = True,
) -> dict:
    """Extents in mm of vertices [V, 3] (reference board frame, z up), two boxes:
    ``upright`` (``upright_box``) and ``oriented``: open3d's minimal oriented box.
    sigma_mm, in quadrature: the scale's relative sigma times the extent, half a
    marching-cubes voxel (the surface's quantisation), and a pixel at the object for each
    of the extent's two sides (``pixel_m``, ``pixel_at_object_m``): the silhouettes place
    a side to about a pixel. Without that term the demo box read 71.43 +- 0.23 mm for
    its 70 mm (docs/benchmarks.md, "The size's sigma").
    Unscaled (``scaled`` false): the vertices are in SfM units and so are the extents
    (keys ``extents_sfm``, ``sigma_sfm``). Not in a board frame (metric cameras' axes, an
    SfM frame): z is not up, so only the oriented box."""
    v = np.asarray(vertices_m, float)
    factor, suffix = (1e3, "mm") if scaled else (1.0, "sfm")
    obb = o3d.geometry.OrientedBoundingBox.create_from_points_minimal(
        o3d.utility.Vector3dVector(v)
    )
    oriented = np.sort(np.asarray(obb.extent))[::-1]

    def mm(extents) -> dict:
        e = np.asarray(extents, float)
        sigma = np.sqrt((e * rel_sigma) ** 2 + (voxel_m / 2) ** 2 + 2 * pixel_m**2)
        return {f"extents_{suffix}": [round(float(x) * factor, 3) for x in e],
                f"sigma_{suffix}": [round(float(s) * factor, 3) for s in sigma]}  # fmt: skip

    out = {"units": "mm" if scaled else "sfm units", "scaled": bool(scaled),
           "board_frame": bool(board_frame)}  # fmt: skip
    if board_frame:
        box = upright_box(v)
        (cx, cy), length, width, height = box["center"], box["length"], box["width"], box["height"]
        out["upright"] = {**mm([length, width, height]), "axes": ["length", "width", "height"],
                          "yaw_deg": round(box["yaw_deg"], 3),
                          f"footprint_center_{suffix}": [round(cx * factor, 3),
                                                         round(cy * factor, 3)]}  # fmt: skip
    out["oriented"] = {**mm(oriented), "rotation": np.asarray(obb.R).tolist(),
                       f"center_{suffix}": [round(float(c) * factor, 3) for c in obb.center]}
    return {**out, "scale_rel_sigma": float(rel_sigma),
            f"pixel_{suffix}": round(float(pixel_m) * factor, 3)}


def coverage_report(
    vertices: np.ndarray, faces: np.ndarray, normals: np.ndarray, counts: np.ndarray,
    min_views: int,
) -> dict:
    """Share of the surface area seen by fewer than ``min_views`` frames, and where it
    faces (area by the nearest of six axis directions): a recapture hint."""
    area = triangle_areas(vertices, faces)  # [F]
    face_counts = np.asarray(counts)[faces].min(1)  # a face is seen as well as its worst corner
    unseen = face_counts < min_views
    total = float(area.sum())
    n = np.asarray(normals, float)[faces].mean(1)  # [F, 3]
    dirs = np.array(list(DIRECTIONS.values()), float)
    nearest = np.argmax(n @ dirs.T, axis=1)
    by_dir = {name: round(float(area[unseen & (nearest == i)].sum() / max(total, 1e-12)), 5)
              for i, name in enumerate(DIRECTIONS)}  # fmt: skip
    return {
        "min_views": int(min_views),
        "unobserved_area_frac": round(float(area[unseen].sum() / max(total, 1e-12)), 5),
        "unobserved_by_direction": by_dir,
        "views_per_vertex": {"median": float(np.median(counts)), "min": int(np.min(counts)),
                             "max": int(np.max(counts))},  # fmt: skip
        "area_m2": total,
    }
