"""E5 distilled: each search variant's ℓ* distilled into its own LFP, head and threshold, run closed loop.

``experiment_e5`` (``experiments/e5_ablation.py``) searches in every mode and replays each ℓ* open-loop; with
``evaluate.ablation.distilled`` it also runs the paper's version of the ablation, built here:

- trajectory (the method): the run's own π^RFT, improvement head and calibrated q̂, nothing retrained;
- phrase, open_loop (static rewrite): the stages of the main run on a ``VariantRun`` whose outputs live in
  ``RUN/ablation/<variant>/`` (``search/results.json`` and ``datasets/D_delta.json`` from that variant's
  search, then ``checkpoints/rft``, ``datasets/D_rft.npz``, ``head/``, ``threshold.json``, ``stages.json``)
  and whose episode store, π^SFT and π^Base are the run's: ``rft.run_rft`` (D_RFT from successful ℓ*
  rollouts, π^RFT from π^SFT with ``rft.train``), ``fit_head.run_fit_head`` (the variant's D_Δ, or its
  π^RFT's own improvement with ``head_labels.source = rft``; features from its π^RFT) and
  ``calibrate.run_calibrate`` (the run's α and calibration grid on E5's tasks);
- every variant's calibrated policy (steer when ψ ≥ q̂, else the task instruction) and the VLA run on the
  same seeds: E5's tasks × ``evaluate.conditions`` × ``evaluate.perturbations``, ``ablation.rollouts``
  each. Phrase and trajectory steer closed loop; the static variant's LFP speaks once, at o_0, and its
  utterance is held for the episode (``HeldLFP``), as a static rewrite is.

Store job names carry the variant and a digest of its ℓ* set (``ablation/<variant>/<digest>/...``), so a
redone search never reuses a stale variant's rollouts, and a folder written for other ℓ* is cleared.
Every variant stage is recorded in the variant's ``stages.json`` and skipped on a rerun.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import shutil
import sys
import time
from collections.abc import Sequence
from dataclasses import dataclass
from functools import cached_property
from functools import partial
from pathlib import Path
from typing import Any

from vlasteer.config import write_json
from vlasteer.environment import EpisodeSpec
from vlasteer.errors import VlasteerError
from vlasteer.phases.rundir import RunDir
from vlasteer.phases.rundir import require
from vlasteer.phases.rundir import stage_seed
from vlasteer.results import Cell
from vlasteer.results import Episodes
from vlasteer.rollouts.language_sources import ClosedLoopLFP
from vlasteer.rollouts.language_sources import rows

MARKER = "variant.json"
"""``RUN/ablation/<variant>/variant.json``: which ℓ* the folder's models were trained on."""

HOLD_AT_O0 = ("open_loop",)
"""Variants whose LFP speaks once, at o_0, and holds the utterance (the static rewrite)."""


class HeldLFP(ClosedLoopLFP):
    """l_0 = LFP(o_0; task), held for the whole episode: the static rewrite as a learned policy."""

    def __init__(self, policy: Any) -> None:
        super().__init__(policy)
        self._held: dict[int, str] = {}

    def reset(self, env_id: int, spec: EpisodeSpec, info: Any) -> None:
        super().reset(env_id, spec, info)
        self._held.pop(env_id, None)

    def prompts(self, env, env_ids, obs, replan_index) -> list[str]:
        env_ids = list(env_ids)
        new = [k for k, i in enumerate(env_ids) if i not in self._held]
        if new:
            said = super().prompts(
                env, [env_ids[k] for k in new], rows(obs, new), [replan_index[k] for k in new]
            )
            for k, text in zip(new, said, strict=True):
                self._held[env_ids[k]] = text
        return [self._held[i] for i in env_ids]


_SOURCES: dict[tuple[str, ...], Any] = {}


