"""Training views packed for fast ray sampling: pixels, masks and cameras on one device.

All views' pixels are stored flat (global pixel id = view offset + row * W + col) so
a batch of rays across views is one ``randint`` plus gathers. Directions come from
pipeline/projection.normalized_coords (OpenCV distortion, pixel centres at
integers): closed form without distortion, otherwise a per-intrinsics lookup map
computed once.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np
import torch

from pipeline.cameras import Intrinsics
from pipeline.errors import InputError
from pipeline.projection import normalized_coords


@dataclass
class TrainView:
    name: str
    image: np.ndarray  # uint8 [H, W, 3] RGB
    mask: np.ndarray | None  # bool [H, W] (object) or None: every pixel counts, no mask loss
    intrinsics: Intrinsics
    cam_from_world: np.ndarray  # [4, 4], world = the caller's output frame (metres)
    video: str = ""


def check_views(views: list[TrainView]) -> None:
    if not views:
        raise InputError("neural field: no training views")
    for v in views:
        h, w = v.intrinsics.height, v.intrinsics.width
        if v.image.shape != (h, w, 3) or v.image.dtype != np.uint8:
            raise InputError(
                f"view {v.video}/{v.name}: image must be uint8 [{h}, {w}, 3] to match its "
                f"intrinsics, got {v.image.dtype} {v.image.shape}"
            )
        if v.mask is not None and v.mask.shape != (h, w):
            raise InputError(f"view {v.video}/{v.name}: mask {v.mask.shape} != image {(h, w)}")
        if not np.all(np.isfinite(v.cam_from_world)):
            raise InputError(f"view {v.video}/{v.name}: camera pose has NaN/inf")


def unit_from_cam_of(cam_from_world: np.ndarray, unit_from_world: np.ndarray) -> np.ndarray:
    return unit_from_world @ np.linalg.inv(cam_from_world)  # [4, 4]


def camera_rays(
    intr: Intrinsics, unit_from_cam: np.ndarray, u: np.ndarray, v: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """Rays (origins [N, 3], unit directions [N, 3]) in unit coordinates through pixels."""
    xy = normalized_coords(intr, np.asarray(u, float), np.asarray(v, float)).reshape(-1, 2)
    d_cam = np.concatenate([xy, np.ones_like(xy[:, :1])], -1)  # [N, 3]
    d = d_cam @ unit_from_cam[:3, :3].T
    d /= np.linalg.norm(d, axis=-1, keepdims=True)
    return np.broadcast_to(unit_from_cam[:3, 3], d.shape).copy(), d


def silhouette_band(mask: np.ndarray, band_px: int) -> np.ndarray:
    """Flat ids of the pixels [n] outside ``mask`` (bool [H, W]) within ``band_px`` of it."""
    k = 2 * band_px + 1
    grown = cv2.dilate(mask.astype(np.uint8), cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (k, k)))
    return np.flatnonzero((grown > 0) & ~mask)


class ViewSet:
    """Pixels, masks and cameras of all views, flat, on ``device``.

    Background pixels within ``band_px`` of a mask are indexed apart (``band``): rays
    far from the object miss its region and teach nothing, rays just outside its
    silhouette are the ones that keep the surface from bloating."""

    def __init__(self, views: list[TrainView], unit_from_world: np.ndarray, device: torch.device,
                 band_px: int = 0):  # fmt: skip
        check_views(views)
        self.device = device
        sizes = [v.intrinsics.width * v.intrinsics.height for v in views]
        self.offsets = torch.tensor(np.cumsum([0, *sizes]), dtype=torch.long, device=device)
        self.n_pixels = int(self.offsets[-1])
        self.rgb = torch.from_numpy(
            np.concatenate([v.image.reshape(-1, 3) for v in views])
        ).to(device)  # uint8 [P, 3]
        masks = [np.ones(s, bool) if v.mask is None else v.mask.reshape(-1)
                 for v, s in zip(views, sizes, strict=True)]  # fmt: skip
        mask = np.concatenate(masks)
        self.mask = torch.from_numpy(mask).to(device)  # bool [P]
        fg = np.flatnonzero(mask)
        if fg.size == 0:
            raise InputError("neural field: every mask is empty; nothing to reconstruct")
        self.fg = torch.from_numpy(fg.astype(np.int64)).to(device)  # [P_fg] global pixel ids
        band = [silhouette_band(v.mask, band_px) + o for v, o in
                zip(views, np.cumsum([0, *sizes[:-1]]), strict=True)
                if v.mask is not None and band_px > 0]  # fmt: skip
        band = np.concatenate(band) if band else np.zeros(0, np.int64)
        self.band = torch.from_numpy(band.astype(np.int64)).to(device)  # [P_band] global ids
        self.has_mask = torch.tensor([v.mask is not None for v in views], device=device)  # [V]
        # videos in order of first appearance: the first is the reference (fan-in order)
        self.video_names = list(dict.fromkeys(v.video for v in views))
        self.video_of_view = torch.tensor([self.video_names.index(v.video) for v in views],
                                          device=device)  # fmt: skip  # [V]
        self.width = torch.tensor([v.intrinsics.width for v in views], device=device)  # [V]
        k = np.array([[v.intrinsics.fx, v.intrinsics.fy, v.intrinsics.cx, v.intrinsics.cy]
                      for v in views])  # fmt: skip
        self.k = torch.tensor(k, dtype=torch.float32, device=device)  # [V, 4]
        ufc = np.stack([unit_from_cam_of(v.cam_from_world, unit_from_world) for v in views])
        self.rot = torch.tensor(ufc[:, :3, :3], dtype=torch.float32, device=device)  # [V, 3, 3]
        self.origin = torch.tensor(ufc[:, :3, 3], dtype=torch.float32, device=device)  # [V, 3]
        self._distortion_maps(views)

    def _distortion_maps(self, views: list[TrainView]) -> None:
        """One normalised-coordinate map per distinct distorted intrinsics (flat, offset)."""
        self.distorted = torch.zeros(len(views), dtype=torch.bool, device=self.device)
        self.map_offset = torch.zeros(len(views), dtype=torch.long, device=self.device)
        maps: dict[Intrinsics, int] = {}
        chunks, start = [], 0
        for i, v in enumerate(views):
            intr = v.intrinsics
            if not intr.has_distortion:
                continue
            if intr not in maps:
                uu, vv = np.meshgrid(np.arange(intr.width), np.arange(intr.height))
                xy = normalized_coords(intr, uu.astype(float), vv.astype(float)).reshape(-1, 2)
                maps[intr] = start
                chunks.append(xy.astype(np.float32))
                start += xy.shape[0]
            self.distorted[i] = True
            self.map_offset[i] = maps[intr]
        self.maps = (torch.from_numpy(np.concatenate(chunks)).to(self.device)
                     if chunks else None)  # fmt: skip  # [M, 2]

    def __len__(self) -> int:
        return len(self.width)

    def sample(self, n_fg: int, n_any: int, gen: torch.Generator,
               n_band: int = 0) -> tuple[torch.Tensor, torch.Tensor]:  # fmt: skip
        """(global pixel ids [n_fg + n_band + n_any], their kind [same]: 0 mask pixel, 1 the
        background band around the masks, 2 any pixel). With no band indexed (no masks)
        the band's rays come from anywhere too."""
        dev = self.device
        a = self.fg[torch.randint(0, self.fg.numel(), (n_fg,), generator=gen, device=dev)]
        if self.band.numel() == 0:
            n_any, n_band = n_any + n_band, 0
        c = self.band[torch.randint(0, max(self.band.numel(), 1), (n_band,), generator=gen,
                                    device=dev)]  # fmt: skip
        b = torch.randint(0, self.n_pixels, (n_any,), generator=gen, device=dev)
        kind = torch.repeat_interleave(torch.arange(3, device=dev),
                                       torch.tensor([n_fg, n_band, n_any], device=dev))  # fmt: skip
        return torch.cat([a, c, b]), kind

    def rays(self, pix: torch.Tensor) -> dict[str, torch.Tensor]:
        """Rays and targets of global pixel ids pix [R]."""
        view = torch.searchsorted(self.offsets, pix, right=True) - 1  # [R]
        local = pix - self.offsets[view]
        w = self.width[view]
        row, col = local // w, local % w
        k = self.k[view]  # [R, 4]
        xy = torch.stack([(col - k[:, 2]) / k[:, 0], (row - k[:, 3]) / k[:, 1]], -1)  # [R, 2]
        if self.maps is not None:
            dist = self.distorted[view]  # [R]
            at = torch.where(dist, self.map_offset[view] + local, 0)
            xy = torch.where(dist[:, None], self.maps[at], xy.float())
        d_cam = torch.cat([xy.float(), torch.ones_like(xy[:, :1], dtype=torch.float32)], -1)
        d = torch.einsum("rij,rj->ri", self.rot[view], d_cam)  # [R, 3]
        d = d / d.norm(dim=-1, keepdim=True)
        return {
            "origins": self.origin[view],  # [R, 3]
            "dirs": d,  # [R, 3]
            "rgb": self.rgb[pix].float() / 255.0,  # [R, 3]
            "mask": self.mask[pix].float(),  # [R]
            "has_mask": self.has_mask[view],  # [R] bool
            "view": view,
            "video": self.video_of_view[view],  # [R] index into video_names
        }
