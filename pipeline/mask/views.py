"""What every mask method works on: the frames of one video with their cameras."""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

from pipeline.cameras import CameraSet, Intrinsics
from pipeline.projection import project


@dataclass
class View:
    """One frame: image and camera (world = board frame in metres, or the cameras' units)."""

    name: str
    image: np.ndarray  # [H, W, 3] uint8 BGR (OpenCV order)
    intr: Intrinsics
    cam_from_world: np.ndarray  # [4, 4]

    @property
    def shape(self) -> tuple[int, int]:
        return self.image.shape[0], self.image.shape[1]

    @property
    def center(self) -> np.ndarray:  # [3] camera centre in world
        r, t = self.cam_from_world[:3, :3], self.cam_from_world[:3, 3]
        return -r.T @ t

    @property
    def axis(self) -> np.ndarray:  # [3] optical axis (camera +z) in world
        return self.cam_from_world[2, :3] / np.linalg.norm(self.cam_from_world[2, :3])


def views_from_cameras(cameras: CameraSet, images: dict[str, np.ndarray]) -> list[View]:
    """Views of the frames that have both an image and a camera, in camera order."""
    return [
        View(n, images[n], cameras.intrinsics_of(i), cameras.cam_from_world[i])
        for i, n in enumerate(cameras.names)
        if n in images
    ]


def project_to_pixels(points: np.ndarray, view: View) -> tuple[np.ndarray, np.ndarray]:
    """Integer pixels (col, row) [M, 2] of the points [N, 3] that land in the image, and
    which points those are (bool [N])."""
    h, w = view.shape
    uv, depth = project(points, view.intr, view.cam_from_world)
    pix = np.floor(uv + 0.5).astype(np.int64)  # pixel centres at integers
    ok = (depth > 0) & (pix[:, 0] >= 0) & (pix[:, 0] < w) & (pix[:, 1] >= 0) & (pix[:, 1] < h)
    return pix[ok], ok


def splat(points: np.ndarray, view: View, radius_px: int = 0) -> np.ndarray:
    """Bool [H, W]: pixels hit by the projected points, dilated by ``radius_px``."""
    out = np.zeros(view.shape, np.uint8)
    pix, _ = project_to_pixels(points, view)
    out[pix[:, 1], pix[:, 0]] = 1
    return dilate(out.astype(bool), radius_px)


def disc(radius_px: int) -> np.ndarray:
    return cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (2 * radius_px + 1,) * 2)


def dilate(mask: np.ndarray, radius_px: int) -> np.ndarray:
    if radius_px <= 0:
        return mask.copy()
    return cv2.dilate(mask.astype(np.uint8), disc(radius_px)).astype(bool)


def erode(mask: np.ndarray, radius_px: int) -> np.ndarray:
    if radius_px <= 0:
        return mask.copy()
    # Outside the image counts as background: an object cut by the border erodes there
    # too, which keeps "sure foreground" away from pixels we know nothing about.
    return cv2.erode(mask.astype(np.uint8), disc(radius_px), borderType=cv2.BORDER_CONSTANT,
                     borderValue=0).astype(bool)  # fmt: skip


def iou(a: np.ndarray, b: np.ndarray) -> float:
    """Intersection over union of two bool masks (1 when both are empty)."""
    union = np.logical_or(a, b).sum()
    return 1.0 if union == 0 else float(np.logical_and(a, b).sum() / union)


def scene_centre(views: list[View]) -> np.ndarray:
    """The point the optical axes pass closest to (least squares): what the camera looks at."""
    a, b = np.zeros((3, 3)), np.zeros(3)
    for v in views:
        p = np.eye(3) - np.outer(v.axis, v.axis)  # projector orthogonal to the axis
        a += p
        b += p @ v.center
    return np.linalg.lstsq(a, b, rcond=None)[0]
