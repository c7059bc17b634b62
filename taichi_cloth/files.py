"""Writing files: atomically (a crash never leaves half a file) and videos with OpenCV."""
import math
import os
from pathlib import Path

import cv2
import numpy as np


def atomic_write(path: str | Path, write, mode: str = "wb") -> Path:
    """Call `write(file)` on a temporary file beside `path`, then rename it into place: readers see
    the old file or the new one, never half of one. The folder is made if missing."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(path.name + ".tmp")
    try:
        with open(tmp, mode) as f:
            write(f)
        os.replace(tmp, path)
    finally:
        if tmp.exists():
            tmp.unlink()
    return path


def write_image(image: np.ndarray, path: str | Path) -> Path:
    """Write an RGB image (H, W, 3) uint8 as PNG (or any format OpenCV knows by the suffix)."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    if not cv2.imwrite(str(path), cv2.cvtColor(np.ascontiguousarray(image), cv2.COLOR_RGB2BGR)):
        raise RuntimeError(f"OpenCV could not write {path}")
    return path


def write_video(frames, path: str | Path, fps: float = 2.0) -> Path:
    """Write RGB frames (each H x W x 3 uint8, all the same size) as an MP4 or GIF with OpenCV."""
    path = Path(path)
    suffix = path.suffix.lower()
    if len(frames) == 0:
        raise ValueError(f"no frames to write to {path}")
    if suffix not in (".mp4", ".gif"):
        raise ValueError(f"unsupported video format {suffix!r}: use .mp4 or .gif")
    path.parent.mkdir(parents=True, exist_ok=True)
    bgr = [cv2.cvtColor(np.ascontiguousarray(f), cv2.COLOR_RGB2BGR) for f in frames]
    if suffix == ".mp4":
        h, w = bgr[0].shape[:2]
        writer = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*"mp4v"), fps, (w, h))
        if not writer.isOpened():
            raise RuntimeError(f"OpenCV could not open an MP4 writer for {path}")
        for f in bgr:
            writer.write(f)
        writer.release()
    else:
        animation = cv2.Animation()
        animation.frames = bgr
        animation.durations = [int(math.ceil(1000 / fps))] * len(bgr)
        if not cv2.imwriteanimation(str(path), animation):
            raise RuntimeError(f"OpenCV could not write the GIF {path}")
    return path
