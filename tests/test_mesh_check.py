"""open3d's self-intersection test block by block (pipeline/mesh/check.py) against the
one-call test, on two marching-cubes spheres that cross along a known circle."""

from __future__ import annotations

import numpy as np
import pytest

from pipeline.field.analytic import SphereField
from pipeline.field.extract import extract_mesh
from pipeline.geometry import make_transform
from pipeline.mesh.check import self_intersecting_pairs, self_intersecting_pairs_reference

RADIUS = 0.5  # unit coordinates = world here
OFFSET = 0.6  # the second sphere's centre on +x


@pytest.fixture(scope="module")
def two_spheres():
    """One face list holding two closed spheres of radius 0.5, centres 0.6 apart."""
    a = extract_mesh(SphereField(RADIUS), make_transform(np.eye(3), [0, 0, 0]), 40)
    b_verts = a.vertices_m + [OFFSET, 0.0, 0.0]
    verts = np.concatenate([a.vertices_m, b_verts])
    faces = np.concatenate([a.faces, a.faces + len(a.vertices_m)])
    return verts, faces, a.voxel_m


def test_blocks_find_what_one_call_finds(two_spheres):
    verts, faces, _ = two_spheres
    ref = self_intersecting_pairs_reference(verts, faces)
    for per_block in (300, 1000, 4000):  # 1000 faces of 10k: 3 x 3 x 3 blocks
        np.testing.assert_array_equal(self_intersecting_pairs(verts, faces, per_block), ref)
    assert len(ref) > 50


def test_crossings_lie_on_the_spheres_circle(two_spheres):
    """The spheres cross on the circle x = 0.3, radius sqrt(0.5^2 - 0.3^2) = 0.4; every
    reported pair has one face of each sphere, both within a voxel of that circle."""
    verts, faces, voxel = two_spheres
    pairs = self_intersecting_pairs(verts, faces, 1000)
    half = len(faces) // 2
    assert np.all((pairs[:, 0] < half) & (pairs[:, 1] >= half))
    centres = verts[faces[pairs.ravel()]].mean(1)  # [2P, 3]
    x0 = OFFSET / 2
    circle_r = np.sqrt(RADIUS**2 - x0**2)
    off = np.hypot(centres[:, 0] - x0, np.linalg.norm(centres[:, 1:], axis=1) - circle_r)
    assert off.max() < voxel
    # and all the way round it: every 30-degree sector of the circle has crossings
    angle = np.degrees(np.arctan2(centres[:, 2], centres[:, 1])) % 360
    assert len(np.unique((angle // 30).astype(int))) == 12


def test_one_sphere_has_none(two_spheres):
    verts, faces, _ = two_spheres
    half = len(faces) // 2
    assert len(self_intersecting_pairs(verts, faces[:half], 300)) == 0
