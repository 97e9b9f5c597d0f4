"""Executors: the same seeded jobs give the same results in-process, in a process pool and on Ray."""

from __future__ import annotations

import functools
import os
import signal
import subprocess
import sys
import time

import pytest

from vlasteer.errors import ConfigError
from vlasteer.errors import UnknownNameError
from vlasteer.rollouts.executor import Executor
from vlasteer.rollouts.executor import InProcessExecutor
from vlasteer.rollouts.executor import Job
from vlasteer.rollouts.executor import ProcessPoolExecutor
from vlasteer.rollouts.executor import make_executor
from vlasteer.rollouts.language_sources import OracleSubtasks
from vlasteer.rollouts.language_sources import TaskInstruction
from vlasteer.rollouts.packing import run_jobs
from vlasteer.rollouts.packing import shard
from vlasteer.rollouts.packing import split_units
from vlasteer.rollouts.packing import unit_count
from vlasteer.rollouts.store import EpisodeStore
from vlasteer.testing.fakes import DyingEnvFactory
from vlasteer.testing.fakes import PointReachEnv
from vlasteer.testing.fakes import PromptedPointVLA
from vlasteer.testing.fakes import point_specs


def jobs(b: int = 4) -> list[Job]:
    return [
        Job("base", functools.partial(PointReachEnv, b), PromptedPointVLA, TaskInstruction, point_specs(9)),
        Job(
            "oracle",
            functools.partial(PointReachEnv, b),
            PromptedPointVLA,
            OracleSubtasks,
            point_specs(7, seed0=100),
        ),
    ]


def outcome(results_per_job):
    return [[(r.spec, r.success, r.length, r.prompts, r.error) for r in rs] for rs in results_per_job]


@pytest.fixture(scope="module")
def reference():
    return outcome(InProcessExecutor().map(jobs()))


def test_in_process_results_do_not_depend_on_batch_size_or_sharding(reference):
    assert outcome(InProcessExecutor().map(jobs(b=1))) == reference
    sharded = [s for job in jobs(b=3) for s in shard(job, 2)]
    flat = [r for rs in InProcessExecutor().map(sharded) for r in rs]
    assert [(r.spec, r.success, r.length, r.prompts, r.error) for r in flat] == [
        e for rs in reference for e in rs
    ]
    successes = [e[1] for rs in reference for e in rs]
    assert any(successes)
    assert not all(successes)


@pytest.mark.slow
def test_process_pool_matches_in_process(reference):
    with ProcessPoolExecutor(max_workers=2) as ex:
        assert isinstance(ex, Executor)
        assert outcome(ex.map(jobs(b=2))) == reference
        got = run_jobs(ex, jobs(b=5), shard_size=3, progress=False)
    assert outcome(got) == reference


@pytest.mark.slow
def test_ray_local_matches_in_process(reference):
    pytest.importorskip("ray")
    ex = make_executor("ray", num_cpus=2)
    try:
        assert outcome(run_jobs(ex, jobs(b=3), shard_size=4, progress=False)) == reference
    finally:
        ex.shutdown()


@pytest.mark.slow
def test_a_dying_worker_is_retried_then_reported_as_errors(tmp_path, reference):
    base = jobs()[0]
    once = Job(
        base.name, DyingEnvFactory(str(tmp_path / "once"), 4, deaths=1), base.vla, base.source, base.specs
    )
    always = Job(
        "doomed",
        DyingEnvFactory(str(tmp_path / "always"), 4, deaths=99),
        base.vla,
        base.source,
        base.specs[:2],
    )
    with ProcessPoolExecutor(max_workers=1, max_job_attempts=2) as ex:
        survived = ex.map([once])
        assert outcome(survived) == reference[:1]  # rerun on a fresh worker, same results
        store = EpisodeStore(tmp_path / "s")
        [doomed] = run_jobs(ex, [always], store=store, progress=False)
    assert all(not r.ok and "worker process died" in r.error and r.attempts == 2 for r in doomed)
    assert len(store.errors()) == 2
    assert len(store.episodes()) == 0  # not done: a rerun tries them again


