"""Mesh rerendering and image metrics against known answers.

The synthetic renderer (pipeline.synth.render, itself tested against an independent
rasteriser) is the reference: rendering its object mesh with our MeshRenderer must
give the same silhouette, depth and (after its Lambert shading) colours.
"""

from __future__ import annotations

import math

import numpy as np
import pytest

from pipeline.cameras import Intrinsics
from pipeline.field.analytic import SphereField
from pipeline.field.extract import extract_mesh
from pipeline.geometry import look_at_cam_from_world
from pipeline.io.capture import read_ground_truth
from pipeline.projection import project
from pipeline.render.compare import (
    chamfer,
    face_normals,
    surface_colors,
    surface_samples,
    visible_from_cameras,
    winding_sign,
)
from pipeline.render.mesh_render import NO_HIT, MeshRenderer, render_mesh
from pipeline.render.metrics import (
    ErrorSums,
    error_sums,
    image_errors,
    mask_iou,
    masked_pixels,
    summarize,
)
from pipeline.synth.render import AMBIENT, DIFFUSE, LIGHT_DIR, Renderer
from tests._shared import REPO

DEMO = REPO / "data" / "capture" / "ground_truth.json"


@pytest.fixture(scope="module")
def demo():
    if not DEMO.exists():
        pytest.skip("demo capture data/capture absent")
    return read_ground_truth(DEMO)


def _lambert(mesh, tri: np.ndarray, eye: np.ndarray) -> np.ndarray:
    """The synthetic renderer's shading factor of triangles ``tri`` seen from ``eye``."""
    v, f = mesh.vertices, mesh.triangles[tri]
    n = np.cross(v[f[:, 1]] - v[f[:, 0]], v[f[:, 2]] - v[f[:, 0]])
    n /= np.linalg.norm(n, axis=1, keepdims=True)
    n *= np.sign(np.einsum("ij,ij->i", eye - v[f[:, 0]], n))[:, None]  # towards the camera
    return AMBIENT + DIFFUSE * np.maximum(0, n @ LIGHT_DIR)


@pytest.mark.parametrize("frame", [3, 17, 31])
def test_textured_render_matches_synthetic_renderer(demo, frame):
    vid = "upright"
    mesh = demo.object_mesh(vid)
    cfw = demo.videos[vid].cam_from_world[frame]
    ref_rgb, ref_mask, ref_depth = Renderer(
        demo.intrinsics, demo.board, mesh, supersample=1
    ).render_linear(cfw)
    out = MeshRenderer.from_textured(mesh).render(demo.intrinsics, cfw)
    assert out.mask.sum() > 2000
    assert mask_iou(out.mask, ref_mask) >= 0.999
    assert mask_iou(out.mask, demo.videos[vid].mask(frame)) >= 0.999  # the GT mask file
    both = out.mask & ref_mask
    assert np.abs(out.depth[both] - ref_depth[both]).max() < 1e-5
    eye = -cfw[:3, :3].T @ cfw[:3, 3]
    shaded = out.rgb[both] * _lambert(mesh, out.triangle[both], eye)[:, None]
    err = np.abs(shaded - ref_rgb[both])
    assert err.mean() < 2.5e-3 and np.percentile(err, 99) < 6e-3  # 8-bit rounding only
    assert np.all(out.triangle[~out.mask] == NO_HIT)
    assert np.all(np.isinf(out.depth[~out.mask]))


def _tetra_scene():
    """A tetrahedron whose vertex colours are a linear function of position."""
    v = np.array([[0, 0, 0], [0.1, 0, 0], [0, 0.1, 0], [0, 0, 0.1]], float) + [0.0, 0.0, 0.5]
    f = np.array([[0, 2, 1], [0, 1, 3], [0, 3, 2], [1, 2, 3]])
    a = np.array([[2.0, 1.0, 0.5], [0.5, 3.0, 1.0], [1.0, 0.5, 4.0]])

    def colour(p):
        return (p - [0, 0, 0.5]) @ a.T + 0.2

    return v, f, colour


def test_vertex_colours_interpolate_linearly_with_distortion():
    v, f, colour = _tetra_scene()
    k = Intrinsics(160, 120, 150.0, 150.0, 79.5, 59.5, k1=-0.05, k2=0.01)
    cfw = look_at_cam_from_world([0.3, -0.25, 0.85], [0.03, 0.03, 0.53])
    out = render_mesh(v, f, colour(v), k, cfw, background=(0.25, 0.5, 0.75))
    assert 300 < out.mask.sum() < out.mask.size
    # the hit point from the depth: a point of the surface, and colour = f(point)
    r = MeshRenderer(v, f, colour(v)).rays(k, cfw).reshape(k.height, k.width, 6)
    p = r[..., :3] + out.depth[..., None] * r[..., 3:]  # [H, W, 3]
    np.testing.assert_allclose(out.rgb[out.mask], colour(p[out.mask]), atol=2e-4)
    np.testing.assert_allclose(out.rgb[~out.mask], np.broadcast_to([0.25, 0.5, 0.75], (
        (~out.mask).sum(), 3)), atol=0)  # fmt: skip
    # a hit pixel projects back to itself through the distorted camera
    rows, cols = np.nonzero(out.mask)
    uv, _ = project(p[rows, cols], k, cfw)
    np.testing.assert_allclose(uv, np.c_[cols, rows], atol=1e-3)


