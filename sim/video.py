"""Episode videos from rgb_array frames."""

from __future__ import annotations

import os
import tempfile
from pathlib import Path

import numpy as np


def write_video(frames: list[np.ndarray], path: Path, fps: int = 10) -> Path:
    """Write frames to a GIF (or MP4 if ``path`` ends in ``.mp4`` and ffmpeg is available).

    The file is written under a temporary name and renamed, so a reader never sees half of it.
    """
    import imageio.v3 as iio

    if not frames:
        raise ValueError("no frames to write")
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(dir=path.parent, suffix=path.suffix)
    os.close(fd)
    stack = np.stack([np.asarray(f, dtype=np.uint8) for f in frames])
    if path.suffix == ".gif":
        iio.imwrite(tmp, stack, duration=1000 / fps, loop=0)
    else:
        iio.imwrite(tmp, stack, fps=fps)
    os.replace(tmp, path)
    return path
