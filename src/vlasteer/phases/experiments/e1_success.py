"""E1: success by visual condition, semantic perturbation and task for every method (paired seeds)."""

from __future__ import annotations

from collections.abc import Mapping
from collections.abc import Sequence

from vlasteer.methods import label
from vlasteer.phases.experiments.common import Results
from vlasteer.phases.experiments.common import cell
from vlasteer.phases.experiments.common import episode_records
from vlasteer.phases.experiments.common import pool
from vlasteer.phases.experiments.common import scene
from vlasteer.phases.rundir import RunDir
from vlasteer.results import Experiment
from vlasteer.results import Table


def experiment_e1(
    run: RunDir,
    res: Results,
    methods: Sequence[str],
    skipped: Mapping[str, str] | None = None,
    reused: Mapping[tuple[str, ...], int] | None = None,
) -> Experiment:
    """E1 from the training-task results ``res``; ``skipped`` gives the reason for each method not built,
    ``reused`` the number of gate-refused episodes per (method, combination) taken from the VLA's."""
    e = run.config.evaluate
    tasks = run.config.exp.tasks
    skipped = skipped or {}
    cols = ("condition", *[label(m) for m in methods])
    by_cond = tuple(
        (scene(run, cond), *[cell(pool(res, m, condition=cond)) for m in methods]) for cond in e.conditions
    )
    everything = [[r for cond in e.conditions for r in pool(res, m, condition=cond)] for m in methods]
    pooled = (("all", *[cell(rs) for rs in everything]),)
    by_pert = tuple(
        (
            p,
            *[
                cell([r for cond in e.conditions for r in pool(res, m, condition=cond, perturbation=p)])
                for m in methods
            ],
        )
        for p in e.perturbations
    )
    by_task = tuple(
        (
            t,
            *[
                cell([r for cond in e.conditions for r in pool(res, m, condition=cond, task=t)])
                for m in methods
            ],
        )
        for t in tasks
    )
    reused = reused or {}
    series = [
        {
            "method": m,
            "condition": cond,
            "perturbation": p,
            "task": t,
            "successes": int(sum(r.success for r in rs if r.ok)),
            "n": int(sum(r.ok for r in rs)),
            "errors": int(sum(not r.ok for r in rs)),
        }
        for (m, cond, p, t), rs in res.items()
        if t in tasks
    ]
    notes = [
        f"{e.rollouts} rollouts per (method, condition, perturbation, task) on identical seeds; success ± binomial s.e.",
        f"ID/OOD relative to the LFP's training scene ({run.config.exp.condition!r}); 'nominal' is the VLA's own scene.",
    ]
    notes += [skipped[m] for m in e.methods if m in skipped]
    if "vla_sft" in methods:
        notes.append(
            "VLA-SFT: the built-in VLA fine-tuned by flow-matching behaviour cloning on the successful ℓ* rollouts "
            f"of D_RFT (the same episodes RFT trains on), {run.config.vla_sft.steps} steps, told the task instruction."
        )
    notes += lfp_notes(run.config.sft)
    n_reused = {m: sum(k for key, k in reused.items() if key[0] == m) for m in methods}
    if any(n_reused.values()):
        notes.append(
            "Gate-refused episodes are the VLA's episode on the same seed (the refused source passes the task "
            "instruction to the same VLA, with the same initial state and noise), so they are taken from the "
            "VLA's stored episode, not rerun: "
            + ", ".join(f"{label(m)} {k}" for m, k in n_reused.items() if k)
            + " episodes (RUN/store rows with meta reused_from)."
        )
    return Experiment(
        "E1",
        "Success by visual condition for every method",
        tables=(
            Table("Success rate by condition (pooled over tasks and paraphrases)", cols, by_cond + pooled),
            Table(
                "Success rate by semantic perturbation (pooled over conditions and tasks)",
                ("perturbation", *cols[1:]),
                by_pert,
            ),
            Table(
                "Success rate by task (pooled over conditions and paraphrases)", ("task", *cols[1:]), by_task
            ),
        ),
        series={
            "success": series,
            "id_conditions": [run.config.exp.condition],
            "episodes": episode_records({k: v for k, v in res.items() if k[3] in tasks}, reused),
        },
        notes=tuple(notes),
    )


def lfp_notes(sft) -> list[str]:
    """The report's notes on the LFP settings beyond the paper that a run turned on (docs/lfp.md)."""
    notes = []
    if sft.proprio:
        notes.append(
            "Beyond the paper: the LFP also reads the robot's proprioceptive state as one prompt token "
            '(sft.proprio; the paper\'s LFP sees images only; docs/lfp.md, "Proprioception and history").'
        )
    if sft.history:
        notes.append(
            "Beyond the paper: the LFP also reads the line it said at the previous replan step (sft.history, "
            f'hidden in {sft.history_dropout:.0%} of training rows); docs/lfp.md, "Proprioception and history".'
        )
    if sft.initial_view:
        notes.append(
            "Beyond the paper: the LFP also reads the agent view of the episode's first replan step (sft.initial_view, "
            f"as {'more prompt tokens' if sft.initial_fusion == 'tokens' else 'more input channels of the agent encoder'}; "
            'the paper\'s LFP sees the current images only; docs/lfp.md, "The first view").'
        )
    if sft.onpolicy_error_repeat > 1:
        notes.append(
            f"Beyond the paper: on-policy rows where the narrator corrected π^SFT appear {sft.onpolicy_error_repeat} "
            "times in each round's data (sft.onpolicy_error_repeat)."
        )
    if sft.fit_target:
        notes.append(
            f"Beyond the paper: after the last round π^SFT is fine-tuned again (at most {sft.fit_chunks} times) while "
            f"some task fits below {sft.fit_target:.0%} of its own training rows (sft.fit_target; "
            'docs/lfp.md, "Train on until the rows fit").'
        )
    if sft.augment_shift:
        notes.append(
            f"Beyond the paper: the LFP trains on views shifted at random by up to {sft.augment_shift} pixels "
            '(sft.augment_shift; docs/lfp.md, "Random shifts and a cosine schedule").'
        )
    if sft.train.schedule != "constant" or sft.onpolicy_train.schedule != "constant":
        notes.append(
            f"Beyond the paper: the LFP's learning rate follows a {sft.train.schedule} schedule in SFT and a "
            f'{sft.onpolicy_train.schedule} one in the on-policy rounds (docs/lfp.md, "Random shifts and a cosine schedule").'
        )
    if sft.train.weight_average or sft.onpolicy_train.weight_average:
        notes.append(
            "Beyond the paper: the LFP ends each training run at a moving average of its weights (decay "
            f"{sft.train.weight_average:g} in SFT, {sft.onpolicy_train.weight_average:g} in the on-policy rounds; "
            '0 is off; docs/lfp.md, "Weight averaging").'
        )
    return notes
