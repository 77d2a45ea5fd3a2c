"""Per-video object masks on disk: ``data/masks/<vid>/{<frame name>.png, manifest.json}``.

Each kept frame has a single-channel uint8 PNG (0 background, 255 object) named like the
frame image. ``manifest.json`` lists every frame with its area, box and whether later stages
may use it (``usable: false`` = object out of view, empty or flagged).
"""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np

from pipeline.errors import InputError
from pipeline.io.atomic import atomic_dir, dumps_json
from pipeline.io.stage_inputs import read_stage_json

MANIFEST = "manifest.json"


def write_masks(
    out_dir: str | Path,
    masks: dict[str, np.ndarray],
    manifest: dict,
    extra_files: dict[str, bytes] | None = None,
) -> None:
    """Write all masks + ``manifest.json`` (+ optional extra files) as one atomic directory.

    ``masks`` maps frame names (``frame_000000.png``) to bool [H, W]; every frame listed in
    ``manifest["frames"]`` must have one. Written PNGs are always 0/255 uint8.
    """
    names = [f["name"] for f in manifest.get("frames", [])]
    missing = [n for n in names if n not in masks]
    if missing:
        raise ValueError(f"manifest lists frames without masks: {missing[:5]}")
    with atomic_dir(out_dir) as tmp:
        for name, mask in masks.items():
            image = np.where(np.asarray(mask, dtype=bool), 255, 0).astype(np.uint8)
            if not cv2.imwrite(str(tmp / _png_name(name)), image):
                raise OSError(f"could not write mask {tmp / name}")
        (tmp / MANIFEST).write_text(dumps_json(manifest))
        for name, data in (extra_files or {}).items():
            (tmp / name).write_bytes(data)


def read_masks(
    mask_dir: str | Path, usable_only: bool = True
) -> tuple[dict, dict[str, np.ndarray]]:
    """(manifest, {frame name: bool [H, W]}) of the usable frames (all if not usable_only).

    A missing directory/manifest, a missing or unreadable PNG, or no usable frame at all is an
    InputError naming the problem.
    """
    mask_dir = Path(mask_dir)
    manifest = read_stage_json(mask_dir / MANIFEST, "mask manifest")
    try:
        frames = list(manifest["frames"])
        wanted = [f["name"] for f in frames if f.get("usable", False) or not usable_only]
    except (KeyError, TypeError) as err:
        raise InputError(
            f"{mask_dir / MANIFEST}: no frames list ({err!r}): rerun the mask stage"
        ) from None
    if not wanted:
        raise InputError(
            f"{mask_dir}: no usable mask (all {len(frames)} frames flagged): check the video "
            "and the mask params, e.g. set videos.<id>.mask_box"
        )
    masks = {}
    for name in wanted:
        path = mask_dir / _png_name(name)
        image = cv2.imread(str(path), cv2.IMREAD_GRAYSCALE)
        if image is None:
            raise InputError(f"mask {path} missing or unreadable: rerun the mask stage")
        masks[name] = image > 127
    return manifest, masks


def _png_name(frame_name: str) -> str:
    # Frame images are PNGs already; keep the same name, force .png for anything else.
    return frame_name if frame_name.lower().endswith(".png") else Path(frame_name).stem + ".png"
