"""The pipeline's one configuration: ``PipelineConfig`` with a sub-config per stage, and its presets.

Presets (``--preset NAME``):

- ``quick``: CI sizes, the whole pipeline in a few minutes on 2 CPU cores (2 tasks, a handful of rollouts);
- ``demo``: the ``vlasteer demo`` sizes, every training task, about 20 minutes on 2 CPU cores;
- ``paper``: the paper's sizes (K = 50, N = 16, M = 25 / G = 8 / +75, K' = 50, N_cal = 20, 50 evaluation
  rollouts per combination). Hours on a CPU; use ``--executor ray`` on a cluster.
- ``libero-ood`` (also ``--config libero-ood``): the same sizes on LIBERO-OOD with pi0.5 behind an openpi
  server, the Qwen3-VL LFP, a VLM narrator and an LLM perturber; ``--vla-url``, ``--sft.model``,
  ``--narrate.endpoint`` and ``--search.endpoint`` have no defaults (docs/libero.md).

``env`` picks the benchmark (``phases/benchmarks.py``); task, condition and perturbation names are checked
against it in ``PipelineConfig.__post_init__``.

Every stage command reads the snapshot ``RUN/config.json`` when it exists, so ``vlasteer search --run DIR``
uses the sizes the run was started with; flags override single fields (``--search.arm.method lucb``).
"""

from __future__ import annotations

import dataclasses
import json
import types
import typing
from dataclasses import dataclass
from dataclasses import field
from dataclasses import replace
from pathlib import Path
from typing import Any
from typing import Literal

from vlasteer.envs.registry import BENCHMARKS
from vlasteer.envs.registry import LiberoEnvOptions
from vlasteer.envs.registry import get_benchmark
from vlasteer.envs.tabletop.conditions import CONDITIONS
from vlasteer.envs.tabletop.tasks import COMPOSE_TASKS
from vlasteer.envs.tabletop.tasks import PERTURBATIONS
from vlasteer.envs.tabletop.tasks import TRAIN_TASKS
from vlasteer.errors import ConfigError
from vlasteer.errors import UnknownNameError
from vlasteer.errors import check_name
from vlasteer.improvement_head import ImprovementHeadConfig
from vlasteer.language_policy import TrainConfig
from vlasteer.language_policy import train_preset
from vlasteer.phases.best_arm import BestArmConfig

METHODS = ("vla", "vla_sft", "base", "sft", "rft", "cp", "nr")
"""Evaluated methods: π^VLA, π^VLA-SFT, π^Base (untuned LFP), π^SFT, π^RFT (ψ ≥ 0), π^CP (ψ ≥ q̂), π^NR."""

SeedBlock = Literal["development", "evaluation", "sealed"]
SEED_BLOCKS: tuple[str, ...] = typing.get_args(SeedBlock)
"""The seed namespaces (``phases/rundir.py`` owns their offsets; docs/pipeline.md says what each is for)."""


def _check_names(kind: str, names: tuple[str, ...], valid: tuple[str, ...], env: str) -> None:
    """Every one of ``names`` is one of ``valid`` (the benchmark's), else a did-you-mean error naming ``env``."""
    for n in names:
        try:
            check_name(kind, n, valid)
        except UnknownNameError as err:
            hint = (
                ""
                if env == "tabletop"
                else f" (env is {env!r}: `--config libero-ood` sets every name for it)"
            )
            raise UnknownNameError(f"{err}{hint}") from None


def _positive(obj: Any, *names: str) -> None:
    for n in names:
        if getattr(obj, n) < 1:
            raise ConfigError(f"{type(obj).__name__}.{n} must be >= 1, got {getattr(obj, n)}")


@dataclass(frozen=True)
class ExpConfig:
    """D_exp: base-VLA rollouts recorded for narration."""

    tasks: tuple[str, ...] = TRAIN_TASKS
    """Training tasks: D_exp, search, RFT and the head use these."""
    condition: str = "viewpoint"
    """Scene of D_exp: the LFP's training scene (visually out of distribution for the VLA)."""
    rollouts: int = 50
    """K: base-VLA rollouts per task (the paper narrates K = 50 videos per task)."""

    def __post_init__(self) -> None:
        _positive(self, "rollouts")
        if not self.tasks:
            raise ConfigError("exp.tasks is empty; name at least one training task")


