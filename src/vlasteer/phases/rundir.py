"""The run directory: where every stage reads its inputs and writes its outputs.

    RUN/config.json            the PipelineConfig snapshot (stage commands start from it; its seed_block is fixed)
    RUN/final.json             a final run's preset and first command (vlasteer.ledger)
    RUN/stages.json            which stages finished, when, how long they took, what they wrote
    RUN/store/                 the episode store (vlasteer.rollouts.store): every rollout of every stage
    RUN/datasets/D_nar.npz     narrated dataset (language_dataset.dataset_path)
    RUN/datasets/D_rft.npz     rejection fine-tuning dataset
    RUN/datasets/D_exp.json    which stored episodes make D_exp
    RUN/datasets/D_delta.json  (o_0 spec, task, context, Δ̂) rows for the improvement head
    RUN/datasets/D_cal.json    calibration rows (o_0 spec, combination, Δ̂, ψ)
    RUN/search/                per (task, context): seed sequence, candidates, best-arm state, result
    RUN/checkpoints/{base,sft,rft}/   LFPs (base: the untuned LFP, π^Base)
    RUN/head/head.pt, fit.json the improvement head with its scaler, and its validation metrics
    RUN/threshold.json         the calibrated threshold (alpha, m, k, q_hat, scores)
    RUN/metrics/E*.json        experiments (vlasteer.results.Experiment)
    RUN/report/                the report (vlasteer report)

A stage is finished when ``stages.json`` says so; every stage is also idempotent on its own (rollouts
come from the store, trained checkpoints are reused), so a killed stage rerun redoes no finished work.
"""

from __future__ import annotations

import atexit
import hashlib
import json
import sys
import time
from collections.abc import Sequence
from dataclasses import dataclass
from dataclasses import field
from functools import cached_property
from functools import partial
from pathlib import Path
from typing import Any

from vlasteer.config import names_a_preset
from vlasteer.config import parse
from vlasteer.config import to_jsonable
from vlasteer.config import write_json
from vlasteer.errors import ConfigError
from vlasteer.errors import check_name
from vlasteer.phases.presets import PRESETS
from vlasteer.phases.schema import SEED_BLOCKS
from vlasteer.phases.schema import PipelineConfig
from vlasteer.phases.snapshot import load_snapshot

CONFIG = "config.json"
STAGES_FILE = "stages.json"

# Episode seeds of each stage live in their own slot above the VLA's training seeds, so no stage ever
# rolls out an initial state that another stage (or the VLA's demonstrations) used.
STAGE_SLOT = {"exp": 0, "search": 1, "rft": 2, "calibrate": 3, "evaluate": 4, "fit_head": 5}
STAGE_SLOT_SIZE = 100_000
"""Seeds of one stage for one run seed: [stage_seed, stage_seed + STAGE_SLOT_SIZE)."""
RUN_SEED_SPAN = 1_000_000
"""Every stage's seeds of one run seed lie in one span of this size (six slots used, four spare)."""
BASE_OFFSET = 50_000
"""Base (task-instruction) rollouts of a Δ̂ estimate use seeds this far above the steered ones: independent."""

# The seed blocks (docs/pipeline.md, "Seed blocks and the sealed-run ledger"). Block b owns the seeds
# [BLOCK_OFFSET[b], BLOCK_OFFSET[b] + BLOCK_SPAN): a whole copy of the seed line a run or a bench uses.
# The evaluation block is offset 0, so its seeds are the ones every run used before blocks had names; its
# span also holds the VLA's training seeds [0, TRAIN_SEED_SPACE). The other two are far above it, and
# MAX_RUN_SEED keeps every stage's seeds of every run seed inside its block's span, so no two blocks ever
# share a seed. Every seed stays below 2**31 (anything that seeds an int32 RNG takes it).
BLOCK_SPAN = 500_000_000
BLOCK_OFFSET = {"evaluation": 0, "development": BLOCK_SPAN, "sealed": 2 * BLOCK_SPAN}
MAX_RUN_SEED = 400
"""Run seeds are 0 .. MAX_RUN_SEED - 1: the last one's stage seeds end at 403e6 < BLOCK_SPAN."""


