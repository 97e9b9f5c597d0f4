"""The episode store: an append-only directory of parquet chunks and compressed frame arrays.

Layout (documented in ``docs/rollouts.md``; pandas and pyarrow read it without vlasteer)::

    STORE/
      store.json                       format name and version, and the column list
      episodes/part-<time>-<id>.parquet  completed episodes (success or task failure), one row each
      errors/part-<time>-<id>.parquet    episodes that ended in infrastructure errors after all retries
      frames/<key>.npz                 "frames": (R, S, S, 3) uint8 agent view per replan step
      steps/<key>.npz                  per-step observations and executed actions (``record_steps``)

Every file is written to a temporary name and renamed into place, so a run killed with ``kill -9``
leaves only whole files. An episode's ``key`` is a hash of its job name and spec; the keys in
``episodes/`` are the finished work (``done_keys``). ``run_stored`` skips them, so a killed run started
again redoes no finished episode and records none twice. Errored episodes are not finished: a
rerun retries them (the server may be back), and ``errors/`` stays as the log of what went wrong.
One process writes a store at a time (the driver; workers send results back to it).
"""

from __future__ import annotations

import hashlib
import json
import os
import time
import uuid
from collections.abc import Collection
from collections.abc import Iterable
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np

from vlasteer.environment import EpisodeSpec
from vlasteer.errors import VlasteerError
from vlasteer.rollouts.episode_results import EpisodeResult

FORMAT = "vlasteer-episode-store"
VERSION = 1

# column -> (arrow type name, meaning); the order is the file's column order
COLUMNS: dict[str, tuple[str, str]] = {
    "key": (
        "string",
        "stable episode id: blake2b(job | task | condition | seed | perturbation), 16 hex chars",
    ),
    "job": ("string", "name of the job that ran it (e.g. 'search/cube_sort/cand03')"),
    "index": ("int64", "position of the spec in the job"),
    "task": ("string", "task name"),
    "condition": ("string", "visual condition"),
    "seed": ("int64", "episode seed (initial state and VLA noise)"),
    "perturbation": ("string", "semantic perturbation id ('nominal', 'sood1', ...)"),
    "instruction": ("string", "the instruction under the perturbation"),
    "success": ("bool", "the task's success predicate held"),
    "length": ("int64", "control steps executed, wait steps excluded"),
    "replan_steps": ("int64", "h: prompt r covers control steps r*h .. r*h + h - 1"),
    "prompts": ("list<string>", "the prompt at every replan step"),
    "subtasks": ("list<string>", "ground-truth subtask at every replan step (null if not recorded)"),
    "gate": ("bool", "steered source only: the gate chose to steer (null otherwise)"),
    "psi": ("double", "steered source only: the improvement score ψ(o_0, task) behind the decision, or null"),
    "vla_ms": ("list<double>", "per replan step: VLA call wall time"),
    "lfp_ms": ("list<double>", "per replan step: language source wall time"),
    "env_ms": ("list<double>", "per replan step: observe + env step wall time"),
    "attempts": ("int64", "attempts used (faulted attempts are retried)"),
    "faults": ("list<string>", "causes of the faulted attempts before this one"),
    "error": ("string", "null in episodes/; the cause in errors/"),
    "frames_path": ("string", "path of frames/<key>.npz relative to the store, or null"),
    "steps_path": ("string", "path of steps/<key>.npz relative to the store, or null"),
    "meta": ("string", "JSON object of job metadata (source, candidate id, ...)"),
    "written_at": ("double", "unix time the row was written"),
}


def episode_key(job: str, spec: EpisodeSpec) -> str:
    """A stable id for one episode of a job: the same job name and spec always give the same key."""
    text = f"{job}|{spec.task}|{spec.condition}|{spec.seed}|{spec.perturbation}"
    return hashlib.blake2b(text.encode(), digest_size=8).hexdigest()


def _schema():
    import pyarrow as pa

    types = {
        "string": pa.string(),
        "int64": pa.int64(),
        "bool": pa.bool_(),
        "double": pa.float64(),
        "list<string>": pa.list_(pa.string()),
        "list<double>": pa.list_(pa.float64()),
    }
    return pa.schema([pa.field(name, types[t]) for name, (t, _) in COLUMNS.items()])


def _atomic_write(path: Path, write) -> None:
    """Call ``write(tmp_path)`` then rename into ``path``: readers never see half a file."""
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".tmp-{uuid.uuid4().hex}-{path.name}")
    try:
        write(tmp)
        with open(tmp, "rb") as f:
            os.fsync(f.fileno())
        os.replace(tmp, path)
    finally:
        if tmp.exists():
            tmp.unlink()


