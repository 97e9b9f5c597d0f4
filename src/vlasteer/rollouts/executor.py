"""The executor seam: map rollout jobs to workers and return their results. One API, three backends.

A ``Job`` names everything a worker needs to roll out a list of episodes: picklable zero-argument
factories for the environment, the VLA and the language source (``functools.partial`` of a class
or function, or a config object with ``__call__``), the specs and the rollout config. A VLA factory
can be a client of a remote VLA server (``functools.partial(vlasteer.vlas.openpi.connect, URL,
"tabletop")``), so many CPU env workers share one GPU server.

- ``InProcessExecutor``: runs jobs one after another in this process (batched envs; the default).
- ``ProcessPoolExecutor``: a local pool of ``spawn``-ed processes (``concurrent.futures``).
- ``RayExecutor``: Ray tasks, on a cluster (``address="ray://head:10001"`` or ``"auto"``) or a local
  Ray started on demand.

Results are order-independent: every episode's initial state and VLA noise come from its spec and
replan index (see ``vlasteer.rollouts.rollout``), so the same jobs give the same results on every backend.
Workers keep each env and VLA they build (keyed by the pickled factory), so a VLA checkpoint is
loaded once per worker, not once per job.

``vlasteer.rollouts.packing.run_jobs`` adds packing and the episode store on top of any backend.
"""

from __future__ import annotations

import dataclasses
import pickle
from collections.abc import Callable
from collections.abc import Iterator
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any
from typing import Protocol
from typing import runtime_checkable

from vlasteer.environment import EpisodeSpec
from vlasteer.environment import VecEnv
from vlasteer.errors import ConfigError
from vlasteer.errors import VlasteerError
from vlasteer.rollouts.episode_results import EpisodeResult
from vlasteer.rollouts.language_sources import LanguageSource
from vlasteer.rollouts.rollout import run_episodes
from vlasteer.rollouts.rollout_config import RolloutConfig
from vlasteer.vla import VLA


@dataclass(frozen=True)
class Job:
    """A list of episodes rolled out with one env, one VLA and one language source."""

    name: str
    """Names the job in the episode store (keys are hashes of name + spec): keep it stable across reruns."""
    env: Callable[[], VecEnv]
    """Picklable factory of the vectorised env (its ``num_envs`` is the batch size B)."""
    vla: Callable[[], VLA]
    """Picklable factory of the VLA, in-process or a client of a VLA server."""
    source: Callable[[], LanguageSource | list[LanguageSource]]
    """Picklable factory of the language source (or of one source per spec); a fresh one per run."""
    specs: tuple[EpisodeSpec, ...]
    rollout: RolloutConfig = dataclasses.field(default_factory=lambda: RolloutConfig(progress=False))
    """Rollout options (h, limits, retries, recording); workers never draw progress bars."""
    meta: dict[str, Any] = dataclasses.field(default_factory=dict)
    """Stored with every episode (source name, candidate id, ...)."""

    def __post_init__(self) -> None:
        object.__setattr__(self, "specs", tuple(self.specs))
        for field in ("env", "vla", "source"):
            if not callable(getattr(self, field)):
                raise ConfigError(
                    f"Job.{field} must be a zero-argument factory (e.g. functools.partial), got {getattr(self, field)!r}"
                )


@runtime_checkable
class Executor(Protocol):
    """Backends also say how many jobs run at once as ``workers`` (``run_jobs`` reads it; 1 if absent)."""

    def map(self, jobs: Sequence[Job]) -> list[list[EpisodeResult]]:
        """Run every job; ``result[j][i]`` is the episode of ``jobs[j].specs[i]``."""
        ...

    def imap(self, jobs: Sequence[Job]) -> Iterator[tuple[int, list[EpisodeResult]]]:
        """Yield ``(job index, results)`` as jobs finish, in any order."""
        ...


# -- the worker side -------------------------------------------------------------------------------

_CACHE: dict[Any, tuple[Callable[[], Any], Any, bool]] = {}
_CACHE_LIMIT = 8