def lfp_digest(path: Path) -> str:
    """A short name for a trained LFP (its training summary: losses, steps), for store job names."""
    summary = path / "train_summary.json"
    data = summary.read_bytes() if summary.is_file() else (path / "lfp.json").read_bytes()
    return hashlib.sha1(data).hexdigest()[:10]


def check_run_seed(seed: int) -> int:
    """``seed`` if it is a run seed the seed blocks can hold (0 .. MAX_RUN_SEED - 1), else a ConfigError."""
    if not 0 <= seed < MAX_RUN_SEED:
        raise ConfigError(
            f"seed must be in 0 .. {MAX_RUN_SEED - 1}, got {seed}: larger run seeds would reach into the "
            "next seed block (docs/pipeline.md, 'Seed blocks'); pick a smaller --seed"
        )
    return seed


def block_seed(seed: int, block: str) -> int:
    """The seed ``seed`` of the evaluation block moved into ``block`` (evaluation: ``seed`` itself).

    For benches with a fixed seed of their own (bench/viewpoint_headroom.py): the same layout in each block.
    """
    check_name("seed block", block, SEED_BLOCKS)
    if not 0 <= seed < BLOCK_SPAN:
        raise ConfigError(f"seed {seed} is outside a seed block's span [0, {BLOCK_SPAN})")
    return BLOCK_OFFSET[block] + seed


def stage_seed(stage: str, seed: int, block: str) -> int:
    """First episode seed of ``stage`` for the run seed ``seed`` in the seed block ``block``.

    Evaluation gives ``TRAIN_SEED_SPACE + 1e6 * (1 + seed) + 1e5 * STAGE_SLOT[stage]``, the seeds every
    run used before seed blocks were named; the other blocks shift that by their ``BLOCK_OFFSET``.
    """
    from vlasteer.vlas.builtin.train_config import TRAIN_SEED_SPACE

    check_run_seed(seed)
    return block_seed(
        TRAIN_SEED_SPACE + RUN_SEED_SPAN * (1 + seed) + STAGE_SLOT_SIZE * STAGE_SLOT[stage], block
    )


