"""Neural field pieces against slow references: the hash grid against a per-point loop,
compositing against a loop, the ray marcher and the occupancy grid against analytic
chords, camera rays with distortion against cv2.projectPoints, and the hull warm start
against the box it fits. (The model, its hand gradient and training: test_field_core.py.)"""

from __future__ import annotations

import cv2
import numpy as np
import torch

from pipeline.cameras import Intrinsics
from pipeline.field.config import PRESETS
from pipeline.field.encoding import HashGrid, encode_reference
from pipeline.field.hull_init import fit_to_hull
from pipeline.field.model import NeuSField
from pipeline.field.render import OccupancyGrid, composite, march, sphere_bounds
from pipeline.field.train import TrainView
from pipeline.field.views import ViewSet, camera_rays
from pipeline.geometry import look_at_cam_from_world, make_transform


# ---------------------------------------------------------------- encoding
def grid_mixed() -> HashGrid:
    g = HashGrid(n_levels=5, features_per_level=2, log2_table_size=10, base_resolution=4,
                 max_resolution=96)  # fmt: skip
    assert g.dense[0] and not g.dense[-1]  # both storage kinds are exercised
    with torch.no_grad():
        g.table.uniform_(-1, 1)
    return g


def test_encoding_matches_reference():
    g = grid_mixed()
    x = torch.rand(700, 3, generator=torch.Generator().manual_seed(1)) * 2.2 - 1.1  # some outside
    w = torch.randn(700, g.out_dim)
    ref = encode_reference(g, x)
    grads = []
    for name, fn in [("ref", lambda: ref), ("fast", lambda: g.encode(x.t())[0].t()),
                     ("autograd", lambda: g(x)), ("naive", lambda: g(x, gather="naive"))]:
        g.table.grad = None
        out = fn() if name != "ref" else encode_reference(g, x)
        torch.testing.assert_close(out, ref, atol=1e-6, rtol=0)
        (out * w).sum().backward()
        grads.append(g.table.grad.clone())
    for other in grads[1:]:
        torch.testing.assert_close(other, grads[0], atol=1e-5, rtol=1e-5)


def test_progressive_levels_skip_compute():
    g = grid_mixed()
    x = torch.rand(50, 3) * 2 - 1
    full = g(x)
    g.set_active_levels(2)
    feat, (c, *_rest) = g.encode(x.t())
    assert feat.shape == (2 * g.n_features, 50) and c.shape[0] == 2  # only 2 levels gathered
    torch.testing.assert_close(feat.t(), full[:, : 2 * g.n_features])


# ---------------------------------------------------------------- rendering pieces
def test_composite_matches_loop():
    gen = torch.Generator().manual_seed(4)
    ray = torch.sort(torch.randint(0, 7, (60,), generator=gen)).values
    alpha = torch.rand(60, generator=gen)
    w = composite(alpha, ray, 9)
    for r in range(9):
        a = alpha[ray == r]
        t = torch.cumprod(torch.cat([torch.ones(1), 1 - a[:-1] + 1e-7]), 0)
        torch.testing.assert_close(w[ray == r], a * t, atol=1e-6, rtol=1e-5)


def test_sphere_bounds_and_march():
    o = torch.tensor([[0.0, 0.0, -3.0], [0.0, 2.0, -3.0]])
    d = torch.tensor([[0.0, 0.0, 1.0], [0.0, 0.0, 1.0]])
    near, far = sphere_bounds(o, d)
    torch.testing.assert_close(near, torch.tensor([2.0, 0.0]))
    torch.testing.assert_close(far, torch.tensor([4.0, 0.0]))
    occ = np.zeros((8, 8, 8), bool)
    occ[:, :, 4:] = True  # z >= 0 only
    grid = OccupancyGrid(8, occ, dilate=0, device="cpu")
    s = march(o, d, grid, 64, torch.zeros(2))
    assert (s.ray == 0).all() and s.t.min() >= 3.0 - 1e-6 and s.t.max() <= 4.0
    assert s.ray.numel() == 32  # half the chord of length 2 at spacing 2 / 64
    cut = march(o, d, grid, 64, torch.zeros(2), max_samples=20)  # the bucket's prefix cut
    assert cut.ray.numel() == 0 and not cut.ray_ok.any()
    assert cut.wanted.tolist() == [32, 0]  # what the rays wanted, cut or not


