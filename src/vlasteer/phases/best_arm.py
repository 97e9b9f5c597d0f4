"""Best-arm allocation for interactive language search, independent of how rollouts are run.

Each candidate language sequence is an arm; one pull is one closed-loop rollout with that
sequence, a Bernoulli success. The base VLA with the task instruction is one more arm, ``BASE``,
pulled independently from the same initial-state distribution, so that for every candidate

    Δ̂ = mean(steered successes) − mean(base successes),
    se(Δ̂) = sqrt(p̂(1 − p̂)/n + p̂_b(1 − p̂_b)/n_b).

Three allocation methods, chosen by ``BestArmConfig.method``:

* ``successive_halving``: the paper's schedule. M = 25 rollouts for every candidate, keep the
  top G = 8, give each of them 75 more, pick the best mean. Spends exactly N·M + min(N, G)·75
  candidate rollouts plus the base rollouts.
* ``lucb``: LUCB (Kalyanakrishnan et al. 2012) with KL confidence bounds for Bernoulli arms.
  After a short warm-up, each round pulls the empirical leader and its strongest challenger(s)
  (the highest upper bounds among the others); it stops once the leader's lower bound is within
  ε of every other arm's upper bound, or the budget is spent. It needs tens of sequential rounds
  where successive halving needs two; ``challengers`` > 1 trades some efficiency for fewer.
* ``elimination``: successive elimination with the same bounds. Each round pulls every
  surviving arm, drops those whose upper bound falls below the best lower bound, and stops like
  LUCB.

Every method is a resumable state machine: ``ask()`` returns the pulls still owed, as
``Pull(arm, first, count)`` where ``first`` is the index of the arm's first rollout in the pull
(rollout i of arm a is the same rollout across restarts, so its seed and store key can be
derived from (a, i)); ``tell(arm, outcomes)`` records results in rollout-index order, partial
pulls allowed; ``skip(arm)`` gives up on a rollout index that keeps failing; ``state_dict()``/``from_state_dict`` (or ``save``/``load_search``) round-trip the
whole state through JSON. Asking twice without telling returns the same pulls, and telling more
than is owed raises, so a restarted search never repeats a rollout. A rollout that failed for
infrastructure reasons is simply not told; it stays owed and is asked again.

The config and the value types (``BestArmConfig``, ``BASE``, ``Pull``, ``ArmEstimate``) live in
``best_arm_config.py``; the KL confidence bounds (``kl_bounds``, ``exploration_rate``) in
``best_arm_bounds.py``.
"""

from __future__ import annotations

import json
import math
from collections.abc import Mapping
from collections.abc import Sequence
from dataclasses import asdict
from dataclasses import dataclass
from dataclasses import field
from pathlib import Path
from typing import Any

import numpy as np

from vlasteer.config import write_json
from vlasteer.errors import VlasteerError
from vlasteer.errors import check_name
from vlasteer.phases.best_arm_bounds import exploration_rate
from vlasteer.phases.best_arm_bounds import kl_bounds
from vlasteer.phases.best_arm_config import BASE
from vlasteer.phases.best_arm_config import ArmEstimate
from vlasteer.phases.best_arm_config import BestArmConfig
from vlasteer.phases.best_arm_config import Pull

FORMAT = "vlasteer.best_arm/1"


# --------------------------------------------------------------------------------------------
# The state machine
# --------------------------------------------------------------------------------------------


