"""``vlasteer pipeline --run DIR``: every stage in order, each resumable, skipping the finished ones.

    vlasteer pipeline --run runs/quick --preset quick     # CI sizes, a few minutes on 2 CPU cores
    vlasteer pipeline --run runs/demo --preset demo       # what `vlasteer demo` runs
    vlasteer pipeline --run runs/paper --preset paper --executor ray
    vlasteer pipeline --run runs/quick --stop-after sft   # stop there; rerun without it to go on
    vlasteer pipeline --run runs/final --preset demo --final  # a final run: sealed seeds, one ledger line
    vlasteer pipeline --run runs/libero --preset libero-ood --vla-url ws://gpu:8000 --sft.model /ckpt/qwen3-vl \
        --narrate.endpoint http://gpu:8001/v1 --search.endpoint http://gpu:8002/v1 --executor ray

Stages: D_exp rollouts → narrate → sft → search → rft → fit-head → calibrate → evaluate → report.
With ``env=libero`` or ``vla=openpi`` a preflight runs first (``envs/libero/preflight.py``: the simulator
renders, the VLA server answers with fitting actions, the LFP checkpoint and the chat endpoints exist) and
stops the run with its report, before any rollout; the report is kept in ``RUN/preflight.json``.
A stage recorded in ``RUN/stages.json`` is not run again; a stage killed half-way is rerun and finds its
finished rollouts in the store and its training checkpoints on disk. The config snapshot is
``RUN/config.json``; rerunning with other sizes updates it but never redoes a finished stage.
"""

from __future__ import annotations

import importlib
import sys
import time
from collections.abc import Sequence
from pathlib import Path

from vlasteer.phases.rundir import RunDir
from vlasteer.phases.rundir import header
from vlasteer.phases.rundir import open_run
from vlasteer.phases.rundir import stage_config
from vlasteer.phases.schema import STAGES


def run_report(run: RunDir) -> str:
    """``vlasteer report`` if it is installed; otherwise say where the metrics are."""
    t0 = time.perf_counter()
    header(9, "report", f"from {run.path('metrics')}")
    try:
        report = importlib.import_module("vlasteer.report")
    except ImportError:
        where = str(run.path("metrics"))
        print(f"report: vlasteer.report is not available; the experiments are in {where}", file=sys.stderr)
        return where
    code = report.main(["--run", str(run.root)])
    if code:
        print(
            f"report: vlasteer report exited with {code}; the experiments are in {run.path('metrics')}",
            file=sys.stderr,
        )
        return str(run.path("metrics"))
    run.mark_finished("report", time.perf_counter() - t0)
    return str(run.path("report"))


def preflight_config(cfg):
    """The ``LiberoPreflightConfig`` of a run that needs outside services (None for a built-in tabletop run)."""
    from vlasteer.envs.libero.preflight import LiberoPreflightConfig

    if cfg.env != "libero" and cfg.vla != "openpi":
        return None
    checkpoint = ""
    if cfg.sft.backend == "qwen3vl" and (cfg.env == "libero" or Path(cfg.sft.model).expanduser().exists()):
        checkpoint = cfg.sft.model  # a hub id on the tabletop is fetched by transformers, not checked here
    return LiberoPreflightConfig(
        vla_url=cfg.vla_url if cfg.vla == "openpi" else "",
        api_key=cfg.vla_api_key,
        lfp_checkpoint=checkpoint,
        narrator_url=cfg.narrate.endpoint if cfg.narrate.narrator == "vlm" else "",
        perturber_url=cfg.search.endpoint if cfg.search.perturber == "llm" else "",
        timeout_s=cfg.vla_timeout_s,
        check_simulator=cfg.env == "libero",
        adapter=cfg.env,
    )


PREFLIGHT_FLAGS = {
    "vla_url": "--vla-url",
    "lfp_checkpoint": "--sft.model",
    "narrator_url": "--narrate.endpoint",
    "perturber_url": "--search.endpoint",
}
"""The pipeline flag behind each preflight field, so a failure says which flag to fix."""


def _flag_of(failure: str) -> str:
    field = failure.split(":", 1)[0]
    return f" [pipeline flag {PREFLIGHT_FLAGS[field]}]" if field in PREFLIGHT_FLAGS else ""


def run_preflight(run: RunDir):
    """Check the run's outside services before stage 1; raise ``VlasteerError`` listing every failure.

    Returns the ``PreflightReport`` (None when the run needs none: a built-in tabletop run). The report,
    passed or failed, is written to ``RUN/preflight.json``.
    """
    from vlasteer.config import write_json
    from vlasteer.envs.libero.preflight import run_checks
    from vlasteer.errors import VlasteerError

    config = preflight_config(run.config)
    if config is None:
        return None
    t0 = time.perf_counter()
    report = run_checks(config)
    write_json(run.path("preflight.json"), report)
    if report.failures:
        lines = "\n".join(f"  - {failure}{_flag_of(failure)}" for failure in report.failures)
        raise VlasteerError(
            f"preflight: the run is not ready ({len(report.failures)} problems; nothing was rolled out):\n{lines}"
        )
    for line in report.passed:
        print(f"preflight: ok  {line}", file=sys.stderr)
    print(f"preflight: ready ({time.perf_counter() - t0:.1f} s)", file=sys.stderr)
    return report


