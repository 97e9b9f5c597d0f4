"""The steered VLA: a language feedback policy plus a gate, wrapped around any VLA (the paper's deployment).

At o_0 of each episode the gate computes ψ(o_0, task) and decides once, for the whole episode, whether
to steer (as the paper does). If it steers, the LFP generates ℓ_t from the current observation at every
replan step; otherwise the task instruction passes through unchanged. The paper's variants are
configurations of one mechanism (``SteerConfig.variant``):

- ``NR``: never refuse (q̂ = −∞);
- ``RFT``: steer iff ψ ≥ 0 (the uncalibrated improvement head);
- ``CP``: steer iff ψ ≥ q̂, the conformal threshold written by ``vlasteer calibrate``.

One mechanism, two entry points. The gating itself is ``language_sources.Steered``; this module adds

- ``SteeredSource``: ``Steered`` plus a per-episode log (decision, ψ, every ℓ_t, timings, fallbacks) and,
  for deployment, a time budget and never-fail fallbacks: when the gate or the LFP raises or overruns
  ``budget_ms`` the original instruction is used and the reason logged. It is what the rollout engine
  runs (``steered_source``), so a steered evaluation and a deployment share every line of gating code;
- ``AsyncLFP`` (beyond the paper): the LFP runs in a worker thread beside the control loop and publishes
  its latest ℓ per episode; a replan step never waits for it. Until an episode's first ℓ arrives the
  task instruction is used (``async_first="instruction"``, the default, so the first VLA call costs no
  LFP latency), or the first step waits once for it, bounded by the budget (``async_first="wait"``);
- ``Steerer``: the prompt-rewriting half on its own, for callers that see requests rather than
  environments (the steering proxy): rows are episode "slots", episodes start explicitly or when a
  slot's prompt changes;
- ``SteeredVLA``: a ``VLA`` that wraps a ``VLA`` (``Steerer`` + ``infer``). Its rows are slots, so
  behind ``PolicyServer`` (which batches rows from many connections) serve it to one client with
  ``max_batch=1``; robots should go through the steering proxy, which keeps state per connection.

No cache of LFP outputs is kept: at replan steps observations essentially never repeat bit for bit,
and the asynchronous mode already takes the LFP off the critical path (see ``docs/deployment.md``).
"""

from __future__ import annotations

import collections
import dataclasses
import math
import threading
import time
from collections.abc import Callable
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any
from typing import Literal

import numpy as np

from vlasteer.calibration import AnyThreshold
from vlasteer.calibration import ImprovementGate
from vlasteer.calibration import Threshold
from vlasteer.calibration import load_threshold
from vlasteer.environment import EnvInfo
from vlasteer.environment import EpisodeSpec
from vlasteer.environment import Observation
from vlasteer.errors import ConfigError
from vlasteer.errors import check_name
from vlasteer.rollouts.language_sources import ClosedLoopLFP
from vlasteer.rollouts.language_sources import Gate
from vlasteer.rollouts.language_sources import LanguagePolicyLike
from vlasteer.rollouts.language_sources import LanguageSource
from vlasteer.rollouts.language_sources import LanguageSourceError
from vlasteer.rollouts.language_sources import Steered
from vlasteer.vla import VLA
from vlasteer.vla import VLAMetadata

VARIANTS = ("NR", "RFT", "CP")
MODES = ("sync", "async")
ASYNC_FIRST = ("instruction", "wait")


