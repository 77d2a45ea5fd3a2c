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

So the corrections can only be as good as the shape constrains them: a can turned
about its own axis has the same SDF, and Adam (which scales every coordinate's step
to its own gradient's size) turns that direction's noise into a full-speed drift
(measured: the HOPE soup's flip went from 0.82 to 3.54 deg, a turn about the can's
axis). Each step is therefore filtered by the shape's point-to-plane information,
as in ICP's degeneracy analysis (Zhang & Singh 2016): d sdf(R x + t) = (x x n) . w +
n . t at a surface sample, so H = sum w J^T J with J = [x x n, n]. A direction whose
eigenvalue is a share r < ``min_info`` of the largest moves r / min_info as fast.
Weakest shares measured in training: the soup's turn 0.015-0.02, the demo box's (its
vertical turn, 0.11 on the true mesh) 0.19-0.21. With min_info 0.2 the soup's flip
stays at 0.87 deg (registration 0.82) and the box's goes 1.26 -> 0.18 deg (was 0.12).

The height of each corrected video (its shift along the reference's up axis, the unit
frame's z) is held by default (``hold_height``). The masks lose 0.5-0.8 px along each
video's table contact (measured on the demo box; the table cue takes the object's foot
for table), and the field satisfies both videos' short feet by raising the flipped one:
on three demo runs the refinement moved it 0.1-0.6 mm further up, to 1.3-1.5 mm above
what the two videos' cameras call for, and the box's bottom face 1.1 mm into it. The
registration's table contact and the rays of its SIFT matches (register/rays.py) pin
that height within ~0.25 mm; the tilt, which the masks do pin, is still refined.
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

    ``delta`` [V - 1, 6]: axis-angle (radians), then translation (unit lengths).
    ``info`` [V - 1, 6, 6] and ``r2`` [V - 1]: running means of each video's surface
    information J^T J and squared radius |x|^2 (``observe``), for ``keep_observable``."""

    def __init__(self, n_videos: int, min_info: float = 0.0, hold_height: bool = False):
        super().__init__()
        k = max(n_videos - 1, 0)
        self.delta = torch.nn.Parameter(torch.zeros(k, 6))
        self.min_info = min_info
        self.hold_height = hold_height
        self.register_buffer("info", torch.zeros(k, 6, 6))
        self.register_buffer("r2", torch.zeros(k))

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

    @torch.no_grad()
    def observe(self, x: torch.Tensor, grad: torch.Tensor, weight: torch.Tensor,
                video: torch.Tensor, decay: float = 0.9) -> None:  # fmt: skip
        """Fold this step's samples (x, SDF gradient [n, 3], render weight [n], video [n])
        into each corrected video's running information (the reference's are dropped)."""
        k = len(self.delta)
        keep = (video > 0) & (weight > 0)
        if not k or not bool(keep.any()):
            return
        x, w, v = x[keep].float(), weight[keep].float(), video[keep] - 1
        n = torch.nn.functional.normalize(grad[keep].float(), dim=-1)
        j = torch.cat([torch.cross(x, n, dim=-1), n], -1)  # [n, 6]
        w_sum = torch.zeros(k, device=x.device).index_add_(0, v, w)
        seen = w_sum > 0
        h = torch.zeros(k, 6, 6, device=x.device).index_add_(
            0, v, w[:, None, None] * j[:, :, None] * j[:, None, :])
        r2 = torch.zeros(k, device=x.device).index_add_(0, v, w * (x * x).sum(-1))
        h, r2 = h / w_sum.clamp_min(1e-12)[:, None, None], r2 / w_sum.clamp_min(1e-12)
        # the old mean's weight: none before a first observation, all for a video unseen now
        keep_old = torch.where(self.r2 > 0, decay, 0.0)
        keep_old = torch.where(seen, keep_old, 1.0)  # [K]
        self.info.copy_(keep_old[:, None, None] * self.info + (1 - keep_old[:, None, None]) * h)
        self.r2.copy_(keep_old * self.r2 + (1 - keep_old) * r2)

    def _scaled_information(self) -> tuple[torch.Tensor, torch.Tensor]:
        """(s [K, 6], H_u [K, 6, 6]) in u = s * delta, rotation times the RMS radius:
        J_u = J / s, so H_u = H / (s s^T) (float64: the weakest eigenvalues are small)."""
        rho = self.r2.double().clamp_min(1e-12).sqrt()[:, None]  # [K, 1]
        s = torch.cat([rho.expand(-1, 3), torch.ones_like(rho).expand(-1, 3)], -1)
        return s, self.info.double() / (s[:, :, None] * s[:, None, :])

    @torch.no_grad()
    def observable_step(self, step: torch.Tensor) -> torch.Tensor:
        """``step`` [V - 1, 6] of delta, each eigen-direction of the information (rotation
        in units of the surface's RMS radius, so the split does not depend on the unit
        frame's scale) scaled by min(1, eigenvalue / (min_info * largest))."""
        if self.min_info <= 0 or not len(step):
            return step
        s, h = self._scaled_information()
        lam, vec = torch.linalg.eigh(h)  # ascending
        top = lam[:, -1:].clamp_min(1e-300)
        f = (lam / top / self.min_info).clamp(0.0, 1.0)
        du = torch.einsum("kij,kj,klj,kl->ki", vec, f, vec, s * step.double())
        seen = (self.r2 > 0) & (lam[:, -1] > 0)  # a video not observed yet: unfiltered
        return torch.where(seen[:, None], (du / s).to(step.dtype), step)

    @torch.no_grad()
    def weakest_information(self) -> float:
        """The smallest ratio eigenvalue / largest over the corrected videos (log)."""
        if not len(self.delta) or not bool((self.r2 > 0).all()):
            return float("nan")
        lam = torch.linalg.eigvalsh(self._scaled_information()[1])
        return float((lam[:, 0] / lam[:, -1].clamp_min(1e-300)).min())

    @torch.no_grad()
    def keep_observable(self, before: torch.Tensor) -> None:
        """After an optimiser step from ``before``: keep only its observable part (and with
        ``hold_height`` none of its shift along z)."""
        step = self.observable_step(self.delta - before)
        if self.hold_height:
            step[:, 5] = 0.0
        self.delta.copy_(before + step)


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