def _cached(factory: Callable[[], Any], owned: bool = False) -> Any:
    """The object ``factory`` built before in this process, or a new one (a VLA loads once per worker).

    ``owned``: the factory builds a fresh object that only this cache holds (an env), so the cache closes it
    when it evicts it. VLA factories may hand out a process-wide shared client (``phases.factories``), which
    is never closed here.
    """
    try:
        key: Any = pickle.dumps(factory)
    except Exception:  # an unpicklable factory (a lambda) can only run in-process: key it by identity
        key = ("id", id(factory))  # the cache holds the factory, so its id is not reused
    if key in _CACHE:
        _CACHE[key] = _CACHE.pop(key)  # most recently used last, so a job's env is never evicted by its VLA
    else:
        if len(_CACHE) >= _CACHE_LIMIT:
            _, evicted, evicted_owned = _CACHE.pop(next(iter(_CACHE)))
            close = getattr(evicted, "close", None)
            if evicted_owned and callable(
                close
            ):  # a LIBERO env holds simulators and a GL context until closed
                close()
        _CACHE[key] = (factory, factory(), owned)
    return _CACHE[key][1]


def run_job(job: Job) -> list[EpisodeResult]:
    """Roll out one job in this process (what every backend's workers run)."""
    env = _cached(job.env, owned=True)
    vla = _cached(job.vla)
    # the driver draws the one progress bar (run_jobs); workers stay quiet
    config = dataclasses.replace(job.rollout, progress=False)
    return run_episodes(env, vla, job.source(), list(job.specs), config=config)


def _run_indexed(index: int, job: Job) -> tuple[int, list[EpisodeResult]]:
    return index, run_job(job)


def failed_results(job: Job, cause: str, attempts: int) -> list[EpisodeResult]:
    """The job's episodes recorded as infrastructure errors (the worker running them died)."""
    return [
        EpisodeResult(
            index=i, spec=spec, instruction="", success=False, length=0, prompts=[], vla_ms=[], lfp_ms=[],
            env_ms=[], error=cause, attempts=attempts, faults=[cause] * attempts,
        )
        for i, spec in enumerate(job.specs)
    ]  # fmt: skip


def _collect(pairs: Iterator[tuple[int, list[EpisodeResult]]], n: int) -> list[list[EpisodeResult]]:
    out: list[list[EpisodeResult] | None] = [None] * n
    for i, results in pairs:
        out[i] = results
    return out  # type: ignore[return-value]


# -- backends --------------------------------------------------------------------------------------


class InProcessExecutor:
    """Runs jobs in order, in this process."""

    workers = 1

    def imap(self, jobs: Sequence[Job]) -> Iterator[tuple[int, list[EpisodeResult]]]:
        for i, job in enumerate(jobs):
            yield i, run_job(job)

    def map(self, jobs: Sequence[Job]) -> list[list[EpisodeResult]]:
        return _collect(self.imap(jobs), len(jobs))


