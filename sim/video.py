"""Episode videos from rgb_array frames."""

from __future__ import annotations

from pathlib import Path

import numpy as np


def write_video(frames: list[np.ndarray], path: Path, fps: int = 10) -> Path:
    """Write frames to a GIF (or MP4 if ``path`` ends in ``.mp4`` and ffmpeg is available).

    The file is written under a temporary name and renamed, so a reader never sees half of it.
    """
    import imageio.v3 as iio

    from sim.files import atomic_write

    if not frames:
        raise ValueError("no frames to write")
    path = Path(path)
    stack = np.stack([np.asarray(f, dtype=np.uint8) for f in frames])
    if path.suffix == ".gif":
        return atomic_write(path, lambda tmp: iio.imwrite(tmp, stack, duration=1000 / fps, loop=0))
    return atomic_write(path, lambda tmp: iio.imwrite(tmp, stack, fps=fps))
