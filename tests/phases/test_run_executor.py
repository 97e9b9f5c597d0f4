"""A run keeps one executor for all its stages: a process pool starts its workers once, and close ends them."""

from __future__ import annotations

import functools
import os
import time
from pathlib import Path

import pytest

from vlasteer.phases.rundir import RunDir
from vlasteer.phases.schema import PipelineConfig
from vlasteer.rollouts.executor import InProcessExecutor
from vlasteer.rollouts.executor import Job
from vlasteer.rollouts.language_sources import TaskInstruction
from vlasteer.testing.fakes import PointReachEnv
from vlasteer.testing.fakes import PromptedPointVLA
from vlasteer.testing.fakes import point_specs


def _jobs(name: str, seed0: int) -> list[Job]:
    env = functools.partial(PointReachEnv, 3)
    return [Job(name, env, PromptedPointVLA, TaskInstruction, point_specs(6, seed0=seed0))]


def _alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    return True


def _outcome(results):
    return [[(r.spec, r.success, r.length) for r in rs] for rs in results]


@pytest.mark.slow
def test_a_runs_process_pool_serves_every_run_jobs_call_and_close_ends_its_workers(tmp_path: Path) -> None:
    run = RunDir(PipelineConfig(run=tmp_path / "run", executor="process", workers=2, progress=False))
    with run:
        first = run.run_jobs(_jobs("a", 0))
        pool = run.executor()._pool
        workers = set(pool._processes)
        second = run.run_jobs(_jobs("b", 50))
        # a variant of the run (a search mode, E5's tasks) shares the pool too
        variant = run.with_config(run.config)
        third = variant.run_jobs(_jobs("c", 90))
        assert run.executor()._pool is pool
        assert set(pool._processes) == workers
        assert len(workers) == 2
        assert variant.executor() is run.executor()
    assert run._executor is None
    deadline = time.monotonic() + 10
    while any(_alive(pid) for pid in workers) and time.monotonic() < deadline:
        time.sleep(0.1)
    assert not any(_alive(pid) for pid in workers)
    # the pool's episodes are the in-process ones
    ref = InProcessExecutor()
    assert _outcome(first) == _outcome(ref.map(_jobs("a", 0)))
    assert _outcome(second) == _outcome(ref.map(_jobs("b", 50)))
    assert _outcome(third) == _outcome(ref.map(_jobs("c", 90)))


def test_an_in_process_run_needs_no_close(tmp_path: Path) -> None:
    run = RunDir(PipelineConfig(run=tmp_path / "run", progress=False))
    got = run.run_jobs(_jobs("a", 0))
    assert run.executor() is run.executor()
    run.close()
    assert _outcome(got) == _outcome(InProcessExecutor().map(_jobs("a", 0)))