@dataclass(frozen=True)
class SteerConfig:
    """How the steered VLA decides and when it talks."""

    variant: Literal["NR", "RFT", "CP"] = "CP"
    """NR never refuses; RFT steers iff ψ ≥ 0; CP steers iff ψ ≥ q̂ from ``threshold``."""
    threshold: Path | None = None
    """The calibration JSON written by ``vlasteer calibrate`` (CP only)."""
    mode: Literal["sync", "async"] = "sync"
    """sync: each replan step waits for ℓ_t (the paper); async: the LFP runs beside the loop, never waited on."""
    budget_ms: float | None = None
    """Deployment: longest the gate plus the LFP may take per request before the instruction is used instead
    (and, with ``async_first="wait"``, the longest the first step waits). None = no limit."""
    fallback: bool = True
    """Deployment: on a gate or LFP error or timeout use the instruction and log why. False raises
    ``LanguageSourceError`` (the rollout engine then records an infrastructure fault and retries)."""
    async_first: Literal["instruction", "wait"] = "instruction"
    """async: what an episode's steps use before its first ℓ arrives (the instruction, or wait once for it)."""
    new_episode_on_prompt_change: bool = True
    """Steerer/proxy: a slot whose incoming prompt differs from its episode's instruction starts a new episode."""
    log_episodes: int = 1000
    """Finished episode records kept in memory (the newest ones)."""

    def __post_init__(self) -> None:
        check_name("steering variant", self.variant, VARIANTS)
        check_name("steering mode", self.mode, MODES)
        check_name("async_first option", self.async_first, ASYNC_FIRST)
        if self.variant == "CP" and self.threshold is None:
            raise ConfigError(
                "variant CP needs threshold: the JSON written by `vlasteer calibrate` (--threshold PATH); "
                "or choose variant NR or RFT"
            )
        if self.variant != "CP" and self.threshold is not None:
            raise ConfigError(
                f"threshold is only read by variant CP, but variant is {self.variant}; drop --threshold or use CP"
            )
        if self.budget_ms is not None and not self.budget_ms > 0:
            raise ConfigError(
                f"budget_ms must be positive milliseconds (or None for no limit), got {self.budget_ms}"
            )
        if self.log_episodes < 1:
            raise ConfigError(f"log_episodes must be at least 1, got {self.log_episodes}")


def threshold_for(config: SteerConfig) -> AnyThreshold:
    """The threshold a variant uses: NR −∞, RFT 0, CP the calibrated q̂ (loaded from ``config.threshold``)."""
    if config.variant == "NR":
        return Threshold.fixed(-math.inf)
    if config.variant == "RFT":
        return Threshold.fixed(0.0)
    return load_threshold(config.threshold)


def always_steer(observations: Observation, tasks: Sequence[str]) -> list[bool]:
    """The NR gate when no improvement head is loaded (ψ is then not computed, and logged as None)."""
    return [True] * len(tasks)


def make_gate(config: SteerConfig, lfp: Any, head: Any | None) -> Gate:
    """ψ = head(lfp.features(o_0, task)) against the variant's threshold; NR without a head always steers."""
    if head is None:
        if config.variant != "NR":
            raise ConfigError(
                f"variant {config.variant} needs an improvement head (--head PATH) to compute ψ; only NR runs without one"
            )
        return always_steer
    if not callable(getattr(lfp, "features", None)):
        raise ConfigError(
            f"the gate needs the LFP's features(observations, tasks); {type(lfp).__name__} has none"
        )
    return ImprovementGate(lfp.features, head, threshold_for(config))


# ------------------------------------------------------------------------------------------------
# Per-episode records
# ------------------------------------------------------------------------------------------------


@dataclass
class SteerRecord:
    """Everything the steered VLA decided in one episode."""

    slot: int
    """Env slot (rollouts) or connection slot (proxy) the episode ran in."""
    episode: int
    """Running episode number, unique within one ``SteeredSource``."""
    instruction: str
    """The task instruction (what passes through when refusing)."""
    spec: EpisodeSpec | None = None
    steer: bool | None = None
    """The gate's decision at o_0 (None until the first replan step)."""
    psi: float | None = None
    """ψ(o_0, task), when the gate computes it."""
    gate_ms: float | None = None
    prompts: list[str] = dataclasses.field(default_factory=list)
    """ℓ_t actually given to the VLA at every replan step (the instruction when refusing or falling back)."""
    step_ms: list[float] = dataclasses.field(default_factory=list)
    """Per replan step: time spent producing the prompt (gate + LFP, or the async hand-off)."""
    fallbacks: list[tuple[int, str]] = dataclasses.field(default_factory=list)
    """(replan step, why) every time the instruction was used because the gate or LFP failed or was slow."""

    def to_json(self) -> dict[str, Any]:
        out = dataclasses.asdict(self)
        out["spec"] = dataclasses.asdict(self.spec) if self.spec is not None else None
        return out


# ------------------------------------------------------------------------------------------------
# A bounded-time call: one worker thread, abandoned (not waited on) when a call overruns
# ------------------------------------------------------------------------------------------------


