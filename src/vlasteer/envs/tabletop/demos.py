"""Demonstrations from the scripted expert, as arrays ready for behaviour cloning.

``collect_demos`` runs the noisy expert on a list of episode specs (in batches, vectorised) and
records every ``record_every``-th step: both camera images, the proprioceptive state, the prompt
the VLA should be trained with at that step, and the next H actions the expert actually executed
(an action chunk, padded at the end of the episode by repeating a stop action). Rows of failed
episodes are kept but flagged (``usable`` is False) so the caller decides, visibly, what to drop.

Prompt modes: ``"task"`` uses the episode's instruction (the nominal one unless the spec names a
paraphrase); ``"subtask"`` uses the subtask under way at that step, read from the simulator. Tasks
whose subtask-level data is withheld from the VLA (``Task.vla_subtask_data`` False, the paper's
Microwave) keep their task instruction in subtask mode; ``subtask_prompt`` says which rows did.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np

from vlasteer.environment import EpisodeSpec
from vlasteer.envs.tabletop.env import TabletopConfig
from vlasteer.envs.tabletop.env import TabletopEnv
from vlasteer.envs.tabletop.expert import ScriptedExpert
from vlasteer.errors import ConfigError

PROMPT_MODES = ("task", "subtask")


def collect_demos(
    specs: Sequence[EpisodeSpec],
    prompt_mode: str = "task",
    horizon: int = 10,
    record_every: int = 1,
    config: TabletopConfig | None = None,
    expert_noise: float = 0.3,
    expert_seed: int = 0,
    batch_size: int = 64,
    progress: bool = False,
) -> dict[str, object]:
    """Run the scripted expert on ``specs`` and return behaviour-cloning arrays.

    Returns, with N recorded steps over E = len(specs) episodes:
        agent_image (N, S, S, 3) uint8, wrist_image (N, S, S, 3) uint8, state (N, D) float32,
        actions (N, horizon, 3) float32: executed actions t .. t+horizon-1 (stop-padded),
        prompt: list[str] (N), subtask_prompt (N,) bool, episode (N,) int64 index into specs,
        step (N,) int64, task: list[str] (N), usable (N,) bool (its episode succeeded),
        episode_success (E,) bool, episode_length (E,) int64, specs: list[EpisodeSpec] (E).
    """
    specs = list(specs)
    if prompt_mode not in PROMPT_MODES:
        raise ConfigError(f"prompt_mode must be one of {PROMPT_MODES}, got {prompt_mode!r}")
    if horizon < 1:
        raise ConfigError(f"horizon must be >= 1, got {horizon}")
    if record_every < 1:
        raise ConfigError(f"record_every must be >= 1, got {record_every}")
    if batch_size < 1:
        raise ConfigError(f"batch_size must be >= 1, got {batch_size}")
    if not specs:
        raise ConfigError("collect_demos needs at least one EpisodeSpec")
    config = config or TabletopConfig()
    expert = ScriptedExpert(noise=expert_noise, seed=expert_seed)

    bar = None
    if progress:
        from tqdm.auto import tqdm

        bar = tqdm(total=len(specs), desc="demos", unit="ep")
    parts: list[dict] = []
    successes = np.zeros(len(specs), bool)
    lengths = np.zeros(len(specs), np.int64)
    for start in range(0, len(specs), batch_size):
        chunk = specs[start : start + batch_size]
        part, succ, length = _run_batch(chunk, start, prompt_mode, horizon, record_every, config, expert)
        parts.append(part)
        successes[start : start + len(chunk)] = succ
        lengths[start : start + len(chunk)] = length
        if bar is not None:
            bar.update(len(chunk))
            bar.set_postfix(success=f"{successes[: start + len(chunk)].mean():.2f}")
    if bar is not None:
        bar.close()

    out: dict[str, object] = {}
    for key in ("agent_image", "wrist_image", "state", "actions", "subtask_prompt", "episode", "step"):
        out[key] = np.concatenate([p[key] for p in parts])
    for key in ("prompt", "task"):
        out[key] = [s for p in parts for s in p[key]]
    out["usable"] = successes[out["episode"]]
    out["episode_success"] = successes
    out["episode_length"] = lengths
    out["specs"] = specs
    return out


def _run_batch(
    specs: list[EpisodeSpec],
    offset: int,
    prompt_mode: str,
    horizon: int,
    record_every: int,
    config: TabletopConfig,
    expert: ScriptedExpert,
) -> tuple[dict, np.ndarray, np.ndarray]:
    B = len(specs)
    env = TabletopEnv(B, config)
    env.reset(specs)
    infos = [env.info(i) for i in range(B)]
    use_subtask = np.array([prompt_mode == "subtask" and t.vla_subtask_data for t in env.tasks])
    T = max(info.max_steps for info in infos)
    actions = np.zeros((T, B, 3), np.float32)
    rec: dict[str, list] = {
        k: [] for k in ("agent_image", "wrist_image", "state", "prompt", "sub", "slot", "step")
    }
    t = 0
    while t < T and not env.done.all():
        live = ~env.done
        if t % record_every == 0:
            ids = np.nonzero(live)[0]
            obs = env.observe(ids)
            subtasks = env.current_subtask(ids) if use_subtask[ids].any() else None
            rec["agent_image"].append(obs["agent_image"])
            rec["wrist_image"].append(obs["wrist_image"])
            rec["state"].append(obs["state"])
            for j, i in enumerate(ids):
                rec["prompt"].append(subtasks[j] if use_subtask[i] else infos[i].instruction)
            rec["sub"].append(use_subtask[ids])
            rec["slot"].append(ids)
            rec["step"].append(np.full(ids.size, t))
        a = expert.act(env)
        actions[t] = a
        env.step(a)
        t += 1
    lengths = env.t.copy()
    success = env.success()
    slot = np.concatenate(rec["slot"]) if rec["slot"] else np.zeros(0, np.int64)
    step = np.concatenate(rec["step"]) if rec["step"] else np.zeros(0, np.int64)
    # Chunk (row) = executed actions step .. step+H-1 of its episode; past the end, a stop action
    # (no motion, the last grip command held) so a policy learns to stay put when done.
    idx = step[:, None] + np.arange(horizon)[None]
    end = lengths[slot][:, None]
    last = np.maximum(end - 1, 0)
    chunk = actions[np.minimum(idx, last), slot[:, None]]
    stop = actions[last[:, 0], slot].copy()
    stop[:, :2] = 0.0
    past = idx >= end
    chunk = np.where(past[..., None], stop[:, None, :], chunk)
    part = {
        "agent_image": np.concatenate(rec["agent_image"]),
        "wrist_image": np.concatenate(rec["wrist_image"]),
        "state": np.concatenate(rec["state"]),
        "actions": chunk.astype(np.float32),
        "subtask_prompt": np.concatenate(rec["sub"]),
        "episode": (slot + offset).astype(np.int64),
        "step": step.astype(np.int64),
        "prompt": rec["prompt"],
        "task": [specs[i].task for i in slot],
    }
    return part, success, lengths
