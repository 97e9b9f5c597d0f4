"""An LFP's open-loop fit on its own training rows, and the sft stage's rule to train on until it fits.

The fit of a task is the share of its training rows on which the LFP's greedy line (as in closed loop)
equals the narrator's label. On the development block the built-in π^SFT's collapse on mug_plate is
announced there: over eight training seeds, the three whose three-round π^SFT loses mug_plate closed loop
are exactly the three that fit its rows below 0.9 (0.74, 0.85, 0.85 against 0.93-0.98; docs/lfp.md,
"The LFP levers over training seeds"). Training every round longer repairs those seeds and moves the
others by −1 to +3 pp, so the lever here is conditional.

With ``sft.fit_target`` > 0 the last round's LFP is scored on that round's training set; while some task
fits below the target, it is fine-tuned again with ``sft.onpolicy_train`` from where it stands, at most
``sft.fit_chunks`` times. Each fine-tune is its own checkpoint (``checkpoints/sft_fit{k}``), and the one
kept is copied to ``checkpoints/sft``, so a run whose LFP fits at once ships exactly the LFP it would
have shipped without the rule. Beyond the paper, off by default.
"""

from __future__ import annotations

import json
import os
import shutil
from collections.abc import Callable
from pathlib import Path

import numpy as np

from vlasteer.config import write_json
from vlasteer.language_dataset import LanguageDataset

BATCH = 256
FIT_FILE = "sft_fit.json"
"""``RUN/datasets/sft_fit.json``: the fit after each fine-tune, and which checkpoint became ``sft``."""


def said(lfp, data: LanguageDataset) -> np.ndarray:
    """The LFP's greedy line for every row of ``data``, in row order."""
    lines: list[str] = []
    for i in range(0, len(data), BATCH):
        rows = np.arange(i, min(i + BATCH, len(data)))
        # every input the dataset holds: the state, the previous line, the first view (each read only by an
        # LFP trained with it)
        lines += lfp.generate(data.observations(rows), [data.task[j] for j in rows])
    return np.asarray(lines, dtype=object)


def task_fit(lines: np.ndarray, data: LanguageDataset) -> dict[str, float]:
    """Per task description: the share of rows whose line equals the label."""
    tasks, targets = np.asarray(data.task, dtype=object), np.asarray(data.target, dtype=object)
    return {str(t): float(np.mean(lines[tasks == t] == targets[tasks == t])) for t in sorted(set(tasks))}


def fit_until(
    start: Path,
    final: Path,
    chunk: Callable[[int], Path],
    *,
    target: float,
    chunks: int,
    measure: Callable[[Path], dict[str, float]],
    train_more: Callable[[Path, Path], object],
    record: Path,
) -> list[dict]:
    """Measure ``start``; while a task fits below ``target`` and fewer than ``chunks`` fine-tunes ran,
    ``train_more(init, out)`` into ``chunk(k)`` and measure that. The last one measured is copied to
    ``final`` (through a temporary folder, so a cut copy is redone), and the history written to ``record``.
    Rerun after it finished with the same ``target`` and ``chunks``, nothing is measured or trained again
    (fine-tunes already written are reused either way)."""
    from vlasteer.lfps import is_complete

    if record.is_file() and is_complete(final):
        done = json.loads(record.read_text())
        if (done["target"], done["chunks"]) == (target, chunks):
            return done["history"]
    current, history = start, []
    for k in range(chunks + 1):
        fit = measure(current)
        history.append({"chunk": k, "checkpoint": current.name, "fit": fit, "min": min(fit.values())})
        if min(fit.values()) >= target or k == chunks:
            break
        nxt = chunk(k + 1)
        train_more(current, nxt)
        current = nxt
    tmp = final.with_name(final.name + ".tmp")
    shutil.rmtree(tmp, ignore_errors=True)
    shutil.rmtree(final, ignore_errors=True)
    shutil.copytree(current, tmp)
    os.replace(tmp, final)
    write_json(record, {"target": target, "chunks": chunks, "kept": current.name, "history": history})
    return history


def fit_last_round(run, dataset: LanguageDataset, start: Path) -> list[dict]:
    """``fit_until`` for the sft stage: the last round's LFP at ``start`` on its training set ``dataset``."""
    from vlasteer.language_policy import load
    from vlasteer.lfps import train_lfp

    c = run.config

    def measure(lfp: Path) -> dict[str, float]:
        return task_fit(said(load(lfp, device=c.device), dataset), dataset)

    def train_more(init: Path, out: Path):
        return train_lfp(dataset, out, c.sft.onpolicy_train, init=init, device=c.device, progress=c.progress)

    return fit_until(
        start,
        run.checkpoint("sft"),
        lambda k: run.checkpoint(f"sft_fit{k}"),
        target=c.sft.fit_target,
        chunks=c.sft.fit_chunks,
        measure=measure,
        train_more=train_more,
        record=run.path("datasets", FIT_FILE),
    )
