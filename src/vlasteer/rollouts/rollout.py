"""The closed-loop rollout engine: B environment slots, one VLA call per replan, refilled from a queue.

Receding horizon (the paper's notation): the VLA returns a chunk of H actions; the first h are
executed open-loop, then the slot is observed and the VLA asked again. h and H come from the VLA's
metadata (or an explicit ``replan_steps``), episode limits and wait steps from ``env.info(i)``.

Batching: all slots that replan at the same step share one ``observe`` and one ``infer`` call, and
only they are rendered. A finished slot is refilled from the queue of specs; the refill is delayed
by at most h - 1 steps so that the new episode's replans fall on the same steps as the others'
(otherwise the batch splinters into h small VLA calls per h steps).

Reproducibility: each VLA row's noise seed is a hash of (rng_seed, spec, replan index), and each
episode's initial state comes from its spec's seed, so an episode's result does not depend on its
slot, its batch, or the executor that ran it.

Infrastructure faults (``VLAError``, ``LanguageSourceError``, timeouts, NaN/inf actions, simulator
exceptions) never count as task failures: the episode is retried up to ``max_attempts`` times and,
if it still fails, returned with ``error`` set. ``VlasteerError`` (bad input) is raised, not recorded.

The engine's settings, ``RolloutConfig``, are in ``rollout_config.py``; what it returns, ``EpisodeResult``,
and the success-rate summaries over results (``summarize``, ``format_summary``) in ``episode_results.py``.
"""

from __future__ import annotations

import collections
import dataclasses
import hashlib
import sys
import time
from collections.abc import Callable
from collections.abc import Sequence

import numpy as np

from vlasteer.environment import EpisodeSpec
from vlasteer.environment import SubtaskOracle
from vlasteer.environment import VecEnv
from vlasteer.errors import ConfigError
from vlasteer.errors import VlasteerError
from vlasteer.rollouts.episode_results import EpisodeResult
from vlasteer.rollouts.episode_results import format_summary
from vlasteer.rollouts.language_sources import LanguageSource
from vlasteer.rollouts.language_sources import LanguageSourceError
from vlasteer.rollouts.language_sources import rows
from vlasteer.rollouts.rollout_config import RolloutConfig
from vlasteer.vla import VLA
from vlasteer.vla import VLAError


class VLAUnavailableError(VlasteerError):
    """The VLA failed on many calls in a row; the run stopped. Finished episodes were delivered (and stored)."""


def noise_seed(rng_seed: int, spec: EpisodeSpec, replan_index: int) -> int:
    """The VLA noise seed of one episode's replan step: a stable 63-bit hash, independent of batching."""
    text = f"{rng_seed}|{spec.task}|{spec.condition}|{spec.seed}|{spec.perturbation}|{replan_index}"
    return int.from_bytes(hashlib.blake2b(text.encode(), digest_size=8).digest(), "little") >> 1


class _Slot:
    """One running episode in an env slot."""

    def __init__(self, index: int, spec: EpisodeSpec, attempt: int, faults: list[str]) -> None:
        self.index = index
        self.spec = spec
        self.attempt = attempt
        self.faults = faults
        self.instruction = ""
        self.max_steps = 0
        self.wait_left = 0
        self.t = 0  # control steps executed
        self.chunk: np.ndarray | None = None  # (h, A) actions still to execute from the current chunk
        self.pos = 0
        self.prompts: list[str] = []
        self.vla_ms: list[float] = []
        self.lfp_ms: list[float] = []
        self.env_ms: list[float] = []
        self.subtasks: list[str] = []
        self.frames: list[np.ndarray] = []
        self.step_obs: dict[str, list[np.ndarray]] = collections.defaultdict(list)
        self.step_actions: list[np.ndarray] = []
        self.source: LanguageSource | None = None

    @property
    def replan_index(self) -> int:
        return len(self.prompts)

    def needs_replan(self) -> bool:
        return self.wait_left == 0 and (self.chunk is None or self.pos >= len(self.chunk))