def _stage_functions():
    from vlasteer.phases.calibrate import run_calibrate
    from vlasteer.phases.evaluate import run_evaluate
    from vlasteer.phases.fit_head import run_fit_head
    from vlasteer.phases.narrate import collect_exp
    from vlasteer.phases.narrate import narrate
    from vlasteer.phases.rft import run_rft
    from vlasteer.phases.search import run_search
    from vlasteer.phases.sft import run_sft

    return {
        "exp": collect_exp,
        "narrate": narrate,
        "sft": run_sft,
        "search": run_search,
        "rft": run_rft,
        "fit_head": run_fit_head,
        "calibrate": run_calibrate,
        "evaluate": run_evaluate,
        "report": run_report,
    }


def run_pipeline(run: RunDir, ledger: Path | None = None, command: Sequence[str] = ()) -> dict[str, float]:
    """Run every unfinished stage in order (up to ``stop_after``); returns seconds per stage run now.

    ``ledger``: a final run's sealed-run ledger; its line (``command``) is appended right after evaluate,
    so the run's own report counts it among the lineage's sealed runs.
    """
    import torch

    torch.set_num_threads(1)  # the shipped checkpoints and timings assume one thread per process
    functions = _stage_functions()
    took: dict[str, float] = {}
    done = run.stages()
    if any(stage not in done for stage in STAGES[:-1]):  # the report needs no outside service
        run_preflight(run)  # before any rollout: a dead server fails in seconds, not hours in
    try:  # one executor (a process pool keeps its workers) for every stage
        for i, stage in enumerate(STAGES, start=1):
            if stage in done:
                print(
                    f"[{i}/9] {stage}: finished earlier ({done[stage].get('seconds', 0):.0f} s), skipped",
                    file=sys.stderr,
                )
            else:
                t0 = time.perf_counter()
                functions[stage](run)
                took[stage] = time.perf_counter() - t0
            if stage == "evaluate" and ledger is not None:
                record_final(run, ledger, command)
            if stage == run.config.stop_after:
                print(
                    f"pipeline: stopped after {stage} (--stop-after); rerun without it to continue",
                    file=sys.stderr,
                )
                break
    finally:
        run.close()
    if ledger is not None and not run.finished("evaluate"):
        print(
            "ledger: evaluate has not finished, so nothing sealed was measured yet; rerun with --final to "
            "finish the run, which then writes its ledger line",
            file=sys.stderr,
        )
    return took


def start_final(run: RunDir, argv: Sequence[str], command: Sequence[str], default_preset: str) -> None:
    """A final run's RUN/final.json (its preset), written before any rollout (``vlasteer.ledger``)."""
    from vlasteer import ledger

    ledger.start_final(run.root, ledger.preset_of(argv, default_preset), command)


def record_final(run: RunDir, ledger_path: Path, command: Sequence[str]) -> None:
    """Append a final run's line to the sealed-run ledger (evaluate has finished; ``vlasteer.ledger``)."""
    from vlasteer import ledger

    line = ledger.record_pipeline_run(ledger_path, run.root, command=command, seed=run.config.seed)
    if line is not None:
        state = "" if line["commit"] else " (no git commit: not a checkout)"
        state += " with uncommitted changes" if line["dirty"] else ""
        print(
            f"ledger: this sealed run is line {len(ledger.read(ledger_path))} of {ledger_path}{state}; "
            "commit it with the code",
            file=sys.stderr,
        )


def main(argv: Sequence[str] | None = None) -> int:
    from vlasteer.ledger import final_flags
    from vlasteer.ledger import resolve_ledger

    argv = list(argv or [])
    flags = final_flags(argv)
    ledger = resolve_ledger(flags.ledger) if flags.final else None
    cfg = stage_config(
        flags.argv,
        "vlasteer pipeline",
        "Run every stage of the method, resumably. --final: a final run on the sealed seed block, recorded "
        "in the sealed-run ledger (--ledger PATH; default the checkout's docs/results/sealed_runs.jsonl).",
        require_run=False,
        final=flags.final,
    )
    fresh = not (cfg.run / "config.json").is_file()
    run = open_run(cfg, final=flags.final)
    command = ["vlasteer", "pipeline", *argv]
    if ledger is not None:
        start_final(run, flags.argv, command, "demo" if fresh else "snapshot")
    t0 = time.perf_counter()
    took = run_pipeline(run, ledger, command)
    ran = ", ".join(f"{k} {v:.0f}s" for k, v in took.items()) or "nothing left to do"
    print(f"pipeline: {run.root} in {time.perf_counter() - t0:.0f} s ({ran})", file=sys.stderr)
    return 0
