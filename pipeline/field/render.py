"""Ray marching through an occupancy grid and NeuS volume rendering (unit coordinates).

Samples sit at fixed spacing dt = 2 / march_steps inside the unit sphere; only
those in occupied cells of the occupancy grid are evaluated, so empty space costs
nothing. The kept samples of a step are capped at a fixed bucket (rays that
overflow it are dropped whole, as in instant-ngp) and, for torch.compile, padded
to exactly that size. Transmittance is accumulated per ray in a small dense
[rays, max samples per ray] layout (exact, no global cumsum round-off).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import torch
import torch.nn.functional as F  # noqa: N812

OCC, INTERIOR, BASE = 1, 2, 4  # bits of OccupancyGrid.code


def sphere_bounds(o: torch.Tensor, d: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """Entry / exit distances [R] of rays (o, unit d) [R, 3] with the unit sphere; miss: 0, 0."""
    b = (o * d).sum(-1)
    c = (o * o).sum(-1) - 1.0
    disc = b * b - c
    hit = disc > 0
    root = torch.sqrt(disc.clamp(min=0))
    near = (-b - root).clamp(min=0)
    far = (-b + root).clamp(min=0)
    return torch.where(hit, near, 0), torch.where(hit, far, 0)


class OccupancyGrid:
    """Bool grids [R, R, R] over the unit cube, indexed [ix, iy, iz]; cell i spans
    [-1 + 2 i / R, -1 + 2 (i + 1) / R]. ``base``: where the object may be at all
    (visual hull, dilated); ``occ``: base cells near the current SDF's surface (the
    only ones sampled); ``interior``: cells deep inside it (rays stop there)."""

    def __init__(self, resolution: int, init: np.ndarray | None, dilate: int, device):
        self.res = resolution
        self.device = torch.device(device)
        self.base = self.base_cells(resolution, init, dilate).to(self.device)
        self.occ = self.base.clone()
        self.interior = torch.zeros_like(self.base)
        self._refresh()

    @staticmethod
    def base_cells(resolution: int, init: np.ndarray | None, dilate: int) -> torch.Tensor:
        """bool [R, R, R] on the CPU: the only cells training ever samples, ``init``
        resampled to ``resolution`` and dilated by ``dilate`` cells (all cells without it)."""
        if init is None:
            return torch.ones((resolution,) * 3, dtype=torch.bool)
        base = resample_occupancy(torch.from_numpy(np.asarray(init, bool)), resolution)
        if dilate > 0:
            k = 2 * dilate + 1
            base = F.max_pool3d(base[None, None].float(), k, 1, dilate)[0, 0] > 0
        return base

    @classmethod
    def sampled_cells(cls, state: dict) -> np.ndarray | None:
        """bool [R, R, R]: the cells a trained field's training sampled (the grid's base,
        rebuilt from the state's initial occupancy and config), or None without one."""
        occ, cfg = state.get("occupancy"), state["config"]
        if occ is None:
            return None
        return cls.base_cells(int(cfg["occupancy_resolution"]), np.asarray(occ, bool),
                              int(cfg["occupancy_dilate"])).numpy()  # fmt: skip

    def _refresh(self) -> None:
        """One uint8 code per cell (OCC | INTERIOR | BASE bits): one lookup per sample."""
        code = self.occ.to(torch.uint8) * OCC + self.interior.to(torch.uint8) * INTERIOR
        self.code = (code + self.base.to(torch.uint8) * BASE).reshape(-1)  # [R^3]

    @property
    def cell(self) -> float:
        return 2.0 / self.res

    def centers(self, flat: torch.Tensor) -> torch.Tensor:
        """Centres [N, 3] of cells with flat indices [N]."""
        r = self.res
        ijk = torch.stack([flat // (r * r), (flat // r) % r, flat % r], -1)
        return (ijk.float() + 0.5) * self.cell - 1.0

    def cell_index(self, x: torch.Tensor) -> torch.Tensor:
        """Flat cell index [...] of points x [..., 3] (clamped to the cube)."""
        r = self.res
        ijk = ((x + 1.0) * (0.5 * r)).clamp(0, r - 1).int()  # truncation = floor here
        return ((ijk[..., 0] * r + ijk[..., 1]) * r + ijk[..., 2]).long()

    def lookup(self, x: torch.Tensor, grid: torch.Tensor | None = None) -> torch.Tensor:
        """Occupied? bool [...] of points x [..., 3] (in ``occ``, or in ``grid``)."""
        g = (self.occ if grid is None else grid).reshape(-1)
        return g.index_select(0, self.cell_index(x).view(-1)).view(x.shape[:-1])

    def surface_band(self, factor: float, inv_s: float) -> float:
        """|sdf| under which a cell counts as near the surface: factor x the larger of the
        half cell diagonal (a centre can be that far from a surface crossing its cell) and
        3 / s (where the NeuS density still has weight)."""
        return factor * max(0.5 * math.sqrt(3.0) * self.cell, 3.0 / inv_s)

    @torch.no_grad()
    def update(self, sdf_fn, band: float, chunk: int = 2**16) -> float:
        """occ = base & (|sdf(centre)| < band), interior = base & (sdf < -band).

        Returns the occupied fraction of base."""
        cand = torch.nonzero(self.base.view(-1)).squeeze(1)
        sdf = torch.empty(cand.numel(), device=self.device)
        for i in range(0, cand.numel(), chunk):
            sdf[i : i + chunk] = sdf_fn(self.centers(cand[i : i + chunk]))
        occ = torch.zeros(self.res**3, dtype=torch.bool, device=self.device)
        interior = torch.zeros_like(occ)
        occ[cand[sdf.abs() < band]] = True
        interior[cand[sdf <= -band]] = True
        self.occ, self.interior = occ.view(self.base.shape), interior.view(self.base.shape)
        self._refresh()
        return float(self.occ.sum() / max(int(cand.numel()), 1))

    def state_dict(self) -> dict:
        return {"res": self.res, "base": self.base.cpu(), "occ": self.occ.cpu(),
                "interior": self.interior.cpu()}  # fmt: skip

    def load_state_dict(self, state: dict) -> None:
        self.res = int(state["res"])
        self.base = state["base"].to(self.device)
        self.occ = state["occ"].to(self.device)
        self.interior = state["interior"].to(self.device)
        self._refresh()


def resample_occupancy(occ: torch.Tensor, res: int) -> torch.Tensor:
    """Bool [r, r, r] -> [res, res, res] conservatively (max-pool down, nearest up)."""
    if occ.ndim != 3 or len(set(occ.shape)) != 1:
        raise ValueError(f"occupancy_init must be a cube [R, R, R], got {tuple(occ.shape)}")
    r = occ.shape[0]
    x = occ[None, None].float()
    if r > res:
        x = F.adaptive_max_pool3d(x, res)
    elif r < res:
        x = F.interpolate(x, size=(res,) * 3, mode="nearest")
    return x[0, 0] > 0


@dataclass
class Samples:
    ray: torch.Tensor  # [n] long, ray of each sample (sorted)
    t: torch.Tensor  # [n] distance along the ray
    x: torch.Tensor  # [n, 3] positions
    dirs: torch.Tensor  # [n, 3]
    ray_ok: torch.Tensor  # [R] bool: rays whose samples all fit the bucket
    n_rays: int
    wanted: torch.Tensor | None = None  # [R] each ray's occupied samples, before the cut


def march(
    o: torch.Tensor,
    d: torch.Tensor,
    grid: OccupancyGrid,
    march_steps: int,
    jitter: torch.Tensor,
    max_samples: int | None = None,
    explore: torch.Tensor | None = None,
    explore_samples: int = 32,
) -> Samples:
    """Occupied samples of rays (o, d) [R, 3]; jitter [R] in [0, 1) shifts each ray's grid.

    explore [R] bool: rays (of mask pixels) that find no occupied cell take their first
    ``explore_samples`` samples in ``grid.base`` instead, so a surface pruned by mistake
    (or not grown yet) can come back."""
    dt = 2.0 / march_steps
    near, far = sphere_bounds(o, d)  # [R]
    n_steps = min(march_steps, int(math.ceil(float((far - near).max()) / dt)) + 1) if len(o) else 0
    t = near[:, None] + (torch.arange(n_steps, device=o.device) + jitter[:, None]) * dt  # [R, S]
    valid = t < far[:, None]
    cell = grid.cell_index(torch.addcmul(o[:, None], t[..., None], d[:, None]))  # [R, S]
    code = grid.code.index_select(0, cell.view(-1)).view(cell.shape) * valid  # [R, S] uint8
    # Stop at the first cell deep inside the surface: nothing behind it is visible. That
    # first interior sample is kept: a ray that enters the unit sphere already inside the
    # object (which the sphere cuts, e.g. DTU's cropped bricks) must come out opaque.
    interior = (code & INTERIOR) > 0
    before = torch.cumsum(interior, 1)  # interior samples up to and including this one
    occ = (((code & OCC) > 0) & (before == 0)) | (interior & (before == 1))
    if explore is not None:
        lost = explore & ~occ.any(1)  # [R]
        hull = lost[:, None] & ((code & BASE) > 0)
        occ |= hull & (torch.cumsum(hull, 1) <= explore_samples)
    ray_ok = torch.ones(len(o), dtype=torch.bool, device=o.device)
    per_ray = occ.sum(1)  # [R]
    if max_samples is not None:
        ray_ok = torch.cumsum(per_ray, 0) <= max_samples  # keep a prefix of the rays
        occ &= ray_ok[:, None]
    flat = torch.nonzero(occ.view(-1)).squeeze(1)  # ray-major, increasing t
    ray = flat // max(n_steps, 1)
    tk = t.view(-1).index_select(0, flat)
    dk = d.index_select(0, ray)
    x = torch.addcmul(o.index_select(0, ray), tk[:, None], dk)
    return Samples(ray, tk, x, dk, ray_ok, len(o), per_ray)


def neus_alpha(
    sdf: torch.Tensor,
    grad: torch.Tensor,
    dirs: torch.Tensor,
    inv_s: torch.Tensor,
    dt: float,
    cos_anneal: float,
) -> torch.Tensor:
    """NeuS opacity [n] of intervals of length dt centred on the samples."""
    true_cos = (dirs * grad).sum(-1)
    # NeuS: anneal from "never fully transparent" to the true cosine
    iter_cos = -(F.relu(-true_cos * 0.5 + 0.5) * (1.0 - cos_anneal)
                 + F.relu(-true_cos) * cos_anneal)  # fmt: skip
    prev_cdf = torch.sigmoid((sdf - iter_cos * (0.5 * dt)) * inv_s)
    next_cdf = torch.sigmoid((sdf + iter_cos * (0.5 * dt)) * inv_s)
    return ((prev_cdf - next_cdf + 1e-5) / (prev_cdf + 1e-5)).clamp(0.0, 1.0)


def composite(alpha: torch.Tensor, ray: torch.Tensor, n_rays: int) -> torch.Tensor:
    """Volume-rendering weights [n] = alpha_i * prod_{j < i, same ray} (1 - alpha_j)."""
    if alpha.numel() == 0:
        return alpha
    counts = torch.bincount(ray, minlength=n_rays)
    start = torch.cumsum(counts, 0) - counts  # [R]
    rank = torch.arange(ray.numel(), device=ray.device) - start[ray]
    k = int(counts.max())
    flat = ray * k + rank
    log_t = torch.log(1.0 - alpha + 1e-7)
    dense = torch.zeros(n_rays * k, dtype=alpha.dtype, device=alpha.device).scatter(0, flat, log_t)
    dense = dense.view(n_rays, k)
    trans = torch.exp(torch.cumsum(dense, 1) - dense).view(-1)[flat]  # exclusive prefix
    return alpha * trans


def accumulate(w: torch.Tensor, values: torch.Tensor, ray: torch.Tensor, n_rays: int):
    """Per-ray sums [R, C] of w [n] * values [n, C]."""
    out = torch.zeros(n_rays, values.shape[1], dtype=values.dtype, device=values.device)
    return out.index_add(0, ray, w[:, None] * values)


def pad_to(n: int, *tensors: torch.Tensor) -> list[torch.Tensor]:
    """Tensors padded with zeros along dim 0 to n rows (fixed-size bucket)."""
    out = []
    for t in tensors:
        pad = t.new_zeros((n - t.shape[0], *t.shape[1:]))
        out.append(torch.cat([t, pad]))
    return out


@torch.no_grad()
def render_rays(
    model,
    o: torch.Tensor,
    d: torch.Tensor,
    grid: OccupancyGrid,
    march_steps: int,
    chunk_rays: int = 4096,
) -> dict[str, torch.Tensor]:
    """Evaluation render: rgb [R, 3] (black background), opacity [R], depth [R] (unit)."""
    inv_s = model.inv_s()
    outs: dict[str, list[torch.Tensor]] = {"rgb": [], "opacity": [], "depth": []}
    for i in range(0, len(o), chunk_rays):
        oc, dc = o[i : i + chunk_rays], d[i : i + chunk_rays]
        s = march(oc, dc, grid, march_steps, torch.full((len(oc),), 0.5, device=o.device))
        sdf, grad, rgb = model(s.x, s.dirs)
        alpha = neus_alpha(sdf, grad, s.dirs, inv_s, 2.0 / march_steps, 1.0)
        w = composite(alpha, s.ray, len(oc))
        vals = torch.cat([rgb, torch.ones_like(s.t[:, None]), s.t[:, None]], -1)
        acc = accumulate(w, vals, s.ray, len(oc))  # [r, 5]
        outs["rgb"].append(acc[:, :3])
        outs["opacity"].append(acc[:, 3])
        outs["depth"].append(acc[:, 4] / acc[:, 3].clamp(min=1e-6))
    return {k: torch.cat(v) for k, v in outs.items()}
