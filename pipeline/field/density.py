"""DensityField: the paper's "NeRF" baseline (instant-ngp style), and its mesh export.

A NeRF has no surface, only a volume density: the same hash grid as ``NeuSField``
(pipeline/field/encoding.py) feeds a small density MLP whose first output is the raw
density (trunc-exp activation, as instant-ngp) and whose others are geometry features;
a colour MLP sees those features and the SH-encoded view direction (no normal: a NeRF
has none). Training lives in ``density_train.py``.

Mesh export as instant-ngp's "Mesh it!": marching cubes of the density at a fixed
threshold (``DENSITY_THRESHOLD``), vertex normals from the mesh, vertex colours from the
colour MLP looking along the direction from the scene centre out through the vertex.
"""

from __future__ import annotations

import math

import numpy as np
import open3d as o3d
import torch
import torch.nn.functional as F  # noqa: N812

from pipeline.errors import ReconstructionError
from pipeline.field.config import FieldConfig, config_dict
from pipeline.field.encoding import HashGrid
from pipeline.field.extract import (
    BATCH,
    MeshResult,
    extraction_grid,
    largest_component,
    model_device,
    surface,
)
from pipeline.field.model import sh_encode
from pipeline.geometry import decompose_similarity, invert_similarity, transform_points

__all__ = ["DENSITY_THRESHOLD", "DensityField", "extract_density_mesh", "trunc_exp"]

# instant-ngp exports at density 2.5 (testbed.h, m_mesh.thresh); its density is per unit
# of its [0, 1]^3 scene box, which holds the object as our [-1, 1]^3 unit cube does (edge
# 2): a density (1 / length) on our scale is half the number, 2.5 / 2 = 1.25 per unit.
# Same optical thickness per object size: a 1-voxel shell at this density is ~0.5-1 %
# opaque, i.e. the threshold sits where the density first rises above empty space.
DENSITY_THRESHOLD = 1.25
INIT_DENSITY = 1.0  # per unit length at init (raw 0, as instant-ngp's exp(0)): a fog
TRUNC_EXP_MAX = 15.0  # instant-ngp clamps the exp's derivative at this input


class _TruncExp(torch.autograd.Function):
    """exp(x) with the gradient's exp clamped (instant-ngp's density activation): a large
    raw density cannot blow up the step."""

    @staticmethod
    def forward(ctx, x):
        ctx.save_for_backward(x)
        return torch.exp(x)

    @staticmethod
    def backward(ctx, g):
        (x,) = ctx.saved_tensors
        return g * torch.exp(x.clamp(-TRUNC_EXP_MAX, TRUNC_EXP_MAX))


def trunc_exp(x: torch.Tensor) -> torch.Tensor:
    return _TruncExp.apply(x)