@dataclass
class RunDir:
    """Paths and bookkeeping of one run directory."""

    config: PipelineConfig
    _executor: Any = field(default=None, init=False, repr=False, compare=False)

    @property
    def root(self) -> Path:
        return Path(self.config.run)

    def path(self, *parts: str) -> Path:
        return self.root.joinpath(*parts)

    def dataset(self, name: str) -> Path:
        from vlasteer.language_dataset import dataset_path

        return dataset_path(self.root, name)

    def checkpoint(self, name: str) -> Path:
        """``checkpoints/<name>``: ``base``, ``sft`` (and ``sft_round{r}``), ``rft``."""
        return self.path("checkpoints", name)

    @property
    def head_path(self) -> Path:
        return self.path("head", "head.pt")

    @property
    def threshold_path(self) -> Path:
        return self.path("threshold.json")

    @cached_property
    def store(self):
        from vlasteer.rollouts.store import EpisodeStore

        return EpisodeStore(self.path("store"))

    def episodes_of(self, jobs: Sequence[str]):
        """Stored completed episodes of the named jobs (one read of the store), as a DataFrame."""
        df = self.store.episodes()
        return df[df["job"].isin(list(jobs))].reset_index(drop=True)

    # -- stages.json --------------------------------------------------------------------------------

    def stages(self) -> dict[str, Any]:
        path = self.path(STAGES_FILE)
        if not path.is_file():
            return {}
        try:
            return json.loads(path.read_text())
        except json.JSONDecodeError as err:
            raise ConfigError(
                f"{path} is not valid JSON ({err}); delete it and rerun (finished work is kept)"
            ) from err

    def finished(self, stage: str) -> bool:
        return stage in self.stages()

    def vla_identity(self) -> str:
        """sha256 prefix of the VLA checkpoint file (openpi: the server URL), so a run records which VLA each stage ran against."""
        if self.config.vla == "openpi":
            return f"openpi:{self.config.vla_url}"
        from vlasteer.vlas.builtin import DEFAULT_CHECKPOINT

        path = Path(self.config.vla_checkpoint or DEFAULT_CHECKPOINT)
        if not path.is_file():
            return "missing"
        return f"{path.name}:{hashlib.sha256(path.read_bytes()).hexdigest()[:12]}"

    def mark_finished(self, stage: str, seconds: float, **outputs: Any) -> None:
        stages = self.stages()
        stages[stage] = {
            "finished_at": time.time(),
            "seconds": round(seconds, 2),
            "vla": self.vla_identity(),
            **outputs,
        }
        write_json(self.path(STAGES_FILE), stages)

    def write_snapshot(self) -> None:
        write_json(self.path(CONFIG), self.config)

    # -- rollouts -----------------------------------------------------------------------------------

    def executor(self):
        """The run's one executor, started on first use and kept until ``close`` (or the process exits).

        A process pool's workers keep their env and VLA between calls (``rollouts.executor._cached``), so one
        pool for the whole pipeline pays the spawn, imports and model loading once per worker, not once per
        ``run_jobs`` call (about 10 s each on 2 cores, a dozen calls per run).
        """
        if self._executor is None:
            from vlasteer.rollouts.executor import make_executor

            c = self.config
            if c.executor == "process":
                self._executor = make_executor("process", max_workers=c.workers)
            elif c.executor == "ray":
                self._executor = make_executor("ray", address=c.ray_address or None)
            else:
                self._executor = make_executor("inprocess")
            if c.executor != "inprocess":
                atexit.register(self.close)
        return self._executor

    def close(self) -> None:
        """Shut the run's executor down (its worker processes or local Ray); the next ``run_jobs`` starts a new one."""
        executor, self._executor = self._executor, None
        shutdown = getattr(executor, "shutdown", None)
        if shutdown is not None:
            atexit.unregister(self.close)
            shutdown()

    def with_config(self, config: PipelineConfig) -> RunDir:
        """The same run under another config (a search variant), sharing this run's episode store and executor."""
        other = RunDir(config)
        other.__dict__["store"] = self.store
        other._executor = self.executor()
        return other

    def __enter__(self) -> RunDir:
        return self

    def __exit__(self, *exc: Any) -> None:
        self.close()

    @property
    def benchmark(self):
        """The run's ``phases.benchmarks.Benchmark`` (names, instructions, env factory)."""
        from vlasteer.envs.registry import get_benchmark

        return get_benchmark(self.config.env)

    def instruction(self, task: str, perturbation: str = "nominal") -> str:
        """The instruction the benchmark gives ``task`` under ``perturbation``."""
        return self.benchmark.instruction(task, perturbation)

    def env_factory(self, batch_size: int | None = None):
        """Picklable factory of the run's vectorised env (tabletop or LIBERO) with B = ``batch_size``."""
        c = self.config
        return self.benchmark.env_factory(batch_size or c.batch_size, c.libero if c.env == "libero" else None)

    def vla_factory(self):
        """Picklable factory of the run's VLA: the built-in one, or an openpi client of ``vla_url``."""
        c = self.config
        if c.vla == "openpi":
            from vlasteer.phases.factories import openpi_vla

            return partial(openpi_vla, c.env, c.vla_url, c.vla_api_key, c.vla_timeout_s, c.vla_connections)
        from vlasteer.phases.factories import builtin_vla

        return partial(builtin_vla, None if c.vla_checkpoint is None else str(c.vla_checkpoint))

    def run_jobs(self, jobs: Sequence[Any]) -> list[list[Any]]:
        """Run jobs through the configured executor, skipping and recording episodes in the store."""
        from vlasteer.rollouts.packing import run_jobs

        if not jobs:
            return []
        return run_jobs(self.executor(), jobs, store=self.store, progress=self.config.progress)


def header(index: int, stage: str, what: str, rollouts: int = 0, train_steps: int = 0) -> None:
    """The one-line stage header with a rough ETA: 9 episodes/s and 0.25 s per LFP training step on 2 threads,
    the rates of the fifth sealed demo run (2026-12-24, docs/pipeline.md). A busy machine is slower, and the
    same machine ran at half that speed a week before, so the ETA is an order of magnitude, not a promise."""
    seconds = rollouts / 9.0 + train_steps * 0.25
    eta = f"~{seconds / 60:.1f} min" if seconds >= 60 else f"~{seconds:.0f} s"
    print(f"[{index}/9] {stage}: {what} (ETA {eta} on 2 CPU cores)", file=sys.stderr, flush=True)


