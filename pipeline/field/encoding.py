"""Multiresolution hash encoding (instant-ngp) with a hand-derived spatial gradient.

Inputs live in the unit cube [-1, 1]^3. Level l has ``floor(base * b^l)`` cells per
side (b spaces the levels geometrically up to ``max_resolution``); coarse levels whose
vertex grid fits the table are stored densely (no collisions), finer ones through
instant-ngp's spatial hash.

Speed (pure PyTorch, CPU first):
- "channels first" layout: tensors are [levels, features, corners, N] with the
  samples innermost, so every elementwise op runs over long contiguous rows;
- all levels live in one flat 1-D parameter (each level's block feature-major);
  corners are gathered with ``index_select`` on it and the backward is one 1-D
  ``index_add_`` (several times faster than advanced indexing's ``index_put_``);
- trilinear interpolation one axis at a time (7 lerps instead of 8 weights);
- corner indices from per-axis terms broadcast over the 2x2x2 corners, in int32;
- progressive levels: only ``n_active`` levels are computed at all;
- the fast path is two ``autograd.Function``s with hand-written backwards: the
  features, and J^T g (spatial gradient of g . features) for the eikonal term, both
  from one gather, so no double backward and nothing torch.compile refuses.

``forward`` is the plain-autograd version (differentiable in x too: the double-backward
reference) and ``encode_reference`` the slow obvious one (explicit corner loop).
"""

from __future__ import annotations

import math

import torch

PRIMES = (1, 2654435761, 805459861)  # instant-ngp's spatial hash


def level_resolutions(n_levels: int, base: int, finest: int) -> list[int]:
    """Cells per side of each level (geometric progression from base to finest)."""
    if n_levels == 1:
        return [base]
    b = math.exp((math.log(finest) - math.log(base)) / (n_levels - 1))
    return [int(math.floor(base * b**lvl + 1e-6)) for lvl in range(n_levels)]


def _lerp3(c: torch.Tensor, w: torch.Tensor) -> torch.Tensor:
    """Trilinear interpolation of corners c [La, F, 2(z), 2(y), 2(x), N], w [La, 3, N]."""
    wx, wy, wz = w[:, None, 0, None, None], w[:, None, 1, None], w[:, None, 2]
    c0, c1 = c.unbind(4)
    cx = torch.lerp(c0, c1, wx)  # [La, F, 2, 2, N]
    c0, c1 = cx.unbind(3)
    cy = torch.lerp(c0, c1, wy)  # [La, F, 2, N]
    c0, c1 = cy.unbind(2)
    return torch.lerp(c0, c1, wz)  # [La, F, N]


def _corner_weights(w: torch.Tensor) -> tuple[torch.Tensor, ...]:
    """Per-axis corner factors [La, 2, N] (1 - w, w) for x, y, z."""
    return tuple(torch.stack([1.0 - w[:, k], w[:, k]], 1) for k in range(3))


class _Encode(torch.autograd.Function):
    """table -> features [La, F, N] (+ the gathered corners, no gradient)."""

    @staticmethod
    def forward(ctx, table, flat, w, shape):
        c = table.index_select(0, flat.view(-1)).view(shape)  # [La, F, 2, 2, 2, N]
        ctx.save_for_backward(flat, w)
        ctx.n_table = table.numel()
        ctx.mark_non_differentiable(c)
        return _lerp3(c, w), c

    @staticmethod
    def backward(ctx, dfeat, _dc):
        flat, w = ctx.saved_tensors
        wx, wy, wz = _corner_weights(w)
        dz = dfeat[:, :, None] * wz[:, None]  # [La, F, 2(z), N]
        yx = wy[:, :, None] * wx[:, None]  # [La, 2(y), 2(x), N]
        contrib = dz[:, :, :, None, None] * yx[:, None, None]  # [La, F, 2, 2, 2, N]
        grad = torch.zeros(ctx.n_table, dtype=dfeat.dtype, device=dfeat.device)
        grad.index_add_(0, flat.view(-1), contrib.reshape(-1))
        return grad, None, None, None