def held_steered(lfp_path: str, head_path: str, threshold: str, device: str = "cpu"):
    """``Steered(HeldLFP(π), ImprovementGate(π.features, ψ, q̂))``, one object per process and checkpoint.

    Shared across the jobs of a worker, like ``factories.steered``, so the engine batches their LFP calls.
    """
    from vlasteer.calibration import ImprovementGate
    from vlasteer.phases import factories
    from vlasteer.rollouts.language_sources import Steered
    from vlasteer.thresholds import load_threshold

    stamps = tuple(
        str(Path(p).stat().st_mtime_ns) for p in (Path(lfp_path) / "lfp.json", head_path, threshold)
    )
    key = (lfp_path, head_path, threshold, device, *stamps)
    if key not in _SOURCES:
        policy = factories.lfp(lfp_path, device)
        gate = ImprovementGate(
            features=policy.features, head=factories.head(head_path), threshold=load_threshold(threshold)
        )
        _SOURCES[key] = Steered(HeldLFP(policy), gate)
    return _SOURCES[key]


@dataclass
class VariantRun(RunDir):
    """A run directory for one E5 variant: its own folder, the parent run's store, π^SFT and π^Base."""

    parent: RunDir

    def checkpoint(self, name: str) -> Path:
        if name in ("sft", "base"):
            return self.parent.checkpoint(name)
        return super().checkpoint(name)

    @cached_property
    def store(self):
        return self.parent.store


def lstar_digest(searches: Sequence[dict]) -> str:
    """A short stable name for a variant's ℓ* set (every (task, context) and its best sequence)."""
    text = "\n\n".join(
        f"{s['task']}\n{s['context']}\n" + "\n".join(s["best_sequence"])
        for s in sorted(searches, key=lambda s: (s["task"], s["context"]))
    )
    return hashlib.sha1(text.encode()).hexdigest()[:10]


def delta_rows(run: RunDir, searches: Sequence[dict]) -> list[dict]:
    """D_Δ of a variant's search, as the main search writes it: one row per o_0 of ℓ*'s rollouts.

    Rollouts that failed to run (infrastructure errors, skipped by the search) are not in the results
    summary, so unlike the main search's D_Δ they give no row here.
    """
    from vlasteer.phases.schema import parse_context

    base_seed = stage_seed("search", run.config.seed, run.config.seed_block)
    out = []
    for s in searches:
        condition, perturbation = parse_context(s["context"])
        pulls = next(c["pulls"] for c in s["candidates"] if c["id"] == s["best"])
        out.extend(
            {
                "task": s["task"],
                "condition": condition,
                "perturbation": perturbation,
                "seed": base_seed + i,
                "context": s["context"],
                "delta_hat": s["delta_hat"],
                "delta_se": s["delta_se"],
            }
            for i in range(int(pulls))
        )
    return out


def variant_run(run: RunDir, name: str, mode: str, summary: dict, tasks: Sequence[str]) -> VariantRun:
    """``RUN/ablation/<name>/`` set up with the variant's search results and D_Δ (cleared if ℓ* changed)."""
    c = run.config
    searches = [s for s in summary["searches"] if s["task"] in tasks]
    digest = lstar_digest(searches)
    root = run.path("ablation", name)
    marker = {"variant": name, "mode": mode, "digest": digest, "tasks": list(tasks)}
    old = root / MARKER
    if old.is_file() and json.loads(old.read_text()) != marker:
        print(
            f"E5: {root} was trained on other ℓ* or tasks; clearing it and distilling {name} again",
            file=sys.stderr,
        )
        shutil.rmtree(root)
    config = dataclasses.replace(c, run=root, exp=dataclasses.replace(c.exp, tasks=tuple(tasks)))
    v = VariantRun(config, run)
    if not (root / MARKER).is_file():
        write_json(v.path("search", "results.json"), {**summary, "searches": searches})
        write_json(v.path("datasets", "D_delta.json"), {"rows": delta_rows(run, searches)})
        write_json(root / MARKER, marker)
    return v


