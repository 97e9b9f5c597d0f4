"""``SteeredSource``: the language source the rollout engine and the deployment wrappers run.

It is ``language_sources.Steered`` (the gate at o_0, then the LFP) plus a per-episode ``SteerRecord``
log and, for deployment, a time budget with never-fail fall-backs, both through one ``CallGuard``: when
the gate or the LFP raises or overruns ``budget_ms`` the original instruction is used and the reason
logged. A steered evaluation and a deployment therefore share every line of gating code.
"""

from __future__ import annotations

import collections
import time
from collections.abc import Callable
from collections.abc import Sequence

from vlasteer.deploy.steering.async_lfp import AsyncLFP
from vlasteer.deploy.steering.config import SteerConfig
from vlasteer.deploy.steering.guard import CallGuard
from vlasteer.deploy.steering.record import SteerRecord
from vlasteer.environment import EnvInfo
from vlasteer.environment import EpisodeSpec
from vlasteer.environment import Observation
from vlasteer.environment import VecEnv
from vlasteer.rollouts.language_sources import ClosedLoopLFP
from vlasteer.rollouts.language_sources import Gate
from vlasteer.rollouts.language_sources import GateResult
from vlasteer.rollouts.language_sources import LanguagePolicyLike
from vlasteer.rollouts.language_sources import LanguageSource
from vlasteer.rollouts.language_sources import LanguageSourceError
from vlasteer.rollouts.language_sources import Steered
from vlasteer.rollouts.language_sources import read_gate


class SteeredSource(Steered):
    """``Steered`` with a per-episode ``SteerRecord`` log and, optionally, a budget and fallbacks.

    ``records`` holds the finished and running episodes (newest ``keep`` of them), ``record(slot)`` the
    running one. With ``fallback`` a gate failure refuses for that episode (the instruction passes
    through, the reason is logged) and an LFP failure uses the instruction for that step only.
    """

    def __init__(
        self,
        inner: LanguageSource,
        gate: Gate,
        *,
        budget_ms: float | None = None,
        fallback: bool = False,
        keep: int = 1000,
        on_record: Callable[[SteerRecord], None] | None = None,
    ) -> None:
        super().__init__(inner, gate)
        self.guard = CallGuard(budget_ms, fallback=fallback)
        self.on_record = on_record
        self.records: collections.deque[SteerRecord] = collections.deque(maxlen=keep)
        self._current: dict[int, SteerRecord] = {}
        self._episodes = 0

    @property
    def budget_ms(self) -> float | None:
        return self.guard.budget_ms

    @property
    def fallback(self) -> bool:
        return self.guard.fallback

    def record(self, slot: int) -> SteerRecord | None:
        """The running episode's record in ``slot``."""
        return self._current.get(slot)

    def record_for(self, spec: EpisodeSpec) -> SteerRecord | None:
        """The newest record of the episode ``spec`` (a retried episode has one per attempt)."""
        return next((r for r in reversed(self.records) if r.spec == spec), None)

    def reset(self, env_id: int, spec: EpisodeSpec, info: EnvInfo) -> None:
        self._finish(env_id)
        super().reset(env_id, spec, info)
        self._episodes += 1
        rec = SteerRecord(slot=env_id, episode=self._episodes, instruction=info.instruction, spec=spec)
        self._current[env_id] = rec
        self.records.append(rec)

    def end(self, env_id: int) -> None:
        """The episode in ``env_id`` is over (the proxy calls this when a connection closes)."""
        self._finish(env_id)

    def _finish(self, env_id: int) -> None:
        rec = self._current.pop(env_id, None)
        if rec is not None and self.on_record is not None:
            self.on_record(rec)

    def _log_fallback(self, env_ids: Sequence[int], steps: Sequence[int], why: str) -> None:
        for i, step in zip(env_ids, steps, strict=True):
            rec = self._current.get(i)
            if rec is not None:
                rec.fallbacks.append((int(step), why))

    def decide(self, env_ids: Sequence[int], obs: Observation) -> GateResult:
        """The gate under the guard; a failure with fallbacks refuses these episodes and logs why."""
        env_ids = list(env_ids)
        tasks = [self.instruction(i) for i in env_ids]
        n = len(tasks)
        refused: list[str] = []

        def refuse(why: str) -> GateResult:
            refused.append(why)
            self._log_fallback(env_ids, [0] * n, f"gate failed, refusing this episode: {why}")
            return GateResult([False] * n, [None] * n)

        t0 = time.perf_counter()
        try:
            result = self.guard.call("gate", lambda: read_gate(self.gate, self.gate(obs, tasks), n), refuse)
        except Exception as err:  # no fallbacks: reported as ``Steered`` reports a failing gate
            raise LanguageSourceError(f"gate failed: {type(err).__name__}: {err}") from err
        if refused:  # a refused episode keeps gate_ms and ψ at None: the gate gave neither
            return result
        ms = (time.perf_counter() - t0) * 1e3
        for i, psi in zip(env_ids, result.psi, strict=True):
            rec = self._current.get(i)
            if rec is not None:
                rec.gate_ms = ms
                rec.psi = psi
        return result

    def steered_prompts(
        self, env: VecEnv, env_ids: Sequence[int], obs: Observation, replan_index: Sequence[int]
    ) -> list[str]:
        """The LFP under the guard; a failure with fallbacks uses the instruction for this step and logs why."""
        env_ids = list(env_ids)

        def instructions(why: str) -> list[str]:
            self._log_fallback(env_ids, replan_index, f"LFP failed, instruction used: {why}")
            return [self.instruction(i) for i in env_ids]

        return list(
            self.guard.call("LFP", lambda: self.inner.prompts(env, env_ids, obs, replan_index), instructions)
        )

    def prompts(self, env, env_ids, obs, replan_index) -> list[str]:
        env_ids = list(env_ids)
        t0 = time.perf_counter()
        with self.guard.budget():  # the gate and the LFP share one budget per request
            out = super().prompts(env, env_ids, obs, replan_index)
        ms = (time.perf_counter() - t0) * 1e3
        for i, prompt in zip(env_ids, out, strict=True):
            rec = self._current.get(i)
            if rec is not None:
                rec.steer = self.gate_decision(i)
                rec.prompts.append(prompt)
                rec.step_ms.append(ms)
        return out

    def close(self) -> None:
        for slot in list(self._current):
            self._finish(slot)
        close = getattr(self.inner, "close", None)
        if callable(close):
            close()


def lfp_source(config: SteerConfig, lfp: LanguagePolicyLike) -> LanguageSource:
    """The inner source for ``config.mode``: ``ClosedLoopLFP`` (sync) or ``AsyncLFP`` (async)."""
    if config.mode == "async":
        return AsyncLFP(lfp, first=config.async_first, first_wait_ms=config.budget_ms)
    return ClosedLoopLFP(lfp)


def steered_source(
    config: SteerConfig,
    lfp: LanguagePolicyLike,
    gate: Gate,
    *,
    on_record: Callable[[SteerRecord], None] | None = None,
) -> SteeredSource:
    """The language source for ``run_episodes``: gate at o_0, then the LFP (sync or async), all logged."""
    return SteeredSource(
        lfp_source(config, lfp),
        gate,
        budget_ms=config.budget_ms,
        fallback=config.fallback,
        keep=config.log_episodes,
        on_record=on_record,
    )
