"""Neural field core: hand gradient vs autograd, masked vs skipped levels, resume and
determinism, a field that learns a sphere, view dependence and appearance codes (the hash
grid and the rendering pieces against their references: test_field_pieces.py)."""

from __future__ import annotations

import io
from dataclasses import replace

import numpy as np
import pytest
import torch

from pipeline.cameras import Intrinsics
from pipeline.errors import ReconstructionError
from pipeline.field.config import OVERRIDABLE, PRESETS, FieldConfig, resolve_preset
from pipeline.field.losses import with_diffuse_term
from pipeline.field.model import NeuSField
from pipeline.field.train import TrainView, train_field, with_video_codes
from pipeline.field.views import camera_rays
from pipeline.geometry import look_at_cam_from_world, make_transform
from pipeline.params import FieldParams

CENTER = np.array([0.02, -0.01, 0.06])  # world metres
RADIUS = 0.05


# ---------------------------------------------------------------- analytic scene
def sphere_texture(p: np.ndarray) -> np.ndarray:
    q = (p - CENTER) / RADIUS  # [N, 3] on the unit sphere
    return np.clip(np.stack([0.5 + 0.4 * np.sin(4 * q[:, 0] + 1), 0.5 + 0.4 * np.sin(5 * q[:, 1]),
                             0.5 + 0.4 * np.cos(3 * q[:, 2])], -1), 0, 1)  # fmt: skip


def sphere_views(n: int = 24, w: int = 96, h: int = 72, dist: float = 0.3) -> list[TrainView]:
    """Analytic ray-sphere renders (textured sphere, noisy background, exact masks)."""
    rng = np.random.default_rng(0)
    f = w / (2 * np.tan(np.radians(35.0) / 2))
    intr = Intrinsics(w, h, f, f, (w - 1) / 2, (h - 1) / 2)
    uu, vv = np.meshgrid(np.arange(w), np.arange(h))
    views = []
    for i in range(n):
        z = 1 - 1.6 * (i + 0.5) / n  # spiral from the top to well below the equator
        phi = np.pi * (3 - np.sqrt(5)) * i
        eye = CENTER + dist * np.array([np.sqrt(1 - z * z) * np.cos(phi),
                                        np.sqrt(1 - z * z) * np.sin(phi), z])  # fmt: skip
        cfw = look_at_cam_from_world(eye, CENTER)
        o, d = camera_rays(intr, np.linalg.inv(cfw), uu.ravel(), vv.ravel())
        oc = o - CENTER
        b = (d * oc).sum(-1)
        disc = b * b - ((oc * oc).sum(-1) - RADIUS**2)
        hit = disc > 0
        p = o + (-b - np.sqrt(np.maximum(disc, 0)))[:, None] * d
        img = np.where(hit[:, None], sphere_texture(p), 0.3 + 0.2 * rng.random((len(d), 3)))
        views.append(TrainView(f"v{i:02d}", (img.reshape(h, w, 3) * 255 + 0.5).astype(np.uint8),
                               hit.reshape(h, w), intr, cfw))  # fmt: skip
    return views


def unit_from_world() -> np.ndarray:
    s = 1 / 0.09  # the sphere ends up with radius 0.56, slightly off-centre
    return make_transform(np.eye(3) * s, -s * (CENTER + [0.004, -0.003, 0.002]))


@pytest.fixture(scope="module")
def views() -> list[TrainView]:
    return sphere_views()


@pytest.fixture(scope="module")
def trained(views):
    return train_field(views, unit_from_world(), FieldParams(preset="quick"), progress=False)


def small_params(**kw) -> FieldParams:
    base = {"preset": "quick", "steps": 30, "samples_per_step": 2048, "max_rays_per_step": 256,
            "occupancy_warmup_steps": 8, "occupancy_update_every": 8, "level_every": 8,
            "lr_warmup_steps": 5, "log_every": 5, "hull_init_steps": 10}  # fmt: skip
    return FieldParams(**{**base, **kw})


def loose_hull(r: int = 32) -> np.ndarray:
    """A box around the sphere in unit coordinates (bool [r, r, r]), as a hull would be."""
    c = (np.arange(r) + 0.5) * 2 / r - 1
    x, y, z = np.meshgrid(c, c, c, indexing="ij")
    return (np.abs(x) < 0.75) & (np.abs(y) < 0.75) & (np.abs(z) < 0.75)


