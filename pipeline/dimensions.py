"""What a user reads off a metric mesh: its size in mm with the scale's uncertainty, and
which parts of the surface no frame saw (where to film again)."""

from __future__ import annotations

import cv2
import numpy as np
import open3d as o3d
from scipy.spatial import ConvexHull, QhullError

from pipeline.cameras import Intrinsics
from pipeline.geometry import signed_volume, triangle_areas

DIRECTIONS = {"+x": (1, 0, 0), "-x": (-1, 0, 0), "+y": (0, 1, 0), "-y": (0, -1, 0),
              "top (+z)": (0, 0, 1), "bottom (-z)": (0, 0, -1)}  # fmt: skip


# A side of the object is the surface that faces along the axis (normal within this angle)
# near the farthest such point: a reconstruction's flared edges and bumps stand out of a
# face by up to a pixel, and a plain maximum (calipers on the mesh) measures them instead.
SIDE_NORMAL_DEG = 5.0
SIDE_BAND_FRAC = 0.04  # "near": within this share of the extent (a face's waviness)
# A side measured from a face (the median of many vertices) sits within a fraction of a
# pixel; the extreme vertex (calipers, no faces) within a pixel.
SIDE_PX = 0.25
OBB_POINTS = 500  # the oriented box only turns the axes: sides are measured on every vertex


def outward_normals(vertices: np.ndarray, faces: np.ndarray) -> np.ndarray:
    """Area-weighted unit vertex normals [V, 3], pointing out of the closed mesh."""
    v, f = np.asarray(vertices, float), np.asarray(faces, np.int64)
    fn = np.cross(v[f[:, 1]] - v[f[:, 0]], v[f[:, 2]] - v[f[:, 0]])  # [F, 3], 2 x area
    n = np.zeros_like(v)
    for k in range(3):
        np.add.at(n, f[:, k], fn)
    n /= np.maximum(np.linalg.norm(n, axis=1, keepdims=True), 1e-300)
    return n if signed_volume(v, f) >= 0 else -n


def side_extents(points: np.ndarray, normals: np.ndarray | None) -> np.ndarray:
    """Extent [3] along each axis of ``points`` [V, 3] (in the box's frame): from side to
    side, each side the median coordinate of the points facing that way within
    SIDE_BAND_FRAC of the extent of the farthest of them (module comment); the plain
    span without normals, or where no point faces a side."""
    p = np.asarray(points, float)
    span = np.ptp(p, axis=0)
    if normals is None:
        return span
    cos = np.cos(np.radians(SIDE_NORMAL_DEG))
    out = np.empty(3)
    for ax in range(3):
        x, n = p[:, ax], np.asarray(normals, float)[:, ax]
        ends = []
        for sign in (1.0, -1.0):
            facing = sign * x[sign * n > cos]
            if facing.size == 0:
                ends.append(sign * (x.max() if sign > 0 else x.min()))
                continue
            near = facing[facing >= facing.max() - SIDE_BAND_FRAC * span[ax]]
            ends.append(float(np.median(near)))
        out[ax] = ends[0] + ends[1]  # hi - lo, each end stored with its sign
    return out


def upright_box(vertices_m: np.ndarray, faces: np.ndarray | None = None) -> dict:
    """The upright box of vertices [V, 3] (board frame, z up), in metres: z from the table
    up, x/y along the smallest rectangle around the footprint (cv2.minAreaRect; length >=
    width). With the mesh's ``faces``, the extents run between its sides (side_extents),
    else between its extreme vertices (an exact mesh: the truth). Cheap: the minimal
    oriented box of a dense mesh takes seconds, so evaluation compares upright boxes only."""
    v = np.asarray(vertices_m, float)
    # in mm: OpenCV's rectangle fit rounds tiny coordinates
    (cx, cy), (a, b), yaw = cv2.minAreaRect((v[:, :2] * 1e3).astype(np.float32))
    yaw = float(yaw if a >= b else yaw + 90.0)
    c, s = np.cos(np.radians(yaw)), np.sin(np.radians(yaw))
    box_from_world = np.array([[c, s, 0.0], [-s, c, 0.0], [0.0, 0.0, 1.0]])
    normals = None if faces is None else outward_normals(v, faces) @ box_from_world.T
    length, width, height = side_extents(v @ box_from_world.T, normals)
    return {"length": float(length), "width": float(width), "height": float(height),
            "yaw_deg": yaw, "center": (cx / 1e3, cy / 1e3)}  # fmt: skip


