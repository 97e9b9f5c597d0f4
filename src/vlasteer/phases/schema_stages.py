"""The run schema's Phase 2 and 3 stage configs: ``search``, ``rft``, ``head_labels``, ``vla_sft``, ``calibrate``.

Part of ``PipelineConfig`` (``phases/schema.py``, which re-exports every class here); split out only to keep
each schema file short. Names of tasks and conditions are checked against the benchmark in ``schema.py``.
"""

from __future__ import annotations

from dataclasses import dataclass
from dataclasses import field
from typing import Literal

from vlasteer.chat.chat_config import ChatEndpointConfig
from vlasteer.errors import ConfigError
from vlasteer.errors import check_name
from vlasteer.lfp_train_config import TrainConfig
from vlasteer.lfp_train_config import train_preset
from vlasteer.phases.best_arm_config import BestArmConfig
from vlasteer.phases.schema_checks import parse_context
from vlasteer.phases.schema_checks import positive as _positive
from vlasteer.phases.schema_checks import unit as _unit
from vlasteer.thresholds import FALLBACKS
from vlasteer.thresholds import METHODS as CALIBRATION_METHODS


@dataclass(frozen=True)
class SearchConfig(ChatEndpointConfig):
    """Interactive language search per (task, context) (``perturbers.make_perturber`` builds its perturber)."""

    contexts: tuple[str, ...] = ()
    """Contexts searched, as CONDITION/PERTURBATION (empty: the LFP's training scene with the nominal
    instruction, where the paper searches)."""
    candidates: int = 16
    """N: perturbations of the seed sequence (the seed itself is one more candidate)."""
    seed_rollouts: int = 8
    """π^SFT closed-loop rollouts offered for the seed sequence; the first successful one gives ℓ̄ (1: the
    paper's single rollout, whatever its outcome)."""
    mode: Literal["trajectory", "phrase", "static"] = "trajectory"
    """trajectory: one consistent rewrite of the whole sequence; phrase: each ℓ_t independently; static: rewrites
    of the task instruction held for the whole episode (phrase and static are the E5 ablations)."""
    perturber: Literal["grammar", "llm"] = "grammar"
    """grammar: the built-in paraphrase grammar; llm: any LLM behind an OpenAI-compatible endpoint."""
    arm: BestArmConfig = field(default_factory=BestArmConfig)
    """Rollout allocation (successive halving M=25, G=8, +75 by default; --search.arm.method lucb)."""

    sft_arm: bool = False
    """Beyond the paper (trajectory mode): π^SFT closed loop is one more arm, so where no rewrite replayed
    open loop beats what π^SFT already does, ℓ* is π^SFT's own behaviour and RFT distils its successful
    closed-loop rollouts there (the search otherwise compares rewrites with the instruction only, and RFT
    can end below π^SFT)."""

    def __post_init__(self) -> None:
        _positive(self, "candidates", "seed_rollouts")
        check_name("search.mode", self.mode, ("trajectory", "phrase", "static"))
        check_name("search.perturber", self.perturber, ("grammar", "llm"))
        for c in self.contexts:
            parse_context(c)  # the form only; PipelineConfig checks the names against its benchmark


@dataclass(frozen=True)
class RFTConfig:
    """Rejection fine-tuning (π^RFT) on successful rollouts of ℓ*."""

    rollouts: int = 50
    """K': successful on-policy rollouts with ℓ* per (task, context) (E3 uses 10, 30, 50)."""
    round_size: int = 32
    """Rollouts per collection round; rounds continue until K' successes or max_rounds."""
    max_rounds: int = 8
    """Give up collecting for a (task, context) after this many rounds (a task ℓ* rarely solves)."""
    train: TrainConfig = field(default_factory=lambda: train_preset("builtin", "rft"))
    """Optimisation hyperparameters (from the SFT checkpoint)."""

    distil: Literal["all", "positive", "lcb"] = "all"
    """Which searched (task, context)s RFT distils: all (every ℓ*, whatever its Δ̂); positive (Δ̂(ℓ*) > 0, the
    paper's rule: "we only train on language sequences with positive expected improvement"); lcb (the lower
    95 % bound Δ̂ − 1.96·s.e. > 0, which also guards against the winner's curse of picking the best of N noisy
    estimates). A context left out adds no D_RFT rows; with none left, π^RFT is π^SFT."""

    replay: float = 0.0
    """Beyond the paper: rows of π^SFT's own training data (D_nar and its on-policy rounds) added to RFT's
    fine-tune, this many per D_RFT row, drawn from the instructions D_RFT has no row for. RFT then keeps
    π^SFT where it distils nothing instead of moving it with the distilled contexts' rows. 0: the paper's
    D_RFT alone."""

    def __post_init__(self) -> None:
        _positive(self, "rollouts", "round_size", "max_rounds")
        check_name("rft.distil rule", self.distil, ("all", "positive", "lcb"))
        if not self.replay >= 0:
            raise ConfigError(f"rft.replay must be >= 0 (0: D_RFT alone), got {self.replay}")


