"""Language sources: the prompt the VLA is given at each replan step of each episode.

The rollout engine asks a source for prompts only for the slots that replan now. A source is told
when a slot starts an episode (``reset``), then asked ``prompts(env, env_ids, obs, replan_index)``
with the freshly rendered observations of exactly those slots. Every source the paper uses is here:

- ``TaskInstruction``: the fixed task instruction (the base VLA);
- ``OpenLoopSequence``: a language sequence l_0:T indexed by replan step. Interactive search replays
  candidates this way. Rule for episodes that outlast the sequence: the last element is held;
- ``StaticRewrite``: one rewrite of the instruction held for the whole episode (the open-loop baseline);
- ``ClosedLoopLFP``: a language feedback policy generates l_t from the current observation;
- ``Steered``: a gate decides at o_0, per episode, between an inner source (the LFP) and the task
  instruction, and the decision is recorded;
- ``OracleSubtasks``: the simulator's ground-truth subtask (probe-vla, the oracle narrator).
"""

from __future__ import annotations

from collections.abc import Callable
from collections.abc import Mapping
from collections.abc import Sequence
from typing import NamedTuple
from typing import Protocol
from typing import runtime_checkable

import numpy as np

from vlasteer.environment import EnvInfo
from vlasteer.environment import EpisodeSpec
from vlasteer.environment import Observation
from vlasteer.environment import SubtaskOracle
from vlasteer.environment import VecEnv
from vlasteer.errors import ConfigError
from vlasteer.lfp_io import INITIAL_IMAGE
from vlasteer.lfp_io import PREVIOUS_LINE


class LanguageSourceError(RuntimeError):
    """An infrastructure fault while producing prompts (LFP server down, malformed LFP output).

    Like ``VLAError``, the rollout engine records it as the episode's error, never as a task failure.
    """


@runtime_checkable
class LanguageSource(Protocol):
    def reset(self, env_id: int, spec: EpisodeSpec, info: EnvInfo) -> None:
        """Slot ``env_id`` starts a new episode described by ``info``."""
        ...

    def prompts(
        self, env: VecEnv, env_ids: Sequence[int], obs: Observation, replan_index: Sequence[int]
    ) -> list[str]:
        """The prompt for each of ``env_ids`` at its ``replan_index`` (0 at o_0); ``obs`` rows match ``env_ids``."""
        ...

    def gate_decision(self, env_id: int) -> bool | None:
        """Whether the episode in ``env_id`` is steered (``Steered`` only; None for every other source)."""
        ...


def _check_prompts(out: Sequence[str], n: int, who: str) -> list[str]:
    out = list(out)
    if len(out) != n or not all(isinstance(s, str) for s in out):
        raise LanguageSourceError(
            f"{who} returned {len(out)} prompts of types {sorted({type(s).__name__ for s in out})}; expected {n} strings"
        )
    return out


class _PerSlot:
    """Keeps each slot's ``EnvInfo``; the base of the simple sources."""

    def __init__(self) -> None:
        self._info: dict[int, EnvInfo] = {}

    def reset(self, env_id: int, spec: EpisodeSpec, info: EnvInfo) -> None:
        self._info[env_id] = info

    def gate_decision(self, env_id: int) -> bool | None:
        return None

    def gate_score(self, env_id: int) -> float | None:
        return None

    def instruction(self, env_id: int) -> str:
        return self._info[env_id].instruction


class TaskInstruction(_PerSlot):
    """The instruction of the episode's spec (nominal or paraphrased), at every replan step."""

    def prompts(self, env, env_ids, obs, replan_index) -> list[str]:
        return [self.instruction(i) for i in env_ids]


class OpenLoopSequence(_PerSlot):
    """Replays l_0:T by replan step: step r gets ``sequence[min(r, T)]`` (episodes that outlast it hold the last).

    ``sequence`` is one sequence for every episode, or a mapping task name -> sequence for multi-task runs.
    """

    def __init__(self, sequence: Sequence[str] | Mapping[str, Sequence[str]]) -> None:
        super().__init__()
        if isinstance(sequence, str):
            raise ConfigError(
                "OpenLoopSequence needs a sequence of strings, got one string; use StaticRewrite for that"
            )
        self._by_task = {k: list(v) for k, v in sequence.items()} if isinstance(sequence, Mapping) else None
        self._one = None if self._by_task is not None else list(sequence)
        for name, seq in (self._by_task or {"sequence": self._one}).items():
            if not seq:
                raise ConfigError(
                    f"OpenLoopSequence: the sequence for {name!r} is empty; give at least one prompt"
                )

    def sequence_for(self, task: str) -> list[str]:
        if self._by_task is None:
            return self._one
        if task not in self._by_task:
            raise ConfigError(
                f"OpenLoopSequence has no sequence for task {task!r}; it has {sorted(self._by_task)}. Add one for every task you run"
            )
        return self._by_task[task]

    def reset(self, env_id: int, spec: EpisodeSpec, info: EnvInfo) -> None:
        self.sequence_for(spec.task)  # fail at the start of the run, not halfway through
        super().reset(env_id, spec, info)

    def prompts(self, env, env_ids, obs, replan_index) -> list[str]:
        out = []
        for i, r in zip(env_ids, replan_index, strict=True):
            seq = self.sequence_for(self._info[i].spec.task)
            out.append(seq[min(int(r), len(seq) - 1)])
        return out