def test_a_finer_grid_samples_a_thinner_shell():
    """Around a sharp surface (s = 1000, the band as the trainer sets it) a ray's samples
    halve from a grid of 64 to 128, so the same bucket holds about twice the rays; every
    sample stays within the band of the first surface it meets."""
    gen = torch.Generator().manual_seed(0)
    o = torch.nn.functional.normalize(torch.randn(256, 3, generator=gen), dim=1) * 3.0
    target = 0.5 * torch.rand(256, 3, generator=gen) - 0.25  # |target| < 0.44: all hit
    d = torch.nn.functional.normalize(target - o, dim=1)
    per_ray = {}
    for res in (64, 128):
        grid = OccupancyGrid(res, None, dilate=0, device="cpu")
        band = grid.surface_band(PRESETS["default"].occupancy_band, 1000.0)  # as in training
        grid.update(lambda x: x.norm(dim=1) - 0.5, band)
        s = march(o, d, grid, 256, torch.rand(256, generator=gen))
        sdf = s.x.norm(dim=1) - 0.5
        assert sdf.abs().max() < band + 3**0.5 * grid.cell  # the shell, not the inside
        b = (o * d).sum(1)
        near = -b - (0.25 - (o.pow(2).sum(1) - b**2)).sqrt()  # [R] entry into the ball
        assert (s.t > near[s.ray] - band - 3**0.5 * grid.cell).all()  # the first surface
        assert torch.bincount(s.ray, minlength=256).min() > 0
        per_ray[res] = s.ray.numel() / 256
    assert per_ray[128] < 0.6 * per_ray[64], per_ray


def test_rays_with_distortion_reproject():
    intr = Intrinsics(64, 48, 60.0, 62.0, 31.2, 24.1, k1=-0.12, k2=0.03, p1=1e-3)
    cfw = look_at_cam_from_world(np.array([0.3, -0.2, 0.25]), np.zeros(3))
    img = np.zeros((48, 64, 3), np.uint8)
    uf = make_transform(np.eye(3) / 0.09, np.array([-0.25, 0.1, -0.7]))  # world -> unit
    vs = ViewSet([TrainView("a", img, None, intr, cfw)], uf, torch.device("cpu"))
    pix = torch.tensor([0, 5, 64 * 20 + 33, 64 * 48 - 1])
    r = vs.rays(pix)
    u, v = (pix % 64).numpy(), (pix // 64).numpy()
    o_np, d_np = camera_rays(intr, uf @ np.linalg.inv(cfw), u, v)
    np.testing.assert_allclose(r["dirs"].numpy(), d_np, atol=1e-5)
    # a point on each ray projects back onto its pixel
    p_unit = o_np + 0.7 * d_np
    p_world = (p_unit - uf[:3, 3]) @ np.linalg.inv(uf[:3, :3]).T
    rvec, _ = cv2.Rodrigues(cfw[:3, :3])
    uv, _ = cv2.projectPoints(p_world, rvec, cfw[:3, 3], intr.K, intr.dist)
    np.testing.assert_allclose(uv.reshape(-1, 2), np.stack([u, v], -1), atol=1e-3)


def test_hull_init_fits_hull_shape():
    """The warm start puts the SDF's zero level on the hull (a flat box, far from the
    geometric init's sphere)."""
    r = 32
    c = (np.arange(r) + 0.5) * 2 / r - 1
    x, y, z = np.meshgrid(c, c, c, indexing="ij")
    occ = (np.abs(x) < 0.6) & (np.abs(y) < 0.4) & (np.abs(z) < 0.15)
    torch.manual_seed(0)
    m = NeuSField(PRESETS["quick"])
    m.set_active_levels(3)
    err = fit_to_hull(m, torch.from_numpy(occ), 120, 2048, 1e-2, torch.Generator().manual_seed(0))
    assert err < 0.03
    t = torch.linspace(0, 0.95, 96)
    for axis, half in ((0, 0.6), (1, 0.4), (2, 0.15)):
        p = torch.zeros(96, 3)
        p[:, axis] = t
        with torch.no_grad():
            d = m.sdf(p)
        assert d[0] < 0 and d[-1] > 0
        crossing = float(t[int(torch.nonzero(d > 0)[0])])
        assert abs(crossing - half) < 0.05, (axis, crossing)
