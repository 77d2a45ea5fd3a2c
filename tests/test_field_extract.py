"""Mesh extraction from SDF fields: analytic shapes (exact answers) and a trained field.

The analytic fields (pipeline/field/analytic.py) are real SDFs with the NeuSField
methods, so extraction is checked against closed-form radius, extents, normals and
colours; a similarity ``unit_from_world`` with rotation checks the way back to metres.
"""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest
import torch

from pipeline.errors import ReconstructionError
from pipeline.field.analytic import BoxField, SphereField, position_color, view_color
from pipeline.field.bounds import (
    OWN_TABLE,
    ObjectBounds,
    cells_above,
    object_bounds,
    planes_to_unit,
    table_of,
    table_planes_unit,
    with_other_tables,
)
from pipeline.field.extract import (
    SampleGrid,
    extract_mesh,
    extraction_grid,
    mesh_stats,
    occupied_box,
    surface,
)
from pipeline.field.render import OccupancyGrid
from pipeline.field.train import train_field
from pipeline.geometry import (
    invert_similarity,
    make_transform,
    rotation_from_axis_angle,
    transform_points,
)
from pipeline.io.capture import read_ground_truth
from pipeline.mesh.decimate import to_open3d as to_open3d_mesh
from pipeline.params import BoundsParams, FieldParams
from pipeline.render.compare import (
    face_normals,
    surface_colors,
    surface_samples,
    visible_from_cameras,
    winding_sign,
)
from stages.field import load_views
from tests._gt_workspace import build_workspace
from tests._shared import REPO

ROT = rotation_from_axis_angle([1.0, 2.0, 0.5], 0.7)
# unit = 8 * R world + t: a 12.5 cm unit sphere somewhere in the world
UNIT_FROM_WORLD = make_transform(ROT, [0.3, -0.8, 1.1], 8.0)


def _to_world(p_unit) -> np.ndarray:
    return transform_points(invert_similarity(UNIT_FROM_WORLD), np.atleast_2d(p_unit))


def test_sphere_radius_normals_and_watertight():
    centre_unit = np.array([0.1, -0.05, 0.2])
    field = SphereField(0.5, centre_unit)
    mesh = extract_mesh(field, UNIT_FROM_WORLD, 64)
    c = _to_world(centre_unit)[0]
    r_true = 0.5 / 8.0
    r = np.linalg.norm(mesh.vertices_m - c, axis=1)
    assert np.abs(r - r_true).max() < 0.05 * mesh.voxel_m  # far inside a voxel
    assert mesh.voxel_m < 2 * r_true / 25  # 64 samples over the unit cube
    radial = (mesh.vertices_m - c) / r[:, None]
    assert np.abs(mesh.normals - radial).max() < 1e-4  # world normals, rotation undone
    stats = mesh_stats(mesh, self_intersection=True)
    assert stats["watertight"] and stats["closed"] and stats["components_before"] == 1
    # faces wind outward
    v, f = mesh.vertices_m, mesh.faces
    n = np.cross(v[f[:, 1]] - v[f[:, 0]], v[f[:, 2]] - v[f[:, 0]])
    assert np.all(np.einsum("ij,ij->i", n, v[f].mean(1) - c) > 0)


def test_box_extents_exact_to_a_voxel():
    half = np.array([0.3, 0.45, 0.2])
    field = BoxField(half, (0.05, 0.0, -0.1))
    ident = make_transform(np.eye(3), [-0.05, 0.0, 0.1], 5.0)  # unit = 5 world + t
    mesh = extract_mesh(field, ident, 80)
    ext = mesh.vertices_m.max(0) - mesh.vertices_m.min(0)
    np.testing.assert_allclose(ext, 2 * half / 5.0, atol=mesh.voxel_m)
    centre = (mesh.vertices_m.max(0) + mesh.vertices_m.min(0)) / 2
    np.testing.assert_allclose(centre, [0.02, 0.0, -0.04], atol=mesh.voxel_m / 2)
    assert mesh_stats(mesh, self_intersection=True)["watertight"]


