"""train_density_field: fit a DensityField (NeRF) to masked views, deterministic on CPU.

The NeuS trainer's pieces, a volume density instead of an SDF: the same views, ray
batches, occupancy-grid marching (render.march) and losses (losses.losses: colour on
mask pixels against the premultiplied target, mask BCE on opacity; no eikonal: a
density has no gradient constraint). Opacity of a sample: alpha = 1 - exp(-sigma dt)
with dt the march spacing. After warm-up the occupancy grid is re-derived from the
density (instant-ngp): a cell stays occupied while the largest density of a few
samples in it gives a step an optical thickness above min(MIN_OPTICAL_THICKNESS, the
mean over the grid).
"""

from __future__ import annotations

import numpy as np
import torch

from pipeline.field.config import FieldConfig, resolve_preset
from pipeline.field.density import DensityField
from pipeline.field.losses import losses, rgba_sums
from pipeline.field.progress import Progress, run_steps
from pipeline.field.render import OccupancyGrid, composite, march
from pipeline.field.train import (
    TrainResult,
    _Trainer,
    active_levels,
    flushed_denormals,
    lr_factor,
    pick_device,
)
from pipeline.field.views import TrainView, ViewSet
from pipeline.params import FieldParams

__all__ = ["train_density_field"]

MIN_OPTICAL_THICKNESS = 0.01  # instant-ngp NERF_MIN_OPTICAL_THICKNESS: sigma dt below it
OCC_SAMPLES_PER_CELL = 4  # random points per cell (plus its centre) in an occupancy update
EMPTY, KEEP = 1e9, 0.0  # pseudo-SDF for OccupancyGrid.update (band 1 keeps |v| < 1)


def make_density_optimizer(model: DensityField, cfg: FieldConfig) -> torch.optim.Adam:
    """Adam as the NeuS trainer's (instant-ngp's betas / eps), table and MLPs apart."""
    table = [model.encoding.table]
    rest = [p for n, p in model.named_parameters() if n != "encoding.table"]
    groups = [{"params": table, "lr": cfg.lr, "name": "encoding"},
              {"params": rest, "lr": cfg.lr, "name": "mlp"}]  # fmt: skip
    kw = {"betas": (0.9, 0.99), "eps": 1e-15}
    try:  # fused Adam: one kernel per step (CPU since torch 2.4, CUDA)
        return torch.optim.Adam(groups, fused=True, **kw)
    except (RuntimeError, TypeError):
        return torch.optim.Adam(groups, foreach=True, **kw)


