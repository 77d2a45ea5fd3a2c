"""Texel colours from the field: the colour MLP at the surface point along -normal.

The paper's colour (what pipeline/field/extract.py::vertex_colors computes for
vertices), evaluated per texel. Texel points lie on the decimated mesh, which is
within about a voxel of the field's zero level; ``project_steps`` Newton steps
``x <- x - sdf(x) grad / |grad|^2`` move them onto it first, so the colour is queried
where the field put the surface.
"""

from __future__ import annotations

import numpy as np
import torch

from pipeline.field.extract import BATCH, model_device, vertex_colors
from pipeline.geometry import transform_points

MAX_STEP_UNIT = 0.05


@torch.no_grad()
def project_to_surface(
    model: torch.nn.Module, points_unit: np.ndarray, steps: int = 1, batch: int = BATCH
) -> np.ndarray:
    """Points [N, 3] (unit coordinates) moved onto the zero level by Newton steps."""
    if steps <= 0:
        return np.asarray(points_unit, np.float32)
    dev = model_device(model)
    out = np.asarray(points_unit, np.float32).copy()
    for s in range(0, len(out), batch):
        x = torch.from_numpy(out[s : s + batch]).to(dev)
        for _ in range(steps):
            d, g, _ = model.sdf_grad(x)
            g2 = (g.float() ** 2).sum(-1).clamp(min=1e-12)
            # a wild gradient far from the surface must not throw a point away: bound
            # the step (unit coordinates; the mesh is within a voxel, ~0.01, of the level)
            t = (d.float() / g2).clamp(-MAX_STEP_UNIT, MAX_STEP_UNIT)
            x = x - t[:, None] * g.float()
        out[s : s + batch] = x.cpu().numpy()
    return out


def field_texel_colors(
    model: torch.nn.Module,
    unit_from_world: np.ndarray,  # [4, 4] similarity
    points_world: np.ndarray,  # [N, 3]
    project_steps: int = 1,
    batch: int = BATCH,
) -> tuple[np.ndarray, np.ndarray]:
    """(colours [N, 3] in [0, 1], query points [N, 3] in unit coordinates)."""
    x = transform_points(np.asarray(unit_from_world, float), np.asarray(points_world, float))
    x = project_to_surface(model, x.astype(np.float32), project_steps, batch)
    colors, _ = vertex_colors(model, x, "opposite_normal", batch=batch)
    return colors, x
