"""``vlasteer search --run DIR``: interactive language search per (task, context), the paper's Phase 2.

    vlasteer search --run runs/x                              # successive halving (M, G, +extra)
    vlasteer search --run runs/x --search.arm.method lucb     # the adaptive best-arm method
    vlasteer search --run runs/x --search.mode phrase         # the E5 phrase-level ablation

For each (task, context = CONDITION/PERTURBATION):
1. π^SFT drives the VLA closed-loop; its prompt at every replan step is the seed sequence ℓ̄_0:T. The paper
   uses one rollout; here ``search.seed_rollouts`` rollouts run and the first successful one gives ℓ̄ (the
   first rollout when none succeeds), because a failed rollout's language is mostly the LFP stuck on one
   subtask, a poor seed for every rewrite;
2. the perturber rewrites it N ways (grammar by default; trajectory mode); the seed is one more candidate;
3. Δ̂ by Monte Carlo: candidate rollout i replays the candidate open-loop by replan step (``OpenLoopSequence``)
   from seed S + i; base rollout i uses the task instruction from the independent seed S + 50000 + i;
4. ``best_arm`` decides how many rollouts each candidate gets; all searches advance together, round by
   round, so one executor batch serves every (task, context);
5. Δ̂ ± s.e. of every candidate goes to ``RUN/search/<task>__<context>.json`` and ℓ* = argmax Δ̂.
Then D_Δ rows (o_0 spec, task, context, Δ̂(ℓ*)) go to ``RUN/datasets/D_delta.json``.

Resumable: the store holds every rollout and each search's best-arm state is saved after every round;
a rerun asks for the same pulls, finds them in the store and tells them, so no rollout runs twice.
"""

from __future__ import annotations

import dataclasses
import json
import sys
import time
from collections.abc import Sequence
from functools import partial
from pathlib import Path
from typing import Any

from vlasteer.config import write_json
from vlasteer.environment import EpisodeSpec
from vlasteer.errors import VlasteerError
from vlasteer.phases.best_arm import BestArmSearch
from vlasteer.phases.best_arm import load_search
from vlasteer.phases.best_arm import make_search
from vlasteer.phases.best_arm_config import BASE
from vlasteer.phases.rundir import BASE_OFFSET
from vlasteer.phases.rundir import RunDir
from vlasteer.phases.rundir import header
from vlasteer.phases.rundir import lfp_digest
from vlasteer.phases.rundir import open_run
from vlasteer.phases.rundir import require
from vlasteer.phases.rundir import stage_config
from vlasteer.phases.rundir import stage_seed
from vlasteer.phases.schema import parse_context

SEED_ROLLOUT_OFFSET = 90_000
SFT_ARM = "sft_closed_loop"
"""The arm id of π^SFT run closed loop (``search.sft_arm``): not a fixed sequence but the LFP itself."""


def context_id(context: str) -> str:
    condition, perturbation = parse_context(context)
    return f"{condition}-{perturbation}"


def _job_prefix(run: RunDir, task: str, context: str) -> str:
    # the mode and method change the rollouts, so they are part of the store's job names
    c = run.config.search
    return f"search/{c.mode}/{c.arm.method}/{task}/{context_id(context)}"


def _state_path(run: RunDir, task: str, context: str) -> Path:
    c = run.config.search
    suffix = (
        "" if (c.mode, c.arm.method) == ("trajectory", "successive_halving") else f"__{c.mode}_{c.arm.method}"
    )
    return run.path("search", f"{task}__{context_id(context)}{suffix}.json")