_UNGUARDED = """
import functools
from vlasteer.rollouts.executor import Job, ProcessPoolExecutor
from vlasteer.rollouts.language_sources import TaskInstruction
from vlasteer.testing.fakes import PointReachEnv, PromptedPointVLA, point_specs
job = Job("base", functools.partial(PointReachEnv, 2), PromptedPointVLA, TaskInstruction, point_specs(2))
with ProcessPoolExecutor(max_workers=1, max_job_attempts=2) as ex:
    print(ex.map([job]))
"""


@pytest.mark.slow
def test_workers_that_cannot_start_are_named_as_a_set_up_fault_not_recorded_as_episodes(tmp_path):
    """A driver script without a ``__main__`` guard: every spawned worker dies re-importing it."""
    script = tmp_path / "driver.py"
    script.write_text(_UNGUARDED)
    env = {**os.environ, "OMP_NUM_THREADS": "1"}
    done = subprocess.run(
        [sys.executable, str(script)], capture_output=True, text=True, timeout=120, env=env, cwd=tmp_path
    )
    assert done.returncode != 0
    assert "no rollout worker process ever started: 2 pools" in done.stderr
    assert 'if __name__ == "__main__":' in done.stderr
    assert "EpisodeResult" not in done.stdout  # nothing was recorded as an episode


def test_run_jobs_with_a_store_resumes_without_duplicates(tmp_path, reference):
    store = EpisodeStore(tmp_path / "s")
    first = run_jobs(InProcessExecutor(), [jobs()[0]], store=store, shard_size=4, progress=False)
    assert outcome(first) == reference[:1]
    vla_calls = []

    class CountingVLA(PromptedPointVLA):
        def infer(self, *a, **k):
            vla_calls.append(1)
            return super().infer(*a, **k)

    again = [*jobs()]
    again = [Job(j.name, j.env, CountingVLA, j.source, j.specs) for j in again]
    got = run_jobs(InProcessExecutor(), again, store=store, shard_size=4, progress=False)
    assert outcome(got) == reference
    assert len(store.episodes()) == 16
    assert store.episodes()["key"].is_unique
    assert len(store.episodes("base")) == 9  # the finished job was not rerun
    n_oracle_replans = sum(len(r.prompts) for r in got[1])
    assert len(vla_calls) <= n_oracle_replans


BATCHES: list[int] = []


class BatchCountingVLA(PromptedPointVLA):
    def infer(self, observations, prompts, noise_seeds=None):
        BATCHES.append(len(prompts))
        return super().infer(observations, prompts, noise_seeds)


def test_run_jobs_packs_small_jobs_into_one_batch(reference):
    # four "search candidates" of 4 episodes each, on a 16-slot env: one engine run, full batches
    specs = point_specs(16)
    small = [
        Job(
            f"cand{c}",
            functools.partial(PointReachEnv, 16),
            BatchCountingVLA,
            TaskInstruction,
            specs[c * 4 : c * 4 + 4],
        )
        for c in range(4)
    ]
    BATCHES.clear()
    packed = run_jobs(InProcessExecutor(), small, progress=False)
    assert BATCHES[0] == 16
    apart = InProcessExecutor().map(small)
    assert outcome(packed) == outcome(apart)
    assert [r.spec for rs in packed for r in rs] == specs


def test_a_batch_is_cut_into_whole_rounds_of_workers_each_unit_at_most_shard_size():
    assert unit_count(336, 256, 1) == 2  # the fit-head batch: no longer one unit of 256 and one of 80
    assert unit_count(336, 256, 2) == 2
    assert unit_count(600, 256, 2) == 4  # 3 units would leave a worker idle in the last round
    assert unit_count(40, 256, 2) == 2
    assert unit_count(1, 256, 2) == 1
    assert unit_count(10, None, 1) == 1
    assert unit_count(10, None, 3) == 3