@dataclass(frozen=True)
class NarrateConfig:
    """Narration of D_exp into D_nar."""

    narrator: Literal["oracle", "vlm"] = "oracle"
    """oracle: simulator ground truth (a stand-in for a VLM); vlm: any VLM behind an OpenAI-compatible endpoint."""
    endpoint: str = ""
    """vlm only: the endpoint root, e.g. http://127.0.0.1:8000/v1."""
    model: str = "default"
    """vlm only: the model name the server expects."""
    max_segment_frames: int = 8
    """Frames kept per run of one label in a video (evenly spaced; 0 keeps all): a stalled base VLA's long runs
    of one subtask would otherwise teach the LFP to repeat it (docs/lfp.md)."""

    def __post_init__(self) -> None:
        if self.max_segment_frames < 0:
            raise ConfigError(
                f"narrate.max_segment_frames must be >= 0 (0 keeps every frame), got {self.max_segment_frames}"
            )


@dataclass(frozen=True)
class SFTStageConfig:
    """Narrated fine-tuning (π^SFT)."""

    backend: Literal["builtin", "qwen3vl"] = "builtin"
    """LFP backend."""
    model: str = "Qwen/Qwen3-VL-4B-Instruct"
    """qwen3vl only: checkpoint directory or hub id."""
    train: TrainConfig = field(default_factory=lambda: train_preset("builtin", "sft"))
    """Optimisation hyperparameters."""
    onpolicy_rounds: int = 0
    """Rounds of on-policy narration after training on D_nar (DAgger with the narrator as expert,
    ``phases/onpolicy.py``): π^SFT drives the VLA, its videos are narrated, and π^SFT is fine-tuned on them.
    0 is the paper's single pass. Each round costs ``onpolicy_rollouts`` x tasks recorded rollouts, their
    narration and a fine-tune."""
    onpolicy_rollouts: int = 16
    """Closed-loop π^SFT rollouts per training task in each on-policy round."""
    onpolicy_train: TrainConfig = field(
        default_factory=lambda: replace(train_preset("builtin", "sft"), epochs=2, max_steps=200)
    )
    """Each round's fine-tune, from the previous round's π^SFT, on D_nar plus every round's rows."""

    def __post_init__(self) -> None:
        if self.onpolicy_rounds < 0:
            raise ConfigError(f"sft.onpolicy_rounds must be >= 0, got {self.onpolicy_rounds}")
        _positive(self, "onpolicy_rollouts")


@dataclass(frozen=True)
class SearchConfig:
    """Interactive language search per (task, context)."""

    contexts: tuple[str, ...] = ("viewpoint/nominal",)
    """Contexts searched, as CONDITION/PERTURBATION (the paper searches in the LFP's training scene)."""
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
    endpoint: str = ""
    """llm only: the endpoint root."""
    model: str = "default"
    """llm only: the model name."""
    arm: BestArmConfig = field(default_factory=BestArmConfig)
    """Rollout allocation (successive halving M=25, G=8, +75 by default; --search.arm.method lucb)."""
    sft_arm: bool = False
    """Beyond the paper (trajectory mode): π^SFT closed loop is one more arm, so where no rewrite replayed
    open loop beats what π^SFT already does, ℓ* is π^SFT's own behaviour and RFT distils its successful
    closed-loop rollouts there (the search otherwise compares rewrites with the instruction only, and RFT
    can end below π^SFT)."""

    def __post_init__(self) -> None:
        _positive(self, "candidates", "seed_rollouts")
        if not self.contexts:
            raise ConfigError("search.contexts is empty; give at least one CONDITION/PERTURBATION")
        for c in self.contexts:
            parse_context(c)  # the form only; PipelineConfig checks the names against its benchmark