class _OverrunError(Exception):
    """The call did not finish within the budget (or an earlier overrunning call still holds the worker)."""


class _BoundedCaller:
    """Runs one call at a time in a daemon thread and waits at most ``timeout_s`` for it.

    A call that overruns keeps the thread; later calls fail fast with ``_OverrunError`` until it returns,
    so a hung LFP costs each request nothing beyond the check, never a pile of blocked threads.
    """

    def __init__(self, name: str) -> None:
        self._name = name
        self._busy: threading.Event | None = None

    def call(self, fn: Callable[[], Any], timeout_s: float | None) -> Any:
        if timeout_s is None:
            return fn()
        if self._busy is not None and not self._busy.is_set():
            raise _OverrunError("still running an earlier call that overran its budget")
        if timeout_s <= 0:
            raise _OverrunError("no budget left")
        done = threading.Event()
        box: dict[str, Any] = {}

        def run() -> None:
            try:
                box["value"] = fn()
            except BaseException as err:  # handed to the caller
                box["error"] = err
            finally:
                done.set()

        self._busy = done
        threading.Thread(target=run, name=self._name, daemon=True).start()
        if not done.wait(timeout_s):
            raise _OverrunError(f"did not answer within {timeout_s * 1000:.0f} ms")
        if "error" in box:
            raise box["error"]
        return box["value"]


# ------------------------------------------------------------------------------------------------
# The language source the rollout engine runs: Steered + log + budget + fallbacks
# ------------------------------------------------------------------------------------------------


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
        super().__init__(_GuardedInner(self, inner), gate)
        self._user_gate = gate
        self.gate = self._guarded_gate
        self.budget_ms = budget_ms
        self.fallback = fallback
        self.on_record = on_record
        self.records: collections.deque[SteerRecord] = collections.deque(maxlen=keep)
        self._current: dict[int, SteerRecord] = {}
        self._episodes = 0
        self._caller = _BoundedCaller("vlasteer-steer")
        self._deadline: float | None = None
        self._gate_slots: list[int] = []
        self._replan: dict[int, int] = {}

    def record(self, slot: int) -> SteerRecord | None:
        """The running episode's record in ``slot``."""
        return self._current.get(slot)

    def gate_score(self, env_id: int) -> float | None:
        # The guarded gate hides the user gate's ``last_scores`` from ``Steered``; ψ lives in the record.
        rec = self._current.get(env_id)
        return None if rec is None else rec.psi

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

    def _remaining_s(self) -> float | None:
        if self._deadline is None:
            return None
        return self._deadline - time.perf_counter()

    def _guarded_gate(self, obs: Observation, tasks: Sequence[str]) -> list[bool]:
        slots = self._gate_slots
        t0 = time.perf_counter()
        try:
            out = list(self._caller.call(lambda: self._user_gate(obs, tasks), self._remaining_s()))
            if len(out) != len(tasks):
                raise LanguageSourceError(f"gate returned {len(out)} decisions for {len(tasks)} episodes")
        except Exception as err:
            if not self.fallback:
                if isinstance(err, _OverrunError):
                    raise LanguageSourceError(f"gate {err}") from None
                raise
            why = f"gate failed, refusing this episode: {_why(err)}"
            for slot in slots:
                rec = self._current.get(slot)
                if rec is not None:
                    rec.fallbacks.append((0, why))
            return [False] * len(tasks)
        ms = (time.perf_counter() - t0) * 1e3
        scores = getattr(self._user_gate, "last_scores", None)
        for k, slot in enumerate(slots):
            rec = self._current.get(slot)
            if rec is None:
                continue
            rec.gate_ms = ms
            if scores is not None and len(scores) == len(slots):
                rec.psi = float(scores[k])
        return out

    def prompts(self, env, env_ids, obs, replan_index) -> list[str]:
        env_ids = list(env_ids)
        t0 = time.perf_counter()
        self._deadline = None if self.budget_ms is None else t0 + self.budget_ms / 1e3
        self._gate_slots = [i for i in env_ids if self.gate_decision(i) is None]
        self._replan = dict(zip(env_ids, (int(r) for r in replan_index), strict=True))
        try:
            out = super().prompts(env, env_ids, obs, replan_index)
        finally:
            self._deadline = None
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
        self.inner.close()


