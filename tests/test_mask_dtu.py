"""Box mode on real photos: DTU scan 37 (49 views, known cameras, given masks).

The box is the bounding box of the given mask of one frame; the cameras come from
cameras_sphere.npz (millimetres, no board: no table plane, no SfM points). Masks are
scored against DTU's at the working size.
"""

from __future__ import annotations

import cv2
import numpy as np
import pytest

from pipeline.io.cameras import read_cameras_npz
from pipeline.mask import segment_video
from pipeline.mask.views import View, iou
from pipeline.params import MaskBox, MaskParams
from tests._shared import require_shared

# Every DTU view has the object (the brick) running off the image: keep cropped views.
DTU_PARAMS = MaskParams(method="box", out_of_view_border_frac=1.0)


def dtu_views(width_px: int, step: int):
    root = require_shared("real", "dtu_scan37")
    cams = read_cameras_npz(root / "cameras_sphere.npz", (1600, 1200))
    scale = width_px / 1600
    views, truth = [], []
    for i in range(0, len(cams), step):
        image = cv2.imread(str(root / "image_jpg" / f"{i:06d}.jpg"))
        image = cv2.resize(image, None, fx=scale, fy=scale, interpolation=cv2.INTER_AREA)
        given = cv2.imread(str(root / "mask" / f"{i:03d}.png"), cv2.IMREAD_GRAYSCALE)
        given = cv2.resize(given, image.shape[1::-1], interpolation=cv2.INTER_AREA) > 127
        k = cams.intrinsics_of(i).scaled(scale)
        views.append(View(f"{i:06d}.png", image, k, cams.cam_from_world[i]))
        truth.append(given)
    return views, truth


def box_of(mask: np.ndarray) -> tuple[int, int, int, int]:
    ys, xs = np.nonzero(mask)
    return int(xs.min()), int(ys.min()), int(xs.max()), int(ys.max())


def run(width_px: int, step: int, p: MaskParams = DTU_PARAMS) -> np.ndarray:
    views, truth = dtu_views(width_px, step)
    box = MaskBox(frame=views[0].name, box_px=box_of(truth[0]))
    res = segment_video(views, p, box=box)
    return np.array([iou(m, t) for m, t in zip(res.masks, truth, strict=True)])


def test_dtu_box_mode_small():
    """320 x 240, every third view (17), a coarser hull: the default suite's check (~15 s)."""
    ious = run(320, 3, DTU_PARAMS.model_copy(update={"voxels": 96}))
    assert ious.mean() >= 0.90, np.round(ious, 3)


@pytest.mark.slow
def test_dtu_box_mode_800px_all_views():
    ious = run(800, 1)
    assert ious.mean() >= 0.90, np.round(ious, 3)
