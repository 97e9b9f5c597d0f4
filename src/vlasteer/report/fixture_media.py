"""The fixture run's small episode store: framed base and steered episodes of the same specs, for the clips.

``write_fixture(..., media=True)`` calls ``write_media``; the frames are drawn here (a gripper carrying a
cube towards a basket, or missing it), so the report's side-by-side GIFs have something to show.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np


def _frames(rng: np.random.Generator, steps: int, success: bool, size: int = 64) -> np.ndarray:
    """(R, S, S, 3) uint8: a grey gripper carrying a green cube towards a blue basket (or missing it)."""
    frames = np.zeros((steps, size, size, 3), np.uint8)
    frames[:] = (176, 140, 100)
    start, goal = np.array([12.0, 46.0]), np.array([48.0, 16.0])
    if not success:
        goal = goal + rng.normal(0, 1, 2) * 4 + np.array([-22.0, 20.0])
    for t in range(steps):
        f = frames[t]
        f[8:26, 40:58] = (60, 90, 200)  # basket
        pos = start + (goal - start) * min(1.0, t / max(1, steps - 3))
        y, x = (round(v) for v in pos)
        f[max(0, y - 4) : y + 4, max(0, x - 4) : x + 4] = (40, 170, 60)
        f[max(0, y - 7) : y - 4, max(0, x - 6) : x + 6] = (90, 90, 90)
    return frames


def write_media(run_dir: Path, rng: np.random.Generator) -> None:
    """A small episode store: base and steered episodes of the same specs, one of them refused."""
    from vlasteer.environment import EpisodeSpec
    from vlasteer.rollouts.episode_results import EpisodeResult
    from vlasteer.rollouts.store import EpisodeStore

    cases = [  # (task, seed, base success, steered success, gate)
        ("cube_sort", 0, False, True, True),
        ("cube_mug", 1, True, True, True),
        ("microwave", 2, True, True, False),
    ]
    with EpisodeStore(run_dir / "store") as store:
        for i, (task, seed, base_ok, steer_ok, gate) in enumerate(cases):
            spec = EpisodeSpec(task, "viewpoint", seed, "nominal")
            instruction = f"do the {task.replace('_', ' ')} task"
            for job, ok, g, prompt in (
                ("evaluate/VLA", base_ok, None, instruction),
                ("evaluate/CP", steer_ok, gate, "pick up the green cube" if gate else instruction),
            ):
                frames = _frames(rng, 12, ok)
                result = EpisodeResult(
                    index=i,
                    spec=spec,
                    instruction=instruction,
                    success=ok,
                    length=60,
                    prompts=[prompt] * 12,
                    vla_ms=[6.0] * 12,
                    lfp_ms=[0.0 if g is None else 20.0] * 12,
                    env_ms=[1.0] * 12,
                    gate=g,
                    replan_steps=5,
                    frames=frames,
                )
                store.append(job, result)
