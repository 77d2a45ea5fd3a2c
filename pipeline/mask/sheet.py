"""Contact sheet: a grid of small frames with their masks, to check a video at a glance."""

from __future__ import annotations

import cv2
import numpy as np

TINT_BGR = (40, 40, 220)  # background tinted red: what the mask leaves out shows at once
OUTLINE_BGR = (60, 255, 60)
FLAG_BGR = (0, 200, 255)


def tile(image: np.ndarray, mask: np.ndarray, width_px: int, label: str, flagged: bool):
    """One frame: background darkened and tinted, the mask's outline, the frame's label."""
    scale = width_px / image.shape[1]
    size = (width_px, max(1, int(round(image.shape[0] * scale))))
    small = cv2.resize(image, size, interpolation=cv2.INTER_AREA)
    m = cv2.resize(mask.astype(np.uint8), size, interpolation=cv2.INTER_NEAREST).astype(bool)
    out = small.copy()
    out[~m] = (0.45 * small[~m] + 0.55 * np.array(TINT_BGR)).astype(np.uint8)
    contours, _ = cv2.findContours(m.astype(np.uint8), cv2.RETR_EXTERNAL, cv2.CHAIN_APPROX_NONE)
    cv2.drawContours(out, contours, -1, OUTLINE_BGR, 1)
    colour = FLAG_BGR if flagged else (255, 255, 255)
    cv2.putText(out, label, (3, 12), cv2.FONT_HERSHEY_SIMPLEX, 0.35, (0, 0, 0), 2, cv2.LINE_AA)
    cv2.putText(out, label, (3, 12), cv2.FONT_HERSHEY_SIMPLEX, 0.35, colour, 1, cv2.LINE_AA)
    if flagged:
        cv2.rectangle(out, (0, 0), (size[0] - 1, size[1] - 1), FLAG_BGR, 2)
    return out


def contact_sheet(
    images: list[np.ndarray],
    masks: list[np.ndarray],
    labels: list[str],
    flagged: list[bool],
    tile_px: int = 160,
    max_tiles: int = 24,
) -> np.ndarray:
    """BGR uint8 grid of up to ``max_tiles`` frames spread evenly over the video."""
    n = len(images)
    if n == 0:
        raise ValueError("no frames for a contact sheet")
    pick = np.unique(np.linspace(0, n - 1, min(n, max_tiles)).round().astype(int))
    tiles = [tile(images[i], masks[i], tile_px, labels[i], flagged[i]) for i in pick]
    h = max(t.shape[0] for t in tiles)
    tiles = [cv2.copyMakeBorder(t, 0, h - t.shape[0], 0, 0, cv2.BORDER_CONSTANT) for t in tiles]
    cols = int(np.ceil(np.sqrt(len(tiles) * 1.5)))
    rows = int(np.ceil(len(tiles) / cols))
    blank = np.zeros_like(tiles[0])
    tiles += [blank] * (rows * cols - len(tiles))
    grid = [np.concatenate(tiles[r * cols:(r + 1) * cols], 1) for r in range(rows)]
    return np.concatenate(grid, 0)


def encode_jpeg(image: np.ndarray, quality: int = 70) -> bytes:
    ok, buf = cv2.imencode(".jpg", image, [cv2.IMWRITE_JPEG_QUALITY, quality])
    if not ok:
        raise OSError("could not encode the contact sheet")
    return buf.tobytes()
