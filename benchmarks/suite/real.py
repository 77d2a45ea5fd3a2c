"""Real photos as suite captures: one video, its own cameras and masks where it has them,
every k-th view held out, and the final mesh scored on the views it never saw.

A real capture's folder (the capture stage's output) holds the training images, their
masks, their cameras (an IDR/NeuS npz renumbered in the images' order: the pipeline
matches npz cameras by index) and ``heldout/`` with the held-out images, masks and
cameras. The pipeline runs on the training part only; ``score_real`` renders the textured
mesh into the held-out cameras (benchmarks/suite/score.py: the evaluate stage's
masked-PSNR protocol).
"""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import cv2
import numpy as np

from benchmarks.suite.spec import RealSpec
from pipeline.errors import InputError
from pipeline.io.atomic import write_json
from pipeline.io.video import IMAGE_EXTS

INFO = "real.json"


def images_in(folder: Path) -> list[Path]:
    files = sorted(p for p in folder.iterdir() if p.suffix.lower() in IMAGE_EXTS)
    if not files:
        raise InputError(f"{folder}: no images")
    return files


def _mask_of(masks: Path, image: Path, index: int) -> Path:
    """The given mask of an image: by its name, else by its index (DTU's mask/000.png)."""
    for cand in (masks / f"{image.stem}.png", masks / f"{index:03d}.png"):
        if cand.is_file():
            return cand
    raise InputError(f"{masks}: no mask for {image.name}")


def _write_part(src: Path, spec: RealSpec, picks: list[int], out: Path) -> list[str]:
    """Copy the picked views' images, masks and (renumbered) cameras into ``out``."""
    files = images_in(src / spec.images)
    (out / "images").mkdir(parents=True)
    for i in picks:
        shutil.copy2(files[i], out / "images" / files[i].name)
    if spec.masks:
        (out / "masks").mkdir()
        for i in picks:
            shutil.copy2(
                _mask_of(src / spec.masks, files[i], i), out / "masks" / f"{files[i].stem}.png"
            )
    if spec.cameras:
        with np.load(src / spec.cameras) as data:
            arrays = {k: data[k] for k in data.files}
        renum = {}
        for j, i in enumerate(picks):
            for kind in ("world_mat", "scale_mat"):
                if f"{kind}_{i}" in arrays:
                    renum[f"{kind}_{j}"] = arrays[f"{kind}_{i}"]
        np.savez(out / "cameras.npz", **renum)
    return [files[i].name for i in picks]


def write_real_capture(spec: RealSpec, src: Path, name: str, out: Path) -> dict:
    """The training part in ``out``, the held-out part in ``out/heldout``; ``real.json``."""
    n = len(images_in(src / spec.images))
    k = spec.holdout_every
    held = list(range(0, n, k)) if k else []
    train = [i for i in range(n) if i not in held]
    h, w = cv2.imread(str(images_in(src / spec.images)[0])).shape[:2]
    info = {"source": spec.path, "video": name, "cameras_unit_m": spec.cameras_unit_m,
            "size_px": [w, h],
            "train": _write_part(src, spec, train, out),
            "heldout": _write_part(src, spec, held, out / "heldout") if held else []}  # fmt: skip
    write_json(out / INFO, info)
    return info


def video_params(spec: RealSpec, capture: Path) -> dict:
    """The project's ``videos`` entry for a real capture folder (paths relative to it)."""
    rel = Path("data") / "capture"
    return {
        json.loads((capture / INFO).read_text())["video"]: {
            "path": str(rel / "images"),
            "cameras": str(rel / "cameras.npz") if spec.cameras else None,
            "cameras_unit_m": spec.cameras_unit_m,
            "masks": str(rel / "masks") if spec.masks else None,
            "mask_box": spec.mask_box,
        }
    }
