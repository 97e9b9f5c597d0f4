"""Side-by-side rollout GIFs for the report: the base VLA against the steered VLA on the same episode.

``make_side_by_side(frames_a, frames_b, labels, path)`` is the helper stages call to write one. The
report also builds a few itself from the episode store (``<run>/store``): it pairs episodes of the
same spec (task, condition, seed, perturbation) where one ran on the plain instruction (no gate) and
one ran under a gate (``Steered``), and prefers a pair where steering was refused, one where
steering turned a failure into a success, and one more. GIFs already in ``<run>/report/media`` are
shown as they are.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from vlasteer.envs.tabletop.video import save_video
from vlasteer.envs.tabletop.video import tile
from vlasteer.envs.tabletop.video import upscale
from vlasteer.errors import VlasteerError

LABEL_HEIGHT = 14
"""Pixels of caption bar above each view, at the frames' own resolution times ``scale``."""


def _caption(text: str, width: int, height: int, ok: bool | None) -> np.ndarray:
    from PIL import Image
    from PIL import ImageDraw

    colour = {True: (30, 120, 40), False: (150, 30, 30), None: (40, 40, 40)}[ok]
    img = Image.new("RGB", (width, height), colour)
    draw = ImageDraw.Draw(img)
    draw.text((3, max(0, (height - 11) // 2)), text, fill=(255, 255, 255))
    return np.asarray(img)


def _pad(frames: np.ndarray, length: int) -> np.ndarray:
    """Hold the last frame so both sides last ``length`` frames."""
    if len(frames) >= length:
        return frames
    return np.concatenate([frames, np.repeat(frames[-1:], length - len(frames), axis=0)])


def make_side_by_side(
    frames_a: np.ndarray,
    frames_b: np.ndarray,
    labels: Sequence[str],
    path: str | Path,
    *,
    fps: int = 4,
    scale: int = 3,
    outcomes: Sequence[bool | None] = (None, None),
) -> Path:
    """Write ``frames_a`` and ``frames_b`` (T, H, W, 3) uint8 side by side, each under its label, to ``path``.

    The shorter rollout holds its last frame. ``outcomes`` (success per side, or None) colours the
    caption bars green or red. ``path`` ends in .gif or .mp4; ``fps`` is frames per second of the
    stored frames (replan-step frames: 20 Hz / h = 4 by default).
    """
    if len(labels) != 2:
        raise VlasteerError(f"labels must be two strings (left, right), got {list(labels)!r}")
    views = []
    for name, frames in (("frames_a", frames_a), ("frames_b", frames_b)):
        frames = np.asarray(frames)
        if frames.ndim != 4 or frames.shape[-1] != 3 or frames.dtype != np.uint8 or len(frames) == 0:
            raise VlasteerError(
                f"{name} must be (T, H, W, 3) uint8 with T >= 1, got {frames.shape} {frames.dtype}"
            )
        views.append(upscale(frames, scale))
    if views[0].shape[1] != views[1].shape[1]:
        raise VlasteerError(
            f"both rollouts need the same frame height, got {views[0].shape[1]} and {views[1].shape[1]} "
            "(pass frames rendered at the same image size)"
        )
    length = max(len(v) for v in views)
    captioned = []
    for view, label, ok in zip(views, labels, outcomes, strict=False):
        view = _pad(view, length)
        bar = _caption(str(label), view.shape[2], LABEL_HEIGHT * max(1, scale // 2 + 1), ok)
        captioned.append(np.concatenate([np.repeat(bar[None], length, axis=0), view], axis=1))
    return save_video(tile(*captioned), path, fps=fps, scale=1)


@dataclass(frozen=True)
class Clip:
    path: Path
    title: str
    caption: str


def _outcome(ok: bool) -> str:
    return "success" if ok else "failure"


def clips_from_store(run_dir: Path, media_dir: Path, limit: int = 3) -> list[Clip]:
    """Build up to ``limit`` base-vs-steered GIFs from ``<run>/store`` into ``media_dir`` (none without frames)."""
    store_dir = run_dir / "store"
    if not (store_dir / "episodes").is_dir():
        return []
    from vlasteer.rollouts.store import EpisodeStore

    store = EpisodeStore(store_dir)
    df = store.episodes()
    if df.empty or "frames_path" not in df:
        return []
    df = df[df["frames_path"].notna()]
    if df.empty:
        return []
    spec_cols = ["task", "condition", "seed", "perturbation"]
    steered = df[df["gate"].notna()]
    base = df[df["gate"].isna()]
    # A base episode runs the plain instruction at every step.
    base = base[
        [
            all(p == row.instruction for p in (row.prompts if row.prompts is not None else []))
            for row in base.itertuples()
        ]
    ]
    pairs = steered.merge(base, on=spec_cols, suffixes=("_s", "_b"))
    if pairs.empty:
        return []
    refused = pairs[~pairs["gate_s"].astype(bool)]
    rescued = pairs[
        pairs["gate_s"].astype(bool) & pairs["success_s"].astype(bool) & ~pairs["success_b"].astype(bool)
    ]
    chosen, used = [], set()
    for frame in (refused, rescued, pairs):
        for row in frame.itertuples():
            key = (row.key_s, row.key_b)
            if key not in used and len(chosen) < limit:
                chosen.append(row)
                used.add(key)
                break
    for row in pairs.itertuples():  # fill up to limit with the rest
        if len(chosen) >= limit:
            break
        if (row.key_s, row.key_b) not in used:
            chosen.append(row)
            used.add((row.key_s, row.key_b))
    clips = []
    for i, row in enumerate(chosen):
        frames_b, frames_s = store.load_frames(row.key_b), store.load_frames(row.key_s)
        right = "steered" if row.gate_s else "steering refused"
        name = f"{i:02d}_{row.task}_{row.condition}_{row.perturbation}_seed{row.seed}.gif"
        path = make_side_by_side(
            frames_b,
            frames_s,
            (f"base: {_outcome(row.success_b)}", f"{right}: {_outcome(row.success_s)}"),
            media_dir / name,
            outcomes=(bool(row.success_b), bool(row.success_s)),
        )
        prompts = list(row.prompts_s) if row.prompts_s is not None else []
        distinct = list(dict.fromkeys(prompts))
        shown = "; ".join(f"“{p}”" for p in distinct[:3]) + (" …" if len(distinct) > 3 else "")
        caption = (
            f"{row.task}, condition {row.condition}, instruction {row.perturbation}, seed {row.seed}. "
            f"Left: the VLA on the instruction “{row.instruction_b}” ({row.job_b}). "
            f"Right ({row.job_s}): the gate {'steered' if row.gate_s else 'refused to steer'}; prompts: {shown}."
        )
        clips.append(Clip(path, f"{row.task} / {row.condition}: {right}", caption))
    return clips


def existing_clips(media_dir: Path) -> list[Clip]:
    """GIFs (and mp4s) that stages put directly in ``media_dir`` (not its subfolders)."""
    found = sorted(p for p in media_dir.glob("*") if p.suffix in (".gif", ".mp4") and p.is_file())
    return [Clip(p, p.stem.replace("_", " "), f"{p.name} from {media_dir}") for p in found]


def size_mb(path: Path) -> float:
    return path.stat().st_size / 2**20 if path.exists() else math.nan