def job_prefix(v: VariantRun) -> str:
    """``ablation/<variant>/<ℓ* digest>``: the start of every store job name of the variant."""
    marker = json.loads((v.root / MARKER).read_text())
    return f"ablation/{marker['variant']}/{marker['digest']}"


def distil(v: VariantRun) -> dict[str, float]:
    """π^RFT, head and q̂ of one variant (each stage skipped when its ``stages.json`` says it finished)."""
    from vlasteer.phases.calibrate import run_calibrate
    from vlasteer.phases.fit_head import run_fit_head
    from vlasteer.phases.rft import run_rft

    prefix = job_prefix(v)
    todo = [s for s in ("rft", "fit_head", "calibrate") if not v.finished(s)]
    if todo:
        print(f"E5: distilling into {v.root} ({', '.join(todo)})", file=sys.stderr, flush=True)
    took = {}
    for stage, fn in (
        ("rft", partial(run_rft, prefix=f"{prefix}/rft")),
        ("fit_head", run_fit_head),
        ("calibrate", partial(run_calibrate, steered_prefix=f"{prefix}/calibrate")),
    ):
        if v.finished(stage):
            continue
        t0 = time.perf_counter()
        fn(v)
        took[stage] = round(time.perf_counter() - t0, 1)
    return took


def sources(run: RunDir, variants: dict[str, VariantRun | None]) -> dict[str, tuple[str, Any]]:
    """variant -> (store job prefix, source factory) of each calibrated policy, and the VLA's."""
    from vlasteer.phases.factories import steered
    from vlasteer.rollouts.language_sources import TaskInstruction

    d = run.config.device
    out: dict[str, tuple[str, Any]] = {"vla": ("eval/vla", TaskInstruction)}
    for name, v in variants.items():
        if v is None:  # the run's own method: the evaluate stage's CP jobs, reused from the store
            rft, head, threshold = run.checkpoint("rft"), run.head_path, run.threshold_path
            prefix = "eval/cp"
        else:
            rft, head, threshold = v.checkpoint("rft"), v.head_path, v.threshold_path
            prefix = f"eval/{job_prefix(v)}"
        args = (
            str(require(rft, "rft")),
            str(require(head, "fit-head")),
            str(require(threshold, "calibrate")),
            d,
        )
        factory = held_steered if name in HOLD_AT_O0 else steered
        out[name] = (prefix, partial(factory, *args))
    return out


def evaluate_distilled(
    run: RunDir, variants: dict[str, VariantRun | None], tasks: Sequence[str]
) -> dict[tuple[str, str, str, str], list[Any]]:
    """(variant or "vla", condition, perturbation, task) -> results, on the evaluate stage's seeds.

    The seeds and names of the VLA and trajectory (CP) jobs are the evaluate stage's, so the episodes it
    ran already come from the store.
    """
    from vlasteer.rollouts.executor import Job
    from vlasteer.rollouts.rollout_config import RolloutConfig

    c, e = run.config, run.config.evaluate
    first = stage_seed("evaluate", c.seed, c.seed_block)
    rollout = RolloutConfig(progress=False, rng_seed=c.seed)
    plan = []
    for name, (prefix, source) in sources(run, variants).items():
        for cond in e.conditions:
            for pert in e.perturbations:
                for task in tasks:
                    plan.append(
                        (
                            (name, cond, pert, task),
                            Job(
                                name=f"{prefix}/{cond}/{pert}/{task}",
                                env=run.env_factory(),
                                vla=run.vla_factory(),
                                source=source,
                                specs=tuple(
                                    EpisodeSpec(task, cond, first + i, pert)
                                    for i in range(e.ablation.rollouts)
                                ),
                                rollout=rollout,
                                meta={"stage": "evaluate", "method": "cp" if prefix == "eval/cp" else name},
                            ),
                        )
                    )
    results = run.run_jobs([job for _, job in plan])
    return {key: rs for (key, _), rs in zip(plan, results, strict=True)}