class _GuardedInner:
    """The inner source as ``Steered`` sees it: each call bounded by the owner's budget, falling back per step."""

    def __init__(self, owner: SteeredSource, inner: LanguageSource) -> None:
        self._owner = owner
        self.source = inner

    def reset(self, env_id: int, spec: EpisodeSpec, info: EnvInfo) -> None:
        self.source.reset(env_id, spec, info)

    def gate_decision(self, env_id: int) -> bool | None:
        return None

    def close(self) -> None:
        close = getattr(self.source, "close", None)
        if callable(close):
            close()

    def prompts(self, env, env_ids, obs, replan_index) -> list[str]:
        owner = self._owner
        try:
            return list(
                owner._caller.call(
                    lambda: self.source.prompts(env, env_ids, obs, replan_index), owner._remaining_s()
                )
            )
        except Exception as err:
            if not owner.fallback:
                if isinstance(err, _OverrunError):
                    raise LanguageSourceError(f"LFP {err}") from None
                raise
            why = f"LFP failed, instruction used: {_why(err)}"
            for i in env_ids:
                rec = owner._current.get(i)
                if rec is not None:
                    rec.fallbacks.append((owner._replan.get(i, -1), why))
            return [owner.instruction(i) for i in env_ids]


def _why(err: BaseException) -> str:
    if isinstance(err, _OverrunError):
        return f"timeout ({err})"
    return f"{type(err).__name__}: {err}"


# ------------------------------------------------------------------------------------------------
# Asynchronous LFP (beyond the paper)
# ------------------------------------------------------------------------------------------------


@dataclass
class _Job:
    epoch: int
    replan_index: int
    obs: dict[str, np.ndarray]  # one row, no batch axis
    task: str


