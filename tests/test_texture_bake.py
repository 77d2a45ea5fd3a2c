"""UV atlas, rasterisation and the field colour bake against analytic answers; exports reload.

An analytic sphere (pipeline/field/analytic.py) with a position colour is meshed,
decimated and unwrapped; every texel's colour must be the analytic colour at its
surface point, and the exported OBJ/GLB must reload (trimesh) with the same
vertices, UVs and texture.
"""

from __future__ import annotations

import numpy as np
import pytest
import torch
import trimesh

from pipeline.field.analytic import SphereField, position_color, view_color
from pipeline.field.extract import extract_mesh
from pipeline.geometry import make_transform, transform_points, triangle_areas
from pipeline.io.export import write_textured
from pipeline.mesh.decimate import decimate
from pipeline.render.texels import lookup, rgba8
from pipeline.texture.atlas import (
    rasterize,
    rasterize_reference,
    texel_coords,
    texel_surface,
    unwrap,
)
from pipeline.texture.field_color import field_texel_colors

RADIUS_M = 0.04
CENTRE_M = np.array([0.02, -0.01, 0.05])
UNIT_FROM_WORLD = make_transform(np.eye(3), -CENTRE_M * 0.5 / RADIUS_M, 0.5 / RADIUS_M)
SIZE = 256


@pytest.fixture(scope="module")
def baked():
    field = SphereField(0.5)
    mesh = extract_mesh(field, UNIT_FROM_WORLD, 48)
    dec = decimate(mesh.vertices_m, mesh.faces, mesh.colors, 1500)
    atlas = unwrap(dec.vertices_m, dec.faces, SIZE, padding_px=4)
    surface = texel_surface(dec.vertices_m, dec.faces, atlas, grow_px=2)
    colors, x_unit = field_texel_colors(field, UNIT_FROM_WORLD, surface.points, project_steps=1)
    return field, dec, atlas, surface, colors, x_unit


def test_atlas_keeps_faces_and_fits(baked):
    _, dec, atlas, surface, _, _ = baked
    np.testing.assert_array_equal(atlas.vmapping[atlas.faces], dec.faces)  # same faces, order
    assert atlas.uvs.min() >= 0 and atlas.uvs.max() <= 1
    assert 0.3 < (~surface.grown).sum() / SIZE**2 < 1  # charts use a fair share of the atlas


def _chart_area_fracs(atlas) -> np.ndarray:
    """Each chart's share of the surface: charts are the faces joined by atlas vertices."""
    from scipy.sparse import coo_matrix
    from scipy.sparse.csgraph import connected_components

    f = atlas.faces
    n_v = int(f.max()) + 1
    rows = np.repeat(np.arange(len(f)), 3)  # face -> its atlas vertices, bipartite graph
    g = coo_matrix((np.ones(rows.size), (rows, len(f) + f.ravel())),
                   shape=(len(f) + n_v, len(f) + n_v))  # fmt: skip
    _, label = connected_components(g, directed=False)
    return label, label[: len(f)]


@pytest.mark.parametrize("frac", [0.05, 0.2])
def test_charts_stay_under_the_area_limit(baked, frac):
    _, dec, _, _, _, _ = baked
    atlas = unwrap(dec.vertices_m, dec.faces, SIZE, padding_px=4, max_chart_frac=frac)
    np.testing.assert_array_equal(atlas.vmapping[atlas.faces], dec.faces)
    v, f = dec.vertices_m, dec.faces
    area = triangle_areas(v, f)
    _, face_chart = _chart_area_fracs(atlas)
    per_chart = np.bincount(face_chart, weights=area) / area.sum()
    per_chart = per_chart[per_chart > 0]
    assert per_chart.max() <= frac * 1.001
    assert len(per_chart) >= 1 / frac  # the limit is what splits them
    unlimited = unwrap(v, f, SIZE, padding_px=4, max_chart_frac=0.0)
    unlimited_max = (np.bincount(_chart_area_fracs(unlimited)[1], weights=area) / area.sum()).max()
    assert unlimited_max > frac  # without it a sphere is cut into few, large charts


def test_packing_does_not_depend_on_the_mesh_units(baked):
    """The same sphere in metres, cm-sized units and hundredths packs the same atlas
    (xatlas alone failed outright at 1/100 and packed metre-scale meshes loosely)."""
    _, dec, _, _, _, _ = baked
    covered = []
    for scale in (0.01, 1.0, 100.0):
        v = dec.vertices_m * scale
        surface = texel_surface(v, dec.faces, unwrap(v, dec.faces, SIZE), grow_px=2)
        covered.append((~surface.grown).mean())
    assert covered[0] > 0.3
    np.testing.assert_allclose(covered, covered[0], atol=0.01)