@pytest.mark.parametrize("sizes", [(9, 7), (1, 1, 1, 1, 1), (40, 3, 17, 2), (5, 5, 5)])
@pytest.mark.parametrize("n", [1, 2, 3, 4])
def test_units_hold_a_near_equal_share_of_every_job_as_one_run(sizes, n):
    members = [(j, i) for j, m in enumerate(sizes) for i in range(m)]
    units = split_units(members, n)
    assert sorted(m for u in units for m in u) == sorted(members)
    lengths = [len(u) for u in units]
    assert max(lengths) - min(lengths) <= 1
    for j in range(len(sizes)):
        shares = [sum(1 for jj, _ in u if jj == j) for u in units]
        assert max(shares) - min(shares) <= 1
        for u in units:  # a job's episodes in a unit are consecutive and in spec order: one source
            mine = [k for k, (jj, _) in enumerate(u) if jj == j]
            if mine:
                assert mine == list(range(mine[0], mine[0] + len(mine)))
                assert [u[k][1] for k in mine] == sorted(u[k][1] for k in mine)


class TwoWorkers(InProcessExecutor):
    """In-process, but reports two workers, and records the units it is given."""

    workers = 2

    def __init__(self) -> None:
        self.units: list[Job] = []

    def imap(self, jobs):
        self.units = list(jobs)
        return super().imap(jobs)


def test_run_jobs_gives_each_worker_a_share_of_every_job(reference):
    ex = TwoWorkers()
    got = run_jobs(ex, jobs(b=4), progress=False)
    assert outcome(got) == reference
    assert len(ex.units) == 2
    for unit in ex.units:  # 9 base and 7 oracle episodes: 4 or 5 of one and 3 or 4 of the other each
        seeds = [s.seed for s in unit.specs]
        assert sum(s < 100 for s in seeds) in (4, 5)
        assert sum(s >= 100 for s in seeds) in (3, 4)


def test_bad_executor_config_is_explained():
    with pytest.raises(UnknownNameError, match="process"):
        make_executor("proces")
    with pytest.raises(ConfigError, match="max_workers"):
        ProcessPoolExecutor(max_workers=0)
    with pytest.raises(ConfigError, match="factory"):
        Job("x", PointReachEnv(1), PromptedPointVLA, TaskInstruction, ())
    with pytest.raises(ConfigError, match="shard_size"):
        shard(jobs()[0], 0)


def test_rollouts_over_an_openpi_server_match_in_process_and_stop_when_it_goes_down():
    # remote workers talk to a VLA server by URL: a loopback server stands in for the GPU machine
    from vlasteer.rollouts.rollout import VLAUnavailableError
    from vlasteer.rollouts.rollout import run_episodes
    from vlasteer.rollouts.rollout_config import RolloutConfig
    from vlasteer.vlas import openpi

    specs = point_specs(8)
    ref = run_episodes(PointReachEnv(4), PromptedPointVLA(), TaskInstruction(), specs, progress=False)
    with openpi.PolicyServer(PromptedPointVLA(), port=0) as server:
        client = openpi.connect(server.url, "tabletop", max_reconnects=0, request_timeout_s=10)
        got = run_episodes(PointReachEnv(4), client, TaskInstruction(), specs, progress=False)
    # the server honours per-row noise seeds, so the same seeds give the same episodes over the wire
    assert outcome([got]) == outcome([ref])
    down = RolloutConfig(max_consecutive_vla_failures=2, progress=False)
    with pytest.raises(VLAUnavailableError, match="failed 2 calls in a row"):
        run_episodes(PointReachEnv(4), client, TaskInstruction(), specs, config=down)


class _Closable:
    def __init__(self, name: str) -> None:
        self.name = name
        self.closed = False

    def close(self) -> None:
        self.closed = True