def _cause(err: BaseException) -> str:
    return f"{type(err).__name__}: {err}"


def run_episodes(
    env: VecEnv,
    vla: VLA,
    source: LanguageSource | Sequence[LanguageSource],
    specs: Sequence[EpisodeSpec],
    *,
    replan_steps: int | None = None,
    max_steps: int | None = None,
    record_frames: bool | None = None,
    record_steps: bool | None = None,
    progress: bool | None = None,
    on_result: Callable[[EpisodeResult], None] | None = None,
    rng_seed: int | None = None,
    max_attempts: int | None = None,
    wait_action: np.ndarray | None = None,
    config: RolloutConfig | None = None,
) -> list[EpisodeResult]:
    """Roll out every spec closed-loop and return one ``EpisodeResult`` per spec, in the order of ``specs``.

    ``env``'s B slots run B episodes at a time; ``source`` gives the prompt at each replan step: one
    source for every episode, or a list with one source per spec (episodes of many search candidates
    then share the batch; slots with the same source object are asked together);
    ``on_result`` is called as each episode finishes (e.g. to append it to an ``EpisodeStore``).
    ``wait_action`` (A,) is executed during each episode's wait steps; None = ``env.wait_action`` if
    the env has one, else zeros. Keyword arguments that are not None override the ``config`` fields.
    """
    overrides = {
        "replan_steps": replan_steps,
        "max_steps": max_steps,
        "record_frames": record_frames,
        "record_steps": record_steps,
        "progress": progress,
        "rng_seed": rng_seed,
        "max_attempts": max_attempts,
    }
    cfg = dataclasses.replace(
        config or RolloutConfig(), **{k: v for k, v in overrides.items() if v is not None}
    )
    return _Engine(env, vla, source, cfg, wait_action, on_result).run(list(specs))


def _bounds(env: VecEnv) -> tuple[np.ndarray, np.ndarray]:
    """Action bounds from ``env.action_bounds`` ((low, high) scalars or (A,) arrays); [-1, 1] otherwise."""
    low, high = getattr(env, "action_bounds", (-1.0, 1.0))
    a = env.action_dim
    return np.broadcast_to(np.asarray(low, np.float32), (a,)), np.broadcast_to(
        np.asarray(high, np.float32), (a,)
    )