class _GradT(torch.autograd.Function):
    """(table, g [La, F, N]) -> J^T g [3, N]: the spatial gradient of g . features."""

    @staticmethod
    def forward(ctx, table, g, c, flat, w, scale, inside):
        g = g.to(c.dtype)
        s = (c * g[:, :, None, None, None]).sum(1)  # [La, 2(z), 2(y), 2(x), N]
        wx, wy, wz = w[:, 0, None, None], w[:, 1, None], w[:, 2]  # [La,1,1,N] [La,1,N] [La,N]
        s0, s1 = s.unbind(3)
        dx = s1 - s0  # [La, 2, 2, N]
        sx = torch.lerp(s0, s1, wx)
        d0, d1 = dx.unbind(2)
        dx = torch.lerp(d0, d1, wy)  # [La, 2, N]
        s0, s1 = sx.unbind(2)
        dy = s1 - s0
        sy = torch.lerp(s0, s1, wy)  # [La, 2, N]
        s0, s1 = sy.unbind(1)
        dz = s1 - s0  # [La, N]
        dx = torch.lerp(*dx.unbind(1), wz)
        dy = torch.lerp(*dy.unbind(1), wz)
        d = torch.stack([dx, dy, dz], 1) * scale[:, None, None]  # [La, 3, N]  d/dx
        ctx.save_for_backward(g, c, flat, w, scale, inside)
        ctx.n_table = table.numel()
        return d.sum(0) * inside  # [3, N]

    @staticmethod
    def backward(ctx, dgx):
        g, c, flat, w, scale, inside = ctx.saved_tensors
        dgx = (dgx * inside)[None] * scale[:, None, None]  # [La, 3, N]
        wx, wy, wz = _corner_weights(w)  # [La, 2, N] each
        sign = torch.tensor([-1.0, 1.0], dtype=w.dtype, device=w.device)[None, :, None]
        sx, sy, sz = (sign * dgx[:, None, k] for k in range(3))  # d weight / d u_k . dgx_k
        # a_k = dgx . d(corner weight k)/dx, factored so only 3 ops touch all 8 corners:
        # a = wz (x) (wy (x) sx + sy (x) wx) + sz (x) (wy (x) wx)  [La, 2, 2, 2, N]
        yx = wy[:, :, None] * sx[:, None] + sy[:, :, None] * wx[:, None]  # [La, 2, 2, N]
        wyx = wy[:, :, None] * wx[:, None]  # [La, 2, 2, N]
        a = wz[:, :, None, None] * yx[:, None] + sz[:, :, None, None] * wyx[:, None]
        contrib = g[:, :, None, None, None] * a[:, None]  # [La, F, 2, 2, 2, N]
        grad = torch.zeros(ctx.n_table, dtype=dgx.dtype, device=dgx.device)
        grad.index_add_(0, flat.view(-1), contrib.reshape(-1))
        dg = (c * a[:, None]).sum((2, 3, 4))  # [La, F, N]
        return grad, dg, None, None, None, None, None