@dataclass
class BestArmSearch:
    """Allocation of rollouts to candidates; see the module docstring for the protocol."""

    config: BestArmConfig
    candidates: tuple[str, ...]
    successes: dict[str, int] = field(default_factory=dict)
    pulls: dict[str, int] = field(default_factory=dict)
    pending: dict[str, int] = field(default_factory=dict)
    alive: list[str] = field(default_factory=list)
    stage: int = 0
    """0 before the first batch; each method counts its batches from 1."""
    finished: bool = False
    tiebreak: dict[str, float] = field(default_factory=dict)
    skipped: dict[str, int] = field(default_factory=dict)
    """Rollout indices given up on per arm (``skip``): they are never counted and never re-asked."""

    def __post_init__(self) -> None:
        self.candidates = tuple(str(c) for c in self.candidates)
        if not self.candidates:
            raise VlasteerError("best-arm search needs at least one candidate.")
        if len(set(self.candidates)) != len(self.candidates):
            dup = next(c for c in self.candidates if self.candidates.count(c) > 1)
            raise VlasteerError(f"candidate ids must be unique; {dup!r} appears twice.")
        if BASE in self.candidates:
            raise VlasteerError(f"{BASE!r} is reserved for the base arm; rename that candidate.")
        arms = (BASE, *self.candidates)
        for arm in arms:
            self.successes.setdefault(arm, 0)
            self.pulls.setdefault(arm, 0)
        if not self.alive and self.stage == 0:
            self.alive = list(self.candidates)
        if not self.tiebreak:
            keys = np.random.default_rng(self.config.seed).random(len(self.candidates))
            self.tiebreak = {c: float(k) for c, k in zip(self.candidates, keys, strict=True)}

    # -- protocol -------------------------------------------------------------------------------

    @property
    def done(self) -> bool:
        return self.finished and not any(self.pending.values())

    def ask(self) -> list[Pull]:
        """The pulls still owed (the same ones again until told); [] once done."""
        if not any(self.pending.values()):
            if self.finished:
                return []
            self._plan_next()
        return [Pull(arm, self._next_index(arm), n) for arm, n in self.pending.items() if n > 0]

    def _next_index(self, arm: str) -> int:
        return self.pulls[arm] + self.skipped.get(arm, 0)

    def skip(self, arm: str, count: int = 1) -> None:
        """Give up on the next ``count`` owed rollouts of ``arm`` (an infrastructure fault that
        retrying does not fix): they stay owed, but the next ask uses fresh rollout indices."""
        if arm not in self.pulls:
            check_name("arm", arm, self.pulls)
        if not 1 <= count <= self.pending.get(arm, 0):
            raise VlasteerError(
                f"cannot skip {count} rollouts of {arm!r}: {self.pending.get(arm, 0)} are owed."
            )
        self.skipped[arm] = self.skipped.get(arm, 0) + count

    def tell(self, arm: str, outcomes: Sequence[bool | int] | int, n: int | None = None) -> None:
        """Record rollouts of ``arm`` in rollout-index order: per-rollout successes (bools or 0/1),
        or a success count with ``n`` rollouts."""
        if arm not in self.pulls:
            check_name("arm", arm, self.pulls)  # raises with a did-you-mean
        if isinstance(outcomes, (int, np.integer)) and not isinstance(outcomes, bool):
            if n is None:
                raise VlasteerError(
                    "tell(arm, successes) with a count needs n=<rollouts>; or pass per-rollout outcomes."
                )
            count, wins = int(n), int(outcomes)
            if not 0 <= wins <= count:
                raise VlasteerError(f"{wins} successes out of {count} rollouts is impossible.")
        else:
            raw = list(outcomes)
            if any(v not in (0, 1) for v in raw):  # True == 1 and False == 0; 0.5 or 2 are refused
                raise VlasteerError(
                    f"outcomes of {arm!r} must be successes (True/1) or failures (False/0), got {raw}."
                )
            values = [int(v) for v in raw]
            if n is not None and n != len(values):
                raise VlasteerError(f"n={n} but {len(values)} outcomes were given for {arm!r}.")
            count, wins = len(values), sum(values)
        owed = self.pending.get(arm, 0)
        if count > owed:
            raise VlasteerError(
                f"{count} rollouts of {arm!r} told but only {owed} are owed: these would be duplicate rollouts. "
                "Tell only the results of pulls returned by ask()."
            )
        self.successes[arm] += wins
        self.pulls[arm] += count
        self.pending[arm] = owed - count
        if self.pending[arm] == 0:
            del self.pending[arm]
        if not self.pending and not self.finished:
            self._batch_complete()

    @property
    def best(self) -> str:
        """The selected candidate (final once ``done``): the leader among surviving candidates."""
        return self._leader(self.alive or list(self.candidates))

    # -- reporting ------------------------------------------------------------------------------

    @property
    def spent(self) -> int:
        """Candidate rollouts told so far (base rollouts excluded)."""
        return sum(self.pulls[c] for c in self.candidates)

    def estimate(self, arm: str) -> ArmEstimate:
        n, s = self.pulls[arm], self.successes[arm]
        p = s / n if n else math.nan
        se = math.sqrt(p * (1 - p) / n) if n else math.nan
        nb, sb = self.pulls[BASE], self.successes[BASE]
        pb = sb / nb if nb else math.nan
        seb = math.sqrt(pb * (1 - pb) / nb) if nb else math.nan
        return ArmEstimate(
            arm=arm,
            pulls=n,
            successes=s,
            mean=p,
            se=se,
            delta_hat=p - pb if arm != BASE else 0.0,
            delta_se=math.sqrt(se**2 + seb**2) if arm != BASE else 0.0,
            alive=arm in self.alive,
        )

    def estimates(self) -> list[ArmEstimate]:
        """Δ̂ ± se for every candidate, in candidate order."""
        return [self.estimate(c) for c in self.candidates]

    def summary(self) -> dict[str, Any]:
        """For a progress bar: candidates alive, rollouts spent, and the current best Δ̂."""
        best = self.estimate(self.best)
        return {
            "alive": len(self.alive),
            "spent": self.spent,
            "budget": self.budget,
            "base": self.pulls[BASE],
            "best": best.arm,
            "best_delta_hat": best.delta_hat,
            "best_delta_se": best.delta_se,
        }

    # -- persistence ----------------------------------------------------------------------------

    def state_dict(self) -> dict[str, Any]:
        return {
            "format": FORMAT,
            "config": asdict(self.config),
            "candidates": list(self.candidates),
            "successes": dict(self.successes),
            "pulls": dict(self.pulls),
            "pending": dict(self.pending),
            "alive": list(self.alive),
            "stage": self.stage,
            "finished": self.finished,
            "tiebreak": dict(self.tiebreak),
            "skipped": dict(self.skipped),
        }

    @classmethod
    def from_state_dict(cls, state: Mapping[str, Any]) -> BestArmSearch:
        if state.get("format") != FORMAT:
            raise VlasteerError(
                f"not a best-arm search state (format={state.get('format')!r}, expected {FORMAT!r})."
            )
        config = BestArmConfig(**state["config"])
        klass = _CLASSES[config.method]
        return klass(
            config=config,
            candidates=tuple(state["candidates"]),
            successes={str(k): int(v) for k, v in state["successes"].items()},
            pulls={str(k): int(v) for k, v in state["pulls"].items()},
            pending={str(k): int(v) for k, v in state["pending"].items()},
            alive=[str(a) for a in state["alive"]],
            stage=int(state["stage"]),
            finished=bool(state["finished"]),
            tiebreak={str(k): float(v) for k, v in state["tiebreak"].items()},
            skipped={str(k): int(v) for k, v in state.get("skipped", {}).items()},
        )

    def save(self, path: str | Path) -> Path:
        """Write the state as JSON atomically; call it after every ``tell`` to survive a kill."""
        return write_json(path, self.state_dict())

    # -- method hooks ---------------------------------------------------------------------------

    @property
    def budget(self) -> int:
        raise NotImplementedError

    def _plan_next(self) -> None:
        raise NotImplementedError

    def _batch_complete(self) -> None:
        raise NotImplementedError

    def _owe(self, arm: str, n: int) -> None:
        if n > 0:
            self.pending[arm] = self.pending.get(arm, 0) + n

    def _means(self, arms: Sequence[str]) -> np.ndarray:
        return np.array([self.successes[a] / self.pulls[a] if self.pulls[a] else -math.inf for a in arms])

    def _ranked(self, arms: Sequence[str]) -> list[str]:
        """Best first: by mean, then by the seeded tie-break (never by candidate order)."""
        means = self._means(arms)
        return [a for _, _, a in sorted(zip(-means, [-self.tiebreak[a] for a in arms], arms, strict=True))]

    def _leader(self, arms: Sequence[str]) -> str:
        return self._ranked(arms)[0]


