"""train_field: fit a NeuSField to masked views (NeuS losses), resumable and deterministic.

No file I/O: checkpoints are dicts handed to ``on_checkpoint`` (the stage saves them
with torch.save) and accepted back as ``resume``. A resumed run ends with exactly
the weights of an uninterrupted one: the state holds model, optimizer, occupancy
grid, the sampling RNG, the adaptive ray count and the step.
"""

from __future__ import annotations

import contextlib
import copy
import math
import time
import warnings
from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np
import torch

from pipeline.errors import InputError, ReconstructionError
from pipeline.field.config import FieldConfig, config_dict, resolve_preset
from pipeline.field.hull_init import fit_to_hull, strict_hull
from pipeline.field.losses import losses, rgba_sums, with_diffuse_term
from pipeline.field.model import NeuSField
from pipeline.field.poses import VideoPoses, linearised_sdf
from pipeline.field.progress import CHECKPOINT_EVERY_S, PROGRESS_EVERY_S, Progress, run_steps
from pipeline.field.render import (
    OccupancyGrid,
    composite,
    march,
    neus_alpha,
    pad_to,
)
from pipeline.field.views import TrainView, ViewSet
from pipeline.params import FieldParams

__all__ = ["TrainResult", "TrainView", "pick_device", "train_field"]

STATE_VERSION = 2  # 2: the pose refinement keeps its information buffers
HULL_FIT_RESOLUTION = 128  # grid of the warm start's target (strictly carved hull)
BUCKET_FILL = 0.9  # background_rays "always": the batch fills this much of the bucket


@dataclass
class TrainResult:
    model: NeuSField
    unit_from_world: np.ndarray  # [4, 4] similarity
    log: list[dict] = field(default_factory=list)  # one row per log_every steps
    state: dict = field(default_factory=dict)  # full resumable state (as checkpoints)
    occupancy: OccupancyGrid | None = None
    # per video (pose refinement, several videos only): [4, 4] rigid in metres,
    # world_from_cam' = C world_from_cam; empty when off
    video_corrections: dict[str, np.ndarray] = field(default_factory=dict)
    resumed_from_step: int | None = None  # the checkpoint's step; None: trained from scratch
    steps_run: int = 0  # in this process (not the resumed ones)
    s_per_step: float | None = None  # this process's training loop over steps_run


def pick_device(device: str) -> torch.device:
    if device == "auto":
        return torch.device("cuda" if torch.cuda.is_available() else "cpu")
    if device == "cuda" and not torch.cuda.is_available():
        raise InputError("field: device 'cuda' requested but no CUDA device is available")
    return torch.device(device)


def make_optimizer(model: NeuSField, cfg: FieldConfig, device: torch.device):
    table = [model.encoding.table]
    var = [model.variance]
    rest = [p for n, p in model.named_parameters() if n not in ("encoding.table", "variance")]
    groups = [
        {"params": table, "lr": cfg.lr, "name": "encoding"},
        {"params": rest, "lr": cfg.lr, "name": "mlp"},
        {"params": var, "lr": cfg.lr, "name": "variance"},
    ]
    kw = {"betas": (0.9, 0.99), "eps": 1e-15}
    try:  # fused Adam: one kernel per step (CPU since torch 2.4, CUDA)
        return torch.optim.Adam(groups, fused=True, **kw)
    except (RuntimeError, TypeError):
        return torch.optim.Adam(groups, foreach=True, **kw)


def lr_factor(step: int, cfg: FieldConfig) -> float:
    """Linear warm-up, then cosine decay to lr_min_ratio at the last step."""
    if step < cfg.lr_warmup_steps:
        return (step + 1) / cfg.lr_warmup_steps
    span = max(cfg.steps - cfg.lr_warmup_steps, 1)
    p = min((step - cfg.lr_warmup_steps) / span, 1.0)
    return cfg.lr_min_ratio + (1 - cfg.lr_min_ratio) * 0.5 * (1 + math.cos(math.pi * p))


