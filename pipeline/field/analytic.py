"""Analytic signed distance fields with the NeuSField interface (unit coordinates).

Exact SDFs of simple shapes with a chosen colour function: known answers for mesh
extraction (radius, extents, colours) and for anything that consumes a field. They
implement the methods ``extract_mesh`` and the renderers use: ``sdf``, ``sdf_grad``
and ``color(x, normal, view_dir, geo_feat)``.
"""

from __future__ import annotations

from collections.abc import Callable

import torch

# colour(x [N, 3], normal [N, 3], view_dir [N, 3]) -> rgb [N, 3] in [0, 1]
ColorFn = Callable[[torch.Tensor, torch.Tensor, torch.Tensor], torch.Tensor]


def position_color(x: torch.Tensor, normal: torch.Tensor, view_dir: torch.Tensor) -> torch.Tensor:
    """A smooth colour of position only (view independent), in [0, 1]."""
    return (0.5 + 0.45 * torch.sin(3.0 * x + torch.tensor([0.0, 1.0, 2.0]))).clamp(0, 1)


def view_color(x: torch.Tensor, normal: torch.Tensor, view_dir: torch.Tensor) -> torch.Tensor:
    """The view direction itself as colour: tells which direction a caller queried."""
    return 0.5 + 0.5 * view_dir


class AnalyticField(torch.nn.Module):
    """Base: subclasses give ``sdf``; gradients come from autograd (exact for these)."""

    geo_dim = 1

    def __init__(self, color_fn: ColorFn = position_color):
        super().__init__()
        self.color_fn = color_fn

    def sdf(self, x: torch.Tensor) -> torch.Tensor:  # [N, 3] -> [N]
        raise NotImplementedError

    def sdf_grad(self, x: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """(sdf [N], grad [N, 3], geo_feat [N, 1]); works with or without grad mode."""
        with torch.enable_grad():
            xg = x.detach().requires_grad_(True)
            d = self.sdf(xg)
            (g,) = torch.autograd.grad(d.sum(), xg)
        return d.detach(), g.detach(), d.detach()[:, None]

    def color(
        self,
        x: torch.Tensor,
        normal: torch.Tensor,
        view_dir: torch.Tensor,
        geo_feat: torch.Tensor | None = None,
    ) -> torch.Tensor:
        return self.color_fn(x, normal, view_dir)


class SphereField(AnalyticField):
    def __init__(self, radius: float, center=(0.0, 0.0, 0.0), color_fn: ColorFn = position_color):
        super().__init__(color_fn)
        self.radius = float(radius)
        self.register_buffer("center", torch.tensor(center, dtype=torch.float32))

    def sdf(self, x: torch.Tensor) -> torch.Tensor:
        return torch.linalg.norm(x - self.center, dim=-1) - self.radius


class BoxField(AnalyticField):
    """Axis-aligned box with half extents ``half_size`` (exact Euclidean SDF)."""

    def __init__(self, half_size, center=(0.0, 0.0, 0.0), color_fn: ColorFn = position_color):
        super().__init__(color_fn)
        self.register_buffer("half_size", torch.tensor(half_size, dtype=torch.float32))
        self.register_buffer("center", torch.tensor(center, dtype=torch.float32))

    def sdf(self, x: torch.Tensor) -> torch.Tensor:
        q = (x - self.center).abs() - self.half_size
        outside = torch.linalg.norm(q.clamp(min=0), dim=-1)
        inside = q.max(dim=-1).values.clamp(max=0)
        return outside + inside
