"""``vlasteer sft --run DIR``: stage 3, narrated fine-tuning, π^SFT = argmax E_{D_nar} log π(ℓ | o, task).

    vlasteer sft --run runs/x                                    # the run's own config snapshot
    vlasteer sft --run runs/x --preset quick                     # a new run at CI sizes
    vlasteer sft --run runs/x --sft.backend qwen3vl --sft.model /models/Qwen3-VL-4B-Instruct \
        --sft.train.learning-rate 1e-5 --sft.train.batch-size 1
    vlasteer sft --run runs/x --sft.train.max-steps 2 --sft.train.checkpoint-every 1   # two steps; rerun resumes

Reads ``RUN/datasets/D_nar.npz`` (``vlasteer narrate``), trains the ``sft.backend`` LFP with ``sft.train``
into ``RUN/checkpoints/sft``, then runs ``sft.onpolicy_rounds`` rounds of on-policy narration
(``phases/onpolicy.py``). The untuned LFP of the same backend is saved once as π^Base
(``RUN/checkpoints/base``). The stage is recorded in ``RUN/stages.json``, like every other stage; ``vlasteer
pipeline`` runs this same function.

Resumable: each training writes step checkpoints to ``OUT/train_state`` (``lfps.train_lfp``), so a killed
stage continues from the last one; a finished checkpoint is not trained again, and on-policy rollouts come
from the store.
"""

from __future__ import annotations

import time
from collections.abc import Sequence
from pathlib import Path

from vlasteer.errors import VlasteerError
from vlasteer.phases.rundir import RunDir
from vlasteer.phases.rundir import header
from vlasteer.phases.rundir import open_run
from vlasteer.phases.rundir import require
from vlasteer.phases.rundir import stage_config


def ensure_base(run: RunDir) -> Path:
    """π^Base, the LFP backend before any fine-tuning (the paper's zero-shot baseline), saved once.

    The built-in LFP's output layer scores only the tokens it is trained to say; π^Base is never
    trained, so it gets the tokens of D_nar's targets, what π^SFT starts from (``lfps/builtin.py``).
    """
    from vlasteer.language_dataset import load_run_dataset
    from vlasteer.lfps import new_policy

    c = run.config
    base = run.checkpoint("base")
    if not (base / "lfp.json").is_file():
        require(run.dataset("nar"), "narrate")
        nar = load_run_dataset(run.root, "nar")
        new_policy(
            c.sft.backend,
            model=c.sft.model,
            device=c.device,
            seed=c.sft.train.seed,
            vocabulary=list(nar.target),
            state_dim=state_dim(run, nar),
            history=reads_history(run, nar),
            history_dropout=c.sft.history_dropout,
            augment_shift=c.sft.augment_shift,
            initial_view=reads_initial_view(run, nar),
            initial_fusion=c.sft.initial_fusion,
        ).save(base)
    return base


def state_dim(run: RunDir, dataset) -> int:
    """The state length the run's LFP reads: D_nar's with ``sft.proprio``, else 0 (images only)."""
    if not run.config.sft.proprio:
        return 0
    if dataset.state is None:
        raise VlasteerError(
            f"sft.proprio needs the robot's state in D_nar, but {run.dataset('nar')} has none (written before "
            "datasets recorded it); delete it and rerun `vlasteer narrate`"
        )
    return int(dataset.state.shape[1])


def reads_history(run: RunDir, dataset) -> bool:
    """Whether the run's LFP reads the previous line (``sft.history``); D_nar must hold them."""
    if run.config.sft.history and dataset.previous is None:
        raise VlasteerError(
            f"sft.history needs each row's previous line in D_nar, but {run.dataset('nar')} has none (written "
            "before datasets recorded it); delete it and rerun `vlasteer narrate`"
        )
    return run.config.sft.history


def reads_initial_view(run: RunDir, dataset) -> bool:
    """Whether the run's LFP reads the episode's first view (``sft.initial_view``); D_nar must hold them."""
    if run.config.sft.initial_view and dataset.initial_image is None:
        raise VlasteerError(
            f"sft.initial_view needs each row's first agent view in D_nar, but {run.dataset('nar')} has none "
            "(written before datasets recorded it); delete it and rerun `vlasteer narrate`"
        )
    return run.config.sft.initial_view


def run_sft(run: RunDir) -> dict:
    """π^SFT on D_nar, then ``sft.onpolicy_rounds`` rounds of on-policy narration; π^Base is saved too."""
    from vlasteer.language_dataset import load_run_dataset
    from vlasteer.lfps import train_lfp
    from vlasteer.phases.onpolicy import run_rounds

    t0 = time.perf_counter()
    c = run.config
    rounds = c.sft.onpolicy_rounds
    header(
        3,
        "sft",
        f"narrated fine-tuning of the {c.sft.backend} LFP"
        + (
            f", then {rounds} on-policy narration round(s) of {c.sft.onpolicy_rollouts} rollouts/task"
            if rounds
            else ""
        ),
        train_steps=(c.sft.train.max_steps or 0) + rounds * (c.sft.onpolicy_train.max_steps or 0),
        rollouts=rounds * c.sft.onpolicy_rollouts * len(c.exp.tasks),
    )
    require(run.dataset("nar"), "narrate")
    ensure_base(run)

    def train_round0(dataset, out):
        return train_lfp(
            dataset,
            out,
            c.sft.train,
            backend=c.sft.backend,
            model=c.sft.model,
            device=c.device,
            progress=c.progress,
            state_dim=state_dim(run, dataset),
            history=reads_history(run, dataset),
            history_dropout=c.sft.history_dropout,
            augment_shift=c.sft.augment_shift,
            initial_view=reads_initial_view(run, dataset),
            initial_fusion=c.sft.initial_fusion,
        )

    history = run_rounds(run, load_run_dataset(run.root, "nar"), train_round0=train_round0)
    last = history[-1]
    run.mark_finished(
        "sft", time.perf_counter() - t0, steps=last["steps"], final_loss=last["final_loss"], rounds=history
    )
    return {"steps": last["steps"], "final_loss": last["final_loss"], "rounds": history}


def main(argv: Sequence[str] | None = None) -> int:
    cfg = stage_config(
        argv,
        "vlasteer sft",
        "Narrated fine-tuning of the LFP on D_nar, then on-policy narration rounds (kill and rerun to resume).",
    )
    run = open_run(cfg)
    out = run_sft(run)
    print(
        f"vlasteer sft: {out['steps']} steps, final loss {out['final_loss']:.3f}, "
        f"{len(out['rounds']) - 1} on-policy round(s); LFP saved to {run.checkpoint('sft')}"
    )
    return 0
