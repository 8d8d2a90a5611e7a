"""Video files of episodes: MP4 (OpenCV `mp4v`, works offline) or GIF (Pillow), plus side-by-side frames."""

from __future__ import annotations

from pathlib import Path
from typing import Sequence

import cv2
import numpy as np

FOURCC = "mp4v"
FORMATS = ("mp4", "gif")
LABEL_HEIGHT = 14  # px strip above each panel for its label


def side_by_side(panels: Sequence[np.ndarray], labels: Sequence[str] = (), height: int = 144) -> np.ndarray:
    """RGB panels scaled to `height` (nearest, so small imagined frames stay crisp), labelled, left to right."""
    out = []
    for i, panel in enumerate(panels):
        panel = np.asarray(panel, dtype=np.uint8)
        width = max(1, int(round(panel.shape[1] * height / panel.shape[0])))
        scaled = cv2.resize(panel, (width, height), interpolation=cv2.INTER_NEAREST)
        strip = np.zeros((LABEL_HEIGHT, width, 3), np.uint8)
        if i < len(labels):
            cv2.putText(strip, labels[i], (2, LABEL_HEIGHT - 3), cv2.FONT_HERSHEY_SIMPLEX, 0.35, (255, 255, 255), 1,
                        cv2.LINE_AA)
        out.append(np.vstack([strip, scaled]))
    return np.hstack(out)


def write_video(path: str | Path, frames: Sequence[np.ndarray], fps: float = 2.0) -> Path:
    """Write RGB frames (same size) to `path`; the suffix picks MP4 (.mp4) or GIF (.gif)."""
    path = Path(path)
    if not frames:
        raise ValueError(f"no frames to write to {path}")
    fmt = path.suffix.lstrip(".").lower()
    if fmt not in FORMATS:
        raise ValueError(f"video {path}: suffix must be one of {', '.join('.' + f for f in FORMATS)}")
    shape = frames[0].shape
    if any(f.shape != shape for f in frames):
        raise ValueError(f"video {path}: frames differ in size; expected all {shape}")
    path.parent.mkdir(parents=True, exist_ok=True)
    if fmt == "gif":
        from PIL import Image

        images = [Image.fromarray(np.asarray(f, dtype=np.uint8)) for f in frames]
        images[0].save(path, save_all=True, append_images=images[1:], duration=int(1000 / fps), loop=0)
        return path
    # mp4v needs even sizes on some decoders; pad by one pixel where needed.
    h, w = shape[0] + shape[0] % 2, shape[1] + shape[1] % 2
    writer = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*FOURCC), float(fps), (w, h))
    if not writer.isOpened():
        raise RuntimeError(f"OpenCV cannot open an {FOURCC} writer for {path}; use a .gif path instead")
    try:
        for f in frames:
            padded = np.zeros((h, w, 3), np.uint8)
            padded[: shape[0], : shape[1]] = f
            writer.write(cv2.cvtColor(padded, cv2.COLOR_RGB2BGR))
    finally:
        writer.release()
    return path


def read_video_frames(path: str | Path) -> int:
    """How many frames a written video holds (for checks and tests)."""
    path = Path(path)
    if path.suffix.lower() == ".gif":
        from PIL import Image

        with Image.open(path) as im:
            return int(getattr(im, "n_frames", 1))
    cap = cv2.VideoCapture(str(path))
    try:
        n = 0
        while cap.read()[0]:
            n += 1
        return n
    finally:
        cap.release()