class SuccessiveHalving(BestArmSearch):
    """The paper's two rounds: M rollouts for all, then ``extra_rollouts`` for the top G."""

    @property
    def budget(self) -> int:
        """Candidate rollouts this search will spend in all (exactly)."""
        return self.config.sh_budget(len(self.candidates))

    def _plan_next(self) -> None:
        c = self.config
        if self.stage == 0:
            self._owe(BASE, c.base_rollouts)
            for arm in self.candidates:
                self._owe(arm, c.initial_rollouts)
        else:
            for arm in self.alive:
                self._owe(arm, c.extra_rollouts)
        self.stage += 1

    def _batch_complete(self) -> None:
        if self.stage == 1:
            self.alive = self._ranked(self.candidates)[: self.config.keep_top]
            if self.config.extra_rollouts == 0:
                self.finished = True
        else:
            self.finished = True


class _ConfidenceBounds(BestArmSearch):
    """Shared by LUCB and elimination: warm-up, budget, bounds and the ε-stopping rule."""

    @property
    def budget(self) -> int:
        """The most candidate rollouts this search will spend (it may stop earlier)."""
        c = self.config
        return c.budget if c.budget is not None else max(1, c.sh_budget(len(self.candidates)) // 2)

    def bounds(self, arms: Sequence[str]) -> tuple[np.ndarray, np.ndarray]:
        """(lower, upper) confidence bounds on the success rates of ``arms``."""
        # candidate tallies change only with ``spent``, so one bisection per state serves a round
        cache = self.__dict__.get("_bounds")
        if cache is None or cache[0] != self.spent:
            beta = exploration_rate(self.spent, len(self.candidates), self.config.delta)
            s = np.array([self.successes[a] for a in self.candidates])
            n = np.array([self.pulls[a] for a in self.candidates])
            lcb, ucb = kl_bounds(s, n, beta)
            cache = (
                self.spent,
                dict(zip(self.candidates, lcb, strict=True)),
                dict(zip(self.candidates, ucb, strict=True)),
            )
            self.__dict__["_bounds"] = cache
        return np.array([cache[1][a] for a in arms]), np.array([cache[2][a] for a in arms])

    def _separated(self) -> bool:
        """The leader's lower bound is within ε of every other surviving arm's upper bound."""
        if len(self.alive) <= 1:
            return True
        lead = self._leader(self.alive)
        lcb, ucb = self.bounds(self.alive)
        i = self.alive.index(lead)
        return bool(lcb[i] > np.delete(ucb, i).max() - self.config.epsilon)

    def _plan_next(self) -> None:
        c = self.config
        if self.stage == 0:
            self._owe(BASE, c.base_rollouts)
            warm = min(c.warmup_rollouts, max(1, self.budget // len(self.candidates)))
            for arm in self.candidates:
                self._owe(arm, warm)
        else:
            self._plan_round(self.budget - self.spent)
        self.stage += 1
        if not self.pending:
            self.finished = True

    def _batch_complete(self) -> None:
        self._prune()
        if self._separated() or self.spent >= self.budget:
            self.finished = True

    def _plan_round(self, remaining: int) -> None:
        raise NotImplementedError

    def _prune(self) -> None:
        """Elimination drops dominated arms; LUCB keeps all."""


class LUCB(_ConfidenceBounds):
    """Each round: the leader and its ``challengers`` strongest challengers (highest upper bounds)
    get a batch each. One challenger is classic LUCB; more fill a wide executor in fewer rounds."""

    def _plan_round(self, remaining: int) -> None:
        lead = self._leader(self.alive)
        others = [a for a in self.alive if a != lead]
        _, ucb = self.bounds(others)
        # ties in the upper bound go to the less-pulled arm, then the seeded tie-break
        ranked = sorted(
            zip(others, ucb, strict=True), key=lambda t: (-t[1], self.pulls[t[0]], -self.tiebreak[t[0]])
        )
        chosen = [lead] + [a for a, _ in ranked[: self.config.challengers]]
        each = min(self.config.batch_rollouts, remaining // len(chosen))
        if each >= 1:
            for arm in chosen:
                self._owe(arm, each)
        elif remaining >= 1:  # fewer rollouts left than arms: spend them on the least pulled
            for arm in sorted(chosen, key=lambda a: self.pulls[a])[:remaining]:
                self._owe(arm, 1)


class SuccessiveElimination(_ConfidenceBounds):
    """Each round every surviving candidate gets a batch; dominated candidates are dropped."""

    def _plan_round(self, remaining: int) -> None:
        each = min(self.config.batch_rollouts, remaining // len(self.alive))
        if each >= 1:
            for arm in self.alive:
                self._owe(arm, each)

    def _prune(self) -> None:
        lcb, ucb = self.bounds(self.alive)
        keep = ucb >= lcb.max()
        self.alive = [a for a, k in zip(self.alive, keep, strict=True) if k]


_CLASSES: dict[str, type[BestArmSearch]] = {
    "successive_halving": SuccessiveHalving,
    "lucb": LUCB,
    "elimination": SuccessiveElimination,
}


def make_search(config: BestArmConfig, candidates: Sequence[str]) -> BestArmSearch:
    """A fresh search over ``candidates`` (unique ids) with the method of ``config``."""
    return _CLASSES[config.method](config=config, candidates=tuple(candidates))


def load_search(path: str | Path) -> BestArmSearch:
    """Resume a search saved with ``BestArmSearch.save``."""
    path = Path(path)
    if not path.is_file():
        raise VlasteerError(f"no search state at {path}; start a new search instead.")
    try:
        state = json.loads(path.read_text())
    except json.JSONDecodeError as err:
        raise VlasteerError(f"{path} is not valid JSON ({err}); delete it to restart this search.") from None
    return BestArmSearch.from_state_dict(state)


__all__ = [
    "LUCB",
    "BestArmSearch",
    "SuccessiveElimination",
    "SuccessiveHalving",
    "load_search",
    "make_search",
]