def seed_sequences(run: RunDir, pairs: list[tuple[str, str]]) -> dict[tuple[str, str], list[str]]:
    """ℓ̄_0:T per (task, context): the prompts π^SFT gave the VLA in a closed-loop rollout.

    ``search.seed_rollouts`` rollouts on consecutive seeds; the first successful one (lowest seed) gives
    the sequence, or the first rollout when none succeeded. ``seed_rollouts = 1`` is the paper's rule.
    """
    from vlasteer.phases.factories import closed_loop
    from vlasteer.rollouts.executor import Job
    from vlasteer.rollouts.rollout_config import RolloutConfig

    c = run.config
    sft = str(require(run.checkpoint("sft"), "sft"))
    first = stage_seed("search", c.seed, c.seed_block) + SEED_ROLLOUT_OFFSET
    jobs = []
    for task, context in pairs:
        condition, perturbation = parse_context(context)
        jobs.append(
            Job(
                name=f"search/seedseq/{task}/{context_id(context)}",
                env=run.env_factory(),
                vla=run.vla_factory(),
                source=partial(closed_loop, sft, c.device),
                specs=tuple(
                    EpisodeSpec(task, condition, first + i, perturbation)
                    for i in range(c.search.seed_rollouts)
                ),
                rollout=RolloutConfig(progress=False, rng_seed=c.seed),
                meta={"stage": "search", "source": "sft_closed_loop"},
            )
        )
    results = run.run_jobs(jobs)
    out = {}
    for pair, rs in zip(pairs, results, strict=True):
        chosen = choose_seed_rollout(rs)
        if chosen is None:
            errors = "; ".join(sorted({str(r.error) for r in rs}))
            raise VlasteerError(
                f"every seed rollout of {pair} failed to run ({errors}); rerun `vlasteer search` to retry them"
            )
        out[pair] = list(chosen.prompts)
    return out


def choose_seed_rollout(results: Sequence[Any]) -> Any | None:
    """The first successful rollout by episode seed, else the first that ran; None when none ran."""
    usable = sorted((r for r in results if r.ok and r.prompts), key=lambda r: r.spec.seed)
    return next((r for r in usable if r.success), usable[0] if usable else None)


def _candidates(
    run: RunDir, task: str, context: str, seed_seq: list[str], instruction: str
) -> dict[str, list[str]]:
    """The local language set: the seed sequence and its N perturbations (fixed once written)."""
    path = run.path("search", f"{task}__{context_id(context)}__{run.config.search.mode}_candidates.json")
    if path.is_file():
        return json.loads(path.read_text())
    from vlasteer.perturbers import make_perturber

    c = run.config.search
    if c.mode == "static":
        # the open-loop baseline: one rewrite of the instruction, held (OpenLoopSequence holds its last element)
        rewrites = make_perturber(c).perturb([instruction], instruction, c.candidates, seed=run.config.seed)
        cands = {"seed": [instruction], **{f"cand{i:02d}": list(r) for i, r in enumerate(rewrites)}}
        write_json(path, cands)
        return cands
    from vlasteer.perturber import PerturberError

    try:
        rewrites = make_perturber(c).perturb(
            seed_seq, instruction, c.candidates, mode=c.mode, seed=run.config.seed
        )
    except PerturberError as err:
        # an undertrained π^SFT can say things no paraphrase rule covers; the search then ranks the seed alone
        # rather than stopping the whole run (the warning says how to get a real local language set)
        print(
            f"search: warning: {task} @ {context}: {err}. Searching the seed sequence alone; train π^SFT "
            "longer or use --search.perturber llm.",
            file=sys.stderr,
        )
        rewrites = []
    cands = {"seed": list(seed_seq)}
    cands.update({f"cand{i:02d}": list(r) for i, r in enumerate(rewrites)})
    write_json(path, cands)
    return cands


def _pull_job(
    run: RunDir, prefix: str, task: str, context: str, arm: str, seqs: dict, first: int, count: int
):
    from vlasteer.rollouts.executor import Job
    from vlasteer.rollouts.language_sources import OpenLoopSequence
    from vlasteer.rollouts.language_sources import TaskInstruction
    from vlasteer.rollouts.rollout_config import RolloutConfig

    condition, perturbation = parse_context(context)
    base_seed = stage_seed("search", run.config.seed, run.config.seed_block)
    offset = BASE_OFFSET if arm == BASE else 0
    name = f"{prefix}/{'base' if arm == BASE else arm}"
    if arm == BASE:
        source = TaskInstruction
    elif arm == SFT_ARM:
        source, name = sft_closed_loop(run)
        name = f"{prefix}/{name}"
    else:
        source = partial(OpenLoopSequence, tuple(seqs[arm]))
    return Job(
        name=name,
        env=run.env_factory(),
        vla=run.vla_factory(),
        source=source,
        specs=tuple(
            EpisodeSpec(task, condition, base_seed + offset + i, perturbation)
            for i in range(first, first + count)
        ),
        rollout=RolloutConfig(progress=False, rng_seed=run.config.seed),
        meta={"stage": "search", "arm": arm},
    )


