"""`neuralmeshing pick-points VIDEO`: matching points on two partial meshes (manual path).

With a display, open3d's editing visualiser opens the reference's partial mesh, then the
video's: shift + left click picks a point, shift + right click undoes, Q closes. Pick the
same >= 3 points, in the same order, in both. Without a display it says how to write the
pairs by hand. Either way the result goes to params.yaml as ``register.points.<VIDEO>``.
"""

from __future__ import annotations

import os
import sys
from pathlib import Path

import numpy as np

from pipeline.errors import NeuralMeshingError
from pipeline.io.field import read_ply

HOW_BY_HAND = """\
Write the pairs by hand instead: open data/partial/{ref}.ply and data/partial/{video}.ply
in a viewer that shows coordinates (MeshLab: Edit > PickPoints / Measure; Blender: the N
panel of a selected vertex; CloudCompare: point picking). Both meshes are in metres, each
in its own video's board frame. Pick >= 3 well-spread points you can find on both (label
corners, edges, printed marks), then add to params.yaml:

register:
  points:
    {video}:
      - {{ref: [x, y, z], video: [x, y, z]}}   # the same point in {ref}.ply and {video}.ply
      - {{ref: [x, y, z], video: [x, y, z]}}
      - {{ref: [x, y, z], video: [x, y, z]}}
"""


def display_problem() -> str | None:
    """Why no window can open here (None: one can)."""
    if sys.platform.startswith("linux") and not (
        os.environ.get("DISPLAY") or os.environ.get("WAYLAND_DISPLAY")
    ):
        return "no display (DISPLAY / WAYLAND_DISPLAY unset)"
    return None


def pick_in_window(path: Path, title: str) -> np.ndarray:
    """Points [K, 3] picked on the mesh's vertices (open3d VisualizerWithEditing)."""
    import open3d as o3d

    verts, faces, colors = read_ply(path)
    pcd = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(verts))
    if colors is not None:
        pcd.colors = o3d.utility.Vector3dVector(colors)
    vis = o3d.visualization.VisualizerWithEditing()
    if not vis.create_window(window_name=title):
        raise NeuralMeshingError("open3d could not open a window here")
    vis.add_geometry(pcd)
    vis.run()
    vis.destroy_window()
    return verts[np.asarray(vis.get_picked_points(), int)]


def yaml_snippet(video: str, ref_pts: np.ndarray, video_pts: np.ndarray) -> str:
    rows = [f"      - {{ref: {np.round(a, 5).tolist()}, video: {np.round(b, 5).tolist()}}}"
            for a, b in zip(ref_pts, video_pts, strict=True)]  # fmt: skip
    return "register:\n  points:\n    " + f"{video}:\n" + "\n".join(rows) + "\n"


def pick_points(partial_dir: Path, ref: str, video: str) -> str:
    """Run the picking; the params.yaml snippet. Errors say how to do it by hand."""
    if video == ref:
        raise NeuralMeshingError(f"{video!r} is the reference video: pick points for another")
    if (why := display_problem()) is not None:
        raise NeuralMeshingError(f"{why}.\n" + HOW_BY_HAND.format(ref=ref, video=video))
    a = pick_in_window(partial_dir / f"{ref}.ply", f"reference {ref}: shift+click >= 3 points")
    b = pick_in_window(partial_dir / f"{video}.ply", f"{video}: the same points, same order")
    if len(a) < 3 or len(a) != len(b):
        raise NeuralMeshingError(
            f"picked {len(a)} points on {ref} and {len(b)} on {video}: pick the same >= 3 "
            "points in both, in the same order"
        )
    return yaml_snippet(video, a, b)
