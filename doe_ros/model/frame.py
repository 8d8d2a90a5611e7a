"""The model's view of one camera frame (the input unit of every DoeWorldModel task)."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True)
class Frame:
    """One front-camera frame: RGB image, acquisition stamp and ego motion since the previous frame.

    `ego_motion` is `(dx, dy, dyaw)` in the previous frame's ego frame (x forward, y left, yaw CCW,
    metres/radians), or None when unknown (first frame of a stream).
    """

    image: np.ndarray
    stamp_ns: int
    ego_motion: np.ndarray | None = None