class AsyncLFP:
    """ℓ from an LFP running in a worker thread; ``prompts`` hands over the observation and returns at once.

    Each call queues the newest observation of each slot (an older one not yet started is replaced:
    only the latest matters) and returns each slot's latest published ℓ of its current episode, or the
    instruction until one exists (``first="instruction"``), or waits once for the first one, at most
    ``first_wait_ms`` (``first="wait"``). The worker runs one batched ``generate`` over everything
    queued. Outputs computed for an episode that has since ended are dropped.

    ``generate_ms`` (per worker call) and ``staleness`` (per served ℓ: replan steps between the
    observation it was computed from and the step that used it) measure what asynchrony costs.
    A failing LFP is reported at the next ``prompts`` call as ``LanguageSourceError``.
    """

    def __init__(
        self, policy: LanguagePolicyLike, *, first: str = "instruction", first_wait_ms: float | None = None
    ) -> None:
        if not callable(getattr(policy, "generate", None)):
            raise ConfigError(
                f"AsyncLFP needs an object with generate(observations, tasks); got {type(policy).__name__}"
            )
        self.policy = policy
        self.first = check_name("async_first option", first, ASYNC_FIRST)
        self.first_wait_s = None if first_wait_ms is None else first_wait_ms / 1e3
        self._info: dict[int, EnvInfo] = {}
        self._cond = threading.Condition()
        self._pending: dict[int, _Job] = {}
        self._latest: dict[int, tuple[int, int, str]] = {}  # slot -> (epoch, replan index of its obs, ℓ)
        self._epoch: dict[int, int] = collections.defaultdict(int)
        self._error: BaseException | None = None
        self._stopping = False
        self._thread: threading.Thread | None = None
        self.generate_ms: list[float] = []
        self.staleness: list[int] = []

    def instruction(self, env_id: int) -> str:
        return self._info[env_id].instruction

    def gate_decision(self, env_id: int) -> bool | None:
        return None

    def reset(self, env_id: int, spec: EpisodeSpec, info: EnvInfo) -> None:
        self._info[env_id] = info
        with self._cond:
            self._epoch[env_id] += 1
            self._latest.pop(env_id, None)
            self._pending.pop(env_id, None)

    def prompts(self, env, env_ids, obs, replan_index) -> list[str]:
        env_ids = list(env_ids)
        with self._cond:
            if self._error is not None:
                err, self._error = self._error, None
                raise LanguageSourceError(f"async LFP generate failed: {type(err).__name__}: {err}") from err
            for k, i in enumerate(env_ids):
                row = {key: np.array(value[k]) for key, value in obs.items()}
                self._pending[i] = _Job(self._epoch[i], int(replan_index[k]), row, self.instruction(i))
            self._ensure_thread()
            self._cond.notify_all()
            if self.first == "wait":
                deadline = None if self.first_wait_s is None else time.perf_counter() + self.first_wait_s
                while not all(self._published(i) for i in env_ids) and self._error is None:
                    left = None if deadline is None else deadline - time.perf_counter()
                    if left is not None and left <= 0:
                        break
                    self._cond.wait(left)
            out = []
            for k, i in enumerate(env_ids):
                got = self._latest.get(i)
                if got is not None and got[0] == self._epoch[i]:
                    out.append(got[2])
                    self.staleness.append(int(replan_index[k]) - got[1])
                else:
                    out.append(self.instruction(i))
            return out

    def _published(self, slot: int) -> bool:
        got = self._latest.get(slot)
        return got is not None and got[0] == self._epoch[slot]

    def _ensure_thread(self) -> None:
        if self._thread is None or not self._thread.is_alive():
            self._stopping = False
            self._thread = threading.Thread(target=self._run, name="vlasteer-async-lfp", daemon=True)
            self._thread.start()

    def _run(self) -> None:
        while True:
            with self._cond:
                while not self._pending and not self._stopping:
                    self._cond.wait()
                if self._stopping:
                    return
                jobs, self._pending = self._pending, {}
            slots = list(jobs)
            batch = {key: np.stack([jobs[i].obs[key] for i in slots]) for key in jobs[slots[0]].obs}
            t0 = time.perf_counter()
            try:
                out = list(self.policy.generate(batch, [jobs[i].task for i in slots]))
                if len(out) != len(slots) or not all(isinstance(s, str) for s in out):
                    raise LanguageSourceError(
                        f"LFP generate returned {len(out)} lines for {len(slots)} observations"
                    )
            except BaseException as err:
                with self._cond:
                    self._error = err
                    self._cond.notify_all()
                continue
            ms = (time.perf_counter() - t0) * 1e3
            with self._cond:
                self.generate_ms.append(ms)
                for i, line in zip(slots, out, strict=True):
                    job = jobs[i]
                    if job.epoch == self._epoch[i]:
                        self._latest[i] = (job.epoch, job.replan_index, line)
                self._cond.notify_all()

    def close(self) -> None:
        """Stop the worker (a hung ``generate`` is abandoned: the thread is a daemon)."""
        with self._cond:
            self._stopping = True
            self._cond.notify_all()
        if self._thread is not None:
            self._thread.join(timeout=1.0)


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


# ------------------------------------------------------------------------------------------------
# Request-level entry points: the Steerer and the SteeredVLA
# ------------------------------------------------------------------------------------------------

_FOREVER = 10**9  # a Steerer's episodes end when told, not after a step count