def sft_closed_loop(run: RunDir) -> tuple[Any, str]:
    """π^SFT closed loop as a language source, and a store-job name part that changes with π^SFT."""
    from vlasteer.phases.factories import closed_loop

    sft = require(run.checkpoint("sft"), "sft")
    return partial(closed_loop, str(sft), run.config.device), f"{SFT_ARM}-{lfp_digest(sft)}"


def arms_of(run: RunDir, cands: dict[str, list[str]]) -> list[str]:
    """The search's arms: the candidates, plus π^SFT closed loop with ``search.sft_arm`` (trajectory mode)."""
    c = run.config.search
    return list(cands) + ([SFT_ARM] if c.sft_arm and c.mode == "trajectory" else [])


def is_main_search(run: RunDir) -> bool:
    """The method's own search (trajectory mode, successive halving): it alone writes D_Δ and results.json."""
    return (run.config.search.mode, run.config.search.arm.method) == ("trajectory", "successive_halving")


def results_path(run: RunDir) -> Path:
    c = run.config.search
    return run.path(
        "search", "results.json" if is_main_search(run) else f"results__{c.mode}_{c.arm.method}.json"
    )


def variant(run: RunDir, mode: str) -> RunDir:
    """The same run searching in another mode (sharing its episode store)."""
    return run.with_config(
        dataclasses.replace(run.config, search=dataclasses.replace(run.config.search, mode=mode))
    )


def run_search(run: RunDir) -> dict[str, Any]:
    """Every (task, context) search to completion; returns and writes ``results_path(run)``."""
    from tqdm.auto import tqdm

    t0 = time.perf_counter()
    c = run.config
    pairs = [(t, ctx) for t in c.exp.tasks for ctx in c.search.contexts]
    budget = sum(c.search.arm.sh_budget(c.search.candidates + 1) + c.search.arm.base_rollouts for _ in pairs)
    header(
        4,
        "search",
        f"{len(pairs)} (task, context) x {c.search.candidates + 1} candidates, "
        f"{c.search.mode} mode, {c.search.arm.method}, <= {budget} rollouts",
        rollouts=budget,
    )
    seeds = seed_sequences(run, pairs)
    searches, cands, prefixes = {}, {}, {}
    for task, context in pairs:
        _, perturbation = parse_context(context)
        instruction = run.instruction(task, perturbation)
        cands[(task, context)] = _candidates(run, task, context, seeds[(task, context)], instruction)
        path = _state_path(run, task, context)
        searches[(task, context)] = (
            load_search(path)
            if path.is_file()
            else make_search(c.search.arm, arms_of(run, cands[(task, context)]))
        )
        prefixes[(task, context)] = _job_prefix(run, task, context)
    bar = tqdm(desc="search rounds", unit="round", disable=not c.progress, dynamic_ncols=True)
    while True:
        work = []
        for key, s in searches.items():
            for pull in s.ask():
                work.append((key, pull))
        if not work:
            break
        jobs = [_pull_job(run, prefixes[k], k[0], k[1], p.arm, cands[k], p.first, p.count) for k, p in work]
        results = run.run_jobs(jobs)
        for (key, pull), rs in zip(work, results, strict=True):
            s = searches[key]
            for r in rs:  # rollout-index order; a rollout that failed for good is skipped, not counted
                if r.ok:
                    s.tell(pull.arm, [bool(r.success)])
                else:
                    s.skip(pull.arm)
        for key, s in searches.items():
            s.save(_state_path(run, *key))
        best = max((s.summary() for s in searches.values()), key=lambda m: m["best_delta_hat"])
        alive = sum(s.summary()["alive"] for s in searches.values())
        spent = sum(s.spent + s.pulls[BASE] for s in searches.values())
        bar.set_postfix(alive=alive, spent=spent, best_delta=f"{best['best_delta_hat']:+.2f}")
        bar.update(1)
    bar.close()
    summary = {"method": c.search.arm.method, "mode": c.search.mode, "searches": []}
    delta_rows = []
    base_seed = stage_seed("search", c.seed, c.seed_block)
    for (task, context), s in searches.items():
        summary["searches"].append(
            search_entry(task, context, seeds[(task, context)], cands[(task, context)], s)
        )
        delta_rows.extend(d_delta_rows(task, context, s, base_seed))
    write_json(results_path(run), summary)
    if is_main_search(run):
        write_json(run.path("datasets", "D_delta.json"), {"rows": delta_rows})
        run.mark_finished("search", time.perf_counter() - t0, searches=len(pairs))
    for e in summary["searches"]:
        print(
            f"search {e['task']} @ {e['context']}: ℓ* = {e['best']} Δ̂ = {e['delta_hat']:+.2f} ± {e['delta_se']:.2f} "
            f"({e['spent']} candidate + {e['base']['pulls']} base rollouts)",
            file=sys.stderr,
        )
    return summary