class DensityField(torch.nn.Module):
    """Hash grid -> density MLP (raw density + geo features) -> colour MLP (geo + SH(dir)).

    Sizes come from the same FieldConfig as NeuSField (hidden_dim/_layers, geo_feat_dim,
    color_hidden_dim/_layers, sh_degree); hidden activations are ReLU as in instant-ngp.
    Coordinates are the unit frame (object inside the unit sphere)."""

    def __init__(self, cfg: FieldConfig):
        super().__init__()
        self.cfg = cfg
        self.encoding = HashGrid(
            cfg.n_levels, cfg.features_per_level, cfg.log2_table_size,
            cfg.base_resolution, cfg.max_resolution,
        )  # fmt: skip
        h, g = cfg.hidden_dim, cfg.geo_feat_dim
        dims = [self.encoding.out_dim] + [h] * cfg.hidden_layers
        self.density_layers = torch.nn.ModuleList(
            torch.nn.Linear(a, b) for a, b in zip(dims[:-1], dims[1:], strict=True)
        )
        self.density_out = torch.nn.Linear(h, 1 + g)
        dir_dim = cfg.sh_degree**2 if cfg.dir_encoding == "sh" else 3
        cdims = [g + dir_dim] + [cfg.color_hidden_dim] * cfg.color_hidden_layers
        self.color_layers = torch.nn.ModuleList(
            torch.nn.Linear(a, b) for a, b in zip(cdims[:-1], cdims[1:], strict=True)
        )
        self.color_out = torch.nn.Linear(cdims[-1], 3)
        with torch.no_grad():
            self.density_out.bias[0] = math.log(INIT_DENSITY)

    @classmethod
    def from_state(cls, state: dict) -> DensityField:
        """The trained model of a ``train_density_field`` state dict."""
        model = cls(FieldConfig(**state["config"]))
        model.load_state_dict(state["model"])
        return model

    def config_dict(self) -> dict:
        return config_dict(self.cfg)

    def set_active_levels(self, n: int) -> None:
        self.encoding.set_active_levels(n)

    # ---------------------------------------------------------------- channels first
    def _first_weight(self) -> torch.Tensor:
        """First layer's weight restricted to the active levels' inputs (skip the rest)."""
        n_in = self.encoding.n_active * self.encoding.n_features
        return self.density_layers[0].weight[:, :n_in]

    def _density_t(self, xt: torch.Tensor) -> torch.Tensor:
        """Density MLP output [1 + G, N] (row 0: raw density) of points xt [3, N]."""
        h = self.encoding.encode(xt)[0].to(xt.dtype)  # [La * F, N]
        for i, lin in enumerate(self.density_layers):
            w = self._first_weight() if i == 0 else lin.weight
            h = F.relu(torch.addmm(lin.bias[:, None], w, h))  # [H, N]
        return torch.addmm(self.density_out.bias[:, None], self.density_out.weight, h).float()

    def _color_t(self, geo: torch.Tensor, dt: torch.Tensor) -> torch.Tensor:
        """rgb [3, N] from geo features [G, N] and unit view directions [3, N]."""
        d = sh_encode(dt.t(), self.cfg.sh_degree).t() if self.cfg.dir_encoding == "sh" else dt
        h = torch.cat([geo, d.to(geo.dtype)], 0)  # [G + D, N]
        for lin in self.color_layers:
            h = F.relu(torch.addmm(lin.bias[:, None], lin.weight, h))
        return torch.sigmoid(torch.addmm(self.color_out.bias[:, None], self.color_out.weight, h))

    # ---------------------------------------------------------------- public API
    def raw_density(self, x: torch.Tensor) -> torch.Tensor:  # [N, 3] -> [N]
        """log density (the MLP's output before trunc-exp)."""
        return self._density_t(x.t())[0]

    def density(self, x: torch.Tensor) -> torch.Tensor:  # [N, 3] -> [N], per unit length
        return trunc_exp(self.raw_density(x))

    def color(self, x: torch.Tensor, view_dir: torch.Tensor) -> torch.Tensor:
        """rgb [N, 3] in [0, 1]; view_dir [N, 3]: unit direction the ray travels."""
        out = self._density_t(x.t())
        return self._color_t(out[1:], view_dir.t()).t()

    def forward(self, x: torch.Tensor, view_dir: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """Training evaluation: (sigma [N], rgb [N, 3])."""
        out = self._density_t(x.t())
        return trunc_exp(out[0]), self._color_t(out[1:], view_dir.t()).t()


# -------------------------------------------------------------------- mesh export
@torch.no_grad()
def sample_log_density(
    model: DensityField, pts: np.ndarray, threshold: float, batch: int = BATCH
) -> np.ndarray:
    """log(threshold) - log(sigma) [N] at unit points [N, 3]: negative inside, the same
    zero set as sigma = threshold. Log, not sigma itself: marching cubes interpolates
    linearly inside a voxel, and the raw (log) density is close to linear across a
    surface where the exp-activated one jumps by orders of magnitude. Clipped to the
    unit sphere (outside it training never constrains the field)."""
    dev = model_device(model)
    out = np.empty(len(pts), np.float32)
    log_thr = math.log(threshold)
    for s in range(0, len(pts), batch):
        x = torch.from_numpy(pts[s : s + batch]).to(dev)
        v = log_thr - model.raw_density(x)  # [B]
        out[s : s + batch] = torch.maximum(v, x.norm(dim=-1) - 1.0).cpu().numpy()
    if not np.all(np.isfinite(out)):
        raise ReconstructionError("the density field is not finite on the extraction grid: "
                                  "training diverged, retrain the field")  # fmt: skip
    return out


@torch.no_grad()
def outward_vertex_colors(
    model: DensityField, verts_unit: np.ndarray, batch: int = BATCH
) -> np.ndarray:  # [V, 3] -> [V, 3] float32 in [0, 1]
    """instant-ngp's export colours: the colour MLP at the vertex, the view direction
    the unit from the scene centre out through it. Testbed::compute_mesh_vertex_colors
    (src/testbed_nerf.cu, NVlabs/instant-ngp) runs the network on the inputs of
    generate_nerf_network_inputs_from_positions: dir = normalize(pos - 0.5) "choose
    outward pointing directions, for want of a better choice" (0.5: the centre of its
    [0, 1]^3 box, our unit frame's origin), then the rgb activation (sigmoid)."""
    dev = model_device(model)
    colors = np.empty((len(verts_unit), 3), np.float32)
    for s in range(0, len(verts_unit), batch):
        x = torch.from_numpy(verts_unit[s : s + batch].astype(np.float32)).to(dev)
        view = F.normalize(x, dim=-1)  # [B, 3]
        colors[s : s + batch] = model.color(x, view).clamp(0, 1).cpu().numpy()
    return colors


def mesh_normals(verts: np.ndarray, faces: np.ndarray) -> np.ndarray:
    """Area-weighted vertex normals [V, 3] of the mesh (instant-ngp: compute_mesh_1ring)."""
    mesh = o3d.geometry.TriangleMesh(
        o3d.utility.Vector3dVector(verts), o3d.utility.Vector3iVector(faces.astype(np.int32))
    )
    mesh.compute_vertex_normals()
    return np.asarray(mesh.vertex_normals, dtype=np.float64)


def extract_density_mesh(
    model: DensityField,
    unit_from_world: np.ndarray,
    resolution: int,
    occupancy: np.ndarray | None = None,
    threshold: float = DENSITY_THRESHOLD,
    keep_largest: bool = True,
) -> MeshResult:
    """Iso-surface sigma = ``threshold`` (per unit length of the unit frame) in world
    coordinates, coloured as instant-ngp's export.

    ``resolution`` samples along the longest side of ``occupancy``'s box (bool [R, R, R]
    over [-1, 1]^3; None: the whole cube), as ``extract_mesh``; the largest connected
    component is kept (floaters go)."""
    if threshold <= 0:
        raise ValueError(f"density threshold must be positive, got {threshold}")
    grid = extraction_grid(resolution, occupancy)
    volume = sample_log_density(model, grid.points(), threshold).reshape(grid.shape)
    if not volume.min() < 0:
        raise ReconstructionError(
            f"the density field never exceeds {threshold:g} in the object's region (max "
            f"{threshold * math.exp(-float(volume.min())):.3g}): check masks and cameras, "
            "or train longer"
        )
    verts, faces = surface(volume, grid)
    n_comp = 1
    if keep_largest:
        verts, faces, n_comp = largest_component(verts, faces)
    colors = outward_vertex_colors(model, verts)
    _, rot, _ = decompose_similarity(unit_from_world)
    world_from_unit = invert_similarity(unit_from_world)
    return MeshResult(
        vertices_m=transform_points(world_from_unit, verts),
        faces=faces,
        colors=colors,
        normals=(mesh_normals(verts, faces) @ rot).astype(np.float32),  # R^T n, row-wise
        voxel_m=grid.step * decompose_similarity(world_from_unit)[0],
        n_components=n_comp,
    )
