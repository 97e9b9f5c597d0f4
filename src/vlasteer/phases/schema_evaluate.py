"""The evaluation's part of the run schema: ``EvaluateConfig``, its E3/E5/E6 groups, and the method table.

``phases/schema.py`` holds the rest of ``PipelineConfig`` and checks these names against the benchmark;
this file checks only what needs no benchmark (counts, flags that need each other, the method names).
"""

from __future__ import annotations

from dataclasses import dataclass
from dataclasses import field

from vlasteer.errors import ConfigError
from vlasteer.errors import check_name
from vlasteer.methods import NAMES as METHODS
from vlasteer.phases.schema_checks import positive as _positive


@dataclass(frozen=True)
class AblationConfig:
    """E5, the search ablation: static rewrites and phrase-level perturbations against the trajectory search."""

    enabled: bool = False
    """Also search with static rewrites and phrase-level perturbations, and replay each variant's ℓ*."""
    rollouts: int = 50
    """Fresh-seed open-loop rollouts of each variant's ℓ* (and of the base VLA) per (task, context)."""
    tasks: tuple[str, ...] = ()
    """The training tasks searched in the static and phrase modes (empty: every training task)."""
    distilled: bool = False
    """Also distil the static and phrase variants' ℓ* into their own π^RFT, head and q̂ (RUN/ablation/)
    and run each variant's calibrated policy closed loop (success, refusal %) on E5's tasks × conditions ×
    perturbations, ``rollouts`` each. Costs per variant a D_RFT collection and fine-tune, a head fit and
    a calibration on E5's tasks, plus the evaluation: +63 to +109 s on quick (2 shared CPU cores), so it is
    on in the paper preset only (docs/pipeline.md)."""

    def __post_init__(self) -> None:
        _positive(self, "rollouts")
        if self.distilled and not self.enabled:
            raise ConfigError(
                "evaluate.ablation.distilled distils E5's searches, which run only with evaluate.ablation.enabled; "
                "pass --evaluate.ablation.enabled too (or drop --evaluate.ablation.distilled)"
            )


@dataclass(frozen=True)
class ScalingConfig:
    """E3, data scaling: π^RFT against π^VLA-SFT fine-tuned on s successful rollouts."""

    sizes: tuple[int, ...] = (10, 30, 50)
    """Successful rollouts per (task, context) that π^RFT_s and π^VLA-SFT_s fine-tune on (each at most
    rft.rollouts = K'; at K' the run's own π^RFT and π^VLA-SFT are reused). Empty: no E3."""
    visual: str = ""
    """E3's visual setting: a held-out visual condition, nominal instruction (empty: the benchmark's first
    held-out condition, tabletop viewpoint_distractors)."""
    semantic: str = "sood3"
    """E3's semantic setting: this paraphrase in the LFP's training scene (exp.condition)."""
    rollouts: int = 50
    """Closed-loop rollouts per (method, size, setting, training task)."""

    def __post_init__(self) -> None:
        _positive(self, "rollouts")
        if any(s < 1 for s in self.sizes) or list(self.sizes) != sorted(set(self.sizes)):
            raise ConfigError(
                f"evaluate.scaling.sizes must be increasing positive counts, e.g. 10 30 50; got {self.sizes}"
            )


@dataclass(frozen=True)
class LatencyConfig:
    """E6, latency: the VLA alone and steered by the run's π^RFT and head, synchronously and asynchronously."""

    enabled: bool = True
    """Time the VLA alone and steered (--evaluate.latency.no-enabled skips E6)."""
    episodes: int = 8
    """Episodes per arm and regime (spread over the training tasks, nominal scene, ``perturbation``)."""
    perturbation: str = "sood2"
    """The instruction's paraphrase (leaves room for steering to help)."""
    regimes: tuple[str, ...] = ("free", "paced")
    """free (as fast as the CPU goes) and/or paced (each replan round takes at least h / CONTROL_HZ)."""
    max_steps: int | None = None
    """Cap every timed episode at this many control steps (None: the task's own limit)."""
    repeats: int = 3
    """Runs of every arm per regime, interleaved (in reverse order on odd repeats, so drifting load falls on
    every arm): timings are medians over them, success pools them. One free-running arm of 4 episodes lasts
    about a second, and five single runs on one π^RFT read async / VLA-only 0.87-1.02 (docs/deployment.md)."""
    async_lfp: str = "auto"
    """Where the async arm's LFP runs: ``thread`` (a worker thread of this process), ``process`` (its own
    process, ``deploy/lfp_process.py``) or ``auto`` (process for a CPU LFP on a machine with 2 or more cores)."""

    def __post_init__(self) -> None:
        _positive(self, "episodes")
        _positive(self, "repeats")
        check_name("evaluate.latency.async_lfp", self.async_lfp, ("auto", "thread", "process"))
        for r in self.regimes:
            check_name("evaluate.latency.regimes", r, ("free", "paced"))
        if self.enabled and not self.regimes:
            raise ConfigError(
                "evaluate.latency.regimes is empty; name free and/or paced, or pass --evaluate.latency.no-enabled"
            )
        if self.max_steps is not None and self.max_steps < 1:
            raise ConfigError(f"evaluate.latency.max_steps must be >= 1 or None, got {self.max_steps}")


@dataclass(frozen=True)
class EvaluateConfig:
    """The evaluation protocol: methods on identical seeds over conditions × perturbations × tasks."""

    methods: tuple[str, ...] = METHODS
    """Which of vla, vla_sft, base, sft, rft, cp, nr to run."""
    conditions: tuple[str, ...] = ()
    """Visual conditions (empty: every condition of the benchmark)."""
    perturbations: tuple[str, ...] = ()
    """nominal plus the SOOD paraphrases (empty: every perturbation of the benchmark)."""
    rollouts: int = 50
    """Rollouts per (method, condition, perturbation, task); the paper uses 50 in simulation."""
    compose_tasks: tuple[str, ...] = ()
    """E2: unseen combinations of learned behaviours (empty: the benchmark's Compose tasks)."""
    compose_condition: str = ""
    """E2's scene (empty: the run's exp.condition, the LFP's training scene)."""
    compose_rollouts: int = 50
    """Rollouts per (method, compose task)."""
    compose_methods: tuple[str, ...] = ("vla", "sft", "rft", "cp")
    """Methods run on the Compose tasks."""
    sweep_splits: int = 5
    """E4: random calibration/test splits of the α sweep."""
    clip_methods: tuple[str, ...] = ("vla", "cp")
    """Methods whose nominal-instruction episodes keep agent-view frames, for the report's base-vs-steered clips."""
    ablation: AblationConfig = field(default_factory=AblationConfig)
    """E5: the search ablation (off by default; on in every preset)."""
    scaling: ScalingConfig = field(default_factory=ScalingConfig)
    """E3: data scaling (the paper's 10, 30, 50)."""
    latency: LatencyConfig = field(default_factory=LatencyConfig)
    """E6: steering latency (on by default)."""

    def __post_init__(self) -> None:
        for m in self.methods + self.compose_methods:
            check_name("evaluate method", m, METHODS)
        _positive(self, "rollouts", "compose_rollouts", "sweep_splits")