def test_metrics_known_values():
    a = np.zeros((4, 5, 3), np.float32)
    b = a.copy()
    b[0, 0] = 0.5  # one pixel off by 0.5 in every channel
    s = error_sums(a, b)
    assert s.n == 60 and math.isclose(s.mae, 1.5 / 60) and math.isclose(s.mse, 0.75 / 60)
    assert math.isclose(s.psnr, -10 * math.log10(0.75 / 60))
    m = np.zeros((4, 5), bool)
    m[0, :2] = True
    masked = image_errors(a, b, rendered_mask=m, object_mask=None)["masked"]
    assert masked.n == 6 and math.isclose(masked.mse, 0.75 / 6)
    assert error_sums(a, a).psnr == 100.0
    u8 = (b * 255).astype(np.uint8)
    assert math.isclose(error_sums(a, u8).mae, error_sums(a, u8 / np.float32(255)).mae)
    # pooled over views = over all their pixels
    both = error_sums(a, b) + error_sums(a, a)
    assert both == ErrorSums(s.abs_sum, s.sq_sum, 120)
    summ = summarize([{"frame": error_sums(a, b)}, {"frame": error_sums(a, a)}])["frame"]
    assert math.isclose(summ["psnr"], both.psnr) and summ["n_views"] == 2
    assert summ["psnr_min_of_views"] == s.psnr


def test_masked_set_is_union_and_iou():
    r = np.zeros((3, 3), bool)
    g = np.zeros((3, 3), bool)
    r[0, :2] = True
    g[0, 1:] = True
    assert masked_pixels(r, g).sum() == 3
    assert math.isclose(mask_iou(r, g), 1 / 3)
    assert mask_iou(np.zeros((2, 2), bool), np.zeros((2, 2), bool)) == 1.0


# --- comparing meshes with the ground truth (pipeline/render/compare.py) ------------------
def test_surface_colours_reproduce_synthetic_frames(demo):
    vid, frame = "upright", 11
    mesh = demo.object_mesh(vid)
    cfw = demo.videos[vid].cam_from_world[frame]
    rgb, mask, depth = Renderer(demo.intrinsics, demo.board, mesh, supersample=1).render_linear(cfw)
    rays = MeshRenderer.from_textured(mesh).rays(demo.intrinsics, cfw)
    rays = rays.reshape(demo.intrinsics.height, demo.intrinsics.width, 6)
    hits = (rays[..., :3] + depth[..., None] * rays[..., 3:])[mask]  # [M, 3] surface points
    colour, dist, _ = surface_colors(mesh, hits)
    assert dist.max() < 1e-6
    err = np.abs(colour - rgb[mask])
    assert err.mean() < 2.5e-3 and np.percentile(err, 99) < 6e-3


def test_visibility_hides_the_base_and_shows_the_top(demo):
    vid = "upright"
    mesh = demo.object_mesh(vid)
    pts, tri = surface_samples(mesh.vertices, mesh.triangles, 4000, seed=3)
    n = face_normals(mesh.vertices, mesh.triangles)[tri] * winding_sign(mesh)
    cams = demo.camera_set(vid)
    vis = visible_from_cameras(pts, n, mesh.vertices, mesh.triangles, cams.intrinsics,
                               cams.cam_from_world)  # fmt: skip
    base, top = n[:, 2] < -0.99, n[:, 2] > 0.99
    assert base.sum() > 50 and top.sum() > 50
    assert vis[base].mean() < 0.03  # on the table: only grazing rays at its very edge
    assert vis[top].all()
    # one camera looking at the top from above sees no side facing away from it
    one = visible_from_cameras(pts, n, mesh.vertices, mesh.triangles, cams.intrinsics,
                               cams.cam_from_world[:1])  # fmt: skip
    eye = cams.centers[0]
    assert np.all(np.einsum("ij,ij->i", eye - pts[one], n[one]) > 0)


def test_chamfer_of_concentric_spheres():
    inner = extract_mesh(SphereField(0.5), np.eye(4), 48)
    outer = extract_mesh(SphereField(0.55), np.eye(4), 48)
    pi, _ = surface_samples(inner.vertices_m, inner.faces, 5000, seed=0)
    po, _ = surface_samples(outer.vertices_m, outer.faces, 5000, seed=1)
    ch = chamfer(pi, inner.vertices_m, inner.faces, po, outer.vertices_m, outer.faces)
    assert abs(ch["accuracy"]["mean"] - 0.05) < 2e-3 and abs(ch["chamfer"] - 0.05) < 2e-3
    same = chamfer(pi, inner.vertices_m, inner.faces, pi, inner.vertices_m, inner.faces)
    assert same["chamfer"] < 1e-6