@dataclass(frozen=True)
class RFTStageConfig:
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

    def __post_init__(self) -> None:
        _positive(self, "rollouts", "round_size", "max_rounds")
        check_name("rft.distil rule", self.distil, ("all", "positive", "lcb"))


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

    def __post_init__(self) -> None:
        _positive(self, "rollouts")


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

    def __post_init__(self) -> None:
        _positive(self, "steps", "batch_size")
        if not self.lr > 0:
            raise ConfigError(f"vla_sft.lr must be positive, got {self.lr}")


@dataclass(frozen=True)
class CalibrateConfig:
    """Conformal calibration of the improvement head on held-out perturbations."""

    conditions: tuple[str, ...] = ("viewpoint_distractors", "distractors", "lighting")
    """Held-out visual conditions (neither π^RFT nor ψ saw them)."""
    perturbations: tuple[str, ...] = ("sood1", "sood2", "sood3", "sood4")
    """Held-out paraphrases."""
    rollouts: int = 20
    """N_cal: steered rollouts per combination (and as many independent base rollouts)."""
    alpha: float = 0.1
    """Target false-positive rate P(steer | harmful)."""
    method: Literal["conformal", "pac"] = "conformal"
    """conformal: the paper's rule; pac: FPR ≤ α with probability ≥ 1 − delta."""
    delta: float = 0.1
    """pac only."""

    def __post_init__(self) -> None:
        _positive(self, "rollouts")
        if not 0 < self.alpha < 1:
            raise ConfigError(f"calibrate.alpha must be in (0, 1), got {self.alpha}")