def active_levels(step: int, cfg: FieldConfig) -> int:
    if cfg.level_every <= 0:
        return cfg.n_levels
    return min(cfg.n_levels, cfg.start_levels + step // cfg.level_every)


class _Trainer:
    def __init__(self, views, unit_from_world, fc: FieldConfig, seed: int, dev, occ_init):
        self.cfg, self.dev = fc, dev
        self.views = ViewSet(views, unit_from_world, dev, fc.band_px)
        with torch.random.fork_rng(devices=[]):  # model init from the seed, caller's RNG intact
            torch.manual_seed(seed)
            self.model = NeuSField(fc, len(self.views.video_names)).to(dev)
        self.opt = make_optimizer(self.model, fc, dev)
        self.grid = OccupancyGrid(fc.occupancy_resolution, occ_init, fc.occupancy_dilate, dev)
        self.hull = None
        if occ_init is not None and fc.hull_init_steps > 0:  # the warm start's target shape
            # finer than the sampling grid: its silhouettes decide which background rays
            # start out opaque
            res = max(fc.occupancy_resolution, HULL_FIT_RESOLUTION)
            occ = OccupancyGrid(res, occ_init, 0, "cpu").base.numpy()
            self.hull = torch.from_numpy(strict_hull(occ, views, unit_from_world)).to(dev)
        self.gen = torch.Generator(device=dev)
        self.gen.manual_seed(seed)
        self.step = 0
        self.samples_per_ray = fc.march_steps / 8.0  # EMA, sizes the ray batch to the bucket
        self.log: list[dict] = []
        self.hull_fit_err: float | None = None  # mean |sdf - hull sdf| after fit_hull
        self.forward = self.model
        if fc.compile:  # optional, never required: fixed shapes (padded bucket, masked levels)
            self.model.use_masked_levels()
            self.forward = torch.compile(self.model, dynamic=False)
        use_amp = dev.type == "cuda" and fc.autocast != "off"
        self.amp_dtype = {"bf16": torch.bfloat16, "fp16": torch.float16}.get(fc.autocast)
        self.use_amp = use_amp
        self._init_poses()

    def _init_poses(self) -> None:
        self.poses, self.pose_opt = None, None
        if self.cfg.pose_refine_lr > 0 and len(self.views.video_names) > 1:
            self.poses = VideoPoses(len(self.views.video_names), self.cfg.pose_refine_min_info,
                                    self.cfg.pose_refine_hold_height).to(self.dev)
            self.pose_opt = torch.optim.Adam(self.poses.parameters(), lr=self.cfg.pose_refine_lr,
                                             betas=(0.9, 0.99))  # fmt: skip

    def refining_poses(self) -> bool:
        return self.poses is not None and self.step >= self.cfg.pose_refine_from_step

    def video_corrections(self, unit_from_world: np.ndarray) -> dict[str, np.ndarray]:
        if self.poses is None:
            return {}
        mats = self.poses.world_corrections(unit_from_world)
        return dict(zip(self.views.video_names, mats, strict=True))

    def fit_hull(self) -> None:
        """Start the SDF from the visual hull (occupancy_init, undilated)."""
        cfg = self.cfg
        if self.hull is None:
            return
        self.model.set_active_levels(active_levels(0, cfg))
        err = fit_to_hull(self.model, self.hull, cfg.hull_init_steps,
                          max(cfg.samples_per_step // 2, 1024), cfg.lr, self.gen)  # fmt: skip
        self.hull_fit_err = err
        # The shape is now known to about a hull cell: start the NeuS density that sharp
        # rather than at init_variance's blur (which would make background rays near the
        # object opaque and have the mask loss undo the warm start).
        s = max(float(self.model.inv_s().detach()), self.hull.shape[0] / 2.0)
        with torch.no_grad():
            self.model.variance.fill_(math.log(s) / 10.0)

    # ------------------------------------------------------------------ state
    def state(self) -> dict:
        return {
            "version": STATE_VERSION,
            "config": config_dict(self.cfg),
            "step": self.step,
            "model": {k: v.detach().cpu().clone() for k, v in self.model.state_dict().items()},
            "optimizer": copy.deepcopy(self.opt.state_dict()),
            "occupancy": self.grid.state_dict(),
            "rng": {"torch": self.gen.get_state().cpu()},
            "samples_per_ray": self.samples_per_ray,
            "log": list(self.log),
            "hull_fit_abs_err": self.hull_fit_err,
            "poses": None if self.poses is None else {
                "module": {k: v.detach().cpu().clone() for k, v in self.poses.state_dict().items()},
                "optimizer": copy.deepcopy(self.pose_opt.state_dict())},
        }

    def load(self, state: dict) -> None:
        if state.get("version") != STATE_VERSION or state.get("config") != config_dict(self.cfg):
            raise InputError(
                "field: the checkpoint was written with other field settings; delete it "
                "to start over, or restore the params it was trained with"
            )
        self.model.load_state_dict(state["model"])
        self.opt.load_state_dict(state["optimizer"])
        self.grid.load_state_dict(state["occupancy"])
        self.gen.set_state(state["rng"]["torch"].to(self.gen.get_state().device))
        self.step = int(state["step"])
        self.samples_per_ray = float(state["samples_per_ray"])
        self.log = list(state["log"])
        self.hull_fit_err = state.get("hull_fit_abs_err")
        if self.poses is not None:
            self.poses.load_state_dict(state["poses"]["module"])
            self.pose_opt.load_state_dict(state["poses"]["optimizer"])

    # ------------------------------------------------------------------ one step
    def _schedule(self) -> None:
        cfg, step = self.cfg, self.step
        self.model.set_active_levels(active_levels(step, cfg))
        if cfg.inv_s_end > 0:
            ramp_steps = max(cfg.inv_s_ramp * (cfg.steps - 1), 1.0)
            self.model.s_floor.fill_(cfg.inv_s_end ** min(step / ramp_steps, 1.0))
        f = lr_factor(step, cfg)
        for g in self.opt.param_groups:
            g["lr"] = cfg.lr * f
        if self.pose_opt is not None:
            self.pose_opt.param_groups[0]["lr"] = cfg.pose_refine_lr * f
        if step >= cfg.occupancy_warmup_steps and step % cfg.occupancy_update_every == 0:
            inv_s = float(self.model.inv_s().detach())
            self.grid.update(self.model.sdf, self.grid.surface_band(cfg.occupancy_band, inv_s))

    def _rays(self) -> dict[str, torch.Tensor]:
        cfg = self.cfg
        fill = BUCKET_FILL if cfg.background_rays == "always" else 1.0
        n = int(fill * cfg.samples_per_step / max(self.samples_per_ray, 1.0))
        n = max(64, min(cfg.max_rays_per_step, n))
        n_fg = int(round(n * cfg.fg_fraction))
        n_band = int(round((n - n_fg) * cfg.band_fraction))
        pix, kind = self.views.sample(n_fg, n - n_fg - n_band, self.gen, n_band)
        rays = self.views.rays(pix)
        rays["kind"] = kind  # [R] 0: mask pixel, 1: band, 2: any
        if self.poses is not None:  # every video's cameras where its correction puts them
            rays["origins"], rays["dirs"] = self.poses.move_rays(rays["origins"], rays["dirs"],
                                                                 rays["video"])  # fmt: skip
        return rays

    def _evaluate(self, x: torch.Tensor, dirs: torch.Tensor, video: torch.Tensor | None):
        opposite = self.cfg.diffuse_weight > 0
        try:
            return self.forward(x, dirs, opposite, video)
        except Exception as err:  # torch.compile is optional: fall back to eager
            if self.forward is self.model:
                raise
            warnings.warn(f"field: torch.compile failed, continuing eager ({err})", stacklevel=2)
            self.forward = self.model
            return self.forward(x, dirs, opposite, video)

    def train_step(self) -> dict:
        cfg, model = self.cfg, self.model
        self._schedule()
        rays = self._rays()
        n_rays = len(rays["dirs"])
        jitter = torch.rand(n_rays, generator=self.gen, device=self.dev)
        s = march(rays["origins"], rays["dirs"], self.grid, cfg.march_steps, jitter,
                  cfg.samples_per_step, rays["mask"] > 0.5, cfg.explore_samples)  # fmt: skip
        n = s.ray.numel()
        # "always": every ray's samples, cut or not; "if_room": the kept ones, which settles
        # where the bucket overflows (see FieldConfig.background_rays)
        want = int(s.wanted.sum()) if cfg.background_rays == "always" else n
        self.samples_per_ray = 0.9 * self.samples_per_ray + 0.1 * max(want / n_rays, 0.5)
        video = rays["video"][s.ray] if cfg.appearance_dim else None  # [n]
        if cfg.compile:  # padded bucket
            x, dirs = pad_to(cfg.samples_per_step, s.x, s.dirs)
            video = None if video is None else pad_to(cfg.samples_per_step, video)[0]
        else:
            x, dirs = s.x, s.dirs
        with torch.autocast(self.dev.type, self.amp_dtype, enabled=self.use_amp):
            sdf, grad, rgb = self._evaluate(x, dirs, video)
        if len(x) > n:  # padded bucket
            sdf, grad, rgb = sdf[:n], grad[:n], rgb[:n]
        sdf, grad, rgb = sdf.float(), grad.float(), rgb.float()
        dirs = s.dirs
        if self.refining_poses():  # same values, plus the path to the videos' corrections
            x_lifted, dirs = self.poses.lift(s.x, s.dirs, rays["video"][s.ray])
            sdf = linearised_sdf(sdf, grad, x_lifted, s.x)
        cos_anneal = min(1.0, self.step / cfg.cos_anneal_steps) if cfg.cos_anneal_steps else 1.0
        inv_s = model.inv_s()
        alpha = neus_alpha(sdf, grad, dirs, inv_s,
                           2.0 / cfg.march_steps, cos_anneal)  # fmt: skip
        w = composite(alpha, s.ray, n_rays)
        if self.refining_poses():  # what the shape constrains of each video's correction
            self.poses.observe(s.x, grad, w.detach(), rays["video"][s.ray])
        acc = rgba_sums(w, rgb[:, :3], s.ray, n_rays)
        terms = losses(cfg, rays, s.ray_ok, acc, grad)
        if rgb.shape[1] > 3:
            terms = with_diffuse_term(cfg, terms, w, rgb, s.ray_ok[s.ray])
        row = self.optimize(terms)
        if self.poses is not None:  # the largest correction so far (log / dvc plots)
            delta = self.poses.delta.detach()
            row["pose_rot_deg"] = math.degrees(float(delta[:, :3].norm(dim=1).max()))
            row["pose_shift"] = float(delta[:, 3:].norm(dim=1).max())  # unit lengths
            row["pose_min_info"] = self.poses.weakest_information()  # see poses.py
        # what the bucket's prefix cut left of each ray kind: the background rays come last
        # (measured on the demo's quick fields: none of them kept from step ~450 on)
        shares = torch.bincount(rays["kind"][s.ray], minlength=3).float() / max(n, 1)
        return {**row, "s": float(inv_s.detach()), "n_rays": n_rays, "n_samples": n,
                "rays_cut": 1.0 - float(s.ray_ok.float().mean()) if n_rays else 0.0,
                "band_share": float(shares[1]), "free_share": float(shares[2])}  # fmt: skip

    def optimize(self, terms: dict[str, torch.Tensor], what: str = "field",
                 kept: str = " (the last checkpoint is kept)") -> dict:  # fmt: skip
        """One optimiser step on terms["loss"] (a non-finite loss is an error) -> the log
        row: every term as a float, the colour MSE as PSNR."""
        loss = terms["loss"]
        if not torch.isfinite(loss):
            raise ReconstructionError(
                f"{what}: the loss became {float(loss.detach())} at step {self.step}; training "
                f"stopped{kept}. Check the cameras/masks, or lower field.lr"
            )
        self.opt.zero_grad(set_to_none=True)
        refine = self.refining_poses()
        if refine:
            self.pose_opt.zero_grad(set_to_none=True)
        if loss.requires_grad:
            loss.backward()
            self.opt.step()
            if refine:
                before = self.poses.delta.detach().clone()
                self.pose_opt.step()
                self.poses.keep_observable(before)
        self.step += 1
        row = {k: float(v.detach()) for k, v in terms.items()}
        row["psnr"] = -10.0 * math.log10(max(row.pop("mse"), 1e-10))
        return row


def train_field(
    views: list[TrainView],
    unit_from_world: np.ndarray,
    cfg: FieldParams | FieldConfig,
    *,
    occupancy_init: np.ndarray | None = None,
    device: str = "auto",
    resume: dict | None = None,
    init_model_state: dict | None = None,
    checkpoint_every: int = 0,
    checkpoint_every_s: float = CHECKPOINT_EVERY_S,
    on_checkpoint: Callable[[dict], None] | None = None,
    progress: bool = True,
    progress_every_s: float = PROGRESS_EVERY_S,
    clock: Callable[[], float] = time.perf_counter,
) -> TrainResult:
    """Train a NeuSField on ``views`` (world = metres) normalised by ``unit_from_world``.

    occupancy_init: bool [R, R, R] over the unit cube [-1, 1]^3, indexed [ix, iy, iz]
    (cell i spans -1 + [i, i + 1] 2 / R; e.g. the visual hull); None = everywhere. It
    bounds where samples are taken and, carved strictly with the views' masks, is the
    shape the SDF is fitted to before rendering starts (``hull_init_steps``; not when
    resuming or warm-starting from ``init_model_state``). ``device="auto"`` defers to
    cfg.device. ``on_checkpoint`` gets the full state every ``checkpoint_every`` steps
    or ``checkpoint_every_s`` seconds of training (0: never), whichever comes first;
    pass one back as ``resume`` to continue (same views and settings; a line on stderr
    says so). Progress (``progress``): a bar on a terminal, else a line every
    ``progress_every_s``; ``clock`` times both (see pipeline/field/progress.py).
    """
    with flushed_denormals():
        tr = _start(views, unit_from_world, cfg, occupancy_init, device, resume,
                    init_model_state)  # fmt: skip
        prog = Progress("field", tr.cfg.steps, tr.step, enabled=progress,
                        every_s=progress_every_s, checkpoint_every=checkpoint_every,
                        checkpoint_every_s=checkpoint_every_s, clock=clock)  # fmt: skip
        if resume is not None:
            prog.say(f"resumed from step {tr.step} (of {tr.cfg.steps})")
        run_steps(tr, prog, on_checkpoint)
        tr.model.eval()
        uw = np.asarray(unit_from_world, float)
        return TrainResult(tr.model, uw, tr.log, tr.state(), tr.grid, tr.video_corrections(uw),
                           resumed_from_step=None if resume is None else prog.start_step,
                           steps_run=prog.steps_run, s_per_step=prog.s_per_step)  # fmt: skip


@contextlib.contextmanager
def flushed_denormals():
    """Denormal floats (the tiny initial hash-table values, their gradients and Adam
    moments) slow CPU arithmetic several-fold; flushing them to zero changes nothing
    useful. Only while training: the mode is per thread and process-wide code such as
    open3d's RANSAC crashed with it left on (torch has no getter: off is the default)."""
    torch.set_flush_denormal(True)
    try:
        yield
    finally:
        torch.set_flush_denormal(False)


def _start(views, unit_from_world, cfg, occupancy_init, device, resume,
           init_model_state) -> _Trainer:  # fmt: skip
    """The trainer at its first step to run: resumed, warm-started or fitted to the hull."""
    fc = cfg if isinstance(cfg, FieldConfig) else resolve_preset(cfg)
    seed = 0 if isinstance(cfg, FieldConfig) else cfg.seed
    dev = pick_device(device if device != "auto" else getattr(cfg, "device", "auto"))
    tr = _Trainer(views, np.asarray(unit_from_world, float), fc, seed, dev, occupancy_init)
    if init_model_state is not None:
        tr.model.load_state_dict(with_video_codes(init_model_state, tr.model.n_videos))
    if resume is not None:
        tr.load(resume)
    elif init_model_state is None and occupancy_init is not None:
        tr.fit_hull()
    return tr


def with_video_codes(state: dict, n_videos: int) -> dict:
    """A model state (a warm start: the reference video's own field) with its appearance
    code repeated for each of n_videos (every video starts with the reference's look)."""
    code = state.get("appearance")
    if code is None or code.shape[0] == n_videos:
        return state
    return {**state, "appearance": code[:1].repeat(n_videos, 1)}

