"""NeuSField: hash-grid SDF MLP (geometric init) + colour MLP, in unit coordinates.

The object lives inside the unit sphere. ``sdf_grad`` is the fast path: the
spatial gradient is written out by hand (MLP backward of d sdf / d input, then
J^T of the hash encoding from the corners gathered in the forward), built from
ordinary differentiable ops, so the eikonal loss costs one ordinary backward
and the whole thing can be ``torch.compile``d. ``sdf_grad_autograd`` is the
double-backward reference it is tested against.
"""

from __future__ import annotations

import math

import torch
import torch.nn.functional as F  # noqa: N812

from pipeline.field.config import FieldConfig, config_dict
from pipeline.field.encoding import HashGrid

SOFTPLUS_BETA = 100.0  # NeuS / IDR: a smooth ReLU, smooth SDF normals


def sh_encode(d: torch.Tensor, degree: int = 4) -> torch.Tensor:
    """Real spherical harmonics of unit vectors d [N, 3]: the first ``degree`` bands
    (tcnn's convention: degree 4 = bands 0..3 = 16 values) -> [N, degree^2]."""
    x, y, z = d.unbind(-1)
    xx, yy, zz = x * x, y * y, z * z
    return torch.stack([
        torch.full_like(x, 0.28209479177387814),
        -0.48860251190291987 * y, 0.48860251190291987 * z, -0.48860251190291987 * x,
        1.0925484305920792 * x * y, -1.0925484305920792 * y * z,
        0.94617469575755997 * zz - 0.31539156525251999, -1.0925484305920792 * x * z,
        0.54627421529603959 * (xx - yy),
        0.59004358992664352 * y * (-3.0 * xx + yy), 2.8906114426405538 * x * y * z,
        0.45704579946446572 * y * (1.0 - 5.0 * zz), 0.3731763325901154 * z * (5.0 * zz - 3.0),
        0.45704579946446572 * x * (1.0 - 5.0 * zz), 1.4453057213202769 * z * (xx - yy),
        0.59004358992664352 * x * (-xx + 3.0 * yy),
    ][: degree * degree], -1)  # fmt: skip


