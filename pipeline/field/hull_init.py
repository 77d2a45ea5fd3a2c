"""Warm start of the SDF from the visual hull: a short regression before rendering.

On a CPU the rendering budget is a few thousand steps; starting from the geometric
init's sphere, a flat or elongated object (DTU's bricks and scissors) spends most
of it growing into its masks, and mask rays that find no surface learn nothing
useful. Fitting the SDF to the hull's signed distance first (cheap: SDF and its
gradient only, no colour, no rays) starts rendering from the right shape.
"""

from __future__ import annotations

import numpy as np
import torch
import torch.nn.functional as F  # noqa: N812
from scipy import ndimage

from pipeline.field.model import NeuSField
from pipeline.projection import project


def hull_sdf(occ: np.ndarray) -> np.ndarray:
    """Signed distance (unit coordinates, < 0 inside) at the cell centres of a bool
    grid [R, R, R] over [-1, 1]^3 (Euclidean distance transform, surface between cells)."""
    cell = 2.0 / occ.shape[0]
    out = ndimage.distance_transform_edt(~occ)  # cells to the nearest inside cell
    ins = ndimage.distance_transform_edt(occ)
    return (np.where(occ, 0.5 - ins, out - 0.5) * cell).astype(np.float32)


def strict_hull(occ: np.ndarray, views, unit_from_world: np.ndarray) -> np.ndarray:
    """``occ`` (bool [R, R, R] over the unit cube) carved with no tolerance: a cell goes
    when any view with a mask puts its centre outside that mask.

    The occupancy a caller passes is conservative on purpose (a view may disagree, masks
    dilated): right for where to sample, but as a shape to start from it leaves a
    solid layer in front of every view's background, which its background rays see."""
    r = occ.shape[0]
    idx = np.flatnonzero(occ)
    ijk = np.stack(np.unravel_index(idx, occ.shape), 1)
    unit = (ijk + 0.5) * (2.0 / r) - 1.0  # [N, 3]
    world = (unit - unit_from_world[:3, 3]) @ np.linalg.inv(unit_from_world[:3, :3]).T
    keep = np.ones(len(idx), bool)
    for v in views:
        if v.mask is None:
            continue
        alive = np.flatnonzero(keep)  # a cell one view removed needs no other view
        uv, depth = project(world[alive], v.intrinsics, v.cam_from_world)
        col, row = np.floor(uv[:, 0] + 0.5).astype(int), np.floor(uv[:, 1] + 0.5).astype(int)
        h, w = v.mask.shape
        seen = (depth > 0) & (col >= 0) & (col < w) & (row >= 0) & (row < h)
        keep[alive[seen]] = v.mask[row[seen], col[seen]]
    out = np.zeros(occ.size, bool)
    out[idx[keep]] = True
    return out.reshape(occ.shape)


def _boundary_cells(occ: torch.Tensor) -> torch.Tensor:
    """Flat indices of the cells on either side of the hull's surface."""
    x = occ[None, None].float()
    grown = F.max_pool3d(x, 3, 1, 1)[0, 0] > 0
    shrunk = -F.max_pool3d(-x, 3, 1, 1)[0, 0] > 0
    return torch.nonzero((grown & ~shrunk).view(-1)).squeeze(1)


def _sample_points(boundary: torch.Tensor, r: int, n: int, gen: torch.Generator) -> torch.Tensor:
    """n points [n, 3]: half uniform in the cube, half in the hull's boundary cells."""
    dev = boundary.device
    x = torch.rand(n // 2, 3, generator=gen, device=dev) * 2 - 1
    pick = boundary[torch.randint(0, boundary.numel(), (n - n // 2,), generator=gen, device=dev)]
    ijk = torch.stack([pick // (r * r), (pick // r) % r, pick % r], -1).float()
    y = (ijk + torch.rand(len(pick), 3, generator=gen, device=dev)) * (2.0 / r) - 1.0
    return torch.cat([x, y])


def fit_to_hull(
    model: NeuSField,
    occ: torch.Tensor,
    steps: int,
    n_points: int,
    lr: float,
    gen: torch.Generator,
    eikonal_weight: float = 0.1,
) -> float:
    """Regress model.sdf to the hull's signed distance (occ: bool [R, R, R] [ix, iy, iz]).

    Returns the final mean absolute SDF error (unit coordinates)."""
    if steps <= 0 or not bool(occ.any()):
        return float("nan")
    target = torch.from_numpy(hull_sdf(occ.cpu().numpy())).to(occ.device)[None, None]
    boundary = _boundary_cells(occ)
    opt = torch.optim.Adam(model.parameters(), lr=lr, betas=(0.9, 0.99), eps=1e-15)
    err = torch.tensor(float("nan"))
    for _ in range(steps):
        x = _sample_points(boundary, occ.shape[0], n_points, gen)  # [n, 3]
        # grid_sample's (x, y, z) index (W, H, D): our [ix, iy, iz] grid is D=ix, W=iz
        g = x[:, [2, 1, 0]].view(1, -1, 1, 1, 3)
        want = F.grid_sample(target, g, align_corners=False, padding_mode="border").view(-1)
        sdf, grad, _ = model.sdf_grad(x)
        err = (sdf - want).abs().mean()
        eik = ((grad.t().square().sum(0).sqrt() - 1.0) ** 2).mean()
        opt.zero_grad(set_to_none=True)
        (err + eikonal_weight * eik).backward()
        opt.step()
    return float(err.detach())