def test_values_at_the_level_still_give_a_watertight_mesh():
    """A rippled sphere whose grid values near the level are squashed to within 1e-6 of
    a voxel of it, as a trained field's float32 values fall now and then (and a cut
    plane through grid nodes gives exactly 0): vertices would sit on grid corners.
    Without the offset (MIN_LEVEL_OFFSET) this gave 238 crossing face pairs, 1103 faces
    under 1e-6 voxel^2 and a pinched surface; open3d's own is_watertight must say yes."""
    n = 96
    grid = SampleGrid(np.full(3, -1.0), 2.0 / (n - 1), (n, n, n))
    p = grid.points().reshape(n, n, n, 3).astype(np.float64)
    vol = np.linalg.norm(p - [0.013, 0.021, -0.007], axis=-1) - 0.6
    vol += 0.3 * grid.step * np.sin(37 * p[..., 0]) * np.cos(29 * p[..., 1])
    near = np.abs(vol) < 0.2 * grid.step
    vol[near] = np.sign(vol[near]) * 1e-6 * grid.step * np.random.default_rng(0).random(near.sum())
    verts, faces = surface(vol.astype(np.float32), grid)
    mesh = to_open3d_mesh(verts, faces)
    assert mesh.is_watertight()  # closed, manifold and no crossing faces (open3d)
    edge1, edge2 = verts[faces[:, 1]] - verts[faces[:, 0]], verts[faces[:, 2]] - verts[faces[:, 0]]
    area = np.linalg.norm(np.cross(edge1, edge2), axis=1) / 2  # [F]
    assert area.min() > 1e-6 * grid.step**2
    r = np.linalg.norm(verts - [0.013, 0.021, -0.007], axis=1)  # the sphere kept
    assert np.abs(r - 0.6).max() < 0.5 * grid.step


def test_table_plane_cuts_and_closes_the_mesh():
    """A sphere standing half below the table: the mesh ends flat at the table, closed."""
    centre_world = np.array([0.02, -0.01, 0.01])  # 1 cm above the table z = 0
    radius_m, unit_radius_m = 0.03, 0.05
    unit_from_world = make_transform(np.eye(3), -centre_world / unit_radius_m, 1 / unit_radius_m)
    field = SphereField(radius_m / unit_radius_m)
    plane = planes_to_unit(OWN_TABLE, centre_world, unit_radius_m)
    mesh = extract_mesh(field, unit_from_world, 96, keep_plane=plane)
    v = mesh.vertices_m
    assert abs(v[:, 2].min()) < 1e-6 and abs(v[:, 2].max() - 0.04) < mesh.voxel_m
    cap = v[:, 2] < 1e-6  # the flat bottom: a disc of the sphere's section at z = 0
    section_r = np.sqrt(radius_m**2 - 0.01**2)
    cap_r = np.linalg.norm(v[cap, :2] - centre_world[:2], axis=1).max()
    assert abs(cap_r - section_r) < mesh.voxel_m
    assert mesh_stats(mesh, self_intersection=True)["watertight"]
    # the occupancy cells kept: every cell with a part above the table, none wholly below
    keep = cells_above(plane, 10)
    z_lo = centre_world[2] + (-1 + np.arange(10) * 0.2) * unit_radius_m  # cells' bottoms
    z_hi = z_lo + 0.2 * unit_radius_m
    np.testing.assert_array_equal(keep[0, 0], z_hi > 0)


