"""Texture lookups shared by the renderers (synthetic scene, mesh rerender, frame baking)."""

from __future__ import annotations

import cv2
import numpy as np


def to_uint8(rgb: np.ndarray) -> np.ndarray:
    """float [.., C] in [0, 1] -> uint8, rounded."""
    return np.clip(rgb * 255.0 + 0.5, 0, 255).astype(np.uint8)


def rgba8(img: np.ndarray) -> np.ndarray:
    """float [.., 3] in [0, 1] -> uint8 [.., 4]: cv2.remap's fastest texture layout."""
    out = np.zeros((*img.shape[:-1], 4), np.uint8)
    out[..., :3] = np.clip(img * 255.0 + 0.5, 0, 255)
    return out


def lookup(texture: np.ndarray, col: np.ndarray, row: np.ndarray) -> np.ndarray:
    """Bilinear texels [N, C] at flat float texel coordinates (texel centres at integers)."""
    n = col.size
    if n == 0:
        return np.zeros((0, texture.shape[2]), texture.dtype)
    width = 2048  # cv2.remap wants both map sides < 32767: fold the flat list into rows
    rows = -(-n // width)
    maps = np.zeros((2, rows * width), np.float32)
    maps[0, :n], maps[1, :n] = col.reshape(-1), row.reshape(-1)
    out = cv2.remap(texture, maps[0].reshape(rows, width), maps[1].reshape(rows, width),
                    cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE)  # fmt: skip
    return out.reshape(-1, texture.shape[2])[:n]