@dataclass(frozen=True)
class HeadLabelConfig:
    """Where the improvement head's targets come from."""

    source: Literal["search", "rft"] = "search"
    """search: each (task, context)'s Δ̂ of ℓ* from the search (the paper's D_Δ); rft: π^RFT's own
    closed-loop improvement there, measured after RFT (``phases/fit_head.py``). The gate decides whether
    to let π^RFT steer, and π^RFT closed loop can gain or lose far more than ℓ* replayed did (docs/lfp.md,
    "What the head should predict")."""
    rollouts: int = 24
    """rft only: π^RFT closed-loop and base rollouts per (task, context), on fresh seeds."""
    contexts: tuple[str, ...] = ()
    """rft only, beyond the paper: more CONDITION/PERTURBATION contexts where each task's π^RFT Δ̂ is measured
    too, so the head sees how steering's effect changes with the instruction and the scene instead of one
    label per task (empty: D_Δ's contexts only, the search's)."""

    def __post_init__(self) -> None:
        _positive(self, "rollouts")
        for c in self.contexts:
            parse_context(c)
        if self.contexts and self.source != "rft":
            raise ConfigError(
                "head_labels.contexts needs head_labels.source rft: the search's labels exist only where it "
                "searched (add the contexts to search.contexts instead)"
            )


@dataclass(frozen=True)
class VLASFTConfig:
    """π^VLA-SFT: the built-in VLA fine-tuned by behaviour cloning on the successful rollouts in D_RFT."""

    steps: int = 300
    """Optimiser steps of flow-matching BC from the shipped checkpoint."""
    batch_size: int = 64
    """Samples (one per control step) per optimiser step."""
    lr: float = 1e-4
    """AdamW learning rate (lower than training from scratch: it fine-tunes)."""
    weight_decay: float = 1e-4
    """AdamW weight decay."""
    threads: int = 1
    """torch CPU threads while fine-tuning (restored afterwards), as ``TrainConfig.threads`` for the LFP."""

    def __post_init__(self) -> None:
        _positive(self, "steps", "batch_size", "threads")
        if not self.lr > 0:
            raise ConfigError(f"vla_sft.lr must be positive, got {self.lr}")


@dataclass(frozen=True)
class CalibrateConfig:
    """Calibration of the improvement head on held-out combinations (``calibration.ConformalCalibrator``)."""

    conditions: tuple[str, ...] = ()
    """Held-out visual conditions, which neither π^RFT nor ψ saw (empty: the benchmark's, tabletop
    viewpoint_distractors, distractors, lighting)."""
    perturbations: tuple[str, ...] = ("sood1", "sood2", "sood3", "sood4")
    """Held-out paraphrases."""
    rollouts: int = 20
    """N_cal: steered rollouts per combination (and as many independent base rollouts)."""
    alpha: float = 0.1
    """Target false-positive rate P(steer | harmful)."""
    method: Literal["conformal", "pac"] = "conformal"
    """conformal: the paper's rule; pac: FPR ≤ α with probability ≥ 1 − delta."""
    delta: float = 0.1
    """pac only: allowed probability that the calibration draw gives FPR > α."""
    per_task: bool = False
    """Mondrian calibration: one threshold per task, from that task's calibration rows only; the gate uses
    its episode's task's threshold (FPR ≤ α within every task, not only over the task mixture)."""
    fallback: Literal["never", "pooled"] = "never"
    """per_task only: a task with too few harmful rows for its own threshold refuses (never) or uses the
    threshold calibrated on every task together (pooled)."""

    def __post_init__(self) -> None:
        _positive(self, "rollouts")
        _unit("calibrate.alpha", self.alpha)
        _unit("calibrate.delta", self.delta)
        check_name("calibrate.method", self.method, CALIBRATION_METHODS)
        check_name("calibrate.fallback", self.fallback, FALLBACKS)