class StaticRewrite(_PerSlot):
    """One rewrite of the instruction, held for the whole episode: a string, or task name -> string."""

    def __init__(self, rewrite: str | Mapping[str, str]) -> None:
        super().__init__()
        self._rewrite = rewrite

    def reset(self, env_id: int, spec: EpisodeSpec, info: EnvInfo) -> None:
        if isinstance(self._rewrite, Mapping) and spec.task not in self._rewrite:
            raise ConfigError(
                f"StaticRewrite has no rewrite for task {spec.task!r}; it has {sorted(self._rewrite)}"
            )
        super().reset(env_id, spec, info)

    def prompts(self, env, env_ids, obs, replan_index) -> list[str]:
        if isinstance(self._rewrite, str):
            return [self._rewrite] * len(env_ids)
        return [self._rewrite[self._info[i].spec.task] for i in env_ids]


class LanguagePolicyLike(Protocol):
    """What ``ClosedLoopLFP`` needs of a language feedback policy (the full seam is ``vlasteer.language_policy``)."""

    def generate(self, observations: Observation, tasks: Sequence[str]) -> list[str]: ...


class ClosedLoopLFP(_PerSlot):
    """l_t = LFP(o_t; task) at every replan step, batched over the replanning slots.

    The LFP is told the episode's instruction (under its semantic perturbation) as the task,
    ``observations["previous_line"]`` holds l_{t-1} ("" at an episode's first step), which only an LFP
    trained with ``sft.history`` reads, and ``observations["initial_agent_image"]`` the episode's first
    agent view, which only an LFP trained with ``sft.initial_view`` reads.
    Exceptions from the LFP and malformed output are infrastructure faults (``LanguageSourceError``).
    """

    def __init__(self, policy: LanguagePolicyLike) -> None:
        super().__init__()
        if not callable(getattr(policy, "generate", None)):
            raise ConfigError(
                f"ClosedLoopLFP needs an object with generate(observations, tasks); got {type(policy).__name__}"
            )
        self.policy = policy
        self._said: dict[int, str] = {}
        self._first: dict[int, np.ndarray] = {}

    def reset(self, env_id: int, spec: EpisodeSpec, info: EnvInfo) -> None:
        super().reset(env_id, spec, info)
        self._said[env_id] = ""
        self._first.pop(env_id, None)

    def prompts(self, env, env_ids, obs, replan_index) -> list[str]:
        tasks = [self.instruction(i) for i in env_ids]
        agent = np.asarray(obs["agent_image"]) if "agent_image" in obs else None
        if agent is not None:  # the first view of each episode is the one its first replan step saw
            for k, i in enumerate(env_ids):
                if i not in self._first:  # copied once per episode, not at every replan step
                    self._first[i] = agent[k].copy()
        obs = {**obs, PREVIOUS_LINE: np.array([self._said.get(i, "") for i in env_ids], dtype=np.str_)}
        if agent is not None:
            obs[INITIAL_IMAGE] = np.stack([self._first[i] for i in env_ids])
        try:
            out = self.policy.generate(obs, tasks)
        except LanguageSourceError:
            raise
        except Exception as err:  # a remote or learned LFP failing is an infrastructure fault
            raise LanguageSourceError(f"LFP generate failed: {type(err).__name__}: {err}") from err
        out = _check_prompts(out, len(env_ids), "LFP generate")
        self._said.update(zip(env_ids, out, strict=True))
        return out


Gate = Callable[[Observation, Sequence[str]], Sequence[bool]]
"""``gate(observations_0, tasks) -> steer?`` per row, batched over episodes that start together.

A gate may expose ``last_scores`` (ψ of its latest call, as ``calibration.ImprovementGate`` does);
``read_gate`` then reports ψ beside each decision.
"""


