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


GIVEN_EXTS = (".png", ".jpg", ".jpeg", ".bmp", ".tif", ".tiff")


def match_given_masks(files: list[str], frames: list[dict]) -> dict[str, str]:
    """Frame name -> given mask file name: by the stem of the frame's source image, then of
    its own name; masks named by bare indices (DTU's ``000.png``) by its ``source_index``.
    Never by position: a wrong match would train on another view's silhouette."""
    by_stem = {Path(f).stem: f for f in files}
    indexed = bool(files) and all(Path(f).stem.isdigit() for f in files)
    by_index = {int(Path(f).stem): f for f in files} if indexed else {}
    out = {}
    for f in frames:
        hit = by_stem.get(Path(f.get("source_name") or f["name"]).stem) or by_stem.get(
            Path(f["name"]).stem)
        if hit is None and f.get("source_index") is not None:
            hit = by_index.get(int(f["source_index"]))
        if hit is not None:
            out[f["name"]] = hit
    return out


def read_given_masks(
    folder: str | Path, frames: list[dict], size_px: tuple[int, int]
) -> dict[str, np.ndarray]:
    """{frame name: bool [H, W]} of the frames that have a given mask in ``folder``
    (``videos.<id>.masks``), resized to the frames' ``size_px`` (w, h) by area (> half)."""
    folder = Path(folder)
    if not folder.is_dir():
        raise InputError(f"given masks folder {folder} not found (videos.<id>.masks)")
    files = sorted(p.name for p in folder.iterdir() if p.suffix.lower() in GIVEN_EXTS)
    matched = match_given_masks(files, frames)
    if not matched:
        raise InputError(
            f"{folder}: no mask matches any frame (masks {', '.join(files[:3])}...; frames' "
            f"sources {', '.join(str(f.get('source_name')) for f in frames[:3])}...): name "
            "them like the source images or by their index"
        )
    out = {}
    for name, file in matched.items():
        image = cv2.imread(str(folder / file), cv2.IMREAD_GRAYSCALE)
        if image is None:
            raise InputError(f"given mask {folder / file} is unreadable")
        if image.shape[1] * size_px[1] != image.shape[0] * size_px[0]:
            raise InputError(f"given mask {folder / file} is {image.shape[1]}x{image.shape[0]} "
                             f"px, the frames {size_px[0]}x{size_px[1]}: not the same aspect")
        grey = cv2.resize(image.astype(np.float32) / 255, size_px, interpolation=cv2.INTER_AREA)
        out[name] = grey > 0.5
    return out