class HashGrid(torch.nn.Module):
    def __init__(
        self,
        n_levels: int = 12,
        features_per_level: int = 2,
        log2_table_size: int = 17,
        base_resolution: int = 16,
        max_resolution: int = 1024,
    ):
        super().__init__()
        self.n_levels, self.n_features = n_levels, features_per_level
        self.table_size = 2**log2_table_size
        self.resolutions = level_resolutions(n_levels, base_resolution, max_resolution)
        self.sizes = [min((r + 1) ** 3, self.table_size) for r in self.resolutions]
        self.dense = [(r + 1) ** 3 <= self.table_size for r in self.resolutions]
        self.n_dense = sum(self.dense)  # dense levels come first (resolutions increase)
        offsets = [0]
        for s in self.sizes:
            offsets.append(offsets[-1] + s * features_per_level)
        # level l, feature f, entry e lives at offsets[l] + f * sizes[l] + e
        self.offsets = offsets
        self.table = torch.nn.Parameter(torch.empty(offsets[-1]).uniform_(-1e-4, 1e-4))
        self.n_active = n_levels
        self._helpers(torch.device("cpu"))

    @property
    def out_dim(self) -> int:
        return self.n_levels * self.n_features

    def set_active_levels(self, n: int) -> None:
        self.n_active = max(1, min(int(n), self.n_levels))

    def _helpers(self, device: torch.device) -> None:
        self._res = torch.tensor(self.resolutions, dtype=torch.float32, device=device)  # [L]
        self._resm1 = torch.tensor(self.resolutions, device=device)[:, None, None] - 1
        stride = torch.tensor(self.resolutions, device=device) + 1  # dense vertices per side
        self._mul = torch.stack([torch.ones_like(stride), stride, stride * stride], 1)  # [L, 3]
        self._primes = torch.tensor(PRIMES, device=device)  # [3]
        f = torch.arange(self.n_features, device=device)
        base = torch.tensor(self.offsets[:-1], device=device)[:, None]
        self._fbase = (base + f[None] * torch.tensor(self.sizes, device=device)[:, None])  # [L, F]

    def _apply(self, fn, recurse=True):  # keep the index helpers on the table's device
        out = super()._apply(fn, recurse)
        self._helpers(self.table.device)
        return out

    # ---------------------------------------------------------------- indexing
    def cells(self, xt: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """For points xt [3, N]: flat table index [La, F, 8, N] (int32), weights
        [La, 3, N] (differentiable in xt) and the 0/1 inside-the-cube mask [3, N]."""
        la = self.n_active
        u = xt.clamp(-1.0, 1.0) * 0.5 + 0.5  # [3, N]
        p = u[None] * self._res[:la, None, None]  # [La, 3, N]
        i0 = torch.minimum(p.detach().floor().long(), self._resm1[:la])  # [La, 3, N]
        w = p - i0.to(p.dtype)
        ax = torch.stack([i0, i0 + 1], 2)  # [La, 3, 2, N]  per-axis corner coordinates
        nd = min(self.n_dense, la)
        parts = []
        if nd:  # dense: x + y * s + z * s^2
            d = (ax[:nd] * self._mul[:nd, :, None, None]).int()
            parts.append(d[:, 2, :, None, None] + d[:, 1, None, :, None] + d[:, 0, None, None, :])
        if la > nd:  # hashed: (x * p0 ^ y * p1 ^ z * p2) mod T, masked per axis first
            h = ((ax[nd:] * self._primes[None, :, None, None]) & (self.table_size - 1)).int()
            parts.append(h[:, 2, :, None, None] ^ h[:, 1, None, :, None] ^ h[:, 0, None, None, :])
        idx = torch.cat(parts) if len(parts) > 1 else parts[0]  # [La, 2, 2, 2, N]
        flat = idx.view(la, 1, 8, xt.shape[1]) + self._fbase[:la, :, None, None].int()
        inside = (xt.abs() <= 1.0).to(xt.dtype)
        return flat, w, inside

    # ---------------------------------------------------------------- fast path
    def encode(self, xt: torch.Tensor) -> tuple[torch.Tensor, tuple]:
        """Features [La * F, N] of points xt [3, N] (gradient: table only) + context."""
        flat, w, inside = self.cells(xt.detach())
        shape = (w.shape[0], self.n_features, 2, 2, 2, w.shape[2])
        feat, c = _Encode.apply(self.table, flat, w, shape)
        return feat.reshape(shape[0] * shape[1], shape[-1]), (c, flat, w, inside)

    def grad_t(self, ctx: tuple, g: torch.Tensor) -> torch.Tensor:
        """J^T g [3, N] for g [La * F, N] (gradients flow to the table and to g)."""
        c, flat, w, inside = ctx
        scale = 0.5 * self._res[: w.shape[0]]  # du/dx = res / 2
        g = g.reshape(w.shape[0], self.n_features, w.shape[2])
        return _GradT.apply(self.table, g, c, flat, w, scale, inside)

    # ---------------------------------------------------------------- plain autograd
    def forward(self, x: torch.Tensor, gather: str = "1d") -> torch.Tensor:
        """Features [N, La * F] of x [N, 3], plain autograd (differentiable in x as well).

        gather="naive" uses advanced indexing (backward: index_put_ with accumulate),
        kept for the benchmark."""
        flat, w, _ = self.cells(x.t())
        if gather == "naive":
            c = self.table[flat.long()]
        else:
            c = self.table.index_select(0, flat.view(-1)).view(flat.shape)
        c = c.view(w.shape[0], self.n_features, 2, 2, 2, x.shape[0])
        return _lerp3(c, w).reshape(w.shape[0] * self.n_features, x.shape[0]).t()


# -------------------------------------------------------------- slow reference
def encode_reference(grid: HashGrid, x: torch.Tensor) -> torch.Tensor:
    """Obvious per-level, per-corner trilinear interpolation: features [N, La * F]."""
    u = x.clamp(-1.0, 1.0) * 0.5 + 0.5  # [N, 3]
    out = []
    for lvl in range(grid.n_active):
        res, size = grid.resolutions[lvl], grid.sizes[lvl]
        table = grid.table[grid.offsets[lvl] : grid.offsets[lvl + 1]].view(grid.n_features, size)
        p = u * res
        i0 = torch.minimum(p.detach().floor().long(), torch.tensor(res - 1))  # [N, 3]
        w = p - i0.to(p.dtype)  # [N, 3]
        acc = torch.zeros(grid.n_features, x.shape[0], dtype=x.dtype)
        for corner in range(8):
            bits = [(corner >> k) & 1 for k in range(3)]  # x, y, z
            ci = [i0[:, k] + bits[k] for k in range(3)]
            if grid.dense[lvl]:
                e = ci[0] + ci[1] * (res + 1) + ci[2] * (res + 1) ** 2
            else:
                e = (ci[0] * PRIMES[0]) ^ (ci[1] * PRIMES[1]) ^ (ci[2] * PRIMES[2])
                e = e % grid.table_size
            weight = torch.ones_like(w[:, 0])
            for k in range(3):
                weight = weight * (w[:, k] if bits[k] else 1 - w[:, k])
            acc = acc + weight[None] * table[:, e]
        out.append(acc.t())
    return torch.cat(out, -1)  # [N, La * F]