def randomised(cfg: FieldConfig, seed: int = 0) -> NeuSField:
    """A model with non-trivial weights everywhere (init switches the hash features off)."""
    torch.manual_seed(seed)
    m = NeuSField(cfg)
    with torch.no_grad():
        m.encoding.table.normal_(0, 0.1)
        for lin in m.sdf_layers:
            lin.weight.normal_(0, 0.3)
    return m


# ---------------------------------------------------------------- encoding
def test_masked_levels_equal_skipped_levels():
    """The fixed-shape variant (for torch.compile) computes what skipping levels does."""
    m = randomised(replace(PRESETS["quick"], n_levels=5))
    x = torch.rand(300, 3) * 1.6 - 0.8
    d = torch.nn.functional.normalize(torch.randn(300, 3), dim=-1)
    outs = []
    for masked in (False, True):
        m.use_masked_levels(masked)
        m.set_active_levels(3)
        m.zero_grad()
        sdf, grad, rgb = m(x, d)
        (sdf.sum() + grad.square().sum() + rgb.sum()).backward()
        outs.append([sdf, grad, rgb, m.encoding.table.grad.clone()])
    for a, b in zip(*outs, strict=True):
        torch.testing.assert_close(a, b, atol=1e-5, rtol=1e-5)


# ---------------------------------------------------------------- hand gradient
def assert_rel(a: torch.Tensor, b: torch.Tensor, tol: float = 1e-4) -> None:
    rel = float((a.detach() - b.detach()).norm() / b.detach().norm().clamp(min=1e-12))
    assert rel < tol, rel


@pytest.mark.parametrize("activation", ["softplus", "relu"])
def test_hand_gradient_matches_autograd(activation):
    cfg = replace(PRESETS["quick"], activation=activation, hidden_layers=2, n_levels=5,
                  log2_table_size=12, max_resolution=96)  # fmt: skip
    m = randomised(cfg)
    assert any(m.encoding.dense) and not all(m.encoding.dense)
    x = torch.rand(800, 3, generator=torch.Generator().manual_seed(2)) * 1.8 - 0.9
    sdf, grad, geo = m.sdf_grad(x)
    sdf_r, grad_r, geo_r = m.sdf_grad_autograd(x)
    torch.testing.assert_close(sdf, sdf_r)
    torch.testing.assert_close(geo, geo_r)
    assert_rel(grad, grad_r)
    # the eikonal loss's parameter gradients agree too (first vs double backward)
    def param_grads(fn):
        m.zero_grad()
        _, gr, _ = fn(x)
        ((gr.norm(dim=-1) - 1) ** 2).mean().backward()
        return torch.cat([torch.zeros_like(p).flatten() if p.grad is None else p.grad.flatten()
                          for p in m.parameters()])  # fmt: skip

    assert_rel(param_grads(m.sdf_grad), param_grads(m.sdf_grad_autograd))


def test_hand_gradient_after_training(trained):
    m = trained.model
    x = torch.rand(600, 3, generator=torch.Generator().manual_seed(3)) * 1.4 - 0.7
    assert_rel(m.sdf_grad(x)[1], m.sdf_grad_autograd(x)[1])


# ---------------------------------------------------------------- training loop
def test_resume_after_kill_gives_identical_weights(views):
    cfg = small_params()
    kw = {"occupancy_init": loose_hull(), "progress": False}  # covers the hull warm start too
    full = train_field(views, unit_from_world(), cfg, **kw)

    class Killed(Exception):
        pass

    saved = {}

    def kill_at_checkpoint(state):
        buf = io.BytesIO()
        torch.save(state, buf)  # as the stage does
        saved["bytes"] = buf.getvalue()
        raise Killed

    with pytest.raises(Killed):
        train_field(views, unit_from_world(), cfg, checkpoint_every=13,
                    on_checkpoint=kill_at_checkpoint, **kw)  # fmt: skip
    state = torch.load(io.BytesIO(saved["bytes"]), weights_only=False)
    assert state["step"] == 13
    resumed = train_field(views, unit_from_world(), cfg, resume=state, **kw)
    a, b = full.model.state_dict(), resumed.model.state_dict()
    assert a.keys() == b.keys()
    for k in a:
        assert torch.equal(a[k], b[k]), k
    assert [r["loss"] for r in full.log] == [r["loss"] for r in resumed.log]
    assert torch.equal(full.occupancy.occ, resumed.occupancy.occ)
    assert np.isfinite(full.state["hull_fit_abs_err"])


