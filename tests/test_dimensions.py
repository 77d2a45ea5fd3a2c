"""Extents between a mesh's sides (pipeline/dimensions.py side_extents) on analytic shapes
with known sizes: a box whose vertical edges flare out by 1 mm (what a reconstruction's
edges do), a can, a sphere and an elongated ellipsoid (a banana's rounded tips)."""

from __future__ import annotations

import numpy as np
import open3d as o3d
import pytest

from pipeline.dimensions import object_dimensions, upright_box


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
    d = object_dimensions(v, 0.0, faces=f)
    assert d["upright"]["extents_mm"] == pytest.approx([70.0, 50.0, 110.0], abs=0.1)
    assert d["oriented"]["extents_mm"] == pytest.approx([110.0, 70.0, 50.0], abs=0.1)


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
