"""π^Base: the LFP backend before any fine-tuning (the paper's zero-shot baseline), saved once per run.

sft saves it before training and evaluate runs it as the ``base`` method; it lives here so neither
stage imports the other (and evaluate does not import the pipeline that runs it).
"""

from __future__ import annotations

from pathlib import Path

from vlasteer.phases.rundir import RunDir


def ensure_base(run: RunDir) -> Path:
    """``RUN/checkpoints/base``, written from the run's LFP config the first time it is asked for."""
    from vlasteer.sft import new_policy

    c = run.config
    base = run.checkpoint("base")
    if not (base / "lfp.json").is_file():
        new_policy(c.sft.backend, model=c.sft.model, device=c.device, seed=c.sft.train.seed).save(base)
    return base