def test_deterministic_with_seed(views):
    runs = [train_field(views, unit_from_world(), small_params(steps=12, seed=s), progress=False)
            for s in (5, 5, 6)]  # fmt: skip
    p = [torch.cat([t.flatten() for t in r.model.state_dict().values()]) for r in runs]
    assert torch.equal(p[0], p[1])
    assert not torch.equal(p[0], p[2])


def test_nan_loss_stops_with_clear_error(views):
    with pytest.raises(ReconstructionError, match="loss became"):
        train_field(views, unit_from_world(), small_params(lr=1e30, lr_warmup_steps=0),
                    progress=False)  # fmt: skip


def test_presets_and_overrides():
    assert set(OVERRIDABLE) == set(FieldParams.model_fields) - {"preset", "device", "seed"}
    gpu = PRESETS["gpu"]
    assert (gpu.n_levels, gpu.log2_table_size, gpu.samples_per_step) == (16, 19, 2**18)
    cfg = resolve_preset(FieldParams(preset="quick", steps=7, compile=False))
    assert cfg.steps == 7 and cfg.n_levels == PRESETS["quick"].n_levels


def test_sharpness_floor_reaches_its_end_at_the_ramp(views):
    # the floor under s rises log-linearly to inv_s_end over inv_s_ramp of the steps and is
    # held there, so the last steps train at the full sharpness (a soft s biases the
    # silhouettes outward: the joint field bloated by a median 0.15 mm with the ramp at 1)
    for ramp in (0.5, 1.0):
        run = train_field(views, unit_from_world(), small_params(steps=30, inv_s_ramp=ramp,
                          inv_s_end=300.0), progress=False)  # fmt: skip
        for row in run.log:
            floor = 300.0 ** min((row["step"] - 1) / (ramp * 29), 1.0)
            assert row["s"] >= floor * (1 - 1e-4), (ramp, row["step"])
        mid = [r["s"] for r in run.log if r["step"] == 20][0]
        assert (mid >= 300.0 * (1 - 1e-4)) == (ramp == 0.5), (ramp, mid)


# ---------------------------------------------------------------- learns a sphere
def extract_radius_m(model: NeuSField, n: int = 96) -> np.ndarray:
    """Distances (metres) from the true centre of the largest marching-cubes component."""
    import open3d as o3d
    from skimage.measure import marching_cubes

    g = torch.linspace(-1, 1, n)
    x = torch.stack(torch.meshgrid(g, g, g, indexing="ij"), -1).reshape(-1, 3)
    with torch.no_grad():
        sdf = torch.cat([model.sdf(c) for c in x.split(2**16)]).numpy()
    sdf = np.where(np.linalg.norm(x.numpy(), axis=1) < 0.98, sdf, 1.0).reshape(n, n, n)
    verts, faces, _, _ = marching_cubes(sdf, 0.0, spacing=(2 / (n - 1),) * 3)
    mesh = o3d.geometry.TriangleMesh(o3d.utility.Vector3dVector(verts - 1.0),
                                     o3d.utility.Vector3iVector(faces))  # fmt: skip
    tri, counts, _ = mesh.cluster_connected_triangles()
    big = np.asarray(tri) == int(np.argmax(np.asarray(counts)))
    v = verts[np.unique(faces[big])] - 1.0  # unit coordinates
    uf = unit_from_world()
    world = (v - uf[:3, 3]) / uf[0, 0]
    return np.linalg.norm(world - CENTER, axis=1)


