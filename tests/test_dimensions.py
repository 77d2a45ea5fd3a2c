"""Extents between a mesh's sides (pipeline/dimensions.py side_extents) on analytic shapes
with known sizes: a box whose vertical edges flare out by 1 mm (what a reconstruction's
edges do), a can, a sphere and an elongated ellipsoid (a banana's rounded tips)."""

from __future__ import annotations

import numpy as np
import open3d as o3d
import pytest

from pipeline.dimensions import SIDE_PX, object_dimensions, upright_box


def _mesh(m: o3d.geometry.TriangleMesh) -> tuple[np.ndarray, np.ndarray]:
    return np.asarray(m.vertices, float), np.asarray(m.triangles, np.int64)


def flared_box(size_m=(0.07, 0.05, 0.11), flare_m=0.001) -> tuple[np.ndarray, np.ndarray]:
    """A box on the table (z >= 0), yawed by 30 deg, whose faces bend outward by up to
    ``flare_m`` within 3 mm of each vertical edge."""
    box = o3d.geometry.TriangleMesh.create_box(*size_m).subdivide_midpoint(6)
    v, f = _mesh(box.remove_duplicated_vertices())
    half = np.array(size_m[:2]) / 2
    v[:, :2] -= half
    for ax in (0, 1):
        other = 1 - ax
        on_face = np.abs(np.abs(v[:, ax]) - half[ax]) < 1e-9
        to_edge = half[other] - np.abs(v[:, other])  # distance to the nearest vertical edge
        lift = flare_m * np.clip(1 - to_edge / 0.003, 0, 1)
        v[on_face, ax] += np.sign(v[on_face, ax]) * lift[on_face]
    yaw = np.radians(30.0)
    rot = np.array([[np.cos(yaw), -np.sin(yaw), 0], [np.sin(yaw), np.cos(yaw), 0], [0, 0, 1]])
    return v @ rot.T + [0.2, 0.03, 0.0], f


def test_a_flared_box_measures_between_its_faces_not_its_flares():
    v, f = flared_box()
    sides = upright_box(v, f)
    assert [sides["length"], sides["width"], sides["height"]] == pytest.approx(
        [0.07, 0.05, 0.11], abs=1e-4)  # fmt: skip
    span = upright_box(v)  # calipers on the mesh: the flares, +2 mm
    assert span["length"] == pytest.approx(0.072, abs=2e-4)
    assert span["width"] == pytest.approx(0.052, abs=2e-4)
    d = object_dimensions(v, 0.0, faces=f, pixel_m=0.0008)
    assert d["upright"]["extents_mm"] == pytest.approx([70.0, 50.0, 110.0], abs=0.1)
    assert d["upright"]["span_mm"] == pytest.approx([72.0, 52.0, 110.0], abs=0.2)
    assert d["oriented"]["extents_mm"] == pytest.approx([110.0, 70.0, 50.0], abs=0.1)
    # between faces a side is placed to SIDE_PX of a pixel, between extreme vertices to one
    assert d["upright"]["sigma_mm"] == pytest.approx([np.sqrt(2) * SIDE_PX * 0.8] * 3, abs=1e-3)
    span = object_dimensions(v, 0.0, pixel_m=0.0008)
    assert span["upright"]["sigma_mm"] == pytest.approx([np.sqrt(2) * 0.8] * 3, abs=1e-3)


@pytest.mark.parametrize(
    "make, extents_m, tol_m",
    [
        (lambda: o3d.geometry.TriangleMesh.create_cylinder(0.033, 0.1, 256, 40),
         (0.066, 0.066, 0.1), 1.5e-4),
        (lambda: o3d.geometry.TriangleMesh.create_sphere(0.03, 120), (0.06, 0.06, 0.06), 2e-4),
        # long and flat along its length: the side facing +-y is a long strip that curves
        # away, the largest loss (1.5 % of its 36 mm)
        (lambda: o3d.geometry.TriangleMesh.create_sphere(1.0, 160), (0.19, 0.036, 0.036),
         6e-4),
    ],
    ids=["can", "sphere", "ellipsoid"],
)  # fmt: skip
def test_curved_shapes_lose_at_most_a_fraction_of_a_millimetre(make, extents_m, tol_m):
    v, f = _mesh(make())
    if extents_m[0] != extents_m[1]:  # the ellipsoid: the unit sphere stretched
        v = v * np.array(extents_m) / 2
    v = v - [0, 0, v[:, 2].min()]
    box = upright_box(v, f)
    got = np.array([box["length"], box["width"], box["height"]])
    want = np.array([max(extents_m[:2]), min(extents_m[:2]), extents_m[2]])
    assert np.all(got <= want + 1e-6) and np.all(got >= want - tol_m), (got, want)


def test_the_truth_is_measured_as_the_mesh_is():
    """A rim 1 mm proud of a carton's top edge: the evaluation's truth leaves it out, as
    dimensions.json's sides do, and keeps it in the truth's span."""
    from pipeline.evaluate import extents_error

    box = o3d.geometry.TriangleMesh.create_box(0.07, 0.05, 0.11).subdivide_midpoint(6)
    v, f = _mesh(box.remove_duplicated_vertices())
    rim = v.copy()
    band = (v[:, 2] > 0.108) & (np.abs(v[:, 0] - 0.07) < 1e-9)  # the +x face's top 2 mm
    rim[band, 0] += 0.001
    e = extents_error(v, rim, f, f)
    np.testing.assert_allclose(e["error_mm"], 0.0, atol=0.05)
    assert e["gt_span_mm"][0] == pytest.approx(71.0, abs=1e-6)
    assert extents_error(v, rim, f)["error_mm"][0] == pytest.approx(-1.0, abs=0.05)  # calipers


def test_minimal_box_of_a_dense_mesh_agrees_with_open3d_on_all_points():
    """The oriented box from a subsample of the hull (a dense scan's hull made open3d run
    out of memory) turns the axes as open3d's box of every point does."""
    from scipy.spatial.transform import Rotation

    from pipeline.dimensions import minimal_box

    # 57k vertices, all on the hull: open3d's box of them all is a MemoryError
    sphere = o3d.geometry.TriangleMesh.create_sphere(1.0, 170)
    v = np.asarray(sphere.vertices) * [0.06, 0.035, 0.02]
    v = v @ Rotation.from_euler("xyz", [20, -35, 50], degrees=True).as_matrix().T

    def extents(box, points):  # every point measured in the box's axes, as the sides are
        return sorted(np.ptp(points @ np.asarray(box.R), axis=0))

    assert extents(minimal_box(v), v) == pytest.approx([0.04, 0.07, 0.12], rel=0.005)
    few = v[::60]  # the reference: open3d on all of a sparser set
    slow = o3d.geometry.OrientedBoundingBox.create_from_points_minimal(
        o3d.utility.Vector3dVector(few))  # fmt: skip
    assert extents(minimal_box(few), few) == pytest.approx(extents(slow, few), rel=0.005)
