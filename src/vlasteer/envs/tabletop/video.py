"""Save rollouts as video: mp4 through imageio-ffmpeg, or gif through Pillow.

Frames are (T, H, W, 3) uint8. ``tile`` puts the agent and wrist views side by side; ``upscale``
enlarges small renders with nearest-neighbour so the pixels stay crisp.
"""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path

import numpy as np

from vlasteer.errors import VlasteerError

VIDEO_SUFFIXES = (".mp4", ".gif")


def tile(*views: np.ndarray) -> np.ndarray:
    """Views (T, H, W, 3) of equal height -> (T, H, sum W + gaps, 3), separated by 2-pixel white bars."""
    T, H = views[0].shape[:2]
    bar = np.full((T, H, 2, 3), 255, np.uint8)
    parts = []
    for i, v in enumerate(views):
        if i:
            parts.append(bar)
        parts.append(v)
    return np.concatenate(parts, axis=2)


def upscale(frames: np.ndarray, factor: int) -> np.ndarray:
    return frames.repeat(factor, axis=-3).repeat(factor, axis=-2) if factor > 1 else frames


def save_video(
    frames: np.ndarray | Sequence[np.ndarray], path: str | Path, fps: int = 20, scale: int = 4
) -> Path:
    """Write ``frames`` (T, H, W, 3) uint8 to ``path`` (.mp4 or .gif); returns the path."""
    path = Path(path)
    if path.suffix not in VIDEO_SUFFIXES:
        raise VlasteerError(f"video path must end in one of {VIDEO_SUFFIXES}, got {path.name!r}")
    frames = np.asarray(frames)
    if frames.ndim != 4 or frames.shape[-1] != 3 or frames.dtype != np.uint8 or len(frames) == 0:
        raise VlasteerError(
            f"frames must be (T, H, W, 3) uint8 with T >= 1, got {frames.shape} {frames.dtype}"
        )
    frames = upscale(frames, scale)
    # Codecs want even sizes.
    h, w = frames.shape[1] - frames.shape[1] % 2, frames.shape[2] - frames.shape[2] % 2
    frames = np.ascontiguousarray(frames[:, :h, :w])
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(path.stem + ".tmp" + path.suffix)
    if path.suffix == ".mp4":
        import imageio.v2 as imageio

        with imageio.get_writer(tmp, fps=fps, codec="libx264", quality=8, macro_block_size=1) as writer:
            for f in frames:
                writer.append_data(f)
    else:
        from PIL import Image

        images = [Image.fromarray(f) for f in frames]
        images[0].save(
            tmp, save_all=True, append_images=images[1:], duration=max(1, round(1000 / fps)), loop=0
        )
    tmp.replace(path)
    return path