class ProcessPoolExecutor:
    """A pool of ``max_workers`` spawned processes; each keeps its envs and VLAs between jobs."""

    def __init__(self, max_workers: int = 2, max_job_attempts: int = 3) -> None:
        """``max_job_attempts``: runs of a job whose worker process dies before its episodes are reported as errors."""
        if max_workers < 1:
            raise ConfigError(f"max_workers must be >= 1, got {max_workers}")
        if max_job_attempts < 1:
            raise ConfigError(f"max_job_attempts must be >= 1, got {max_job_attempts}")
        self.max_workers = max_workers
        self.workers = max_workers
        self.max_job_attempts = max_job_attempts
        self._pool = None
        self._started = None  # workers that got as far as their initializer, over every pool so far

    def _get_pool(self):
        import concurrent.futures
        import multiprocessing

        if self._pool is None:
            # spawn, not fork: torch and threads do not survive a fork
            ctx = multiprocessing.get_context("spawn")
            if self._started is None:
                self._started = ctx.Value("i", 0)
            self._pool = concurrent.futures.ProcessPoolExecutor(
                self.max_workers, mp_context=ctx, initializer=_worker_init, initargs=(self._started,)
            )
        return self._pool

    def imap(self, jobs: Sequence[Job]) -> Iterator[tuple[int, list[EpisodeResult]]]:
        import concurrent.futures
        from concurrent.futures.process import BrokenProcessPool

        tries = [0] * len(jobs)
        pending = {self._get_pool().submit(_run_indexed, i, job): i for i, job in enumerate(jobs)}
        try:
            while pending:
                done, _ = concurrent.futures.wait(pending, return_when=concurrent.futures.FIRST_COMPLETED)
                for fut in done:
                    i = pending.pop(fut)
                    try:
                        result = fut.result()
                    except BrokenProcessPool as err:
                        # A worker died (a simulator segfault, the OOM killer): an infrastructure fault.
                        # Every job in flight fails with it; each is retried on a fresh pool.
                        self._pool = None
                        tries[i] += 1
                        if tries[i] < self.max_job_attempts:
                            pending[self._get_pool().submit(_run_indexed, i, jobs[i])] = i
                        elif self._started is not None and self._started.value == 0:
                            raise VlasteerError(_no_worker_started(tries[i])) from err
                        else:
                            yield i, failed_results(jobs[i], f"worker process died: {err}", tries[i])
                        continue
                    yield result
        finally:
            for fut in pending:
                fut.cancel()

    def map(self, jobs: Sequence[Job]) -> list[list[EpisodeResult]]:
        return _collect(self.imap(jobs), len(jobs))

    def shutdown(self) -> None:
        if self._pool is not None:
            self._pool.shutdown(cancel_futures=True)
            self._pool = None

    def __enter__(self) -> ProcessPoolExecutor:
        return self

    def __exit__(self, *exc) -> None:
        self.shutdown()


def _no_worker_started(attempts: int) -> str:
    return (
        f"no rollout worker process ever started: {attempts} pools of spawned workers died before any "
        "worker reached its first job, so this is a set-up fault, not a crash in a job. The usual cause is "
        "a script that starts vlasteer at its top level: spawned workers re-import the main module, so put "
        'its entry point under `if __name__ == "__main__":`. The workers\' own traceback is printed above; '
        "or run the pipeline with `--executor inprocess`."
    )


def _worker_init(started=None) -> None:
    # Workers share the machine's cores: one BLAS/torch thread each. Set before torch is imported (by a
    # VLA factory), which reads it then; importing torch here would slow every worker's start.
    import os
    import sys

    if started is not None:  # lets the driver tell workers that cannot start from ones that die in a job
        with started.get_lock():
            started.value += 1

    os.environ.setdefault("OMP_NUM_THREADS", "1")
    os.environ.setdefault("MKL_NUM_THREADS", "1")
    if "torch" in sys.modules:
        sys.modules["torch"].set_num_threads(int(os.environ["OMP_NUM_THREADS"]))
    if sys.platform.startswith("linux"):
        _die_with_parent()


def _die_with_parent() -> None:
    """Linux: have the kernel send this worker SIGTERM when the process that started it dies.

    Without it, a stage command stopped by ``kill`` or ``timeout`` (SIGTERM or SIGKILL to that process
    alone) leaves its workers rolling out their unit to the end, on cores the next command needs. Ctrl-C
    reaches the whole process group and needs no help. The parent is the thread that submitted the first
    job (``run_jobs``, the main thread).
    """
    import ctypes
    import os
    import signal

    pr_set_pdeathsig = 1
    parent = os.getppid()
    libc = ctypes.CDLL(None, use_errno=True)
    if libc.prctl(pr_set_pdeathsig, int(signal.SIGTERM), 0, 0, 0) != 0:
        return  # not permitted here (a seccomp sandbox): workers then outlive a killed parent, as before
    if os.getppid() != parent:  # the parent died before the request took effect
        os._exit(1)


