"""Fit any camera frame to the model's input size: deterministic center crop to the aspect, then resize."""

from __future__ import annotations

import cv2
import numpy as np


def check_image(image: np.ndarray, name: str = "image") -> None:
    """Raise ValueError unless `image` is a uint8 (H, W, 3) RGB array."""
    if not isinstance(image, np.ndarray):
        raise ValueError(f"{name}: expected a numpy uint8 array of shape (H, W, 3), got {type(image).__name__}")
    if image.ndim != 3 or image.shape[2] != 3 or image.shape[0] < 1 or image.shape[1] < 1:
        raise ValueError(f"{name}: expected shape (H, W, 3), got {image.shape}")
    if image.dtype != np.uint8:
        raise ValueError(f"{name}: expected dtype uint8, got {image.dtype}")


def crop_box(src_w: int, src_h: int, width: int, height: int) -> tuple[int, int, int, int]:
    """(x0, y0, w, h) of the centred crop of a src_w x src_h frame with the target's aspect ratio."""
    if src_w * height > width * src_h:  # too wide: keep the full height
        w = max(1, min(src_w, round(src_h * width / height)))
        return (src_w - w) // 2, 0, w, src_h
    h = max(1, min(src_h, round(src_w * height / width)))
    return 0, (src_h - h) // 2, src_w, h


def fit_image(image: np.ndarray, width: int, height: int) -> np.ndarray:
    """uint8 (H, W, 3) -> uint8 (height, width, 3): centre crop to width:height, then resize.

    INTER_AREA when shrinking (no aliasing), bicubic when enlarging; an already fitting frame is copied.
    A 1600x900 nuScenes frame and a 256x144 built-in frame both work, as does any other size.
    """
    check_image(image)
    if width < 1 or height < 1:
        raise ValueError(f"target size: expected width, height >= 1, got {width}x{height}")
    x0, y0, w, h = crop_box(image.shape[1], image.shape[0], width, height)
    crop = image[y0:y0 + h, x0:x0 + w]
    if (w, h) == (width, height):
        return crop.copy()  # never hand back a view of the caller's buffer
    crop = np.ascontiguousarray(crop)
    interp = cv2.INTER_AREA if w * h > width * height else cv2.INTER_CUBIC
    return cv2.resize(crop, (width, height), interpolation=interp)
