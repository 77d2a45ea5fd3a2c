"""The frames texture reproduces a synthetic object's texture (demo capture ground truth).

Frames are rendered from the ground-truth textured box (data/capture) at 320x240 with
its exact masks; the "reconstruction" is that box, densely subdivided, vertex-coloured
from the truth and decimated to 1000 faces, as the mesh stage + decimate would give.
Rerendered at held-out ground-truth cameras, the frames texture must beat the vertex
colours by a wide margin (label text survives), as the issue's acceptance asks.
"""

from __future__ import annotations

import numpy as np
import open3d as o3d
import pytest

from pipeline.field.views import TrainView
from pipeline.geometry import signed_volume
from pipeline.io.capture import read_ground_truth
from pipeline.mesh.decimate import decimate, is_closed
from pipeline.render.compare import surface_colors
from pipeline.render.mesh_render import MeshRenderer
from pipeline.render.metrics import error_sums, masked_pixels
from pipeline.render.texels import to_uint8
from pipeline.texture.atlas import interpolate_vertex_colors, texel_surface, unwrap
from pipeline.texture.frames import FramesBakeConfig, bake_frames, even_subset
from tests._shared import REPO

VIDEO = "upright"
SIZE = 512


def box_reconstruction(truth, faces: int = 1000):
    """The GT box subdivided, vertex-coloured from the truth, decimated (outward, closed)."""
    dense = o3d.geometry.TriangleMesh(o3d.utility.Vector3dVector(truth.vertices),
                                      o3d.utility.Vector3iVector(truth.triangles))  # fmt: skip
    dense = dense.subdivide_midpoint(6)
    v, f = np.asarray(dense.vertices), np.asarray(dense.triangles, np.int64)
    if signed_volume(v, f) < 0:
        f = f[:, ::-1].copy()  # outward, like a marching-cubes mesh
    colors, _, _ = surface_colors(truth, v, shaded=False)
    return decimate(v, f, colors, faces)


@pytest.fixture(scope="module")
def scene():
    gt = read_ground_truth(REPO / "data/capture/ground_truth.json")
    truth = gt.object_mesh(VIDEO)
    intr = gt.intrinsics.scaled(0.5)  # 320 x 240
    cams = gt.camera_set(VIDEO)
    render = MeshRenderer.from_textured(truth)
    idx = np.arange(len(cams))
    train_idx, test_idx = idx[idx % 4 != 2][::2], idx[idx % 4 == 2][::3]
    views, tests = [], []
    for i in np.r_[train_idx, test_idx]:
        r = render.render(intr, cams.cam_from_world[i])
        v = TrainView(cams.names[i], to_uint8(r.rgb), r.mask, intr, cams.cam_from_world[i])
        (views if i in train_idx else tests).append(v)
    dec = box_reconstruction(truth)
    assert is_closed(dec.vertices_m, dec.faces)
    return dec, views, tests


def _psnr(renderer: MeshRenderer, views: list[TrainView]) -> float:
    total = None
    for t in views:
        r = renderer.render(t.intrinsics, t.cam_from_world)
        s = error_sums(r.rgb, t.image, masked_pixels(r.mask, t.mask))
        total = s if total is None else total + s
    return total.psnr


def test_frames_texture_beats_vertex_colours(scene):
    dec, views, tests = scene
    atlas = unwrap(dec.vertices_m, dec.faces, SIZE)
    surface = texel_surface(dec.vertices_m, dec.faces, atlas, grow_px=2)
    bake = bake_frames(surface, dec.vertices_m, dec.faces, views, FramesBakeConfig(), False)
    seen = bake.weight > 0
    assert 0.6 < seen.mean() < 0.95  # the bottom stands on the table: never seen upright
    fallback = interpolate_vertex_colors(surface, dec.faces, dec.colors)
    colors = np.where(seen[:, None], bake.colors, fallback)
    texture = surface.image(colors)
    textured = MeshRenderer(dec.vertices_m, dec.faces, triangle_uvs=atlas.triangle_uvs(),
                            texture=texture)  # fmt: skip
    psnr_tex = _psnr(textured, tests)
    psnr_vc = _psnr(MeshRenderer(dec.vertices_m, dec.faces, dec.colors), tests)
    assert psnr_tex > psnr_vc + 3.0, (psnr_tex, psnr_vc)
    # measured 20.6 dB: 320x240 frames (1.4 mm/px) of a 0.25 mm label texture, point-sampled
    # (aliased) by the renderer; at 640x480 the same bake gives 23.6 dB on the texels
    assert psnr_tex > 19.0, psnr_tex


def test_occluded_views_are_not_used(scene):
    """Views that see a texel only through the mesh give it no colour: a view from
    inside-out (behind the box) contributes to no texel of the far side."""
    dec, views, _ = scene
    atlas = unwrap(dec.vertices_m, dec.faces, 128)
    surface = texel_surface(dec.vertices_m, dec.faces, atlas, grow_px=0)
    one = even_subset(views, 1)
    bake = bake_frames(surface, dec.vertices_m, dec.faces, one, FramesBakeConfig(min_cos=0.0),
                       False)  # fmt: skip
    v = one[0]
    centre = -v.cam_from_world[:3, :3].T @ v.cam_from_world[:3, 3]
    toward = np.einsum("ij,ij->i", surface.normals, centre - surface.points) > 0
    assert not np.any(bake.weight[~toward] > 0)  # back faces: culled or occluded
    # front-facing texels behind the box's near faces exist only for a box seen edge-on;
    # every texel the view sees is one the ray cast reaches first
    assert (bake.weight > 0).sum() > 0.2 * toward.sum()


def test_videos_under_different_light_are_averaged(scene):
    """A second video with the same cameras but 0.6x the light: each texel gets the
    mean of the two videos' colours (0.8x the first video's), not one video's."""
    dec, views, _ = scene
    atlas = unwrap(dec.vertices_m, dec.faces, 128)
    surface = texel_surface(dec.vertices_m, dec.faces, atlas, grow_px=0)
    first = [TrainView(v.name, v.image, v.mask, v.intrinsics, v.cam_from_world, "a")
             for v in even_subset(views, 6)]  # fmt: skip
    dim = [TrainView(v.name, (v.image * 0.6).round().astype(np.uint8), v.mask, v.intrinsics,
                     v.cam_from_world, "b") for v in first]  # fmt: skip
    only_a = bake_frames(surface, dec.vertices_m, dec.faces, first, FramesBakeConfig(), False)
    both = bake_frames(surface, dec.vertices_m, dec.faces, first + dim, FramesBakeConfig(), False)
    seen = only_a.weight > 0
    assert seen.mean() > 0.3
    np.testing.assert_array_equal(both.seen_by, 2 * only_a.seen_by)
    err = np.abs(both.colors[seen] - 0.8 * only_a.colors[seen]).max(1)
    # the dim frames are less sharp, which reorders a few texels' best views (0.7 %)
    assert np.quantile(err, 0.98) < 1.5 / 255, np.quantile(err, 0.98)
    # one blend over all six views of a texel would weight the ties in any order: the
    # dim copies (equal weights: same cameras) take some texels' best slots, not half
    mixed = bake_frames(surface, dec.vertices_m, dec.faces, first + dim,
                        FramesBakeConfig(balance_videos=False), False)  # fmt: skip
    off = np.abs(mixed.colors[seen] - 0.8 * only_a.colors[seen]).max(1) > 4 / 255
    assert off.mean() > 0.2
