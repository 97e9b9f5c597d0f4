"""``RolloutConfig``: how the rollout engine runs episodes (replan steps, limits, retries, recording, progress).

The engine that reads it is ``rollout.py`` (``run_episodes``); what each episode returns, and the
success-rate summaries over them, are in ``episode_results.py``.
"""

from __future__ import annotations

from dataclasses import dataclass

from vlasteer.errors import ConfigError


@dataclass(frozen=True)
class RolloutConfig:
    """How episodes are rolled out; every field has a default that reads the rest from the VLA and env."""

    replan_steps: int | None = None
    """h: actions executed per chunk before replanning; None = the VLA's ``metadata.replan_steps``."""
    max_steps: int | None = None
    """Cut episodes off after this many control steps; None = each env slot's ``info.max_steps``."""
    max_attempts: int = 3
    """Attempts per episode when infrastructure faults occur (1 = no retry)."""
    max_consecutive_vla_failures: int = 10
    """Stop the run (``VLAUnavailableError``) after this many VLA calls in a row fail: the server is down,
    and recording every remaining episode as an error would help nobody. Finished episodes are kept."""
    record_frames: bool = False
    """Keep the agent-view frame of every replan step (uint8) in ``EpisodeResult.frames``."""
    frame_key: str = "agent_image"
    """Observation key recorded as frames."""
    record_steps: bool = False
    """Keep per-step observations and executed actions (``EpisodeResult.steps``), e.g. for LeRobot export.
    This renders every step, not only at replans, so it is slower."""
    record_subtasks: bool | None = None
    """Record ``env.current_subtask()`` at each replan step; None = when the env is a ``SubtaskOracle``."""
    align_replans: bool = True
    """Delay a refill by up to h - 1 steps so every slot replans on the same steps (bigger VLA batches)."""
    rng_seed: int = 0
    """Mixed into every VLA noise seed: two runs with different ``rng_seed`` sample different noise."""
    progress: bool = True
    """Show a tqdm bar: episodes done/total, success so far, errors, episodes/s, ETA."""
    summary: bool = True
    """With ``progress``: print a one-screen summary (success ± s.e. per task, errors) to stderr at the end."""
    summary_by: tuple[str, ...] = ("task",)
    """Spec fields the summary groups by (any of task, condition, perturbation)."""

    def __post_init__(self) -> None:
        if self.replan_steps is not None and self.replan_steps < 1:
            raise ConfigError(
                f"replan_steps must be >= 1 (or None to use the VLA's), got {self.replan_steps}"
            )
        if self.max_steps is not None and self.max_steps < 1:
            raise ConfigError(f"max_steps must be >= 1 (or None to use the env's), got {self.max_steps}")
        if self.max_attempts < 1:
            raise ConfigError(f"max_attempts must be >= 1, got {self.max_attempts}")
        if self.max_consecutive_vla_failures < 1:
            raise ConfigError(
                f"max_consecutive_vla_failures must be >= 1, got {self.max_consecutive_vla_failures}"
            )
