"""Replay other refusal gates on a finished evaluation, with no new rollouts (``bench/gate_stability.py``).

E1 runs π^NR (π^RFT, never refusing) and the VLA on the same seeds. A gated method's episode is the
VLA's where its gate refuses at o_0 (evaluate stores a copy of it) and π^NR's where it steers (same
π^RFT, o_0 and VLA noise: ``tests/phases/test_pipeline_quick.py`` checks the replay against the stored
π^CP and π^RFT episodes). So the E1 outcome of any gate follows from ψ(o_0) and its threshold alone:
a head trained with another seed, a threshold calibrated on another draw of D_cal. That is how
``bench/gate_stability.py`` measures how much CP − VLA depends on those draws, in seconds instead of
an evaluate stage. Compose has no π^NR arm, so only the training tasks replay.

The inputs are the run's own: the head's labels (``D_delta_rft.json`` or ``D_delta.json``), D_cal's
rows (``D_cal.json``), and π^RFT's features of o_0 for both and for every replayed E1 episode.
"""

from __future__ import annotations

import json
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np

from vlasteer.environment import EpisodeSpec
from vlasteer.errors import VlasteerError
from vlasteer.phases.rundir import RunDir
from vlasteer.phases.rundir import require
from vlasteer.stats.paired import PairedDiff
from vlasteer.stats.paired import paired_difference
from vlasteer.stats.paired import verdict


@dataclass(frozen=True)
class E1Pairs:
    """The E1 episodes on training tasks that ran for both π^NR and the VLA, in one seed order."""

    specs: tuple[EpisodeSpec, ...]
    vla: np.ndarray
    """(N,) VLA success."""
    nr: np.ndarray
    """(N,) π^NR success on the same seed."""
    psi: np.ndarray
    """(N,) ψ(o_0) that π^NR's episode recorded: the run's own head."""


def e1_pairs(run: RunDir, episodes=None) -> E1Pairs:
    """Every E1 (task, condition, perturbation, seed) with an ok π^NR and an ok VLA episode.

    ``episodes``: the store's episode table when the caller has read it already (one pass over the store).
    """
    df = run.store.episodes() if episodes is None else episodes
    df = df[df["error"].isna()]  # an errored episode has no outcome to replay
    key = ["task", "condition", "perturbation", "seed"]
    nr = df[df["job"].str.startswith("eval/nr/")].set_index(key)
    vla = df[df["job"].str.startswith("eval/vla/")].set_index(key)
    both = nr[["success", "psi"]].join(vla[["success"]], rsuffix="_vla", how="inner").sort_index()
    if both.empty:
        raise VlasteerError(
            f"{run.root} has no E1 episodes of both π^NR and the VLA; run `vlasteer evaluate --run {run.root}` "
            "with nr and vla among evaluate.methods first"
        )
    specs = tuple(EpisodeSpec(t, c, int(s), p) for t, c, p, s in both.index)
    return E1Pairs(
        specs=specs,
        vla=both["success_vla"].to_numpy(dtype=float),
        nr=both["success"].to_numpy(dtype=float),
        psi=both["psi"].to_numpy(dtype=float),
    )


def replay(pairs: E1Pairs, steer: np.ndarray) -> np.ndarray:
    """(N,) outcomes of a gate that steers where ``steer`` is true: π^NR's there, the VLA's elsewhere."""
    steer = np.asarray(steer, dtype=bool)
    if steer.shape != pairs.vla.shape:
        raise VlasteerError(f"steer has shape {steer.shape}; the E1 pairs have {pairs.vla.shape}")
    return np.where(steer, pairs.nr, pairs.vla)


@dataclass(frozen=True)
class HeadData:
    """What a head and a threshold are fitted on: the labels' features and Δ̂, D_cal's features and rows."""

    features: np.ndarray
    delta: np.ndarray
    contexts: tuple[str, ...]
    """(task|context) of each label row: the unit a bootstrap of the labels resamples."""
    cal_features: np.ndarray
    cal_rows: tuple[dict, ...]


def head_data(run: RunDir, features) -> HeadData:
    """The run's head labels and D_cal with their features; ``features(specs) -> (N, d)``."""
    name = "D_delta_rft.json" if run.config.head_labels.source == "rft" else "D_delta.json"
    rows = json.loads(require(run.path("datasets", name), "fit-head").read_text())["rows"]
    cal = json.loads(require(run.path("datasets", "D_cal.json"), "calibrate").read_text())["rows"]
    return HeadData(
        features=features(specs_of(rows)),
        delta=np.array([r["delta_hat"] for r in rows], dtype=np.float32),
        contexts=tuple(f"{r['task']}|{r['context']}" for r in rows),
        cal_features=features(specs_of(cal)),
        cal_rows=tuple(cal),
    )


def specs_of(rows: Sequence[dict]) -> list[EpisodeSpec]:
    return [EpisodeSpec(r["task"], r["condition"], int(r["seed"]), r["perturbation"]) for r in rows]


@dataclass(frozen=True)
class GateOutcome:
    """One gate replayed on E1: its threshold, how often it steers, and CP − VLA / CP − RFT paired."""

    q_hat: float
    m: int
    steer_rate: float
    cp_vla: PairedDiff
    cp_rft: PairedDiff
    rft_vla: PairedDiff
    """RFT (the same ψ against 0) − VLA."""
    per_condition: dict[str, float]
    """CP − VLA (mean) in each visual condition."""

    def to_dict(self) -> dict[str, Any]:
        def diff(d: PairedDiff, direction: str) -> dict[str, Any]:
            return {"mean": d.mean, "lo": d.lo, "hi": d.hi, "n": d.n, "verdict": verdict(d, direction)}

        return {
            "q_hat": self.q_hat,
            "m": self.m,
            "steer_rate": self.steer_rate,
            "cp_minus_vla": diff(self.cp_vla, "greater"),
            "cp_minus_rft": diff(self.cp_rft, "greater"),
            "rft_minus_vla": diff(self.rft_vla, "greater"),
            "cp_minus_vla_by_condition": self.per_condition,
        }


def gate_outcome(pairs: E1Pairs, e1_scores: np.ndarray, threshold, rft_scores: np.ndarray) -> GateOutcome:
    """Replay CP (ψ = ``e1_scores`` against ``threshold``) and RFT (``rft_scores`` ≥ 0) on the E1 pairs."""
    tasks = [s.task for s in pairs.specs]
    steer = threshold.steer(e1_scores, tasks)
    cp = replay(pairs, steer)
    rft = replay(pairs, np.asarray(rft_scores) >= 0.0)
    conditions = np.array([s.condition for s in pairs.specs])
    return GateOutcome(
        q_hat=float(getattr(threshold, "q_hat", np.nan)),
        m=int(getattr(threshold, "m", 0)),
        steer_rate=float(np.mean(steer)),
        cp_vla=paired_difference(cp, pairs.vla),
        cp_rft=paired_difference(cp, rft),
        rft_vla=paired_difference(rft, pairs.vla),
        per_condition={
            c: float(np.mean(cp[conditions == c] - pairs.vla[conditions == c]))
            for c in sorted(set(conditions))
        },
    )