def test_the_worker_cache_closes_what_it_evicts_least_recently_used_first() -> None:
    from vlasteer.rollouts import executor

    partial = functools.partial
    executor._CACHE.clear()
    try:
        shared = executor._cached(partial(_Closable, "shared vla"))  # not owned: may be held elsewhere
        made = [
            executor._cached(partial(_Closable, f"env{i}"), owned=True)
            for i in range(executor._CACHE_LIMIT - 1)
        ]
        executor._cached(partial(_Closable, "env0"), owned=True)  # used again: now the most recent
        executor._cached(partial(_Closable, "new"), owned=True)  # evicts the shared object, the oldest
        assert not shared.closed  # evicted, but never closed: its owner may still use it
        extra = executor._cached(partial(_Closable, "newer"), owned=True)  # evicts env1
        assert made[1].closed  # the least recently used owned env went, and was closed
        assert not made[0].closed
        assert executor._cached(partial(_Closable, "env0"), owned=True) is made[0]
        assert not extra.closed
    finally:
        executor._CACHE.clear()


def test_a_ray_cluster_that_refuses_the_driver_names_the_token_step(monkeypatch):
    ray = pytest.importorskip("ray")
    from ray.exceptions import AuthenticationError

    from vlasteer.errors import VlasteerError
    from vlasteer.rollouts.executor import RayExecutor

    # what ray.init(address=...) raises when the cluster uses token authentication and this machine has no token
    message = "Token authentication is enabled but no authentication token was found."

    def refuse(*args, **kwargs):
        raise AuthenticationError(message)

    monkeypatch.setattr(ray, "is_initialized", lambda: False)
    monkeypatch.setattr(ray, "init", refuse)
    with pytest.raises(VlasteerError) as caught:
        RayExecutor(address="head:6379")
    text = str(caught.value)
    assert "head:6379" in text
    assert message in text
    assert "ray get-auth-token --generate" in text
    assert "every" in text


def test_a_rerun_of_finished_jobs_reads_the_store_once_and_returns_each_jobs_own_episodes(
    tmp_path, reference, monkeypatch
):
    """Resuming a stage whose jobs are all stored (or a gated pass whose refused episodes were prefilled)
    reads the episodes back in one pass over the store's parts, not one pass per job."""
    store = EpisodeStore(tmp_path / "s", flush_every=2)  # many small parts, as a long run writes
    run_jobs(InProcessExecutor(), jobs(), store=store, shard_size=3, progress=False)
    reads = []
    real = EpisodeStore.episodes
    monkeypatch.setattr(EpisodeStore, "episodes", lambda self, job=None: reads.append(job) or real(self, job))
    got = run_jobs(InProcessExecutor(), jobs(), store=store, progress=False)
    assert outcome(got) == reference
    assert reads == [None]


_PARENT = """
import os, sys, time
from vlasteer.rollouts.executor import ProcessPoolExecutor
ex = ProcessPoolExecutor(max_workers=1)
pool = ex._get_pool()
print(pool.submit(os.getpid).result(), flush=True)
pool.submit(time.sleep, 120)
time.sleep(120)
"""


def _alive(pid: int) -> bool:
    try:
        with open(f"/proc/{pid}/status") as f:
            return "\\nState:\\tZ" not in f.read()  # a zombie has exited; only its reaping is left
    except FileNotFoundError:
        return False


@pytest.mark.slow
@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="the parent-death signal is Linux's")
def test_workers_exit_when_their_parent_is_killed(tmp_path):
    """``timeout`` or ``kill`` stops only the stage command's own process: its workers must not roll on."""
    parent = subprocess.Popen(
        [sys.executable, "-c", _PARENT], stdout=subprocess.PIPE, text=True, start_new_session=True
    )
    worker = None
    try:
        worker = int(parent.stdout.readline())
        assert _alive(worker)
        parent.kill()
        parent.wait(timeout=10)
        deadline = time.monotonic() + 15
        while _alive(worker) and time.monotonic() < deadline:
            time.sleep(0.1)
        assert not _alive(worker), "the worker outlived its killed parent"
    finally:
        if parent.poll() is None:
            parent.kill()
        if worker is not None and _alive(worker):
            os.kill(worker, signal.SIGKILL)