class _DensityTrainer(_Trainer):
    """_Trainer with a DensityField: inherits the ray batches (_rays), the resumable
    state (state / load) and eager evaluation; replaces model, schedule and step."""

    def __init__(self, views, unit_from_world, fc: FieldConfig, seed: int, dev, occ_init):
        # not super().__init__: that builds a NeuSField, its optimizer and the hull target
        self.cfg, self.dev = fc, dev
        self.views = ViewSet(views, unit_from_world, dev, fc.band_px)
        with torch.random.fork_rng(devices=[]):  # model init from the seed, caller's RNG intact
            torch.manual_seed(seed)
            self.model = DensityField(fc).to(dev)
        self.opt = make_density_optimizer(self.model, fc)
        self.grid = OccupancyGrid(fc.occupancy_resolution, occ_init, fc.occupancy_dilate, dev)
        self.gen = torch.Generator(device=dev)
        self.gen.manual_seed(seed)
        self.step = 0
        self.samples_per_ray = fc.march_steps / 8.0  # EMA, sizes the ray batch to the bucket
        self.log: list[dict] = []
        self.hull, self.hull_fit_err = None, None  # no SDF warm start for a density
        self.forward = self.model  # eager only (cfg.compile is for the NeuS path)
        self.use_amp = dev.type == "cuda" and fc.autocast != "off"
        self.amp_dtype = {"bf16": torch.bfloat16, "fp16": torch.float16}.get(fc.autocast)
        self.dt = 2.0 / fc.march_steps  # sample spacing (unit lengths) = every sample's delta
        self.poses, self.pose_opt = None, None  # no pose refinement for the baseline

    def fit_hull(self) -> None:  # the NeuS warm start regresses an SDF: nothing to do here
        return

    @torch.no_grad()
    def _cell_thickness(self, centers: torch.Tensor) -> torch.Tensor:
        """Optical thickness sigma dt [N] of cells: the largest of the cell's centre and
        OCC_SAMPLES_PER_CELL random points in it."""
        half = 0.5 * self.grid.cell
        best = self.model.density(centers)
        for _ in range(OCC_SAMPLES_PER_CELL):
            u = torch.rand(centers.shape, generator=self.gen, device=self.dev)
            best = torch.maximum(best, self.model.density(centers + (2 * u - 1) * half))
        return best * self.dt

    @torch.no_grad()
    def update_occupancy(self, chunk: int = 2**16) -> float:
        """occ = base cells thicker than min(MIN_OPTICAL_THICKNESS, mean thickness): the
        mean, as instant-ngp's grid_to_bitfield, keeps a still-diffuse early density
        (opaque over a long chord, thin per step) from being emptied wholesale."""
        grid = self.grid
        cand = torch.nonzero(grid.base.view(-1)).squeeze(1)
        thick = torch.cat([self._cell_thickness(grid.centers(c)) for c in cand.split(chunk)])
        thr = min(MIN_OPTICAL_THICKNESS, float(thick.mean())) if thick.numel() else 0.0
        pseudo = torch.full((grid.res**3,), EMPTY, device=self.dev)
        pseudo[cand[thick >= thr]] = KEEP
        # OccupancyGrid.update keeps base cells with |pseudo| < band = 1 (no interior)
        return grid.update(lambda x: pseudo[grid.cell_index(x)], 1.0)

    def _schedule(self) -> None:
        cfg, step = self.cfg, self.step
        self.model.set_active_levels(active_levels(step, cfg))
        f = lr_factor(step, cfg)
        for g in self.opt.param_groups:
            g["lr"] = cfg.lr * f
        if step >= cfg.occupancy_warmup_steps and step % cfg.occupancy_update_every == 0:
            self.update_occupancy()

    def train_step(self) -> dict:
        cfg = self.cfg
        self._schedule()
        rays = self._rays()
        n_rays = len(rays["dirs"])
        jitter = torch.rand(n_rays, generator=self.gen, device=self.dev)
        s = march(rays["origins"], rays["dirs"], self.grid, cfg.march_steps, jitter,
                  cfg.samples_per_step, rays["mask"] > 0.5, cfg.explore_samples)  # fmt: skip
        n = s.ray.numel()
        # per kept ray: rays that overflow the bucket are dropped whole, and a diffuse
        # early density fills the whole hull, so samples / all rays would under-count
        per_ray = n / max(int(s.ray_ok.sum()), 1)
        self.samples_per_ray = 0.9 * self.samples_per_ray + 0.1 * max(per_ray, 0.5)
        with torch.autocast(self.dev.type, self.amp_dtype, enabled=self.use_amp):
            sigma, rgb = self.forward(s.x, s.dirs)
        sigma, rgb = sigma.float(), rgb.float()
        alpha = 1.0 - torch.exp(-sigma * self.dt)  # [n]
        acc = rgba_sums(composite(alpha, s.ray, n_rays), rgb, s.ray, n_rays)
        no_grad = torch.zeros(0, 3, device=self.dev)  # no SDF gradient: the eikonal term is 0
        terms = losses(cfg, rays, s.ray_ok, acc, no_grad)
        terms.pop("eikonal")
        row = self.optimize(terms, "density field", kept="")
        occ = float(self.grid.occ.float().mean())
        return {**row, "occupied": occ, "n_rays": n_rays, "n_samples": n}


def train_density_field(
    views: list[TrainView],
    unit_from_world: np.ndarray,
    cfg: FieldParams | FieldConfig,
    *,
    occupancy_init: np.ndarray | None = None,
    device: str = "auto",
    progress: bool = True,
) -> TrainResult:
    """Train a DensityField on ``views`` (world = metres) normalised by ``unit_from_world``.

    ``cfg`` and ``occupancy_init`` as ``train_field`` (the same presets and schedules;
    the SDF-only settings, eikonal_weight, inv_s_end, cos_anneal_steps, init_*,
    hull_init_steps and compile, are unused). ``occupancy_init`` bounds where samples
    are taken. Same seed, same device -> the same weights. Progress as ``train_field``'s
    (no checkpoints: nothing resumes a density field)."""
    fc = cfg if isinstance(cfg, FieldConfig) else resolve_preset(cfg)
    seed = 0 if isinstance(cfg, FieldConfig) else cfg.seed
    dev = pick_device(device if device != "auto" else getattr(cfg, "device", "auto"))
    unit_from_world = np.asarray(unit_from_world, float)
    with flushed_denormals():
        tr = _DensityTrainer(views, unit_from_world, fc, seed, dev, occupancy_init)
        run_steps(tr, Progress("density field", fc.steps, enabled=progress))
    tr.model.eval()
    return TrainResult(tr.model, unit_from_world, tr.log, tr.state(), tr.grid)