class NeuSField(torch.nn.Module):
    def __init__(self, cfg: FieldConfig, n_videos: int = 1):
        super().__init__()
        self.cfg = cfg
        self.n_videos = int(n_videos)
        self.encoding = HashGrid(
            cfg.n_levels, cfg.features_per_level, cfg.log2_table_size,
            cfg.base_resolution, cfg.max_resolution,
        )  # fmt: skip
        h, g = cfg.hidden_dim, cfg.geo_feat_dim
        dims = [3 + self.encoding.out_dim] + [h] * cfg.hidden_layers
        self.sdf_layers = torch.nn.ModuleList(
            torch.nn.Linear(a, b) for a, b in zip(dims[:-1], dims[1:], strict=True)
        )
        self.sdf_out = torch.nn.Linear(h, 1 + g)
        dir_dim = cfg.sh_degree**2 if cfg.dir_encoding == "sh" else 3
        app = cfg.appearance_dim
        cdims = [g + 3 + dir_dim + app] + [cfg.color_hidden_dim] * cfg.color_hidden_layers
        # one appearance code per video [V, A] (zeros: the videos start alike)
        self.appearance = torch.nn.Parameter(torch.zeros(self.n_videos, app)) if app else None
        self.color_layers = torch.nn.ModuleList(
            torch.nn.Linear(a, b) for a, b in zip(cdims[:-1], cdims[1:], strict=True)
        )
        self.color_out = torch.nn.Linear(cdims[-1], 3)
        # NeuS: inv-sharpness s = exp(10 * variance), learned
        self.variance = torch.nn.Parameter(torch.tensor(float(cfg.init_variance)))
        self.register_buffer("s_floor", torch.tensor(0.0))  # set by the trainer's schedule
        # Progressive levels normally skip the inactive levels' compute; under
        # torch.compile (fixed shapes) they are computed and masked instead.
        self.masked_levels = False
        self.register_buffer("level_mask", torch.ones(self.encoding.out_dim, 1), persistent=False)
        self._geometric_init(cfg.init_radius)

    @classmethod
    def from_state(cls, state: dict) -> NeuSField:
        """The trained model of a ``train_field`` state / checkpoint dict."""
        code = state["model"].get("appearance")  # [V, A]: one code per video trained on
        model = cls(FieldConfig(**state["config"]), 1 if code is None else code.shape[0])
        model.load_state_dict(state["model"])
        return model

    def config_dict(self) -> dict:
        return config_dict(self.cfg)

    @torch.no_grad()
    def _geometric_init(self, radius: float) -> None:
        """SAL/IDR geometric init: the SDF starts as |x| - radius."""
        for i, lin in enumerate(self.sdf_layers):
            out = lin.weight.shape[0]
            lin.bias.zero_()
            lin.weight.normal_(0.0, math.sqrt(2.0) / math.sqrt(out))
            if i == 0:
                lin.weight[:, 3:] = 0.0  # hash features start switched off
        h = self.sdf_out.weight.shape[1]
        self.sdf_out.weight.normal_(0.0, 1.0 / math.sqrt(h))
        self.sdf_out.bias.zero_()
        self.sdf_out.weight[0].normal_(math.sqrt(math.pi) / math.sqrt(h), 1e-4)
        self.sdf_out.bias[0] = -radius

    # ---------------------------------------------------------------- helpers
    def inv_s(self) -> torch.Tensor:
        """NeuS inv-sharpness: learned, never below the schedule's floor ``s_floor``."""
        return torch.maximum(torch.exp(self.variance * 10.0), self.s_floor).clamp(1e-6, 1e6)

    def set_active_levels(self, n: int) -> None:
        if not self.masked_levels:
            self.encoding.set_active_levels(n)
            return
        self.encoding.set_active_levels(self.encoding.n_levels)
        self.level_mask.zero_()
        self.level_mask[: n * self.encoding.n_features] = 1.0

    def use_masked_levels(self, on: bool = True) -> None:
        """Fixed shapes for torch.compile: compute every level, mask the inactive ones."""
        n = self.encoding.n_active
        self.masked_levels = on
        self.encoding.set_active_levels(self.encoding.n_levels)
        self.level_mask.fill_(1.0)
        self.set_active_levels(n)

    def _act(self, z: torch.Tensor) -> torch.Tensor:
        if self.cfg.activation == "relu":
            return F.relu(z)
        return F.softplus(z, beta=SOFTPLUS_BETA)

    def _act_grad(self, z: torch.Tensor) -> torch.Tensor:
        if self.cfg.activation == "relu":
            return (z > 0).to(z.dtype)
        return torch.sigmoid(z * SOFTPLUS_BETA)

    def _first_weight(self) -> torch.Tensor:
        """First layer's weight restricted to the active levels' inputs (skip the rest)."""
        return self.sdf_layers[0].weight[:, : 3 + self.encoding.n_active * self.encoding.n_features]

    def _mlp_t(self, xt: torch.Tensor, feat: torch.Tensor):
        """SDF MLP, channels first: out [1 + G, N] and hidden pre-activations [H, N]."""
        if self.masked_levels:
            feat = feat * self.level_mask
        h = torch.cat([xt, feat.to(xt.dtype)], 0)  # [3 + La * F, N]
        zs = []
        for i, lin in enumerate(self.sdf_layers):
            w = self._first_weight() if i == 0 else lin.weight
            z = torch.addmm(lin.bias[:, None], w, h)  # [H, N]
            zs.append(z)
            h = self._act(z)
        return torch.addmm(self.sdf_out.bias[:, None], self.sdf_out.weight, h), zs

    def _sdf_grad_t(self, xt: torch.Tensor):
        """(out [1 + G, N], grad [3, N]) with the hand-derived gradient."""
        feat, ctx = self.encoding.encode(xt)  # [La * F, N]
        out, zs = self._mlp_t(xt, feat)
        # d sdf / d (layer input), backward through the MLP by hand
        v = self.sdf_out.weight[0, :, None].to(zs[-1].dtype)  # [H, 1]
        for i in range(len(self.sdf_layers) - 1, -1, -1):
            v = v * self._act_grad(zs[i])  # [H, N]
            w = self._first_weight() if i == 0 else self.sdf_layers[i].weight
            v = w.t().to(v.dtype) @ v  # [in_i, N]
        v = v.float()
        # split, not slices: a slice's backward allocates and zero-fills the whole tensor
        vx, g = v.split([3, v.shape[0] - 3])  # d sdf / d x (direct), d sdf / d features
        if self.masked_levels:
            g = g * self.level_mask
        grad = vx + self.encoding.grad_t(ctx, g)  # [3, N]
        return out.float(), grad

    def _color_t(self, geo: torch.Tensor, grad: torch.Tensor, dt: torch.Tensor,
                 video: torch.Tensor | None = None) -> torch.Tensor:  # fmt: skip
        """rgb [3, N] from geo features [G, N], SDF gradients [3, N], view dirs [3, N] and
        the samples' video indices [N] (None: the mean of the videos' codes)."""
        n = grad / (grad.norm(dim=0, keepdim=True) + 1e-6)
        d = sh_encode(dt.t(), self.cfg.sh_degree).t() if self.cfg.dir_encoding == "sh" else dt
        parts = [geo.to(n.dtype), n, d.to(n.dtype)]
        if self.cfg.appearance_dim:
            code = self.appearance.mean(0)[:, None].expand(-1, n.shape[1]) if video is None else (
                self.appearance.index_select(0, video).t())  # fmt: skip
            parts.append(code.to(n.dtype))
        h = torch.cat(parts, 0)  # [G + 3 + D + A, N]
        for lin in self.color_layers:
            h = F.relu(torch.addmm(lin.bias[:, None], lin.weight, h))
        return torch.sigmoid(torch.addmm(self.color_out.bias[:, None], self.color_out.weight, h)
                             .float())  # fmt: skip

    # ---------------------------------------------------------------- public API
    def sdf(self, x: torch.Tensor) -> torch.Tensor:  # [N, 3] -> [N]
        xt = x.t()
        return self._mlp_t(xt, self.encoding.encode(xt)[0])[0][0].float()

    def sdf_geo(self, x: torch.Tensor, gather: str = "1d") -> tuple[torch.Tensor, torch.Tensor]:
        """(sdf [N], geo_feat [N, G]); plain autograd (differentiable in x)."""
        xt = x.t()
        out = self._mlp_t(xt, self.encoding(x, gather).t())[0].float()
        sdf, geo = out.split([1, out.shape[0] - 1])
        return sdf[0], geo.t()

    def sdf_grad(self, x: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """(sdf [N], grad [N, 3], geo_feat [N, G]) with the hand-derived gradient."""
        out, grad = self._sdf_grad_t(x.t())
        sdf, geo = out.split([1, out.shape[0] - 1])
        return sdf[0], grad.t(), geo.t()

    def sdf_grad_autograd(
        self, x: torch.Tensor, gather: str = "1d"
    ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """Reference: the same outputs with the gradient from autograd (double backward).

        gather="naive": advanced indexing into the table (benchmark baseline)."""
        with torch.enable_grad():
            xg = x.detach().requires_grad_(True)
            sdf, geo = self.sdf_geo(xg, gather)
            (grad,) = torch.autograd.grad(sdf.sum(), xg, create_graph=True)
        return sdf, grad, geo

    def color(
        self,
        x: torch.Tensor,
        normal: torch.Tensor,
        view_dir: torch.Tensor,
        geo_feat: torch.Tensor | None = None,
        video: torch.Tensor | None = None,
    ) -> torch.Tensor:
        """rgb [N, 3] in [0, 1]; view_dir: unit direction the ray travels (camera -> point);
        video [N]: whose appearance (None: the videos' mean, what the mesh shows)."""
        if geo_feat is None:
            xt = x.t()
            geo_feat = self._mlp_t(xt, self.encoding.encode(xt)[0])[0][1:].float().t()
        return self._color_t(geo_feat.t(), normal.t(), view_dir.t(), video).t()

    def forward(
        self, x: torch.Tensor, view_dir: torch.Tensor, opposite: bool = False,
        video: torch.Tensor | None = None,
    ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """Training evaluation: (sdf [N], grad [N, 3], rgb [N, 3]) with the fast gradient.

        opposite: rgb [N, 6], the colour seen along view_dir, then along the opposite of
        the normal (the mesh's colour query; losses.with_diffuse_term ties the two).
        video [N]: each sample's video (its appearance code; None: the videos' mean).
        """
        out, grad = self._sdf_grad_t(x.t())
        sdf, geo = out.split([1, out.shape[0] - 1])
        rgb = self._color_t(geo, grad, view_dir.t(), video)
        if opposite:
            n = grad / (grad.norm(dim=0, keepdim=True) + 1e-6)
            rgb = torch.cat([rgb, self._color_t(geo, grad, -n, video)], 0)
        return sdf[0], grad.t(), rgb.t()