@dataclass(frozen=True)
class EvaluateConfig:
    """The evaluation protocol: methods on identical seeds over conditions × perturbations × tasks."""

    methods: tuple[str, ...] = ("vla", "vla_sft", "base", "sft", "rft", "cp", "nr")
    """Which of vla, vla_sft, base, sft, rft, cp, nr to run."""
    conditions: tuple[str, ...] = tuple(CONDITIONS)
    """Visual conditions."""
    perturbations: tuple[str, ...] = PERTURBATIONS
    """nominal plus the SOOD paraphrases."""
    rollouts: int = 50
    """Rollouts per (method, condition, perturbation, task); the paper uses 50 in simulation."""
    compose_tasks: tuple[str, ...] = COMPOSE_TASKS
    """E2: unseen combinations of learned behaviours."""
    compose_condition: str = "viewpoint"
    """E2's scene."""
    compose_rollouts: int = 50
    """Rollouts per (method, compose task)."""
    compose_methods: tuple[str, ...] = ("vla", "sft", "rft", "cp")
    """Methods run on the Compose tasks."""
    sweep_splits: int = 5
    """E4: random calibration/test splits of the α sweep."""
    clip_methods: tuple[str, ...] = ("vla", "cp")
    """Methods whose nominal-instruction episodes keep agent-view frames, for the report's base-vs-steered clips."""
    ablation: bool = False
    """E5: also search with static rewrites and phrase-level perturbations, and replay each variant's ℓ*."""
    ablation_rollouts: int = 50
    """E5: fresh-seed open-loop rollouts of each variant's ℓ* (and of the base VLA) per (task, context)."""
    ablation_tasks: tuple[str, ...] = ()
    """E5: the training tasks searched in the static and phrase modes (empty: every training task)."""
    ablation_distilled: bool = False
    """E5: also distil the static and phrase variants' ℓ* into their own π^RFT, head and q̂ (RUN/ablation/)
    and run each variant's calibrated policy closed loop (success, refusal %) on E5's tasks × conditions ×
    perturbations, ablation_rollouts each. Costs per variant a D_RFT collection and fine-tune, a head fit and
    a calibration on E5's tasks, plus the evaluation: +63 to +109 s on quick (2 shared CPU cores), so it is
    on in the paper preset only (docs/pipeline.md)."""
    scaling_sizes: tuple[int, ...] = (10, 30, 50)
    """E3: successful rollouts per (task, context) that π^RFT_s and π^VLA-SFT_s fine-tune on (each at most
    rft.rollouts = K'; at K' the run's own π^RFT and π^VLA-SFT are reused). Empty: no E3."""
    scaling_visual: str = "viewpoint_distractors"
    """E3's visual setting: a held-out visual condition, nominal instruction."""
    scaling_semantic: str = "sood3"
    """E3's semantic setting: this paraphrase in the LFP's training scene (exp.condition)."""
    scaling_rollouts: int = 50
    """E3: closed-loop rollouts per (method, size, setting, training task)."""
    latency: bool = True
    """E6: time the VLA alone and steered by the run's π^RFT and head, synchronously and asynchronously."""
    latency_episodes: int = 8
    """E6: episodes per arm and regime (spread over the training tasks, nominal scene, latency_perturbation)."""
    latency_perturbation: str = "sood2"
    """E6: the instruction's paraphrase (leaves room for steering to help)."""
    latency_regimes: tuple[str, ...] = ("free", "paced")
    """E6: free (as fast as the CPU goes) and/or paced (each replan round takes at least h / CONTROL_HZ)."""
    latency_max_steps: int | None = None
    """E6: cap every timed episode at this many control steps (None: the task's own limit)."""

    def __post_init__(self) -> None:
        for m in self.methods + self.compose_methods:
            check_name("evaluate method", m, METHODS)
        _positive(
            self,
            "rollouts",
            "compose_rollouts",
            "sweep_splits",
            "ablation_rollouts",
            "scaling_rollouts",
            "latency_episodes",
        )
        if any(s < 1 for s in self.scaling_sizes) or list(self.scaling_sizes) != sorted(
            set(self.scaling_sizes)
        ):
            raise ConfigError(
                f"evaluate.scaling_sizes must be increasing positive counts, e.g. 10 30 50; got {self.scaling_sizes}"
            )
        for r in self.latency_regimes:
            check_name("evaluate.latency_regimes", r, ("free", "paced"))
        if self.ablation_distilled and not self.ablation:
            raise ConfigError(
                "evaluate.ablation_distilled distils E5's searches, which run only with evaluate.ablation; "
                "pass --evaluate.ablation too (or drop --evaluate.ablation-distilled)"
            )
        if self.latency and not self.latency_regimes:
            raise ConfigError(
                "evaluate.latency_regimes is empty; name free and/or paced, or pass --evaluate.no-latency"
            )
        if self.latency_max_steps is not None and self.latency_max_steps < 1:
            raise ConfigError(
                f"evaluate.latency_max_steps must be >= 1 or None, got {self.latency_max_steps}"
            )


STAGES = ("exp", "narrate", "sft", "search", "rft", "fit_head", "calibrate", "evaluate", "report")
"""Stage names in pipeline order (``fit_head`` is the ``fit-head`` command)."""