def test_vectorised_rasterizer_matches_reference(baked):
    _, _, atlas, _, _, _ = baked
    tri_xy = texel_coords(atlas.triangle_uvs()[:200].astype(np.float64), SIZE, SIZE)
    fast_id, fast_w = rasterize(tri_xy, SIZE, SIZE)
    ref_id, ref_w = rasterize_reference(tri_xy, SIZE, SIZE)
    np.testing.assert_array_equal(fast_id >= 0, ref_id >= 0)
    same = (fast_id == ref_id) & (ref_id >= 0)
    assert same.sum() > 0.98 * (ref_id >= 0).sum()  # ties on shared edges may differ
    np.testing.assert_allclose(fast_w[same], ref_w[same], atol=1e-9)
    # the same in many small chunks (the batching of large atlases)
    chunk_id, chunk_w = rasterize(tri_xy, SIZE, SIZE, chunk_texels=97)
    np.testing.assert_array_equal(chunk_id, fast_id)
    np.testing.assert_array_equal(chunk_w, fast_w)


def test_texel_points_lie_on_the_mesh_and_match_their_uv(baked):
    _, dec, atlas, surface, _, _ = baked
    inner = ~surface.grown
    r = np.linalg.norm(surface.points - CENTRE_M, axis=1)
    assert np.abs(r - RADIUS_M).max() < 0.002  # on the decimated sphere (chordal error)
    # the UV interpolated with the texel's barycentrics is the texel centre
    uv = np.einsum("nk,nkc->nc", surface.bary[inner], atlas.triangle_uvs()[surface.tri[inner]])
    xy = texel_coords(uv, SIZE, SIZE)
    np.testing.assert_allclose(xy[:, 0], surface.cols[inner], atol=1e-4)
    np.testing.assert_allclose(xy[:, 1], surface.rows[inner], atol=1e-4)


def test_field_bake_is_the_analytic_colour(baked):
    _, _, _, surface, colors, x_unit = baked
    # projected onto the exact sphere (r = 0.5 unit) by the Newton step ...
    assert np.abs(np.linalg.norm(x_unit, axis=1) - 0.5).max() < 1e-4
    # ... and coloured with the analytic colour there
    expect = position_color(torch.from_numpy(x_unit), None, None).numpy()
    np.testing.assert_allclose(colors, expect, atol=1e-5)
    # the texel point itself is within the decimation error: colours agree closely too
    at_texel = position_color(torch.from_numpy(
        transform_points(UNIT_FROM_WORLD, surface.points).astype(np.float32)), None, None).numpy()
    assert np.abs(colors - at_texel).max() < 0.05


def test_field_bake_queries_along_minus_normal():
    field = SphereField(0.5, color_fn=view_color)
    p_world = CENTRE_M + RADIUS_M * np.array([[0.0, 0.6, 0.8], [1.0, 0.0, 0.0]])
    colors, _ = field_texel_colors(field, UNIT_FROM_WORLD, p_world, project_steps=0)
    view = 2 * colors - 1  # view_color = 0.5 + 0.5 view_dir
    np.testing.assert_allclose(view, -(p_world - CENTRE_M) / RADIUS_M, atol=1e-5)


def test_obj_and_glb_reload_with_texture(baked, tmp_path):
    _, dec, atlas, surface, colors, _ = baked
    texture = surface.image(colors)
    paths = write_textured(tmp_path / "textured", dec.vertices_m, dec.faces, atlas, texture)
    tex8 = rgba8(texture)[..., :3]
    # reference colour at each face centroid's UV in our own texture
    uv_c = atlas.triangle_uvs().mean(1)
    ref = lookup(rgba8(texture), uv_c[:, 0] * SIZE - 0.5, (1 - uv_c[:, 1]) * SIZE - 0.5)[:, :3]
    for key in ("mesh.obj", "mesh.glb"):
        m = trimesh.load(paths[key], force="mesh", process=False)
        assert len(m.faces) == len(dec.faces)
        got = np.unique(np.round(np.asarray(m.vertices), 6), axis=0)
        np.testing.assert_allclose(got, np.unique(np.round(dec.vertices_m, 6), axis=0), atol=2e-6)
        img = np.asarray(m.visual.material.image if key.endswith("obj")
                         else m.visual.material.baseColorTexture)[..., :3]  # fmt: skip
        np.testing.assert_array_equal(img, tex8)
        uv = np.asarray(m.visual.uv)[np.asarray(m.faces)].mean(1)  # trimesh: v up, like OBJ
        back = lookup(rgba8(img / 255.0), uv[:, 0] * SIZE - 0.5, (1 - uv[:, 1]) * SIZE - 0.5)
        # faces keep their order; colours at the centroid UVs are the same texels
        assert np.abs(back[:, :3].astype(int) - ref.astype(int)).max() <= 1