def search_entry(
    task: str, context: str, seed_sequence: list[str], candidates: dict[str, list[str]], search: BestArmSearch
) -> dict[str, Any]:
    """results.json's entry for one finished search: ℓ* = the search's best arm, and every candidate's Δ̂ ± s.e.

    π^SFT's closed-loop arm (``search.sft_arm``) has no fixed sequence: its seed rollout's language stands
    for it where a sequence is shown, and ``best_source`` says which kind of arm won.
    """
    best = search.best
    est = {e.arm: e for e in search.estimates()}
    seq = {**candidates, SFT_ARM: seed_sequence}
    return {
        "task": task,
        "context": context,
        "seed_sequence": seed_sequence,
        "best": best,
        "best_source": "sft_closed_loop" if best == SFT_ARM else "open_loop",
        "best_sequence": seq[best],
        "delta_hat": est[best].delta_hat,
        "delta_se": est[best].delta_se,
        "base": {"pulls": search.pulls[BASE], "successes": search.successes[BASE]},
        "spent": search.spent,
        "candidates": [
            {
                "id": e.arm,
                "sequence_head": _runs(seq[e.arm]),
                "pulls": e.pulls,
                "success": e.mean,
                "success_se": e.se,
                "delta_hat": e.delta_hat,
                "delta_se": e.delta_se,
                "alive": e.alive,
            }
            for e in search.estimates()
        ],
    }


def d_delta_rows(task: str, context: str, search: BestArmSearch, base_seed: int) -> list[dict[str, Any]]:
    """D_Δ rows of one search: one per o_0 of ℓ*'s rollouts (seeds base_seed + i), each labelled with ℓ*'s Δ̂.

    Every rollout index ℓ* was given counts, skipped ones (failed for good) included: a row needs only o_0,
    which the spec fixes.
    """
    best = search.best
    est = search.estimate(best)
    condition, perturbation = parse_context(context)
    n_best = search.pulls[best] + search.skipped.get(best, 0)
    return [
        {
            "task": task,
            "condition": condition,
            "perturbation": perturbation,
            "seed": base_seed + i,
            "context": context,
            "delta_hat": est.delta_hat,
            "delta_se": est.delta_se,
        }
        for i in range(n_best)
    ]


def _runs(seq: Sequence[str]) -> list[str]:
    """The distinct phrases of a sequence in order (what a reader wants to see of a candidate)."""
    out: list[str] = []
    for p in seq:
        if not out or out[-1] != p:
            out.append(p)
    return out


def main(argv: Sequence[str] | None = None) -> int:
    cfg = stage_config(
        argv, "vlasteer search", "Interactive language search per (task, context) (resumable)."
    )
    run_search(open_run(cfg))
    return 0
