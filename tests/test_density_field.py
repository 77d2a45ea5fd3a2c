"""The NeRF baseline: a density field learns the analytic textured sphere of
test_field_core, its density mesh has the sphere's radius and texture, training is
deterministic and stops on a NaN loss."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from pipeline.errors import ReconstructionError
from pipeline.field.config import PRESETS
from pipeline.field.density import DENSITY_THRESHOLD, DensityField, extract_density_mesh
from pipeline.field.density_train import train_density_field
from pipeline.params import FieldParams
from tests.test_field_core import (
    CENTER,
    RADIUS,
    loose_hull,
    small_params,
    sphere_texture,
    sphere_views,
    unit_from_world,
)


@pytest.fixture(scope="module")
def views():
    return sphere_views()


# A short run that still gets the shape and the texture (~25 s on 2 cores: slow). mask
# weight 1: with the premultiplied colour target a density can always lower the colour
# loss by thinning out, and at the NeuS default (0.1) the mask term loses that tug of war
# early on this scene (an SDF's opacity is held up by its sign change, a density's is
# not). geo_feat_dim 15: the colour MLP sees position only through these features.
SPHERE_PARAMS = FieldParams(
    preset="quick", steps=250, mask_weight=1.0, samples_per_step=2**14, geo_feat_dim=15,
    color_hidden_dim=64, lr_min_ratio=0.3, occupancy_warmup_steps=50,
    occupancy_update_every=25,
)  # fmt: skip


class AnalyticDensity(DensityField):
    """log sigma = log(threshold) + K (R - |x - c|): the threshold's iso-surface is the
    sphere (c, R) exactly; colour = 0.5 + 0.5 * view direction (which one was asked)."""

    def __init__(self, center, radius: float, k: float = 40.0):
        super().__init__(PRESETS["quick"])
        self.c, self.r, self.k = torch.tensor(center, dtype=torch.float32), radius, k

    def raw_density(self, x):
        return np.log(DENSITY_THRESHOLD) + self.k * (self.r - (x - self.c).norm(dim=-1))

    def color(self, x, view_dir):
        return 0.5 + 0.5 * view_dir


def test_extraction_of_analytic_density():
    """Known answer: the iso-surface is the sphere, in world metres, outward normals, and
    instant-ngp's colours (view direction from the unit frame's centre out through the
    vertex, not the surface normal: the sphere is off-centre so the two differ)."""
    uf = unit_from_world()
    c_unit = uf[:3, :3] @ CENTER + uf[:3, 3]  # the sphere in the unit frame
    r_unit = RADIUS * uf[0, 0]
    mesh = extract_density_mesh(AnalyticDensity(c_unit, r_unit), uf, 64)
    r = np.linalg.norm(mesh.vertices_m - CENTER, axis=1)
    assert abs(r.mean() / RADIUS - 1) < 0.002, r.mean() / RADIUS
    assert np.abs(r / RADIUS - 1).max() < 0.02  # a voxel is 5.6 % of the radius
    radial = (mesh.vertices_m - CENTER) / r[:, None]
    assert (mesh.normals * radial).sum(1).min() > 0.95
    v_unit = mesh.vertices_m @ uf[:3, :3].T + uf[:3, 3]
    outward = v_unit / np.linalg.norm(v_unit, axis=1, keepdims=True)
    np.testing.assert_allclose(mesh.colors, 0.5 + 0.5 * outward, atol=1e-5)
    # extraction_grid: the whole cube over 64 - 1 - 2 * 2 margin steps, in metres
    assert mesh.voxel_m == pytest.approx(2.0 / 59 / uf[0, 0], rel=1e-6)


@pytest.fixture(scope="module")
def sphere_mesh(views):
    res = train_density_field(views, unit_from_world(), SPHERE_PARAMS,
                              occupancy_init=loose_hull(), progress=False)  # fmt: skip
    return res, extract_density_mesh(res.model, unit_from_world(), 64, occupancy=loose_hull())


@pytest.mark.slow
def test_density_mesh_has_sphere_radius(sphere_mesh):
    res, mesh = sphere_mesh
    r = np.linalg.norm(mesh.vertices_m - CENTER, axis=1)
    # the threshold (1.25 / unit) is where the density first rises above empty space, so
    # the iso-surface sits a little outside the rendered surface: ~+2 % here
    assert abs(r.mean() / RADIUS - 1) < 0.04, r.mean() / RADIUS
    assert np.percentile(np.abs(r / RADIUS - 1), 90) < 0.06
    assert mesh.n_components >= 1 and len(mesh.faces) > 1000
    # outward normals, world coordinates
    radial = (mesh.vertices_m - CENTER) / r[:, None]
    assert np.median((mesh.normals * radial).sum(1)) > 0.95
    assert res.log[-1]["psnr"] > 20


@pytest.mark.slow
def test_density_mesh_colors_match_texture(sphere_mesh):
    _, mesh = sphere_mesh
    r = np.linalg.norm(mesh.vertices_m - CENTER, axis=1, keepdims=True)
    gt = sphere_texture(CENTER + (mesh.vertices_m - CENTER) / r * RADIUS)  # [V, 3]
    err = np.abs(mesh.colors - gt)
    # instant-ngp colours with a view direction no camera saw (outward from the centre):
    # the pattern comes out, with an offset (~0.18 here)
    assert err.mean() < 0.22, err.mean()
    for c in range(3):  # the texture's pattern, not only its mean
        assert np.corrcoef(mesh.colors[:, c], gt[:, c])[0, 1] > 0.5, c


@pytest.mark.slow
def test_threshold_moves_surface_inward(sphere_mesh):
    """A higher density level is a smaller surface (the density grows inward)."""
    res, mesh = sphere_mesh
    inner = extract_density_mesh(res.model, unit_from_world(), 64, occupancy=loose_hull(),
                                 threshold=8 * DENSITY_THRESHOLD)  # fmt: skip
    r_out = np.linalg.norm(mesh.vertices_m - CENTER, axis=1).mean()
    r_in = np.linalg.norm(inner.vertices_m - CENTER, axis=1).mean()
    assert r_in < r_out


def test_deterministic_with_seed(views):
    runs = [train_density_field(views, unit_from_world(), small_params(steps=12, seed=s),
                                progress=False) for s in (5, 5, 6)]  # fmt: skip
    p = [torch.cat([t.flatten() for t in r.model.state_dict().values()]) for r in runs]
    assert torch.equal(p[0], p[1])
    assert not torch.equal(p[0], p[2])
    assert [r["loss"] for r in runs[0].log] == [r["loss"] for r in runs[1].log]


def test_nan_loss_stops_with_clear_error(views):
    with pytest.raises(ReconstructionError, match="loss became"):
        train_density_field(views, unit_from_world(), small_params(lr=1e30, lr_warmup_steps=0),
                            progress=False)  # fmt: skip


def test_empty_field_has_no_mesh():
    """A density nowhere above the threshold is a clear error, not an empty mesh."""
    m = DensityField(PRESETS["quick"])
    with torch.no_grad():
        m.density_out.bias[0] = -20.0  # sigma ~ 2e-9 everywhere
        m.density_out.weight[0] = 0.0
    with pytest.raises(ReconstructionError, match="never exceeds"):
        extract_density_mesh(m, unit_from_world(), 32)