def minimal_box(points: np.ndarray) -> o3d.geometry.OrientedBoundingBox:
    """open3d's minimal oriented box of points [N, 3], fitted to at most OBB_POINTS of
    their convex hull's vertices, farthest-point sampled so that the extremes stay (the
    box of a set is its hull's; open3d runs out of memory on a dense mesh's hull)."""
    p = np.asarray(points, float)
    try:
        p = p[ConvexHull(p).vertices]
    except QhullError:  # flat or degenerate: all the points
        pass
    cloud = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(p))
    if len(p) > OBB_POINTS:
        cloud = cloud.farthest_point_down_sample(OBB_POINTS)
    # its search warns of the non-orthogonal candidates it rejects; the box it returns is fine
    with o3d.utility.VerbosityContextManager(o3d.utility.VerbosityLevel.Error):
        return o3d.geometry.OrientedBoundingBox.create_from_points_minimal(cloud.points)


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
    scaled: bool = True, board_frame: bool = True, faces: np.ndarray | None = None,
) -> dict:
    """Extents in mm of vertices [V, 3] (reference board frame, z up), two boxes:
    ``upright`` (``upright_box``) and ``oriented``: open3d's minimal oriented box; with
    the mesh's ``faces`` both measured between its sides (``side_extents``).
    sigma_mm, in quadrature: the scale's relative sigma times the extent, half a
    marching-cubes voxel (the surface's quantisation), and for each of the extent's two
    sides a share of a pixel at the object (``pixel_m``, ``pixel_at_object_m``): SIDE_PX
    between faces, a whole pixel between extreme vertices (no ``faces``).
    Unscaled (``scaled`` false): the vertices are in SfM units and so are the extents
    (keys ``extents_sfm``, ``sigma_sfm``). Not in a board frame (metric cameras' axes, an
    SfM frame): z is not up, so only the oriented box."""
    v = np.asarray(vertices_m, float)
    factor, suffix = (1e3, "mm") if scaled else (1.0, "sfm")
    obb = minimal_box(v)
    obb_from_world = np.asarray(obb.R).T
    normals = None if faces is None else outward_normals(v, faces) @ obb_from_world.T
    oriented = np.sort(side_extents(v @ obb_from_world.T, normals))[::-1]
    side_m = pixel_m * (SIDE_PX if faces is not None else 1.0)

    def mm(extents) -> dict:
        e = np.asarray(extents, float)
        sigma = np.sqrt((e * rel_sigma) ** 2 + (voxel_m / 2) ** 2 + 2 * side_m**2)
        return {f"extents_{suffix}": [round(float(x) * factor, 3) for x in e],
                f"sigma_{suffix}": [round(float(s) * factor, 3) for s in sigma]}  # fmt: skip

    out = {"units": "mm" if scaled else "sfm units", "scaled": bool(scaled),
           "board_frame": bool(board_frame)}  # fmt: skip
    if board_frame:
        box = upright_box(v, faces)
        (cx, cy), length, width, height = box["center"], box["length"], box["width"], box["height"]
        span = upright_box(v) if faces is not None else box  # calipers: rims, tabs, flares
        out["upright"] = {**mm([length, width, height]), "axes": ["length", "width", "height"],
                          f"span_{suffix}": [round(span[k] * factor, 3)
                                             for k in ("length", "width", "height")],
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
