"""On-policy narration in stage 3: narrate the videos π^SFT's own language produces, and fine-tune on them.

π^SFT learns D_nar from base-VLA videos. Closed loop, its own language moves the VLA into states the base VLA
rarely visits, and there it can be wrong in a way that holds itself in place. On the tabletop, after the first
goal of CubeSort is done, π^SFT keeps saying "pick up the green cube", so the VLA hovers over the basket it has
just filled, and π^SFT sees again the scene it was wrong about (docs/lfp.md, "On-policy narration").

Each round r = 1 … ``sft.onpolicy_rounds``:

1. π^SFT_{r-1} drives the VLA closed loop, ``sft.onpolicy_rollouts`` episodes per training task in the LFP's
   training scene (``exp.condition``), recorded every step into the run's store;
2. the run's narrator labels those videos exactly as it labels D_exp (``narrate.narrate_jobs``, same run cap);
3. π^SFT_r is fine-tuned from π^SFT_{r-1} with ``sft.onpolicy_train`` on D_nar plus every round's rows so far,
   written as ``RUN/datasets/D_nar_round{r}.npz``.

This is DAgger (Ross, Gordon and Bagnell, 2011) with the narrator as the expert: a narrator labels any video,
so it can label the learner's own states. The paper's Phase 1 narrates "expert demonstration or policy
rollouts"; zero rounds is its single pass. The last round's LFP is ``checkpoints/sft``; earlier rounds are
``checkpoints/sft_round{r}`` (round 0 is the LFP trained on D_nar alone).

Resumable: rollouts come from the store, a written round dataset is not narrated again, and training resumes
from its step checkpoints. Store job names carry a digest of the LFP that drove them, so a retrained round
never reuses another LFP's rollouts.
"""

from __future__ import annotations

from functools import partial
from pathlib import Path

import numpy as np

from vlasteer.environment import EpisodeSpec
from vlasteer.phases.rundir import RunDir
from vlasteer.phases.rundir import lfp_digest
from vlasteer.phases.rundir import stage_seed

ROUND_SEEDS = 10_000
"""Round r's episodes start r * ROUND_SEEDS above the first D_exp seed (inside the exp seed block)."""
ROUND_EPISODES = 1_000_000
"""Round r's dataset rows number their episodes from r * ROUND_EPISODES (D_exp's start at 0)."""


def round_checkpoint(run: RunDir, r: int) -> Path:
    """Where round r's LFP goes: ``checkpoints/sft`` for the last round, ``checkpoints/sft_round{r}`` before
    (and for the last round too with ``sft.fit_target``, whose rule then decides what ``sft`` is)."""
    last = r == run.config.sft.onpolicy_rounds and not run.config.sft.fit_target
    return run.checkpoint("sft") if last else run.checkpoint(f"sft_round{r}")


def round_jobs(run: RunDir, r: int, driver: Path) -> list:
    """Round r's closed-loop rollouts of the LFP at ``driver`` (π^SFT_{r-1}), one job per training task."""
    from vlasteer.phases.factories import closed_loop
    from vlasteer.rollouts.executor import Job
    from vlasteer.rollouts.rollout_config import RolloutConfig

    c = run.config
    first = stage_seed("exp", c.seed, c.seed_block) + r * ROUND_SEEDS
    digest = lfp_digest(driver)
    return [
        Job(
            name=f"sft/onpolicy/round{r}/{task}/{c.exp.condition}/{digest}",
            env=run.env_factory(),
            vla=run.vla_factory(),
            source=partial(closed_loop, str(driver), c.device),
            specs=tuple(
                EpisodeSpec(task, c.exp.condition, first + i) for i in range(c.sft.onpolicy_rollouts)
            ),
            rollout=RolloutConfig(progress=False, record_steps=True, rng_seed=c.seed),
            meta={"stage": "sft", "source": "sft_closed_loop", "round": r},
        )
        for task in c.exp.tasks
    ]


def round_dataset(run: RunDir, r: int, previous, driver: Path):
    """D_nar_round{r}: ``previous`` (D_nar or the last round's dataset) plus round r's narrated rollouts."""
    from vlasteer.config import write_json
    from vlasteer.language_dataset import LanguageDataset
    from vlasteer.phases.narrate import narrate_jobs

    out = run.dataset(f"nar_round{r}")
    if out.is_file():
        return LanguageDataset.load(out)
    jobs = round_jobs(run, r, driver)
    results = run.run_jobs(jobs)
    ok = [x for rs in results for x in rs if x.ok]
    rows, info = narrate_jobs(
        run, jobs, what=f"on-policy round {r}", first_episode=r * ROUND_EPISODES, previous_from="said"
    )
    rows, repeated = repeat_corrections(rows, run.config.sft.onpolicy_error_repeat)
    dataset = LanguageDataset.concat([previous, LanguageDataset.from_rows(rows)])
    info.update(
        round=r,
        driver=str(driver),
        episodes=len(ok),
        errors=sum(len(rs) for rs in results) - len(ok),
        success_rate=float(np.mean([x.success for x in ok])) if ok else float("nan"),
        label_accuracy=label_accuracy(ok),
        corrections_repeated=repeated,
        total_rows=len(dataset),
    )
    write_json(run.path("datasets", f"narration_round{r}.json"), info)
    dataset.save(out)
    return dataset


def repeat_corrections(rows: list[dict], repeat: int) -> tuple[list[dict], int]:
    """Rows where π^SFT said something other than the narrator's label (``said`` != ``target``), the steps
    the narrator corrects, each ``repeat`` times in all (``sft.onpolicy_error_repeat``); and how many such rows."""
    wrong = [row for row in rows if "said" in row and row["said"] != row["target"]]
    return rows + [row for row in wrong for _ in range(repeat - 1)], len(wrong)


def label_accuracy(results) -> dict[str, float]:
    """Per task: the fraction of replan steps whose prompt was the simulator's subtask (when recorded)."""
    by: dict[str, list[float]] = {}
    for x in results:
        if x.subtasks:
            pairs = list(zip(x.prompts, x.subtasks, strict=False))
            by.setdefault(x.spec.task, []).append(float(np.mean([p == s for p, s in pairs])))
    return {task: float(np.mean(v)) for task, v in by.items()}


def run_rounds(run: RunDir, dataset, *, train_round0) -> list[dict]:
    """Round 0 (``train_round0(dataset, out)``), then every on-policy round; returns one summary per round."""
    from vlasteer.lfps import train_lfp

    c = run.config
    out = round_checkpoint(run, 0)
    summary = train_round0(dataset, out)
    rounds = [{"round": 0, "rows": len(dataset), "steps": summary.steps, "final_loss": summary.final_loss}]
    for r in range(1, c.sft.onpolicy_rounds + 1):
        driver = round_checkpoint(run, r - 1)
        dataset = round_dataset(run, r, dataset, driver)
        summary = train_lfp(
            dataset,
            round_checkpoint(run, r),
            c.sft.onpolicy_train,
            init=driver,
            device=c.device,
            progress=c.progress,
        )
        rounds.append(
            {"round": r, "rows": len(dataset), "steps": summary.steps, "final_loss": summary.final_loss}
        )
    if c.sft.fit_target:
        from vlasteer.phases.row_fit import fit_last_round

        fit = fit_last_round(run, dataset, round_checkpoint(run, c.sft.onpolicy_rounds))
        rounds[-1]["fit"] = fit
        rounds[-1]["steps"] += (len(fit) - 1) * (c.sft.onpolicy_train.max_steps or 0)
    return rounds
