"""Packing rollout jobs into units for an executor, and running them against the episode store.

``run_jobs`` skips episodes already stored, packs the episodes of jobs that share an env, a VLA and a
rollout config into units (so 16 search candidates of 25 rollouts fill one batch of 64 slots, each
episode with its own job's source), deals every job's episodes evenly over the units so the workers
finish together, and appends each unit's results as it comes back, so a killed driver resumes where
it stopped. The executors themselves (``vlasteer.rollouts.executor``) know nothing of the store.
"""

from __future__ import annotations

import dataclasses
import pickle
from collections.abc import Callable
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

from vlasteer.errors import ConfigError
from vlasteer.rollouts.episode_results import EpisodeResult
from vlasteer.rollouts.executor import Executor
from vlasteer.rollouts.executor import Job
from vlasteer.rollouts.language_sources import LanguageSource


def shard(job: Job, shard_size: int) -> list[Job]:
    """Split a job into jobs of at most ``shard_size`` specs (same name: store keys are unchanged)."""
    if shard_size < 1:
        raise ConfigError(f"shard_size must be >= 1, got {shard_size}")
    return [
        dataclasses.replace(job, specs=job.specs[i : i + shard_size])
        for i in range(0, len(job.specs), shard_size)
    ]


@dataclass(frozen=True)
class _Sources:
    """Picklable factory of the per-spec sources of a packed unit: each job's source is built once."""

    parts: tuple[tuple[Callable[[], LanguageSource], int], ...]
    """(source factory, number of consecutive specs it serves)."""

    def __call__(self) -> list[LanguageSource]:
        out: list[LanguageSource] = []
        for factory, n in self.parts:
            out += [factory()] * n
        return out


def _group_key(job: Job) -> Any:
    try:
        return pickle.dumps((job.env, job.vla, job.rollout))
    except Exception:  # unpicklable factories (in-process only): group by identity
        return (id(job.env), id(job.vla), job.rollout)


def unit_count(episodes: int, shard_size: int | None, workers: int) -> int:
    """Units for a group of ``episodes``: at most ``shard_size`` episodes each, and whole rounds of ``workers``.

    With one unit per ``shard_size`` alone, 336 episodes became units of 256 and 80, and a second
    worker sat idle for most of the batch; with two workers they now become two units of 168.
    """
    n = 1 if shard_size is None else -(-episodes // shard_size)
    if workers > 1:
        n = -(-max(n, workers) // workers) * workers
    return max(1, min(n, episodes))


def split_units(members: Sequence[tuple[int, int]], n: int) -> list[list[tuple[int, int]]]:
    """Deal ``(job, spec)`` pairs into ``n`` units that each hold a near-equal share of every job.

    Units of equal size are not enough: the episodes of one job can cost ten times another's (a
    closed-loop LFP against the bare VLA), and cut in order, one unit would get all of one method.
    So each job is cut into ``n`` contiguous pieces, one per unit (a job stays one run of episodes,
    one language source, in each unit), and the pieces one longer than the rest go to the units
    that have had fewest so far, so unit sizes differ by at most one.
    """
    units: list[list[tuple[int, int]]] = [[] for _ in range(n)]
    by_job: dict[int, list[tuple[int, int]]] = {}
    for m in members:
        by_job.setdefault(m[0], []).append(m)
    start = 0
    for episodes in by_job.values():
        base, extra = divmod(len(episodes), n)
        k = 0
        for u in range(n):
            size = base + ((u - start) % n < extra)
            units[u] += episodes[k : k + size]
            k += size
        start = (start + extra) % n
    return [u for u in units if u]


def run_jobs(
    executor: Executor,
    jobs: Sequence[Job],
    *,
    store=None,
    shard_size: int | None = 256,
    progress: bool = True,
) -> list[list[EpisodeResult]]:
    """Run ``jobs`` on ``executor``; with an ``EpisodeStore``, skip stored episodes and store new ones as units finish.

    Episodes of jobs that share the env, VLA and rollout config are packed together and cut into units
    of at most ``shard_size`` episodes (None: one unit per group), each unit one engine run with a
    source per episode. So many small jobs (search candidates of 25 rollouts) fill the same env batch,
    the units spread over the workers, and a kill loses at most the units in flight. A group is cut
    into at least as many units as the executor has workers, each with its share of every job
    (``split_units``), so the workers finish together.
    Returns ``result[j][i]`` for ``jobs[j].specs[i]`` (stored episodes are read back without frames).
    """
    from vlasteer.rollouts.store import check_unique
    from vlasteer.rollouts.store import episode_key

    if shard_size is not None and shard_size < 1:
        raise ConfigError(f"shard_size must be >= 1 (or None), got {shard_size}")
    done = store.done_keys() if store is not None else set()
    groups: dict[Any, list[tuple[int, int]]] = {}  # group key -> pending (job index, spec index)
    for j, job in enumerate(jobs):
        check_unique(job.specs, job.name)
        todo = [(j, i) for i, s in enumerate(job.specs) if episode_key(job.name, s) not in done]
        if todo:
            groups.setdefault(_group_key(job), []).extend(todo)
    units: list[tuple[list[tuple[int, int]], Job]] = []
    workers = max(1, int(getattr(executor, "workers", 1)))
    for members in groups.values():
        for part in split_units(members, unit_count(len(members), shard_size, workers)):
            runs: list[list] = []  # consecutive episodes of the same job share one source
            for j, _ in part:
                if runs and runs[-1][0] == j:
                    runs[-1][1] += 1
                else:
                    runs.append([j, 1])
            first = jobs[part[0][0]]
            unit = Job(
                name=f"unit-{len(units)}",
                env=first.env,
                vla=first.vla,
                source=_Sources(tuple((jobs[j].source, n) for j, n in runs)),
                specs=tuple(jobs[j].specs[i] for j, i in part),
                rollout=first.rollout,
            )
            units.append((part, unit))
    out: list[list[EpisodeResult | None]] = [[None] * len(job.specs) for job in jobs]
    total = sum(len(part) for part, _ in units)
    bar = None
    if progress and total:
        from tqdm.auto import tqdm

        bar = tqdm(total=total, desc="episodes", unit="ep", dynamic_ncols=True)
    n_ok = n_success = n_error = 0
    try:
        for u, results in executor.imap([unit for _, unit in units]):
            part, _ = units[u]
            for (j, i), r in zip(part, results, strict=True):
                r.index = i
                out[j][i] = r
                if store is not None:
                    store.append(jobs[j].name, r, jobs[j].meta)
                n_ok += r.ok
                n_success += r.success
                n_error += not r.ok
            if store is not None:
                store.flush()
            if bar is not None:
                bar.set_postfix(
                    success=f"{n_success / n_ok:.2f}" if n_ok else "-", errors=n_error, refresh=False
                )
                bar.update(len(part))
    finally:
        if bar is not None:
            bar.close()
    if store is not None and any(r is None for rs in out for r in rs):
        pending = {job.name for job, rs in zip(jobs, out, strict=True) if any(r is None for r in rs)}
        stored = store.results_by_key(pending)
        for j, job in enumerate(jobs):
            for i, s in enumerate(job.specs):
                if out[j][i] is None:
                    out[j][i] = stored[episode_key(job.name, s)]
    return out  # type: ignore[return-value]