def _run_from_argv(argv: Sequence[str]) -> Path | None:
    for i, arg in enumerate(argv):
        if arg == "--run" and i + 1 < len(argv):
            return Path(argv[i + 1])
        if arg.startswith("--run="):
            return Path(arg.split("=", 1)[1])
    return None


def stage_config(
    argv: Sequence[str] | None,
    prog: str,
    description: str,
    *,
    require_run: bool = True,
    final: bool = False,
) -> PipelineConfig:
    """Parse a stage command's flags, starting from RUN/config.json when the run has one, else a preset.

    ``--preset NAME`` (or its alias ``--config NAME``) picks a preset of ``phases/presets.py`` even when the
    run has a snapshot; without either, a run with a snapshot starts from it and a new run from ``demo``.
    ``final`` (``--final`` on demo and pipeline) selects the sealed seed block; nothing else may, so a
    sealed run or ``--seed-block sealed`` without it is a ``ConfigError``.
    """
    argv = list(argv or [])
    if final:
        argv += ["--seed-block", "sealed"]
    run = _run_from_argv(argv)
    presets: dict[str, PipelineConfig] = dict(PRESETS)
    default = "demo"
    if run is not None and (run / CONFIG).is_file() and not names_a_preset(argv):
        presets = {"snapshot": load_snapshot(run / CONFIG), **presets}
        default = "snapshot"
    if require_run and run is None and not any(a in ("-h", "--help") for a in argv):
        raise ConfigError(f"{prog} needs --run DIR (the run directory to read from and write to)")
    cfg = parse(
        PipelineConfig, argv, prog=prog, description=description, presets=presets, default_preset=default
    )
    check_final(cfg, final)
    return cfg


def check_final(cfg: PipelineConfig, final: bool) -> None:
    """Only a final run (``final``: ``--final`` on demo and pipeline, which keep the ledger) uses the sealed block."""
    if cfg.seed_block == "sealed" and not final:
        raise ConfigError(
            f"{cfg.run} would run on the sealed seed block, which only final runs use: start or resume it with "
            "`vlasteer pipeline --run DIR --final` (or `vlasteer demo --final`), which records it in the "
            "sealed-run ledger. To iterate, use --seed-block development."
        )


def open_run(cfg: PipelineConfig, *, final: bool = False) -> RunDir:
    """The run directory of ``cfg``, with its config snapshot written (or refreshed).

    Raises ``ConfigError`` listing every missing input flag (``PipelineConfig.check_inputs``) before
    anything is written, and when the run's seed block is not the snapshot's, or is sealed without ``final``.
    """
    cfg.check_inputs()
    check_run_seed(cfg.seed)
    check_final(cfg, final)
    run = RunDir(cfg)
    old = run.path(CONFIG)
    if old.is_file():
        before = json.loads(old.read_text())
        # snapshots from before seed blocks were named used the evaluation block's seeds
        before.setdefault("seed_block", "evaluation")
        check_same_block(run.root, before["seed_block"], cfg.seed_block)
        after = to_jsonable(cfg)
        changed = sorted(
            k for k in after if before.get(k) != after.get(k) and k not in ("stop_after", "progress")
        )
        if changed:
            print(
                f"note: {old} differs from this invocation in {changed}; the snapshot is updated. Stages already "
                "finished are not redone (delete their entry from stages.json to redo one).",
                file=sys.stderr,
            )
    run.root.mkdir(parents=True, exist_ok=True)
    run.write_snapshot()
    return run


def check_same_block(root: Path, started: str, asked: str) -> None:
    """A run directory keeps the seed block it was started on (snapshots without one used evaluation's seeds)."""
    if started == asked:
        return
    if started == "sealed":
        resume = "with --final"
    elif asked == "sealed":
        resume = "without --final"
    else:
        resume = f"with --seed-block {started}"
    raise ConfigError(
        f"{root} was started on the {started!r} seed block, and this invocation asks for {asked!r}: a run never "
        f"mixes seed blocks. Use a new --run DIR for the {asked!r} block, or resume this one {resume}."
    )


def require(path: Path, stage: str) -> Path:
    """``path`` must exist; otherwise say which stage writes it."""
    if not path.exists():
        raise ConfigError(
            f"{path} does not exist; run `vlasteer {stage} --run DIR` first (or `vlasteer pipeline`)"
        )
    return path