def test_other_videos_table_cuts_the_top():
    """A second placement stood the object upside down on its table 2 cm above this one:
    registered into this frame, that table is z <= 0.02 (normal down), and the mesh of
    a sphere reaching z = 0.04 ends flat there too, closed; occupancy cells wholly above
    it go."""
    flip = make_transform(np.diag([1.0, -1.0, -1.0]), np.array([0.0, 0.0, 0.02]))
    np.testing.assert_allclose(table_of(flip), [0, 0, -1, 0.02], atol=1e-12)
    centre_world = np.array([0.02, -0.01, 0.01])
    radius_m, unit_radius_m = 0.03, 0.05
    unit_from_world = make_transform(np.eye(3), -centre_world / unit_radius_m, 1 / unit_radius_m)
    planes = planes_to_unit(np.array([OWN_TABLE, table_of(flip)]), centre_world,
                            unit_radius_m)  # fmt: skip
    mesh = extract_mesh(SphereField(radius_m / unit_radius_m), unit_from_world, 96,
                        keep_plane=planes)  # fmt: skip
    v = mesh.vertices_m
    assert abs(v[:, 2].min()) < 1e-6 and abs(v[:, 2].max() - 0.02) < 1e-6
    top = v[:, 2] > 0.02 - 1e-6  # the cut at the upper table: the section at z = 0.02
    section_r = np.sqrt(radius_m**2 - 0.01**2)
    assert abs(np.linalg.norm(v[top, :2] - centre_world[:2], axis=1).max() - section_r) \
        < mesh.voxel_m  # fmt: skip
    assert mesh_stats(mesh, self_intersection=True)["watertight"]
    keep = cells_above(planes, 10)  # cells span z = 0.01 + (-1 + 0.2 i) 0.05 ... + 0.01
    z_lo = centre_world[2] + (-1 + np.arange(10) * 0.2) * unit_radius_m
    np.testing.assert_array_equal(keep[0, 0], (z_lo + 0.2 * unit_radius_m > 0) & (z_lo < 0.02))


def test_other_tables_move_with_their_video():
    """Re-cutting at a moved table (the joint field's refined registration) replaces the
    other videos' planes and keeps the board frame's own; bounds cut at no table stay so."""
    centre_world, unit_radius_m = np.array([0.02, -0.01, 0.01]), 0.05
    flip = make_transform(np.diag([1.0, -1.0, -1.0]), np.array([0.0, 0.0, 0.02]))
    planes = table_planes_unit(table_of(flip), centre_world, unit_radius_m)
    bounds = ObjectBounds(np.eye(4), centre_world, unit_radius_m, np.zeros(3), np.ones(3),
                          np.ones((4, 4, 4), bool), np.zeros(3), np.ones(3), 3, planes)  # fmt: skip
    lower = make_transform(np.eye(3), np.array([0.0, 0.0, -0.001])) @ flip  # 1 mm down
    moved = with_other_tables(bounds, table_of(lower)[None])
    np.testing.assert_allclose(moved.keep_plane_unit[0], bounds.keep_plane_unit[0])
    # unit z of the world's z = 0.019: (0.019 - 0.01) / 0.05, the normal still down
    np.testing.assert_allclose(moved.keep_plane_unit[1], [0, 0, -1, 0.18], atol=1e-12)
    np.testing.assert_allclose(bounds.keep_plane_unit[1], [0, 0, -1, 0.2], atol=1e-12)
    assert moved.occupancy is bounds.occupancy
    uncut = replace(bounds, keep_plane_unit=None)
    assert with_other_tables(uncut, table_of(lower)[None]).keep_plane_unit is None


def test_largest_component_and_occupancy_region():
    class TwoSpheres(SphereField):
        def sdf(self, x):
            big = torch.linalg.norm(x - torch.tensor([-0.4, 0.0, 0.0]), dim=-1) - 0.35
            small = torch.linalg.norm(x - torch.tensor([0.5, 0.0, 0.0]), dim=-1) - 0.15
            return torch.minimum(big, small)

    field = TwoSpheres(0.0)
    mesh = extract_mesh(field, UNIT_FROM_WORLD, 64)
    assert mesh.n_components == 2
    c_big = _to_world([-0.4, 0.0, 0.0])[0]
    assert np.abs(np.linalg.norm(mesh.vertices_m - c_big, axis=1) - 0.35 / 8).max() < mesh.voxel_m
    # occupancy around the small sphere only: a finer grid over just that region
    occ = np.zeros((32, 32, 32), bool)
    lo, hi = (
        np.floor((np.array([0.3, -0.2, -0.2]) + 1) * 16),
        np.ceil((np.array([0.7, 0.2, 0.2]) + 1) * 16),
    )
    occ[int(lo[0]):int(hi[0]), int(lo[1]):int(hi[1]), int(lo[2]):int(hi[2])] = True  # fmt: skip
    small = extract_mesh(field, UNIT_FROM_WORLD, 64, occupancy=occ)
    c_small = _to_world([0.5, 0.0, 0.0])[0]
    d = np.linalg.norm(small.vertices_m - c_small, axis=1)
    assert np.abs(d - 0.15 / 8).max() < small.voxel_m
    assert small.voxel_m < mesh.voxel_m / 3