def test_background_rays_are_trained_every_step(views, trained):
    # "always" (the quick preset): the batch is sized by every ray's samples, so the
    # bucket's prefix cut, which drops the rays at the end of the batch (the background
    # ones), stays rare. "if_room" (the old sizing) settles where the bucket overflows and
    # the band gets almost nothing once the occupied shell is thick.
    cfg = resolve_preset(FieldParams(preset="quick"))
    assert cfg.background_rays == "always"
    late = trained.log[len(trained.log) // 3:]
    assert np.mean([r["rays_cut"] for r in late]) < 0.1
    band = np.mean([r["band_share"] for r in late])
    assert band > 0.05
    assert np.mean([r["n_samples"] for r in late]) > 0.6 * cfg.samples_per_step  # still full


@pytest.mark.slow  # a second training (~30 s); the fast test above keeps the preset's check
def test_if_room_sizing_cuts_the_background_rays(views, trained):
    late = trained.log[len(trained.log) // 3:]
    band = np.mean([r["band_share"] for r in late])
    old = train_field(views, unit_from_world(), FieldParams(preset="quick", steps=300,
                      background_rays="if_room"), progress=False)  # fmt: skip
    late_old = old.log[len(old.log) // 3:]
    assert np.mean([r["rays_cut"] for r in late_old]) > 0.2
    assert np.mean([r["band_share"] for r in late_old]) < 0.5 * band


def test_field_learns_sphere(trained):
    r = extract_radius_m(trained.model)
    assert abs(np.median(r) / RADIUS - 1) < 0.02, np.median(r)
    assert np.percentile(np.abs(r / RADIUS - 1), 90) < 0.05
    assert trained.log[-1]["psnr"] > 20


@pytest.mark.slow
def test_compiled_matches_eager():
    """torch.compile (optional) gives the eager outputs and gradients; slow: it compiles."""
    m = randomised(replace(PRESETS["quick"], n_levels=4))
    m.use_masked_levels()
    m.set_active_levels(3)
    x = torch.rand(512, 3) * 1.6 - 0.8
    d = torch.nn.functional.normalize(torch.randn(512, 3), dim=-1)
    outs = []
    for fn in (m, torch.compile(m, dynamic=False)):
        m.zero_grad()
        sdf, grad, rgb = fn(x, d)
        (sdf.sum() + grad.square().sum() + rgb.sum()).backward()
        outs.append([sdf, grad, rgb, m.encoding.table.grad.clone()])
    for a, b in zip(*outs, strict=True):
        torch.testing.assert_close(a, b, atol=1e-4, rtol=1e-4)


# ---------------------------------------------------------------- view dependence
def test_opposite_normal_colour_and_the_diffuse_term():
    m = randomised(PRESETS["quick"])
    gen = torch.Generator().manual_seed(4)
    x = torch.rand(300, 3, generator=gen) * 1.6 - 0.8
    d = torch.nn.functional.normalize(torch.randn(300, 3, generator=gen), dim=1)
    _, grad, rgb6 = m(x, d, opposite=True)
    torch.testing.assert_close(rgb6[:, :3], m(x, d)[2])
    n = torch.nn.functional.normalize(grad, dim=1)
    torch.testing.assert_close(rgb6[:, 3:], m.color(x, n, -n), atol=1e-5, rtol=1e-4)
    # the rendering-weighted mean |difference|; a dropped ray's samples do not count
    w = torch.tensor([0.5, 0.25, 0.25, 1.0])
    rgb = torch.zeros(4, 6)
    rgb[:, 3:] = torch.tensor([0.2, 0.4, 0.0, 9.0])[:, None]
    ok = torch.tensor([True, True, True, False])
    cfg = replace(PRESETS["quick"], diffuse_weight=0.5)
    out = with_diffuse_term(cfg, {"loss": torch.tensor(1.0)}, w, rgb, ok)
    assert float(out["diffuse"]) == pytest.approx(0.2)
    assert float(out["loss"]) == pytest.approx(1.1)


def view_spread(model: NeuSField, n_dirs: int = 8) -> float:
    """Mean std over view directions (each within 60 deg of looking straight at the
    surface) of the colour at points on the learned sphere."""
    gen = torch.Generator().manual_seed(5)
    p = torch.nn.functional.normalize(torch.randn(400, 3, generator=gen), dim=1) * 0.56
    with torch.no_grad():
        _, grad, geo = model.sdf_grad(p)
        n = torch.nn.functional.normalize(grad, dim=1)
        cols = []
        for _ in range(n_dirs):
            d = -n + 0.6 * torch.nn.functional.normalize(torch.randn(400, 3, generator=gen), dim=1)
            cols.append(model.color(p, n, torch.nn.functional.normalize(d, dim=1), geo))
    return float(torch.stack(cols).std(0).mean())


def test_diffuse_weight_makes_the_colour_view_independent(views):
    """The sphere's texture is view independent; with the term the colour MLP keeps it so
    (it ties what the mesh is coloured with to what the frames show)."""
    kw = {"steps": 200, "log_every": 50}
    free = train_field(views, unit_from_world(), FieldParams(preset="quick", **kw),
                       progress=False)  # fmt: skip
    tied = train_field(views, unit_from_world(),
                       FieldParams(preset="quick", diffuse_weight=1.0, **kw), progress=False)
    assert "diffuse" in tied.log[-1] and "diffuse" not in free.log[-1]
    assert view_spread(tied.model) < 0.5 * view_spread(free.model)


# ---------------------------------------------------------------- appearance codes
def test_appearance_codes_per_video():
    """Codes: another video's code changes the colour; None is the mean code; a warm
    start repeats the reference's code for every video."""
    cfg = replace(PRESETS["quick"], appearance_dim=4)
    m = NeuSField(cfg, n_videos=2)
    with torch.no_grad():
        m.appearance.normal_(0, 1)
    gen = torch.Generator().manual_seed(8)
    x = torch.rand(100, 3, generator=gen) * 1.2 - 0.6
    d = torch.nn.functional.normalize(torch.randn(100, 3, generator=gen), dim=1)
    zero, one = torch.zeros(100, dtype=torch.long), torch.ones(100, dtype=torch.long)
    assert float((m(x, d, video=one)[2] - m(x, d, video=zero)[2]).abs().mean()) > 1e-3
    mean = NeuSField(cfg, n_videos=1)
    mean.load_state_dict({**m.state_dict(), "appearance": m.appearance.mean(0, keepdim=True)})
    torch.testing.assert_close(m(x, d)[2], mean(x, d, video=zero)[2])
    n = torch.nn.functional.normalize(m(x, d)[1], dim=1)
    torch.testing.assert_close(m(x, d, opposite=True, video=one)[2][:, 3:],
                               m.color(x, n, -n, video=one), atol=1e-5, rtol=1e-4)  # fmt: skip
    single = NeuSField(cfg).state_dict()
    warm = with_video_codes(single, 3)
    assert warm["appearance"].shape == (3, 4) and torch.equal(warm["appearance"][2],
                                                              single["appearance"][0])  # fmt: skip
    assert NeuSField.from_state({"config": cfg.__dict__, "model": m.state_dict()}).n_videos == 2


def test_appearance_codes_absorb_a_video_lit_differently(views):
    """Half the views (a second video) see the sphere 40 % darker. With codes the reference
    video's colour stays the texture's, the other code carries the dimming, and the mean
    code (the mesh's colour) lies in between."""
    dark = []
    for v in views[1::2]:
        img = v.image.astype(np.float32)
        img[v.mask] *= 0.6
        dark.append(replace(v, image=(img + 0.5).astype(np.uint8), video="b"))
    two = [replace(v, video="a") for v in views[::2]] + dark
    res = train_field(two, unit_from_world(),
                      FieldParams(preset="quick", steps=300, appearance_dim=4, log_every=50),
                      progress=False)  # fmt: skip
    m = res.model
    gen = torch.Generator().manual_seed(5)
    q = torch.nn.functional.normalize(torch.randn(400, 3, generator=gen), dim=1)
    p_world = CENTER + RADIUS * q.numpy()
    p = torch.from_numpy(
        (p_world * unit_from_world()[0, 0] + unit_from_world()[:3, 3]).astype(np.float32))
    with torch.no_grad():
        _, grad, geo = m.sdf_grad(p)
        n = torch.nn.functional.normalize(grad, dim=1)
        ref = m.color(p, n, -n, geo, video=torch.zeros(400, dtype=torch.long))
        other = m.color(p, n, -n, geo, video=torch.ones(400, dtype=torch.long))
        mesh = m.color(p, n, -n, geo)  # the mean code: between the two lightings
    truth = torch.from_numpy(sphere_texture(p_world).astype(np.float32))
    ratio = float(other.sum() / ref.sum())
    err = float((ref - truth).abs().mean())
    assert 0.5 < ratio < 0.72
    assert 0.7 < float(mesh.sum() / ref.sum()) < 0.92
    assert err < 0.09  # measured: 0.075; without codes 0.17; one undimmed video 0.057