@dataclass(frozen=True)
class PipelineConfig:
    """Everything one run of the method needs; snapshotted to RUN/config.json."""

    run: Path = Path("runs/demo")
    """The run directory every stage reads from and writes to."""
    seed: int = 0
    """Offsets every episode seed and the VLA noise (a second seed is an independent replicate)."""
    seed_block: SeedBlock = "evaluation"
    """Seed namespace of every stage: development (choosing designs and hyperparameters), evaluation (the
    default, today's seeds) or sealed (final runs only: ``--final`` on demo/pipeline, recorded in the ledger)."""
    batch_size: int = 32
    """Environment slots stepped together (B)."""
    executor: Literal["inprocess", "process", "ray"] = "inprocess"
    """Where rollouts run: in this process, a local process pool, or Ray."""
    workers: int = 2
    """process executor: worker processes."""
    ray_address: str = ""
    """ray executor: cluster address ('' starts a local Ray)."""
    env: Literal["tabletop", "libero"] = "tabletop"
    """The benchmark: the built-in tabletop, or LIBERO-10/LIBERO-OOD on MuJoCo (``--config libero-ood``)."""
    vla: Literal["builtin", "openpi"] = "builtin"
    """builtin: the shipped tabletop VLA in this process; openpi: any openpi policy server at vla_url (pi0.5)."""
    vla_url: str = ""
    """openpi only: the policy server, ws://host:port (openpi's serve_policy.py or ``vlasteer serve-vla``)."""
    vla_api_key: str = ""
    """openpi only: sent as ``Authorization: Api-Key <key>`` when set."""
    vla_timeout_s: float = 30.0
    """openpi only: seconds to wait for each action chunk (pi0.5 on a GPU answers in about 0.1 s)."""
    vla_connections: int = 4
    """openpi only: websockets per worker, i.e. requests of one batch in flight at once."""
    vla_checkpoint: Path | None = None
    """Built-in VLA checkpoint (None: the one shipped in the package)."""
    device: str = "cpu"
    """Torch device of the LFP."""
    stop_after: str = ""
    """pipeline only: stop after this stage (e.g. sft); a rerun without it resumes."""
    progress: bool = True
    """tqdm progress bars."""
    exp: ExpConfig = field(default_factory=ExpConfig)
    """D_exp: training tasks, scene and K."""
    narrate: NarrateConfig = field(default_factory=NarrateConfig)
    """Narrator backend."""
    sft: SFTStageConfig = field(default_factory=SFTStageConfig)
    """LFP backend and SFT hyperparameters."""
    search: SearchConfig = field(default_factory=SearchConfig)
    """Contexts, perturber and best-arm allocation."""
    rft: RFTStageConfig = field(default_factory=RFTStageConfig)
    """K' and RFT hyperparameters."""
    head: ImprovementHeadConfig = field(default_factory=ImprovementHeadConfig)
    """The improvement head (the paper's defaults)."""
    head_labels: HeadLabelConfig = field(default_factory=HeadLabelConfig)
    """The head's targets: the search's Δ̂ of ℓ* (the paper) or π^RFT's own measured improvement."""
    vla_sft: VLASFTConfig = field(default_factory=VLASFTConfig)
    """The VLA-SFT baseline."""
    calibrate: CalibrateConfig = field(default_factory=CalibrateConfig)
    """Held-out combinations, N_cal and α."""
    evaluate: EvaluateConfig = field(default_factory=EvaluateConfig)
    """Methods, combinations and rollouts of the evaluation."""
    libero: LiberoEnvOptions = field(default_factory=LiberoEnvOptions)
    """env=libero only: episode length, renders and work folder of the LIBERO simulators."""

    def __post_init__(self) -> None:
        _positive(self, "batch_size", "workers", "vla_connections")
        check_name("seed block", self.seed_block, SEED_BLOCKS)
        if self.stop_after:
            check_name("stop_after stage", self.stop_after, STAGES)
        check_name("env", self.env, BENCHMARKS)
        if not self.vla_timeout_s > 0:
            raise ConfigError(f"vla_timeout_s must be positive seconds, got {self.vla_timeout_s}")
        if self.vla == "openpi" and self.vla_url:
            from vlasteer.vlas.openpi import protocol

            try:
                protocol.ws_url(self.vla_url)
            except ConfigError as err:
                raise ConfigError(f"vla_url: {err}") from None
        if self.env == "libero" and self.vla == "builtin":
            raise ConfigError(
                "env is 'libero' but vla is 'builtin': the built-in VLA drives only the tabletop. Pass --vla openpi "
                "--vla-url ws://HOST:PORT (pi0.5-LIBERO behind openpi's serve_policy.py), or use --config libero-ood"
            )
        if self.env == "libero" and self.narrate.narrator == "oracle":
            raise ConfigError(
                "narrate.narrator is 'oracle' but env is 'libero': the oracle reads the simulator's ground-truth "
                "subtasks, which LIBERO does not provide. Pass --narrate.narrator vlm --narrate.endpoint URL"
            )
        self._check_benchmark_names()

    def _check_benchmark_names(self) -> None:
        bench = get_benchmark(self.env)
        env = self.env
        _check_names("task in exp.tasks", self.exp.tasks, bench.tasks, env)
        _check_names("exp.condition", (self.exp.condition,), bench.conditions, env)
        for context in self.search.contexts:
            parse_context(context, env)
        _check_names("condition in calibrate.conditions", self.calibrate.conditions, bench.conditions, env)
        _check_names(
            "perturbation in calibrate.perturbations", self.calibrate.perturbations, bench.perturbations, env
        )
        e = self.evaluate
        _check_names("condition in evaluate.conditions", e.conditions, bench.conditions, env)
        _check_names("perturbation in evaluate.perturbations", e.perturbations, bench.perturbations, env)
        _check_names("task in evaluate.compose_tasks", e.compose_tasks, bench.tasks, env)
        _check_names("evaluate.compose_condition", (e.compose_condition,), bench.conditions, env)
        # the E3/E5/E6 names are only checked when the experiment is on (the libero preset leaves E3/E6 off)
        if e.scaling_sizes:
            _check_names("evaluate.scaling_visual", (e.scaling_visual,), bench.conditions, env)
            _check_names("evaluate.scaling_semantic", (e.scaling_semantic,), bench.perturbations, env)
        if e.latency:
            _check_names("evaluate.latency_perturbation", (e.latency_perturbation,), bench.perturbations, env)
        if e.ablation:
            _check_names("task in evaluate.ablation_tasks", e.ablation_tasks, self.exp.tasks, env)

    def missing_inputs(self) -> list[str]:
        """The flags this config needs a value for before a run can start (its outside services and files)."""
        missing = []
        if self.vla == "openpi" and not self.vla_url:
            missing.append("--vla-url ws://HOST:PORT (the openpi policy server)")
        if self.sft.backend == "qwen3vl" and not self.sft.model:
            missing.append("--sft.model PATH (the Qwen3-VL checkpoint folder the LFP starts from)")
        if self.narrate.narrator == "vlm" and not self.narrate.endpoint:
            missing.append(
                "--narrate.endpoint URL (the narrator VLM's OpenAI-compatible base URL, e.g. http://HOST:8001/v1)"
            )
        if self.search.perturber == "llm" and not self.search.endpoint:
            missing.append("--search.endpoint URL (the perturber LLM's OpenAI-compatible base URL)")
        return missing

    def check_inputs(self) -> None:
        """Raise one ``ConfigError`` listing every missing flag (``missing_inputs``); every stage calls it first."""
        missing = self.missing_inputs()
        if missing:
            lines = "\n".join(f"  {m}" for m in missing)
            raise ConfigError(f"this run needs {len(missing)} more input(s); pass:\n{lines}")


