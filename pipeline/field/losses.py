"""The NeuS training losses: colour, eikonal and mask terms from per-ray sums, plus the
diffuse term (view dependence costs), which takes the terms so far and adds its own."""

from __future__ import annotations

import torch
import torch.nn.functional as F  # noqa: N812

from pipeline.field.config import FieldConfig
from pipeline.field.render import accumulate


def rgba_sums(w: torch.Tensor, rgb: torch.Tensor, ray: torch.Tensor, n_rays: int) -> torch.Tensor:
    """Per-ray composited colour and opacity [R, 4] from sample weights w [n], rgb [n, 3]."""
    return accumulate(w, torch.cat([rgb, torch.ones_like(w[:, None])], -1), ray, n_rays)


def losses(cfg: FieldConfig, rays: dict, ray_ok: torch.Tensor, acc: torch.Tensor,
           grad: torch.Tensor) -> dict[str, torch.Tensor]:  # fmt: skip
    """Colour (mask pixels), eikonal and mask BCE terms from per-ray sums acc [R, 4]
    (rgb, opacity) and the samples' SDF gradients grad [n, 3]."""
    opacity = acc[:, 3]
    col = ray_ok & (rays["mask"] > 0.5)
    # Colour loss on mask pixels with the target as background: colour says where along
    # the ray the surface is and what colour it has, the mask loss alone sets opacity (a
    # black background would push the opacity out past the silhouette).
    target = rays["rgb"][col]  # [r, 3]
    err = acc[col, :3] - opacity[col, None] * target
    zero = acc.sum() * 0.0  # keeps the graph when a term has no elements
    if not err.numel():
        rgb_loss, mse = zero, zero + float("nan")
    elif cfg.rgb_loss == "huber":
        rgb_loss = F.huber_loss(err, torch.zeros_like(err), delta=cfg.huber_delta)
    else:
        rgb_loss = err.abs().mean()
    if err.numel():
        mse = (err.detach() ** 2).mean()
    gt = grad.t()  # [3, n]: the contiguous layout the model produced
    eik = ((gt.square().sum(0).sqrt() - 1.0) ** 2).mean() if grad.numel() else zero
    mk = ray_ok & rays["has_mask"]
    o = opacity[mk].clamp(1e-4, 1.0 - 1e-4)
    m = rays["mask"][mk]  # BCE by hand: a NaN must reach the finiteness check
    mask_loss = -(m * o.log() + (1 - m) * (1 - o).log()).mean() if o.numel() else zero
    loss = rgb_loss + cfg.eikonal_weight * eik + cfg.mask_weight * mask_loss
    return {"loss": loss, "rgb_loss": rgb_loss, "eikonal": eik, "mask_loss": mask_loss,
            "mse": mse}  # fmt: skip


def with_diffuse_term(cfg: FieldConfig, terms: dict, w: torch.Tensor, rgb: torch.Tensor,
                      ok: torch.Tensor) -> dict:  # fmt: skip
    """terms plus ``diffuse``: |colour along the ray - colour along -normal| [n] (rgb [n, 6])
    averaged with the samples' rendering weights w [n] (fixed: it shapes colour and normals,
    not where the surface is), times ``diffuse_weight`` in the loss. Without it the colour
    MLP's view dependence explains what the geometry should (bumps on a flat face)."""
    wk = w.detach() * ok
    diff = (rgb[:, :3] - rgb[:, 3:]).abs().mean(1)  # [n]
    term = (wk * diff).sum() / wk.sum().clamp(min=1e-6)
    return {**terms, "loss": terms["loss"] + cfg.diffuse_weight * term, "diffuse": term}