def test_hull_clip_cuts_a_fin_outside_the_hull_and_closes_the_mesh():
    # a box with a thin fin (as a quick field grew on the demo) and the box's visual
    # hull: the clip removes the fin, keeps the box within a hull cell, stays closed
    box = BoxField([0.3, 0.2, 0.25])

    class BoxWithFin(BoxField):
        def sdf(self, x):
            fin = BoxField([0.2, 0.02, 0.1], center=[0.45, 0.0, 0.0]).sdf(x)
            return torch.minimum(box.sdf(x), fin)

    field = BoxWithFin([0.3, 0.2, 0.25])
    c = 64
    centres = -1 + (np.arange(c) + 0.5) * 2 / c
    x, y, z = np.meshgrid(centres, centres, centres, indexing="ij")
    pts = torch.from_numpy(np.stack([x, y, z], -1).reshape(-1, 3)).float()
    hull = (box.sdf(pts) <= 0.5 * 2 / c).numpy().reshape(c, c, c)  # cells the box enters
    plain = extract_mesh(field, UNIT_FROM_WORLD, 96)
    clipped = extract_mesh(field, UNIT_FROM_WORLD, 96, hull=hull)
    to_unit = lambda v: transform_points(UNIT_FROM_WORLD, v)  # noqa: E731
    assert to_unit(plain.vertices_m)[:, 0].max() > 0.6  # the fin, 0.35 beyond the face
    p = to_unit(clipped.vertices_m)
    margin = 2 / c + plain.voxel_m * 8  # one hull cell + one sample of the grid
    np.testing.assert_array_less(np.abs(p).max(0), [0.3, 0.2, 0.25] + np.array(margin))
    np.testing.assert_array_less([0.3, 0.2, 0.25] - np.array(plain.voxel_m * 8), np.abs(p).max(0))
    assert mesh_stats(clipped)["closed"] and clipped.n_components == 1


def test_mesh_is_cut_a_quarter_cell_past_the_sampled_cells():
    # a field solid past the cells training sampled (as a sheet grew outside the demo's
    # grid): the mesh ends a quarter cell past those cells' faces, closed
    c = 32  # cell i spans [-1 + i / 16, -1 + (i + 1) / 16]: cells 8..23 span [-0.5, 0.5]
    centres = -1 + (np.arange(c) + 0.5) * 2 / c
    inner = np.abs(centres) < 0.5
    sampled = inner[:, None, None] & inner[None, :, None] & inner[None, None, :]
    big = BoxField([0.7, 0.3, 0.3])  # sticks out of the sampled cube along x only
    mesh = extract_mesh(big, UNIT_FROM_WORLD, 96, sampled=sampled)
    p = transform_points(UNIT_FROM_WORLD, mesh.vertices_m)
    step = 1.4 / 95  # the extraction grid's spacing over the field's box
    cut = 0.5 + 0.25 * 2 / c
    assert abs(p[:, 0].max() - cut) < step / 2 and abs(p[:, 0].min() + cut) < step / 2
    assert abs(np.abs(p[:, 1]).max() - 0.3) < step  # inside the cells: untouched
    assert mesh_stats(mesh)["closed"] and mesh.n_components == 1
    # the stage's cells are the trainer's: the initial occupancy dilated as it dilates it
    occ = np.zeros((16, 16, 16), bool)
    occ[5, 6, 7] = True
    config = {"occupancy_resolution": 16, "occupancy_dilate": 1}
    cells = OccupancyGrid.sampled_cells({"occupancy": occ, "config": config})
    assert cells.sum() == 27 and cells[4:7, 5:8, 6:9].all()
    assert OccupancyGrid.sampled_cells({"occupancy": None, "config": {}}) is None