def parse_context(text: str, env: str | None = None) -> tuple[str, str]:
    """'viewpoint/nominal' -> ('viewpoint', 'nominal'); a bare condition means the nominal instruction.

    With ``env`` the names are checked against that benchmark's; without, only the form is (a
    ``PipelineConfig`` has checked its contexts against its own benchmark already).
    """
    condition, _, perturbation = text.partition("/")
    perturbation = perturbation or "nominal"
    if not condition or "/" in perturbation:
        raise ConfigError(
            f"context {text!r} must be CONDITION or CONDITION/PERTURBATION, e.g. viewpoint/sood1"
        )
    if env is not None:
        bench = get_benchmark(env)
        _check_names("context condition", (condition,), bench.conditions, env)
        _check_names("context perturbation", (perturbation,), bench.perturbations, env)
    return condition, perturbation


def _quick() -> PipelineConfig:
    tasks = ("cube_sort", "marker_block")
    return PipelineConfig(
        run=Path("runs/quick"),
        batch_size=32,
        exp=ExpConfig(tasks=tasks, rollouts=6),
        sft=SFTStageConfig(
            train=replace(train_preset("builtin", "sft"), max_steps=40, checkpoint_every=20),
            onpolicy_rounds=1,
            onpolicy_rollouts=2,
            onpolicy_train=replace(train_preset("builtin", "sft"), max_steps=10, checkpoint_every=10),
        ),
        search=SearchConfig(
            candidates=3,
            arm=BestArmConfig(initial_rollouts=4, keep_top=2, extra_rollouts=4, base_rollouts=8),
        ),
        head_labels=HeadLabelConfig(source="rft", rollouts=4),
        rft=RFTStageConfig(
            rollouts=3,
            round_size=8,
            max_rounds=2,
            train=replace(train_preset("builtin", "rft"), max_steps=10, checkpoint_every=10),
        ),
        head=ImprovementHeadConfig(max_epochs=50),
        # α = 0.25 needs only ⌈1/α⌉ − 1 = 3 harmful calibration examples, so even CI's tiny D_cal can steer
        calibrate=CalibrateConfig(
            conditions=("distractors",), perturbations=("sood1", "sood2"), rollouts=4, alpha=0.25
        ),
        vla_sft=VLASFTConfig(steps=20),
        evaluate=EvaluateConfig(
            methods=("vla", "vla_sft", "base", "sft", "rft", "cp", "nr"),
            conditions=("nominal", "viewpoint"),
            perturbations=("nominal", "sood3"),
            rollouts=3,
            compose_tasks=("cube_sort_swap",),
            compose_rollouts=3,
            compose_methods=("vla", "rft", "cp"),
            sweep_splits=5,
            # E3, E5, E6 at CI sizes: E5 searches one task, E6 times 2 short episodes per arm
            ablation=True,
            ablation_tasks=("cube_sort",),
            ablation_rollouts=2,
            scaling_sizes=(1, 3),
            scaling_rollouts=1,
            latency_episodes=2,
            latency_max_steps=50,
        ),
    )


