"""Method `sam2` (optional): SAM2's video predictor prompted with a box, propagated both ways.

Needs the `sam2` package (https://github.com/facebookresearch/sam2, `pip install sam2`
or from source) and a checkpoint file (mask.sam2_checkpoint, e.g. the sam2.1 "small"
weights) with its model config (mask.sam2_config, a config name inside the package).
Neither ships with NeuralMeshing; without them this method stops with an InputError
saying what to install. SAM2 reads a video as a folder of JPEG frames named by index,
so the frames are written to a temporary folder for it.
"""

from __future__ import annotations

import importlib.util
import tempfile
from pathlib import Path

import cv2
import numpy as np

from pipeline.errors import InputError
from pipeline.params import MaskParams

INSTALL_HINT = (
    "install SAM2 (`pip install sam2`, or from https://github.com/facebookresearch/sam2) and "
    "download a checkpoint (e.g. sam2.1_hiera_small.pt), then set mask.sam2_checkpoint to "
    "its path and mask.sam2_config to its config (configs/sam2.1/sam2.1_hiera_s.yaml); or use "
    "mask.method: geometric or box, which need no model weights"
)


def check_available(p: MaskParams) -> Path:
    """The checkpoint path; InputError when the package or the checkpoint is missing."""
    if importlib.util.find_spec("sam2") is None:
        raise InputError(f"mask.method is sam2 but the `sam2` package is not installed: "
                         f"{INSTALL_HINT}")  # fmt: skip
    if not p.sam2_checkpoint:
        raise InputError(
            f"mask.method is sam2 but mask.sam2_checkpoint is not set: {INSTALL_HINT}"
        )
    ckpt = Path(p.sam2_checkpoint)
    if not ckpt.is_file():
        raise InputError(f"SAM2 checkpoint {ckpt} not found: {INSTALL_HINT}")
    return ckpt


def _device(p: MaskParams) -> str:
    import torch

    if p.sam2_device != "auto":
        return p.sam2_device
    return "cuda" if torch.cuda.is_available() else "cpu"


def segment_sam2(
    images: list[np.ndarray], prompt_index: int, box_px: tuple[int, int, int, int], p: MaskParams
) -> list[np.ndarray]:
    """Bool [H, W] per image (BGR uint8, video order) from a box in image ``prompt_index``."""
    ckpt = check_available(p)
    import torch
    from sam2.build_sam import build_sam2_video_predictor

    device = _device(p)
    predictor = build_sam2_video_predictor(p.sam2_config, str(ckpt), device=device)
    masks: dict[int, np.ndarray] = {}
    with tempfile.TemporaryDirectory(prefix="nm_sam2_") as tmp:
        for i, image in enumerate(images):
            if not cv2.imwrite(str(Path(tmp) / f"{i:06d}.jpg"), image,
                               [cv2.IMWRITE_JPEG_QUALITY, 95]):  # fmt: skip
                raise OSError(f"could not write a frame for SAM2 in {tmp}")
        with torch.inference_mode():
            state = predictor.init_state(video_path=tmp)
            box = np.asarray(box_px, np.float32)
            predictor.add_new_points_or_box(state, frame_idx=prompt_index, obj_id=1, box=box)
            for reverse in (False, True):
                for idx, _, logits in predictor.propagate_in_video(
                    state, start_frame_idx=prompt_index, reverse=reverse
                ):
                    masks[int(idx)] = (logits[0] > 0.0).cpu().numpy().reshape(images[0].shape[:2])
    return [masks.get(i, np.zeros(images[0].shape[:2], bool)) for i in range(len(images))]
