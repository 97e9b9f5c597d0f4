"""What the rollout engine returns: one ``EpisodeResult`` per episode, and success-rate summaries over them.

``summarize`` and ``format_summary`` group results by spec fields (success ± binomial s.e., errors
counted apart). The engine that produces the results is ``rollout.py``; its settings are
``RolloutConfig`` in ``rollout_config.py``.
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from vlasteer.environment import EpisodeSpec


@dataclass
class EpisodeResult:
    """One finished episode (the final attempt; earlier faulted attempts are listed in ``faults``)."""

    index: int
    """Position of the spec in the ``specs`` given to ``run_episodes``."""
    spec: EpisodeSpec
    instruction: str
    """The task instruction under the spec's semantic perturbation (what the base VLA is told)."""
    success: bool
    """The task's success predicate held; always False when ``error`` is set (and such episodes are excluded from rates)."""
    length: int
    """Control steps executed, wait steps excluded."""
    prompts: list[str]
    """The prompt given to the VLA at every replan step."""
    vla_ms: list[float]
    """Per replan step: wall time of the (batched) VLA call that produced the chunk."""
    lfp_ms: list[float]
    """Per replan step: wall time of the language source call (LFP and gate)."""
    env_ms: list[float]
    """Per replan step: wall time of the observe call plus the env steps that executed the chunk."""
    error: str | None = None
    """None, or the cause of the infrastructure fault that ended the last attempt."""
    attempts: int = 1
    faults: list[str] = dataclasses.field(default_factory=list)
    """The causes of every faulted attempt, in order (the last one equals ``error`` when it is set)."""
    gate: bool | None = None
    """``Steered`` only: True when the gate chose to steer."""
    psi: float | None = None
    """``Steered`` only: the improvement score ψ(o_0, task) behind the decision, when the gate exposes it."""
    subtasks: list[str] | None = None
    """Per replan step: the simulator's ground-truth subtask, when recorded."""
    replan_steps: int = 0
    """h used for this episode (prompt r covers control steps r*h .. r*h + h - 1)."""
    frames: np.ndarray | None = None
    """(R, S, S, 3) uint8: the agent view at each replan step, when ``record_frames``."""
    steps: dict[str, np.ndarray] | None = None
    """When ``record_steps``: observation keys (T, ...) before each action, and ``action`` (T, A) executed (clipped)."""

    @property
    def ok(self) -> bool:
        """Completed without an infrastructure fault (counts towards success rates)."""
        return self.error is None


# -- summaries -----------------------------------------------------------------------------------


@dataclass(frozen=True)
class GroupSummary:
    key: tuple[str, ...]
    episodes: int
    """Completed episodes (errors excluded)."""
    successes: int
    errors: int
    mean_success_length: float

    @property
    def rate(self) -> float:
        return self.successes / self.episodes if self.episodes else math.nan

    @property
    def stderr(self) -> float:
        n = self.episodes
        return math.sqrt(self.rate * (1 - self.rate) / n) if n else math.nan


def summarize(results: Sequence[EpisodeResult], by: Sequence[str] = ("task",)) -> list[GroupSummary]:
    """Success rate ± binomial standard error per group of spec fields; errored episodes are only counted as errors."""
    groups: dict[tuple[str, ...], list[EpisodeResult]] = {}
    for r in results:
        groups.setdefault(tuple(str(getattr(r.spec, f)) for f in by), []).append(r)
    out = []
    for key in sorted(groups):
        rs = groups[key]
        ok = [r for r in rs if r.ok]
        wins = [r.length for r in ok if r.success]
        out.append(
            GroupSummary(
                key, len(ok), len(wins), len(rs) - len(ok), float(np.mean(wins)) if wins else math.nan
            )
        )
    return out


def format_summary(results: Sequence[EpisodeResult], by: Sequence[str] = ("task",)) -> str:
    """A one-screen table: per group success ± s.e., episodes, errors, mean successful length; then totals."""
    rows = summarize(results, by)
    head = " / ".join(by)
    width = max([len(head), *(len(" / ".join(r.key)) for r in rows)])
    lines = [f"{head:<{width}}  success ± s.e.   n     errors  len(success)"]

    def line(name: str, g: GroupSummary) -> str:
        rate = f"{g.rate:6.3f} ± {g.stderr:5.3f}" if g.episodes else f"{'-':>6}   {'-':>5}"
        length = f"{g.mean_success_length:8.1f}" if g.successes else f"{'-':>8}"
        return f"{name:<{width}}  {rate}  {g.episodes:<5} {g.errors:<7} {length}"

    lines += [line(" / ".join(r.key), r) for r in rows]
    total = summarize(results, by=())
    if total:
        lines.append(line("all", total[0]))
    faulted = [r for r in results if not r.ok]
    if faulted:
        lines.append(
            f"{len(faulted)} episode(s) ended in infrastructure errors (excluded from rates); first: {faulted[0].error}"
        )
    return "\n".join(lines)