class Steerer:
    """Rewrites prompts request by request: rows are slots (episodes), the gate runs at each episode's o_0.

    ``rewrite(observations, prompts, slots=None, episode_start=None)`` returns the prompts to send the VLA.
    ``prompts`` are the task instructions the client sends. A slot starts a new episode when
    ``episode_start`` says so, when it has none, or (``new_episode_on_prompt_change``) when its prompt
    differs from the running episode's instruction. Every decision, ψ and ℓ_t lands in
    ``source.records`` and is handed to ``on_record`` when the episode ends.
    """

    def __init__(
        self,
        lfp: LanguagePolicyLike,
        gate: Gate,
        config: SteerConfig | None = None,
        *,
        on_record: Callable[[SteerRecord], None] | None = None,
    ) -> None:
        self.config = config or SteerConfig(variant="NR")
        self.source = steered_source(self.config, lfp, gate, on_record=on_record)
        self._step: dict[int, int] = {}
        self._lock = threading.Lock()

    def start_episode(self, slot: int, instruction: str) -> SteerRecord:
        """Begin a new episode in ``slot`` with task ``instruction`` (the gate runs at its next request)."""
        if not isinstance(instruction, str):
            raise ConfigError(f"instruction must be a string, got {type(instruction).__name__}")
        spec = EpisodeSpec(task=instruction)
        self.source.reset(slot, spec, EnvInfo(spec=spec, instruction=instruction, max_steps=_FOREVER))
        self._step[slot] = 0
        rec = self.source.record(slot)
        assert rec is not None
        return rec

    def end_episode(self, slot: int) -> None:
        self.source.end(slot)
        self._step.pop(slot, None)

    def rewrite(
        self,
        observations: Observation,
        prompts: Sequence[str],
        slots: Sequence[int] | None = None,
        episode_start: Sequence[bool] | None = None,
    ) -> list[str]:
        """The prompts to give the VLA for B rows of ``observations`` (B, ...) and their task ``prompts``."""
        prompts = list(prompts)
        slots = list(range(len(prompts))) if slots is None else [int(s) for s in slots]
        if len(slots) != len(prompts):
            raise ConfigError(f"got {len(slots)} slots for {len(prompts)} prompts; pass one slot per row")
        starts = [False] * len(prompts) if episode_start is None else [bool(s) for s in episode_start]
        with self._lock:  # one request at a time per Steerer: episode state is per slot, not per thread
            for slot, prompt, start in zip(slots, prompts, starts, strict=True):
                rec = self.source.record(slot)
                changed = (
                    rec is not None and self.config.new_episode_on_prompt_change and rec.instruction != prompt
                )
                if start or rec is None or changed:
                    self.start_episode(slot, prompt)
            steps = [self._step[s] for s in slots]
            out = self.source.prompts(None, slots, observations, steps)
            for s in slots:
                self._step[s] += 1
            return out

    def record(self, slot: int) -> SteerRecord | None:
        return self.source.record(slot)

    def close(self) -> None:
        self.source.close()


class SteeredVLA:
    """A ``VLA`` that wraps a ``VLA``: ``infer`` rewrites the prompts with a ``Steerer``, then asks ``vla``.

    Use ``start_episode(slot, instruction)`` (or ``infer(..., episode_start=...)``) to mark episodes;
    without it, a row's prompt change starts a new episode (``SteerConfig.new_episode_on_prompt_change``).
    In the rollout engine prefer ``steered_source`` with the plain VLA: the engine knows the episodes.
    """

    def __init__(
        self,
        vla: VLA,
        lfp: LanguagePolicyLike,
        gate: Gate,
        config: SteerConfig | None = None,
        *,
        on_record: Callable[[SteerRecord], None] | None = None,
    ) -> None:
        if not isinstance(vla, VLA):
            raise ConfigError(
                f"{type(vla).__name__} is not a VLA: it needs a `metadata` property and `infer`"
            )
        self.vla = vla
        self.steerer = Steerer(lfp, gate, config, on_record=on_record)
        self.last_prompts: list[str] = []
        """The prompts the wrapped VLA was given in the last ``infer``."""

    @property
    def metadata(self) -> VLAMetadata:
        return self.vla.metadata

    def start_episode(self, slot: int, instruction: str) -> SteerRecord:
        return self.steerer.start_episode(slot, instruction)

    def record(self, slot: int) -> SteerRecord | None:
        return self.steerer.record(slot)

    @property
    def records(self) -> Sequence[SteerRecord]:
        return self.steerer.source.records

    def infer(
        self,
        observations: Observation,
        prompts: Sequence[str],
        noise_seeds: np.ndarray | None = None,
        *,
        slots: Sequence[int] | None = None,
        episode_start: Sequence[bool] | None = None,
    ) -> np.ndarray:
        """Action chunks (B, H, A) from the wrapped VLA, under the steered prompts."""
        self.last_prompts = self.steerer.rewrite(observations, prompts, slots, episode_start)
        return self.vla.infer(observations, self.last_prompts, noise_seeds)

    def close(self) -> None:
        self.steerer.close()


__all__ = [
    "AsyncLFP",
    "SteerConfig",
    "SteerRecord",
    "SteeredSource",
    "SteeredVLA",
    "Steerer",
    "always_steer",
    "lfp_source",
    "make_gate",
    "steered_source",
    "threshold_for",
]