def _demo() -> PipelineConfig:
    # sized so the whole demo fits in about 20 minutes on 2 shared CPU cores (docs/pipeline.md)
    return PipelineConfig(
        run=Path("runs/demo"),
        batch_size=64,
        exp=ExpConfig(rollouts=16),
        # two on-policy narration rounds: π^SFT's closed-loop label accuracy on CubeSort 0.47 -> 0.77 after one
        # (docs/lfp.md, "On-policy narration")
        sft=SFTStageConfig(train=replace(train_preset("builtin", "sft"), max_steps=250), onpolicy_rounds=2),
        search=SearchConfig(
            candidates=6,
            arm=BestArmConfig(initial_rollouts=8, keep_top=3, extra_rollouts=12, base_rollouts=24),
        ),
        rft=RFTStageConfig(
            rollouts=10,
            round_size=24,
            max_rounds=3,
            train=replace(train_preset("builtin", "rft"), max_steps=80),
        ),
        # the gate learns π^RFT's own improvement: with the search's Δ̂ of ℓ* it let π^RFT steer where it
        # hurt (docs/lfp.md, "What the head should predict"); 48 + 48 rollouts per task, about 2 minutes
        head_labels=HeadLabelConfig(source="rft", rollouts=48),
        calibrate=CalibrateConfig(perturbations=("sood1", "sood2"), rollouts=5),
        evaluate=EvaluateConfig(
            methods=("vla", "vla_sft", "base", "sft", "rft", "cp", "nr"),
            conditions=("nominal", "viewpoint", "distractors", "viewpoint_distractors"),
            perturbations=("nominal", "sood3"),
            rollouts=3,  # 4 took the demo to 20:56 with the head-label rollouts (README)
            compose_rollouts=4,
            # E3, E5, E6 sized to add about 3 minutes (docs/pipeline.md)
            ablation=True,
            ablation_tasks=("cube_sort", "marker_block"),
            ablation_rollouts=4,
            scaling_sizes=(3, 10),
            scaling_rollouts=2,
            latency_episodes=4,
            latency_max_steps=150,
        ),
    )


def _paper() -> PipelineConfig:
    return PipelineConfig(
        run=Path("runs/paper"),
        batch_size=128,
        evaluate=EvaluateConfig(ablation=True, ablation_distilled=True),
    )


