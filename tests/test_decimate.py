"""Decimation of a marching-cubes sphere: closed, at the target face count, same radius.

The sphere comes from the analytic SDF (pipeline/field/analytic.py) through the real
extraction code, so it has the staircase-free but dense triangulation a field mesh has.
"""

from __future__ import annotations

import numpy as np
import pytest

from pipeline.errors import ParamsError
from pipeline.field.analytic import BoxField, SphereField
from pipeline.field.extract import extract_mesh
from pipeline.geometry import make_transform, signed_volume
from pipeline.io.atomic import read_json
from pipeline.io.field import read_ply, write_ply
from pipeline.mesh.decimate import (
    decimate,
    is_closed,
    surface_distances_m,
    target_face_count,
    to_open3d,
)
from pipeline.params import DecimateParams, parse_params
from stages import decimate as decimate_stage

RADIUS_M = 0.04
CENTRE_M = np.array([0.1, 0.0, 0.05])
UNIT_FROM_WORLD = make_transform(np.eye(3), -CENTRE_M * 0.5 / RADIUS_M, 0.5 / RADIUS_M)  # r = 0.5


@pytest.fixture(scope="module")
def sphere():
    return extract_mesh(SphereField(0.5), UNIT_FROM_WORLD, 64)


def test_decimated_sphere_is_closed_on_target_and_keeps_radius(sphere):
    assert is_closed(sphere.vertices_m, sphere.faces) and len(sphere.faces) > 8000
    out = decimate(sphere.vertices_m, sphere.faces, sphere.colors, 2000)
    assert is_closed(out.vertices_m, out.faces)
    assert abs(len(out.faces) - 2000) <= 20
    r = np.linalg.norm(out.vertices_m - CENTRE_M, axis=1)
    assert np.abs(r - RADIUS_M).max() < sphere.voxel_m  # radius within a voxel
    assert signed_volume(out.vertices_m, out.faces) > 0  # still wound outward
    d = surface_distances_m(sphere.vertices_m, sphere.faces, out.vertices_m, out.faces)
    assert d["a_to_b"]["max"] < sphere.voxel_m and d["b_to_a"]["max"] < sphere.voxel_m
    # colours: those of the nearest original vertex (the position colour varies smoothly)
    near = np.argmin(((sphere.vertices_m[None] - out.vertices_m[:50, None]) ** 2).sum(-1), 1)
    np.testing.assert_array_equal(out.colors[:50], sphere.colors[near])


def test_flat_sides_decimate_without_crossing_faces():
    """A box's flat sides: fast-simplification's collapses there leave faces of one side
    overlapping each other (at 2000 faces: 1 pair with agg 7, 3 with agg 3, 1 with agg 1;
    the mesh still closed), so open3d's is_watertight said no. The kept result must pass
    open3d's own test, and the metrics of every try say what it found."""
    unit_from_world = make_transform(np.eye(3), [0.0, 0.0, 0.0], 10.0)
    box = extract_mesh(BoxField(np.array([0.5, 0.25, 0.375]), (0.01, 0.02, 0.0)),
                       unit_from_world, 96)  # fmt: skip
    out = decimate(box.vertices_m, box.faces, box.colors, 2000)
    assert to_open3d(out.vertices_m, out.faces).is_watertight()
    assert abs(len(out.faces) - 2000) <= 20
    assert out.attempts[-1]["self_intersecting_pairs"] == 0
    ext = out.vertices_m.max(0) - out.vertices_m.min(0)
    np.testing.assert_allclose(ext, [0.1, 0.05, 0.075], atol=box.voxel_m)


def test_target_above_input_keeps_mesh(sphere):
    out = decimate(sphere.vertices_m, sphere.faces, sphere.colors, len(sphere.faces) + 1)
    assert out.method == "none" and len(out.faces) == len(sphere.faces)


def test_ratio_and_target():
    assert target_face_count(10_000, 500, None) == 500
    assert target_face_count(10_000, 500, 0.1) == 1000  # ratio wins
    with pytest.raises(ValueError):
        target_face_count(10_000, None, 1.5)


def test_stage_writes_mesh_and_metrics(sphere, tmp_path):
    write_ply(tmp_path / "in.ply", sphere.vertices_m, sphere.faces, sphere.colors)
    outs = {"mesh": tmp_path / "dec" / "mesh.ply", "metrics": tmp_path / "m.json"}
    decimate_stage.main({"decimate": DecimateParams(target_faces=1500)},
                        {"mesh": tmp_path / "in.ply"}, outs)  # fmt: skip
    v, f, c = read_ply(outs["mesh"])
    m = read_json(outs["metrics"])
    assert len(f) == m["faces_out"] and abs(len(f) - 1500) <= 15 and m["closed"]
    assert m["watertight"] and m["self_intersecting_pairs"] == 0
    assert c is not None and m["max_dist_mm"] < sphere.voxel_m * 1000
    np.testing.assert_allclose(m["extents_out_mm"], m["extents_in_mm"], atol=sphere.voxel_m * 1e3)


def test_open_input_is_decimated_and_reported(sphere, tmp_path):
    """A mesh with a hole (not what the mesh stage writes) decimates; metrics say open."""
    keep = sphere.vertices_m[sphere.faces].mean(1)[:, 2] < CENTRE_M[2] + 0.02
    write_ply(tmp_path / "in.ply", sphere.vertices_m, sphere.faces[keep], sphere.colors)
    outs = {"mesh": tmp_path / "o.ply", "metrics": tmp_path / "m.json"}
    decimate_stage.main({"decimate": DecimateParams(target_faces=1000)},
                        {"mesh": tmp_path / "in.ply"}, outs)  # fmt: skip
    m = read_json(outs["metrics"])
    assert not m["input_closed"] and not m["closed"] and abs(m["faces_out"] - 1000) <= 10


def test_target_below_minimum_is_a_params_error():
    with pytest.raises(ParamsError):
        parse_params({"decimate": {"target_faces": 10}}, "decimate")