class EpisodeStore:
    """Append ``EpisodeResult``s to a store directory; read them back as a pandas DataFrame.

    Results are buffered and written as one parquet chunk every ``flush_every`` episodes or
    ``flush_seconds`` seconds (whichever comes first), and on ``flush``/``close``/``with`` exit; a kill
    loses at most the unflushed buffer, which a rerun redoes.
    """

    def __init__(self, root: str | Path, *, flush_every: int = 32, flush_seconds: float = 30.0) -> None:
        if flush_every < 1:
            raise VlasteerError(f"flush_every must be >= 1, got {flush_every}")
        self.root = Path(root)
        self.flush_every = flush_every
        self.flush_seconds = flush_seconds
        self._buffer: dict[str, list[dict[str, Any]]] = {"episodes": [], "errors": []}
        self._last_flush = time.monotonic()
        self._init_dir()
        self._done = self._read_keys("episodes")

    def _init_dir(self) -> None:
        meta = self.root / "store.json"
        if meta.exists():
            info = json.loads(meta.read_text())
            if info.get("format") != FORMAT or info.get("version") != VERSION:
                raise VlasteerError(
                    f"{self.root} is not a version-{VERSION} vlasteer episode store (store.json says "
                    f"{info.get('format')!r} version {info.get('version')!r}); use a new directory"
                )
        else:
            if self.root.exists() and any(self.root.iterdir()):
                raise VlasteerError(
                    f"{self.root} exists and is not an episode store; choose an empty or new directory"
                )
            body = {
                "format": FORMAT,
                "version": VERSION,
                "columns": {k: {"type": t, "doc": d} for k, (t, d) in COLUMNS.items()},
            }
            _atomic_write(meta, lambda p: p.write_text(json.dumps(body, indent=2) + "\n"))
        for sub in ("episodes", "errors"):
            (self.root / sub).mkdir(parents=True, exist_ok=True)
        # leftovers of writes cut short by a kill
        for tmp in self.root.rglob(".tmp-*"):
            tmp.unlink(missing_ok=True)

    def _parts(self, table: str) -> list[Path]:
        return sorted((self.root / table).glob("part-*.parquet"))

    def _read_keys(self, table: str) -> set[str]:
        import pyarrow.parquet as pq

        keys: set[str] = set()
        for part in self._parts(table):
            keys.update(pq.read_table(part, columns=["key"]).column("key").to_pylist())
        return keys

    # -- writing -----------------------------------------------------------------------------------

    def done_keys(self) -> set[str]:
        """Keys of completed episodes, flushed or buffered."""
        return set(self._done)

    def append(self, job: str, result: EpisodeResult, meta: dict[str, Any] | None = None) -> bool:
        """Buffer one result of ``job``; False (and nothing written) if its key is already done."""
        key = episode_key(job, result.spec)
        if key in self._done:
            return False
        table = "episodes" if result.ok else "errors"
        row = {
            "key": key,
            "job": job,
            "index": result.index,
            "task": result.spec.task,
            "condition": result.spec.condition,
            "seed": int(result.spec.seed),
            "perturbation": result.spec.perturbation,
            "instruction": result.instruction,
            "success": bool(result.success),
            "length": int(result.length),
            "replan_steps": int(result.replan_steps),
            "prompts": list(result.prompts),
            "subtasks": None if result.subtasks is None else list(result.subtasks),
            "gate": result.gate,
            "psi": None if result.psi is None else float(result.psi),
            "vla_ms": [float(x) for x in result.vla_ms],
            "lfp_ms": [float(x) for x in result.lfp_ms],
            "env_ms": [float(x) for x in result.env_ms],
            "attempts": int(result.attempts),
            "faults": list(result.faults if result.ok else result.faults[:-1]),
            "error": result.error,
            "frames_path": None,
            "steps_path": None,
            "meta": json.dumps(meta or {}, sort_keys=True),
            "written_at": time.time(),
        }
        # arrays first, so that a row never points at a file that is not there yet
        if result.ok and result.frames is not None:
            row["frames_path"] = self._write_npz("frames", key, {"frames": result.frames})
        if result.ok and result.steps:
            row["steps_path"] = self._write_npz("steps", key, result.steps)
        self._buffer[table].append(row)
        if result.ok:
            self._done.add(key)
        pending = sum(map(len, self._buffer.values()))
        if pending >= self.flush_every or time.monotonic() - self._last_flush > self.flush_seconds:
            self.flush()
        return True

    def _write_npz(self, sub: str, key: str, arrays: dict[str, np.ndarray]) -> str:
        rel = f"{sub}/{key}.npz"

        def write(tmp: Path) -> None:
            with open(tmp, "wb") as f:
                np.savez_compressed(f, **arrays)

        _atomic_write(self.root / rel, write)
        return rel

    def flush(self) -> None:
        """Write the buffered rows as new parquet chunks (atomically)."""
        import pyarrow as pa
        import pyarrow.parquet as pq

        for table, rows in self._buffer.items():
            if not rows:
                continue
            arrow = pa.Table.from_pylist(rows, schema=_schema())
            name = f"part-{time.time_ns():020d}-{uuid.uuid4().hex[:8]}.parquet"
            _atomic_write(
                self.root / table / name, lambda p, t=arrow: pq.write_table(t, p, compression="zstd")
            )
            rows.clear()
        self._last_flush = time.monotonic()

    def close(self) -> None:
        self.flush()

    def __enter__(self) -> EpisodeStore:
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    # -- reading -----------------------------------------------------------------------------------

    def episodes(self, job: str | None = None):
        """Completed episodes as a pandas DataFrame (flushed chunks only), optionally of one job."""
        return self._read("episodes", job)

    def errors(self, job: str | None = None):
        """Episodes that ended in infrastructure errors, with their causes."""
        return self._read("errors", job)

    def _read(self, table: str, job: str | None):
        import pyarrow as pa
        import pyarrow.parquet as pq

        parts = self._parts(table)
        arrow = pa.concat_tables([pq.read_table(p) for p in parts]) if parts else _schema().empty_table()
        df = arrow.to_pandas()
        return df if job is None else df[df["job"] == job].reset_index(drop=True)

    def load_frames(self, key: str) -> np.ndarray:
        """(R, S, S, 3) uint8 frames of episode ``key``."""
        return self._load(f"frames/{key}.npz")["frames"]

    def load_steps(self, key: str) -> dict[str, np.ndarray]:
        """Per-step arrays of episode ``key``: observation keys (T, ...) and ``action`` (T, A)."""
        return self._load(f"steps/{key}.npz")

    def _load(self, rel: str) -> dict[str, np.ndarray]:
        path = self.root / rel
        if not path.exists():
            raise VlasteerError(f"{path} does not exist: that episode was stored without these arrays")
        with np.load(path) as z:
            return {k: z[k] for k in z.files}

    def results(self, job: str | None = None) -> list[EpisodeResult]:
        """Completed episodes rebuilt as ``EpisodeResult``s (without frames and steps; load those by key)."""
        return [row_to_result(row) for row in self.episodes(job).to_dict("records")]

    def results_by_key(self, jobs: Collection[str]) -> dict[str, EpisodeResult]:
        """Episode key -> completed episode, for every stored episode of ``jobs``, in one read of the store
        (``results`` per job reads every part each time: seconds per job on a demo's store)."""
        df = self.episodes()
        df = df[df["job"].isin(set(jobs))]
        return {row["key"]: row_to_result(row) for row in df.to_dict("records")}