def refusal(results: Sequence[Any]) -> Cell:
    """Fraction of episodes (that ran) where the gate refused, ± binomial s.e."""
    ok = [r for r in results if r.ok]
    return Cell.success_rate(sum(r.gate is False for r in ok), len(ok))


def success(results: Sequence[Any]) -> Cell:
    ok = [r for r in results if r.ok]
    return Cell.success_rate(sum(bool(r.success) for r in ok), len(ok))


def run_distilled(
    run: RunDir, summaries: dict[str, dict], modes: dict[str, str], tasks: Sequence[str]
) -> dict[str, Any]:
    """Distil every variant but the run's own search mode, then evaluate all of them and the VLA.

    ``summaries``: variant -> its search's results (``search.run_search``); ``modes``: variant -> search
    mode. Returns the pooled and per-combination numbers, the training summaries and the seconds spent.
    """
    t0 = time.perf_counter()
    variants: dict[str, VariantRun | None] = {}
    training: dict[str, Any] = {}
    seconds: dict[str, Any] = {}
    for name, mode in modes.items():
        if mode == run.config.search.mode:
            variants[name] = None
            training[name] = {"checkpoint": str(run.checkpoint("rft")), "own": True}
            continue
        v = variant_run(run, name, mode, summaries[name], tasks)
        try:
            seconds[name] = distil(v)
        except VlasteerError as err:
            # e.g. no rollout of this variant's ℓ* succeeded, so its D_RFT is empty: no policy to evaluate
            training[name] = {"error": str(err)}
            print(f"E5: {name} not distilled: {err}", file=sys.stderr)
            continue
        variants[name] = v
        rft_info = json.loads(v.path("datasets", "D_rft.json").read_text())
        threshold = json.loads(v.threshold_path.read_text())
        training[name] = {
            "checkpoint": str(v.checkpoint("rft")),
            "own": False,
            "d_rft_rows": rft_info["rows"],
            "pairs": [
                {k: p[k] for k in ("task", "context", "successful", "wanted")} for p in rft_info["pairs"]
            ],
            "train": rft_info.get("train"),
            "head": json.loads(v.path("head", "fit.json").read_text()),
            "threshold": {k: threshold.get(k) for k in ("alpha", "m", "k", "q_hat", "n_cal", "warning")},
            "job_prefix": job_prefix(v),
        }
    seconds["distil"] = round(time.perf_counter() - t0, 1)
    t1 = time.perf_counter()
    res = evaluate_distilled(run, variants, tasks)
    seconds["evaluate"] = round(time.perf_counter() - t1, 1)
    names = ["vla", *[n for n in modes if n in variants]]
    pooled = {n: [r for (m, *_), rs in res.items() if m == n for r in rs] for n in names}
    return {
        "success": {n: success(pooled[n]) for n in names if n != "vla"},
        "refusal": {n: refusal(pooled[n]) for n in names if n != "vla"},
        "vla": success(pooled["vla"]),
        "not_distilled": {n: t["error"] for n, t in training.items() if "error" in t},
        "episodes": [Episodes.of(m, rs) for (m, *_), rs in res.items() if rs],
        "combinations": [
            {
                "variant": m,
                "condition": cond,
                "perturbation": pert,
                "task": task,
                "successes": int(sum(bool(r.success) for r in rs if r.ok)),
                "refused": int(sum(r.gate is False for r in rs if r.ok)),
                "n": int(sum(r.ok for r in rs)),
                "errors": int(sum(not r.ok for r in rs)),
            }
            for (m, cond, pert, task), rs in res.items()
        ],
        "training": training,
        "seconds": seconds,
        "rollouts": run.config.evaluate.ablation.rollouts,
        "conditions": list(run.config.evaluate.conditions),
        "perturbations": list(run.config.evaluate.perturbations),
        "tasks": list(tasks),
    }