class RayExecutor:
    """Ray tasks. ``address``: None starts a local Ray (``num_cpus``), or give a cluster address.

    Each task asks for ``cpus_per_job`` CPUs (an env worker; the VLA is usually a server it talks to
    by URL). ``runtime_env`` is passed to ``ray.init`` (e.g. ``{"pip": [...]}`` or a ``working_dir``).
    A task whose worker dies is rerun up to ``max_retries`` times, then its episodes are reported as errors.
    """

    def __init__(
        self,
        address: str | None = None,
        *,
        num_cpus: int | None = None,
        cpus_per_job: float = 1.0,
        runtime_env: dict[str, Any] | None = None,
        max_retries: int = 2,
    ) -> None:
        try:
            import ray
        except ImportError as err:
            raise ConfigError("the Ray executor needs ray: pip install 'vlasteer[ray]'") from err
        self._ray = ray
        if not ray.is_initialized():
            kwargs: dict[str, Any] = {"include_dashboard": False, "log_to_driver": False}
            if runtime_env:
                kwargs["runtime_env"] = runtime_env
            if address is None:
                ray.init(num_cpus=num_cpus, **kwargs)
            else:
                try:
                    ray.init(address=address, **kwargs)
                except ConnectionError as err:  # ray.exceptions.AuthenticationError is one too
                    raise VlasteerError(ray_connection_help(address, err)) from err
        # tasks that can run at once: what run_jobs cuts a batch for
        self.workers = max(1, int(ray.cluster_resources().get("CPU", 1) // cpus_per_job))
        # Ray retries a task whose worker or node dies; exceptions raised by the job itself are not retried
        self.max_retries = max_retries
        self._remote = ray.remote(num_cpus=cpus_per_job, max_retries=max_retries)(_ray_task)
        from ray import exceptions as rex

        self._system_errors = tuple(
            getattr(rex, name)
            for name in (
                "WorkerCrashedError",
                "NodeDiedError",
                "ObjectLostError",
                "OwnerDiedError",
                "LocalRayletDiedError",
            )
            if hasattr(rex, name)
        )

    def imap(self, jobs: Sequence[Job]) -> Iterator[tuple[int, list[EpisodeResult]]]:
        ray = self._ray
        refs = {self._remote.remote(i, job): i for i, job in enumerate(jobs)}
        pending = list(refs)
        try:
            while pending:
                ready, pending = ray.wait(pending, num_returns=1)
                try:
                    yield ray.get(ready[0])
                except self._system_errors as err:
                    # Ray already retried the task max_retries times on fresh workers
                    i = refs[ready[0]]
                    yield (
                        i,
                        failed_results(
                            jobs[i], f"Ray worker failed: {type(err).__name__}: {err}", self.max_retries + 1
                        ),
                    )
        finally:
            for ref in pending:
                ray.cancel(ref)

    def map(self, jobs: Sequence[Job]) -> list[list[EpisodeResult]]:
        return _collect(self.imap(jobs), len(jobs))

    def shutdown(self) -> None:
        self._ray.shutdown()


RAY_TOKEN_STEPS = (
    "Ray 2.61 starts clusters with token authentication, and every node and the driver need the same "
    "token: run `ray get-auth-token --generate` once (it writes ~/.ray/auth_token), copy that file to "
    "~/.ray/auth_token on every machine (or point RAY_AUTH_TOKEN_PATH at it), then `ray start --head` "
    "on the head and `ray start --address=HEAD:6379` on the others (docs/rollouts.md, 'A search on a "
    "Ray cluster')"
)


def ray_connection_help(address: str, err: BaseException) -> str:
    """What to do when ``ray.init(address=...)`` fails: the cause, then the token steps."""
    return (
        f"could not connect to the Ray cluster at {address!r}: {type(err).__name__}: {err}\n{RAY_TOKEN_STEPS}"
    )


def _ray_task(index: int, job: Job) -> tuple[int, list[EpisodeResult]]:
    _worker_init()
    return _run_indexed(index, job)


def make_executor(kind: str = "inprocess", **kwargs: Any) -> Executor:
    """``inprocess``, ``process`` (``max_workers``) or ``ray`` (``address``, ``num_cpus``, ``cpus_per_job``)."""
    from vlasteer.errors import check_name

    backends = {"inprocess": InProcessExecutor, "process": ProcessPoolExecutor, "ray": RayExecutor}
    return backends[check_name("executor", kind, backends)](**kwargs)