def row_to_result(row: dict[str, Any]) -> EpisodeResult:
    def lst(v) -> list:
        return [] if v is None else list(v)

    gate = row.get("gate")
    psi = row.get("psi")
    return EpisodeResult(
        index=int(row["index"]),
        spec=EpisodeSpec(row["task"], row["condition"], int(row["seed"]), row["perturbation"]),
        instruction=row["instruction"],
        success=bool(row["success"]),
        length=int(row["length"]),
        prompts=lst(row["prompts"]),
        vla_ms=[float(x) for x in lst(row["vla_ms"])],
        lfp_ms=[float(x) for x in lst(row["lfp_ms"])],
        env_ms=[float(x) for x in lst(row["env_ms"])],
        error=row["error"] if isinstance(row.get("error"), str) else None,
        attempts=int(row["attempts"]),
        faults=lst(row["faults"]),
        gate=None if gate is None or (isinstance(gate, float) and np.isnan(gate)) else bool(gate),
        psi=None if psi is None or np.isnan(psi) else float(psi),
        subtasks=None if row.get("subtasks") is None else list(row["subtasks"]),
        replan_steps=int(row["replan_steps"]),
    )


def pending_specs(store: EpisodeStore, job: str, specs: Sequence[EpisodeSpec]) -> list[int]:
    """Indices of ``specs`` that ``job`` has not completed in ``store``."""
    done = store.done_keys()
    return [i for i, s in enumerate(specs) if episode_key(job, s) not in done]


def check_unique(specs: Iterable[EpisodeSpec], job: str) -> None:
    seen: set[EpisodeSpec] = set()
    for s in specs:
        if s in seen:
            raise VlasteerError(
                f"job {job!r} lists the episode {s} twice; give each repeat its own seed (the store keys episodes by spec)"
            )
        seen.add(s)


def run_stored(
    store: EpisodeStore,
    job: str,
    env,
    vla,
    source,
    specs: Sequence[EpisodeSpec],
    *,
    meta: dict[str, Any] | None = None,
    **rollout_kwargs,
) -> list[EpisodeResult]:
    """``run_episodes`` for the specs ``job`` has not finished, appending each result to ``store``.

    Returns the job's completed results in the order of ``specs``: finished ones read back from the
    store (without frames), new ones as run; specs that ended in errors are returned with ``error`` set.
    """
    from vlasteer.rollouts.rollout import run_episodes

    specs = list(specs)
    check_unique(specs, job)
    todo = pending_specs(store, job, specs)
    out: list[EpisodeResult | None] = [None] * len(specs)

    def keep(r: EpisodeResult) -> None:
        r.index = todo[r.index]  # position in this job, not in the list of pending specs
        store.append(job, r, meta)

    if todo:
        new = run_episodes(env, vla, source, [specs[i] for i in todo], on_result=keep, **rollout_kwargs)
        for i, r in zip(todo, new, strict=True):
            out[i] = r
    store.flush()
    if len(todo) < len(specs):
        by_key = {episode_key(job, r.spec): r for r in store.results(job)}
        for i, s in enumerate(specs):
            if out[i] is None:
                out[i] = by_key[episode_key(job, s)]
    return out  # type: ignore[return-value]