def _libero_ood() -> PipelineConfig:
    """LIBERO-OOD with pi0.5 at the paper's sizes (docs/libero.md); the outside services have no defaults."""
    from vlasteer.envs.libero.tasks import PERTURBATIONS as LIBERO_PERTURBATIONS
    from vlasteer.envs.libero.tasks import compose_tasks
    from vlasteer.envs.libero.tasks import libero10_tasks

    scene = "visual_viewpoint"  # the LFP's training scene, visually out of distribution for pi0.5-LIBERO
    return PipelineConfig(
        run=Path("runs/libero-ood"),
        env="libero",
        vla="openpi",
        batch_size=8,
        device="auto",
        exp=ExpConfig(tasks=tuple(libero10_tasks()), condition=scene, rollouts=50),
        narrate=NarrateConfig(narrator="vlm"),
        sft=SFTStageConfig(backend="qwen3vl", model="", train=train_preset("qwen3vl", "sft")),
        search=SearchConfig(contexts=(f"{scene}/nominal",), candidates=16, perturber="llm"),
        rft=RFTStageConfig(rollouts=50, train=train_preset("qwen3vl", "rft")),
        # held out from π^RFT and ψ (both trained in visual_viewpoint on the nominal instruction)
        calibrate=CalibrateConfig(
            conditions=("visual_scene", "visual_scene_viewpoint"),
            perturbations=("sood1", "sood2", "sood3", "sood4"),
            rollouts=20,
        ),
        evaluate=EvaluateConfig(
            conditions=("libero10", "visual_scene", "visual_viewpoint", "visual_scene_viewpoint"),
            perturbations=LIBERO_PERTURBATIONS,
            rollouts=50,
            compose_tasks=tuple(compose_tasks()),
            compose_condition=scene,
            compose_rollouts=50,
            # E3 and E6 fine-tune and time the built-in VLA on the tabletop; they do not apply to pi0.5 here
            scaling_sizes=(),
            latency=False,
        ),
    )


PRESETS: dict[str, PipelineConfig] = {
    "demo": _demo(),
    "quick": _quick(),
    "paper": _paper(),
    "libero-ood": _libero_ood(),
}


# -- the snapshot -----------------------------------------------------------------------------------


def from_dict(cls: type, data: dict[str, Any]) -> Any:
    """Rebuild a (nested) frozen config dataclass from its JSON form (``config.to_jsonable``)."""
    hints = typing.get_type_hints(cls)
    kwargs = {}
    names = {f.name for f in dataclasses.fields(cls)}
    for key, value in data.items():
        if key not in names:
            continue  # a field removed since the snapshot was written
        kwargs[key] = _convert(hints[key], value)
    return cls(**kwargs)


def _convert(hint: Any, value: Any) -> Any:
    if value is None:
        return None
    origin = typing.get_origin(hint)
    args = typing.get_args(hint)
    if origin in (typing.Union, types.UnionType):
        for arg in args:
            if arg is type(None):
                continue
            try:
                return _convert(arg, value)
            except (TypeError, ValueError):
                continue
        return value
    if dataclasses.is_dataclass(hint) and isinstance(value, dict):
        return from_dict(hint, value)
    if hint is Path:
        return Path(value)
    if origin is tuple:
        inner = args[0] if args else Any
        if len(args) == 2 and args[1] is Ellipsis:
            return tuple(_convert(inner, v) for v in value)
        return tuple(_convert(a, v) for a, v in zip(args, value, strict=False))
    if hint is float and isinstance(value, (int, float, str)):
        return float(value)
    return value


def load_snapshot(path: str | Path) -> PipelineConfig:
    """The ``PipelineConfig`` stored in RUN/config.json."""
    try:
        data = json.loads(Path(path).read_text())
    except (OSError, json.JSONDecodeError) as err:
        raise ConfigError(
            f"cannot read the run's config snapshot {path} ({err}); delete it to start afresh"
        ) from err
    return from_dict(PipelineConfig, data)
