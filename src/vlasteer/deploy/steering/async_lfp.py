"""``AsyncLFP`` (beyond the paper): the LFP runs in a worker thread beside the control loop.

It publishes its latest ℓ per episode, and a replan step never waits for it. Until an episode's first ℓ
arrives the task instruction is used (``first="instruction"``, so the first VLA call costs no LFP
latency), or the first step waits once for it, bounded by the budget (``first="wait"``).
"""

from __future__ import annotations

import collections
import threading
import time
from dataclasses import dataclass

import numpy as np

from vlasteer.deploy.steering.config import ASYNC_FIRST
from vlasteer.environment import EnvInfo
from vlasteer.environment import EpisodeSpec
from vlasteer.errors import ConfigError
from vlasteer.errors import check_name
from vlasteer.lfp_io import INITIAL_IMAGE
from vlasteer.lfp_io import PREVIOUS_LINE
from vlasteer.rollouts.language_sources import LanguagePolicyLike
from vlasteer.rollouts.language_sources import LanguageSourceError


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
        self._first: dict[int, tuple[int, np.ndarray]] = {}  # slot -> (epoch, the episode's first agent view)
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
            self._first.pop(env_id, None)

    def prompts(self, env, env_ids, obs, replan_index) -> list[str]:
        env_ids = list(env_ids)
        with self._cond:
            if self._error is not None:
                err, self._error = self._error, None
                raise LanguageSourceError(f"async LFP generate failed: {type(err).__name__}: {err}") from err
            for k, i in enumerate(env_ids):
                row = {key: np.array(value[k]) for key, value in obs.items()}
                # l_{t-1} for an LFP trained with sft.history: the slot's latest published line of this episode
                got = self._latest.get(i)
                row[PREVIOUS_LINE] = np.array(got[2] if got is not None and got[0] == self._epoch[i] else "")
                # the episode's first agent view, for an LFP trained with sft.initial_view
                if "agent_image" in row:
                    first = self._first.get(i)
                    if first is None or first[0] != self._epoch[i]:
                        first = self._first[i] = (self._epoch[i], row["agent_image"].copy())
                    row[INITIAL_IMAGE] = first[1]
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