class GateResult(NamedTuple):
    """The gate's decisions for a batch of episodes at o_0, with ψ where the gate exposes it."""

    steer: list[bool]
    psi: list[float | None]


def read_gate(gate: Gate, decisions: Sequence[bool], n: int) -> GateResult:
    """Check that ``gate`` decided for all ``n`` episodes and pair each decision with its ψ (or None).

    The one place that reads a gate's output: ``Steered`` and the deployment's ``SteeredSource`` share it.
    """
    decisions = list(decisions)
    if len(decisions) != n:
        raise LanguageSourceError(f"gate returned {len(decisions)} decisions for {n} episodes")
    scores = list(getattr(gate, "last_scores", None) or [])
    psi = [float(s) for s in scores] if len(scores) == n else [None] * n
    return GateResult([bool(d) for d in decisions], psi)


class Steered(_PerSlot):
    """At o_0 the gate decides per episode: steer with ``inner`` (True) or pass the instruction through (False).

    The decision is made once, at replan index 0, and held for the episode; ``gate_decision`` reports it.
    A gate that raises or returns the wrong number of decisions is an infrastructure fault.
    Subclasses change how the gate and the inner source are called by overriding ``decide`` and
    ``steered_prompts`` (the deployment's ``SteeredSource`` adds a time budget and fall-backs there).
    """

    def __init__(self, inner: LanguageSource, gate: Gate) -> None:
        super().__init__()
        self.inner = inner
        self.gate = gate
        self._steer: dict[int, bool | None] = {}
        self._score: dict[int, float | None] = {}

    def reset(self, env_id: int, spec: EpisodeSpec, info: EnvInfo) -> None:
        super().reset(env_id, spec, info)
        self.inner.reset(env_id, spec, info)
        self._steer[env_id] = None
        self._score[env_id] = None

    def gate_decision(self, env_id: int) -> bool | None:
        return self._steer.get(env_id)

    def gate_score(self, env_id: int) -> float | None:
        """ψ(o_0, task) behind the decision, when the gate exposes it (``ImprovementGate.last_scores``)."""
        return self._score.get(env_id)

    def decide(self, env_ids: Sequence[int], obs: Observation) -> GateResult:
        """The gate's decisions for the episodes in ``env_ids``, at their o_0 (``obs`` rows match)."""
        tasks = [self.instruction(i) for i in env_ids]
        try:
            decisions = list(self.gate(obs, tasks))
        except Exception as err:
            raise LanguageSourceError(f"gate failed: {type(err).__name__}: {err}") from err
        return read_gate(self.gate, decisions, len(tasks))

    def steered_prompts(
        self, env: VecEnv, env_ids: Sequence[int], obs: Observation, replan_index: Sequence[int]
    ) -> list[str]:
        """The inner source's prompts for the steered episodes among the replanning ones."""
        return self.inner.prompts(env, env_ids, obs, replan_index)

    def prompts(self, env, env_ids, obs, replan_index) -> list[str]:
        env_ids = list(env_ids)
        first = [k for k, i in enumerate(env_ids) if self._steer.get(i) is None]
        if first:
            result = self.decide([env_ids[k] for k in first], rows(obs, first))
            for k, d, psi in zip(first, result.steer, result.psi, strict=True):
                self._steer[env_ids[k]] = d
                self._score[env_ids[k]] = psi
        out = [self.instruction(i) for i in env_ids]
        steer = [k for k, i in enumerate(env_ids) if self._steer[i]]
        if steer:
            sub = rows(obs, steer)
            inner = self.steered_prompts(
                env, [env_ids[k] for k in steer], sub, [replan_index[k] for k in steer]
            )
            for k, p in zip(steer, _check_prompts(inner, len(steer), "steered inner source"), strict=True):
                out[k] = p
        return out


class OracleSubtasks(_PerSlot):
    """The subtask each slot should be doing now, read from simulator state (``env.current_subtask``)."""

    def prompts(self, env, env_ids, obs, replan_index) -> list[str]:
        if not isinstance(env, SubtaskOracle):
            raise ConfigError(
                f"OracleSubtasks needs an environment with current_subtask(); {type(env).__name__} has none"
            )
        return _check_prompts(env.current_subtask(list(env_ids)), len(env_ids), "env.current_subtask")


def rows(obs: Observation, index: Sequence[int] | np.ndarray) -> Observation:
    """The given rows of a batched observation."""
    return {key: value[np.asarray(index, np.int64)] for key, value in obs.items()}