class _Engine:
    def __init__(self, env, vla, source, cfg: RolloutConfig, wait_action, on_result) -> None:
        self.env = env
        self.vla = vla
        self.source = source  # one LanguageSource, or one per spec
        self.cfg = cfg
        self.on_result = on_result
        meta = vla.metadata
        self.horizon = meta.action_horizon
        self.h = cfg.replan_steps if cfg.replan_steps is not None else meta.replan_steps
        if self.h > self.horizon:
            raise ConfigError(
                f"replan_steps (h={self.h}) exceeds the VLA's action_horizon (H={self.horizon}); choose h <= H"
            )
        self.action_dim = env.action_dim
        if meta.action_dim != self.action_dim:
            raise ConfigError(
                f"the VLA outputs {meta.action_dim}-d actions but the env takes {self.action_dim}-d; "
                "pair a VLA and an environment of the same embodiment"
            )
        self.low, self.high = _bounds(env)
        if wait_action is None:
            wait_action = getattr(env, "wait_action", None)
        self.wait_action = (
            np.zeros(self.action_dim, np.float32)
            if wait_action is None
            else np.asarray(wait_action, np.float32)
        )
        if self.wait_action.shape != (self.action_dim,):
            raise ConfigError(
                f"wait_action must have shape ({self.action_dim},), got {self.wait_action.shape}"
            )
        self.B = env.num_envs
        self.record_subtasks = (
            isinstance(env, SubtaskOracle) if cfg.record_subtasks is None else cfg.record_subtasks
        )

    # -- episode lifecycle -------------------------------------------------------------------------

    def run(self, specs: list[EpisodeSpec]) -> list[EpisodeResult]:
        if isinstance(self.source, (list, tuple)):
            if len(self.source) != len(specs):
                raise ConfigError(
                    f"got {len(self.source)} language sources for {len(specs)} specs; give one per spec"
                )
            self.sources = list(self.source)
        else:
            self.sources = [self.source] * len(specs)
        self.results: list[EpisodeResult | None] = [None] * len(specs)
        # queue entries: (index in specs, spec, attempt number, causes of earlier faulted attempts)
        self.queue = collections.deque((i, s, 1, []) for i, s in enumerate(specs))
        self.slots: list[_Slot | None] = [None] * self.B
        self.last_wait = [0] * self.B
        self.n_done = self.n_success = self.n_error = 0
        self.vla_failures = 0  # consecutive failed VLA calls
        self.bar = None
        if not specs:
            return []
        if self.cfg.progress:
            from tqdm.auto import tqdm

            self.bar = tqdm(total=len(specs), desc="episodes", unit="ep", dynamic_ncols=True)
        try:
            self._loop(specs[0])
        finally:
            if self.bar is not None:
                self.bar.close()
        if self.cfg.progress and self.cfg.summary:
            print(format_summary(self.results, by=self.cfg.summary_by), file=sys.stderr)  # type: ignore[arg-type]
        return self.results  # type: ignore[return-value]

    def _loop(self, filler: EpisodeSpec) -> None:
        tick = 0  # env steps taken; replans of aligned slots fall on ticks that are multiples of h
        self._refill(tick, force=True)
        # Slots that get no episode (fewer specs than B) still step with the batch: give them a valid
        # state once; their results are never read.
        unused = [i for i in range(self.B) if self.slots[i] is None]
        if unused and not self.queue:
            self.env.reset([filler] * len(unused), unused)
        while self.queue or any(s is not None for s in self.slots):
            if not any(s is not None for s in self.slots):
                tick = 0  # nothing running to align with
                self._refill(tick, force=True)
                continue
            self._act()
            tick += 1
            self._refill(tick)

    def _refill(self, tick: int, force: bool = False) -> None:
        free = [i for i in range(self.B) if self.slots[i] is None]
        if self.cfg.align_replans and not force:
            # a new episode's first replan comes after its wait steps (guessed from the slot's last episode)
            free = [i for i in free if (tick + self.last_wait[i]) % self.h == 0]
        starting = [(i, _Slot(*self.queue.popleft())) for i in free[: len(self.queue)]]
        if not starting:
            return
        try:
            self.env.reset([s.spec for _, s in starting], [i for i, _ in starting])
        except VlasteerError:
            raise
        except Exception as err:  # a simulator that cannot load a scene: retry the episodes elsewhere
            for i, slot in starting:
                self._fault(i, slot, f"env.reset failed: {_cause(err)}")
            return
        for i, slot in starting:
            info = self.env.info(i)
            slot.instruction = info.instruction
            slot.max_steps = self.cfg.max_steps if self.cfg.max_steps is not None else info.max_steps
            slot.wait_left = info.wait_steps
            self.last_wait[i] = info.wait_steps
            slot.source = self.sources[slot.index]
            slot.source.reset(i, slot.spec, info)
            self.slots[i] = slot

    def _fault(self, i: int, slot: _Slot, cause: str) -> None:
        """Record an infrastructure fault in slot ``i``; requeue the episode or give up on it."""
        faults = [*slot.faults, cause]
        if slot.attempt < self.cfg.max_attempts:
            self.slots[i] = None
            # retried next, so a fault is resolved (or reported) promptly
            self.queue.appendleft((slot.index, slot.spec, slot.attempt + 1, faults))
            return
        slot.faults = faults
        self._finish(i, slot, success=False, error=cause)

    def _finish(self, i: int, slot: _Slot, success: bool, error: str | None = None) -> None:
        self.slots[i] = None
        steps = None
        if self.cfg.record_steps:
            steps = {k: np.stack(v) for k, v in slot.step_obs.items() if v}
            if slot.step_actions:
                steps["action"] = np.stack(slot.step_actions).astype(np.float32)
        result = EpisodeResult(
            index=slot.index,
            spec=slot.spec,
            instruction=slot.instruction,
            success=bool(success) and error is None,
            length=slot.t,
            prompts=slot.prompts,
            vla_ms=slot.vla_ms,
            lfp_ms=slot.lfp_ms,
            env_ms=slot.env_ms,
            error=error,
            attempts=slot.attempt,
            faults=slot.faults,
            gate=slot.source.gate_decision(i) if slot.source is not None else None,
            psi=getattr(slot.source, "gate_score", lambda _: None)(i) if slot.source is not None else None,
            subtasks=slot.subtasks if self.record_subtasks else None,
            replan_steps=self.h,
            frames=np.stack(slot.frames) if self.cfg.record_frames and slot.frames else None,
            steps=steps,
        )
        self.results[slot.index] = result
        self.n_done += 1
        self.n_error += error is not None
        self.n_success += result.success
        if self.bar is not None:
            ok = self.n_done - self.n_error
            self.bar.set_postfix(
                success=f"{self.n_success / ok:.2f}" if ok else "-", errors=self.n_error, refresh=False
            )
            self.bar.update(1)
        if self.on_result is not None:
            self.on_result(result)

    # -- one env step ------------------------------------------------------------------------------

    def _act(self) -> None:
        active = [(i, s) for i, s in enumerate(self.slots) if s is not None]
        replan = {i for i, s in active if s.needs_replan()}
        observe = [(i, s) for i, s in active if (s.wait_left == 0 if self.cfg.record_steps else i in replan)]
        if observe:
            self._observe_and_replan(observe, replan)
        active = [(i, s) for i, s in enumerate(self.slots) if s is not None]  # some may have faulted
        actions = np.broadcast_to(self.wait_action, (self.B, self.action_dim)).copy()
        for i, s in active:
            if s.wait_left == 0:
                actions[i] = s.chunk[s.pos]
                if self.cfg.record_steps:
                    s.step_actions.append(actions[i].copy())
        t0 = time.perf_counter()
        try:
            res = self.env.step(actions)
        except VlasteerError:
            raise
        except Exception as err:
            # a simulator exception cannot be pinned on one slot: every running episode is redone
            for i, s in active:
                self._fault(i, s, f"env.step failed: {_cause(err)}")
            return
        dt = (time.perf_counter() - t0) * 1e3
        done, success = np.asarray(res.done), np.asarray(res.success)
        for i, s in active:
            if s.wait_left > 0:
                s.wait_left -= 1
                continue
            s.pos += 1
            s.t += 1
            s.env_ms[-1] += dt
            if done[i] or s.t >= s.max_steps:
                self._finish(i, s, success=bool(success[i]))

    def _prompts(self, slots: list[tuple[int, _Slot]], obs) -> tuple[list[str], list[float], list[int]]:
        """Ask each source for its slots' prompts; returns prompts, per-slot source ms, and the rows that did not fault."""
        groups: dict[int, list[int]] = {}
        for k, (_, s) in enumerate(slots):
            groups.setdefault(id(s.source), []).append(k)
        prompts: list[str] = [""] * len(slots)
        ms: list[float] = [0.0] * len(slots)
        faulted: set[int] = set()
        for ks in groups.values():
            group = [slots[k] for k in ks]
            source = group[0][1].source
            sub = obs if len(ks) == len(slots) else rows(obs, ks)
            t0 = time.perf_counter()
            try:
                out = list(
                    source.prompts(self.env, [i for i, _ in group], sub, [s.replan_index for _, s in group])
                )
                if len(out) != len(group) or not all(isinstance(p, str) for p in out):
                    raise LanguageSourceError(
                        f"language source returned {len(out)} prompts for {len(group)} slots; expected strings"
                    )
            except (LanguageSourceError, TimeoutError, ConnectionError) as err:
                for i, s in group:
                    self._fault(i, s, f"language source failed: {_cause(err)}")
                faulted.update(ks)
                continue
            dt = (time.perf_counter() - t0) * 1e3
            for k, p in zip(ks, out, strict=True):
                prompts[k] = p
                ms[k] = dt
        return prompts, ms, [k for k in range(len(slots)) if k not in faulted]

    def _observe_and_replan(self, observe: list[tuple[int, _Slot]], replan: set[int]) -> None:
        ids = [i for i, _ in observe]
        t0 = time.perf_counter()
        try:
            obs = self.env.observe(ids)
        except VlasteerError:
            raise
        except Exception as err:
            for i, s in observe:
                self._fault(i, s, f"env.observe failed: {_cause(err)}")
            return
        obs_ms = (time.perf_counter() - t0) * 1e3
        if self.cfg.record_steps:
            for k, (_, s) in enumerate(observe):
                for key, value in obs.items():
                    s.step_obs[key].append(np.array(value[k]))
        picked = [k for k, i in enumerate(ids) if i in replan]
        if not picked:
            return
        if len(picked) != len(ids):
            obs = rows(obs, picked)
        slots = [observe[k] for k in picked]
        prompts, lfp_ms, ok = self._prompts(slots, obs)
        if len(ok) != len(slots):
            if not ok:
                return
            obs = rows(obs, ok)
            slots = [slots[k] for k in ok]
            prompts = [prompts[k] for k in ok]
            lfp_ms = [lfp_ms[k] for k in ok]
        rids = [i for i, _ in slots]
        subtasks = self.env.current_subtask(rids) if self.record_subtasks else None
        seeds = np.array([noise_seed(self.cfg.rng_seed, s.spec, s.replan_index) for _, s in slots], np.int64)
        t0 = time.perf_counter()
        try:
            chunks = np.asarray(self.vla.infer(obs, prompts, noise_seeds=seeds), dtype=np.float32)
            expected = (len(slots), self.action_dim)
            if chunks.ndim != 3 or (chunks.shape[0], chunks.shape[2]) != expected or chunks.shape[1] < self.h:
                raise VLAError(
                    f"VLA returned actions of shape {chunks.shape}; expected ({len(slots)}, >={self.h}, {self.action_dim})"
                )
        except VlasteerError:
            raise
        except (VLAError, TimeoutError, ConnectionError, OSError) as err:
            self.vla_failures += 1
            if self.vla_failures >= self.cfg.max_consecutive_vla_failures:
                raise VLAUnavailableError(
                    f"the VLA failed {self.vla_failures} calls in a row (last: {_cause(err)}); stopping. "
                    "Check the VLA server, then run again: finished episodes are kept"
                ) from err
            for i, s in slots:
                self._fault(i, s, f"VLA infer failed: {_cause(err)}")
            return
        self.vla_failures = 0
        vla_ms = (time.perf_counter() - t0) * 1e3
        chunks = chunks[:, : self.h]
        finite = np.isfinite(chunks).all(axis=(1, 2))
        chunks = np.clip(chunks, self.low, self.high)
        for k, (i, s) in enumerate(slots):
            if not finite[k]:
                self._fault(i, s, f"VLA returned NaN/inf actions at replan step {s.replan_index}")
                continue
            s.prompts.append(prompts[k])
            s.vla_ms.append(vla_ms)
            s.lfp_ms.append(lfp_ms[k])
            s.env_ms.append(obs_ms)
            if subtasks is not None:
                s.subtasks.append(subtasks[k])
            if self.cfg.record_frames:
                s.frames.append(np.array(obs[self.cfg.frame_key][k]))
            s.chunk = chunks[k]
            s.pos = 0
