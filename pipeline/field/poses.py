"""Per-video rigid pose refinement inside the joint field.

Registration (FPFH + ICP on partial meshes, then silhouettes) leaves each video off
by ~0.5-1 deg / ~0.5-1 mm. The joint field then sees two silhouettes of the object
that disagree where the error points and fits a bulge there, which makes the
extents millimetres too large. So every video but the first (the reference, which
fixes the gauge) gets a rigid correction T_v in the unit frame, applied to all its
cameras (unit_from_cam' = T_v unit_from_cam) and learnt with the field's own losses.

Rotations are about the unit frame's origin, the object's centre, so rotation and
translation barely couple. Gradients reach T_v through the sample positions: the
training forward does not differentiate the hash grid in x, but the SDF's spatial
gradient is already there (the eikonal term needs it), so the SDF is linearised:
sdf(x') = sdf(x) + grad(x) . (x' - x) with x' = x in value. That is exact to first
order, and ``reference_pose_grad`` checks it against plain autograd through the
field. The colour's own dependence on position is left out: the mask and the
SDF-driven weights of the colour loss are what align the silhouettes.
"""

from __future__ import annotations

import numpy as np
import torch


def skew(w: torch.Tensor) -> torch.Tensor:  # [K, 3] -> [K, 3, 3]
    z = torch.zeros_like(w[:, 0])
    return torch.stack([torch.stack([z, -w[:, 2], w[:, 1]], -1),
                        torch.stack([w[:, 2], z, -w[:, 0]], -1),
                        torch.stack([-w[:, 1], w[:, 0], z], -1)], -2)  # fmt: skip


class VideoPoses(torch.nn.Module):
    """Rigid corrections of videos 1..V-1 (video 0 is the reference: identity).

    ``delta`` [V - 1, 6]: axis-angle (radians), then translation (unit lengths)."""

    def __init__(self, n_videos: int):
        super().__init__()
        self.delta = torch.nn.Parameter(torch.zeros(max(n_videos - 1, 0), 6))

    def matrices(self) -> tuple[torch.Tensor, torch.Tensor]:
        """(R [V, 3, 3], t [V, 3]) with the reference's identity first (differentiable)."""
        rot = torch.linalg.matrix_exp(skew(self.delta[:, :3]))
        eye = torch.eye(3, dtype=rot.dtype, device=rot.device)[None]
        zero = torch.zeros(1, 3, dtype=rot.dtype, device=rot.device)
        return torch.cat([eye, rot]), torch.cat([zero, self.delta[:, 3:]])

    @torch.no_grad()
    def move_rays(self, o: torch.Tensor, d: torch.Tensor, video: torch.Tensor):
        """Rays (o, d) [R, 3] of videos [R] moved by the current corrections (no grad)."""
        rot, t = self.matrices()
        r = rot[video]  # [R, 3, 3]
        return (torch.einsum("rij,rj->ri", r, o) + t[video],
                torch.einsum("rij,rj->ri", r, d))  # fmt: skip

    def lift(self, x: torch.Tensor, d: torch.Tensor, video: torch.Tensor):
        """Samples x, dirs d [n, 3] already moved by the current corrections, as
        functions of ``delta``: the same values, with gradients to the corrections."""
        rot, t = self.matrices()
        r_now, t_now = rot.detach()[video], t.detach()[video]  # [n, 3, 3], [n, 3]
        x0 = torch.einsum("nji,nj->ni", r_now, x - t_now)  # R^T (x - t): the unmoved sample
        d0 = torch.einsum("nji,nj->ni", r_now, d)
        r = rot[video]
        return torch.einsum("nij,nj->ni", r, x0) + t[video], torch.einsum("nij,nj->ni", r, d0)

    @torch.no_grad()
    def world_corrections(self, unit_from_world: np.ndarray) -> list[np.ndarray]:
        """Per video [4, 4] rigid C_v in metres: world_from_cam' = C_v world_from_cam."""
        rot, t = self.matrices()
        u = np.asarray(unit_from_world, float)
        out = []
        for r, tt in zip(rot.cpu().double().numpy(), t.cpu().double().numpy(), strict=True):
            m = np.eye(4)
            m[:3, :3], m[:3, 3] = r, tt
            c = np.linalg.inv(u) @ m @ u
            c[:3, :3] = orthonormal(c[:3, :3])  # the similarity's scale cancels
            out.append(c)
        return out


def orthonormal(r: np.ndarray) -> np.ndarray:
    u, _, vt = np.linalg.svd(r)
    return u @ vt


def linearised_sdf(sdf: torch.Tensor, grad: torch.Tensor, x_lifted: torch.Tensor,
                   x: torch.Tensor) -> torch.Tensor:  # fmt: skip
    """sdf [n] + grad [n, 3] . (x_lifted - x): the same values, and d sdf / d x_lifted =
    grad (the corrections' gradient path; x is the detached sample position)."""
    return sdf + ((x_lifted - x.detach()) * grad.detach()).sum(-1)


def reference_pose_grad(model, poses: VideoPoses, x: torch.Tensor, d: torch.Tensor,
                        video: torch.Tensor, weight: torch.Tensor) -> torch.Tensor:  # fmt: skip
    """Slow reference: d/d delta of sum(weight * sdf(x')) by plain autograd through the
    field (``model.sdf_geo`` is differentiable in x); compare with the linearised path."""
    poses.zero_grad(set_to_none=True)
    xl, _ = poses.lift(x, d, video)
    sdf, _ = model.sdf_geo(xl)
    (weight * sdf).sum().backward()
    return poses.delta.grad.clone()