def test_extraction_grid_covers_occupied_box():
    occ = np.zeros((16, 16, 16), bool)
    occ[4:9, 2:14, 7] = True
    lo, hi = occupied_box(occ)
    np.testing.assert_allclose(lo, [-0.5, -0.75, -0.125])
    np.testing.assert_allclose(hi, [0.125, 0.75, 0.0])
    g = extraction_grid(100, occ)
    top = g.lo + (np.array(g.shape) - 1) * g.step
    assert np.all(g.lo <= lo - g.step) and np.all(top >= hi + g.step)
    assert max(g.shape) == 100
    np.testing.assert_allclose(occupied_box(None)[0], -1)


def test_colour_queries_opposite_normal_or_fixed_direction():
    field = SphereField(0.5, color_fn=view_color)  # colour = 0.5 + 0.5 view_dir (unit frame)
    mesh = extract_mesh(field, UNIT_FROM_WORLD, 40, color="opposite_normal")
    n_unit = mesh.normals @ ROT.T  # world -> unit directions
    np.testing.assert_allclose(mesh.colors, 0.5 - 0.5 * n_unit, atol=1e-5)
    d_world = np.array([0.0, 0.0, -1.0])
    fixed = extract_mesh(field, UNIT_FROM_WORLD, 40, color="fixed_dir", fixed_dir=d_world)
    np.testing.assert_allclose(
        fixed.colors, np.broadcast_to(0.5 + 0.5 * ROT @ d_world, fixed.colors.shape), atol=1e-6
    )
    pos = extract_mesh(SphereField(0.5), UNIT_FROM_WORLD, 40)
    x_unit = torch.from_numpy(transform_points(UNIT_FROM_WORLD, pos.vertices_m)).float()
    expected = position_color(x_unit, x_unit, x_unit).numpy()
    np.testing.assert_allclose(pos.colors, expected, atol=1e-5)


def test_no_surface_is_an_error():
    with pytest.raises(ReconstructionError, match="no surface"):
        extract_mesh(SphereField(3.0), UNIT_FROM_WORLD, 24)  # all inside: clipped sphere ...
    with pytest.raises(ReconstructionError, match="no surface"):
        extract_mesh(SphereField(0.5, (5.0, 0, 0)), UNIT_FROM_WORLD, 24)  # all outside


# --- a trained field: the paper's colour query against a fixed direction ---------------------
@pytest.fixture(scope="module")
def trained_demo(tmp_path_factory):
    path = REPO / "data" / "capture" / "ground_truth.json"
    if not path.exists():
        pytest.skip("demo capture data/capture absent")
    gt = read_ground_truth(path)
    ws = build_workspace(gt, "upright", tmp_path_factory.mktemp("colour"), max_side_px=320)
    views, cams, _ = load_views(*(ws.inputs[k] for k in ("frames", "sfm", "marker", "masks")))
    b = object_bounds([v.mask for v in views], cams.intrinsics, cams.cam_from_world,
                      BoundsParams(), board_frame=True, occupancy_resolution=32)  # fmt: skip
    res = train_field(views, b.unit_from_world, FieldParams(preset="quick", device="cpu"),
                      occupancy_init=b.occupancy, progress=False)  # fmt: skip
    return gt, cams, res.model, b


@pytest.mark.slow
def test_opposite_normal_colour_matches_texture_better_than_fixed_direction(trained_demo):
    gt, cams, model, b = trained_demo
    mesh = gt.object_mesh("upright")
    pts, tri = surface_samples(mesh.vertices, mesh.triangles, 20000)
    n = face_normals(mesh.vertices, mesh.triangles)[tri] * winding_sign(mesh)
    seen = visible_from_cameras(pts, n, mesh.vertices, mesh.triangles, cams.intrinsics,
                                cams.cam_from_world)  # fmt: skip
    seen_tri = np.zeros(len(mesh.triangles), bool)
    seen_tri[tri[seen]] = True
    errors = {}
    for method in ("opposite_normal", "fixed_dir"):  # fixed: straight down (NeuS2-style)
        m = extract_mesh(model, b.unit_from_world, 128, occupancy=b.occupancy, color=method)
        ref, dist, near_tri = surface_colors(mesh, m.vertices_m)  # what the frames show
        use = (dist < 0.003) & seen_tri[near_tri]
        assert use.sum() > 500
        errors[method] = float(np.abs(m.colors[use] - ref[use]).mean())
    assert errors["opposite_normal"] < 0.9 * errors["fixed_dir"], errors
