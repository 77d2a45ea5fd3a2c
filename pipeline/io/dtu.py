"""DTU / IDR-style scans: ``image_jpg/*.jpg`` (or ``image/*.png``), ``mask/NNN.png`` and
``cameras_sphere.npz`` (``world_mat_i`` = K [R | t] for the full-size images, world in mm).
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np

from pipeline.cameras import Intrinsics
from pipeline.errors import InputError
from pipeline.io.cameras import read_cameras_npz


@dataclass
class ScanView:
    name: str
    image: np.ndarray  # [H, W, 3] uint8 RGB
    mask: np.ndarray  # [H, W] bool
    intrinsics: Intrinsics
    cam_from_world: np.ndarray  # [4, 4], world = the file's units (DTU: mm)


def read_idr_scan(root: str | Path, scale: float = 1.0) -> list[ScanView]:
    """Every view of the scan, images and masks resized by ``scale`` (INTER_AREA)."""
    root = Path(root)
    images = sorted((root / "image_jpg").glob("*.jpg")) or sorted((root / "image").glob("*.png"))
    if not images:
        raise InputError(f"{root}: no images in image_jpg/ or image/")
    first = cv2.imread(str(images[0]))
    if first is None:
        raise InputError(f"{images[0]}: not a readable image")
    cams = read_cameras_npz(root / "cameras_sphere.npz", (first.shape[1], first.shape[0]))
    if len(images) != len(cams):
        raise InputError(f"{root}: {len(images)} images but {len(cams)} cameras")
    views = []
    for i, path in enumerate(images):
        intr = cams.intrinsics_of(i).scaled(scale)
        size = (intr.width, intr.height)
        bgr = cv2.imread(str(path))
        m = cv2.imread(str(root / "mask" / f"{i:03d}.png"), cv2.IMREAD_GRAYSCALE)
        if bgr is None or m is None:
            raise InputError(f"{root}: image {path.name} or mask {i:03d}.png unreadable")
        if scale != 1.0:
            bgr = cv2.resize(bgr, size, interpolation=cv2.INTER_AREA)
        mask = cv2.resize(m.astype(np.float32) / 255, size, interpolation=cv2.INTER_AREA) > 0.5
        views.append(ScanView(f"{i:03d}", np.ascontiguousarray(bgr[..., ::-1]), mask, intr,
                              cams.cam_from_world[i]))  # fmt: skip
    return views


def unit_sphere(root: str | Path) -> tuple[np.ndarray, float]:
    """(centre [3], radius) of the scan's ``scale_mat_0``: the region NeuS/IDR reconstruct."""
    with np.load(Path(root) / "cameras_sphere.npz") as data:
        s = data["scale_mat_0"]
    return s[:3, 3].astype(float), float(s[0, 0])
