"""The pipeline's one configuration: ``PipelineConfig`` with a sub-config per stage, and its presets.

Presets (``--preset NAME``):

- ``quick``: CI sizes, the whole pipeline in a few minutes on 2 CPU cores (2 tasks, a handful of rollouts);
- ``demo``: the ``vlasteer demo`` sizes, every training task, about 20 minutes on 2 CPU cores;
- ``paper``: the paper's sizes (K = 50, N = 16, M = 25 / G = 8 / +75, K' = 50, N_cal = 20, 50 evaluation
  rollouts per combination). Hours on a CPU; use ``--executor ray`` on a cluster.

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

from vlasteer.best_arm import BestArmConfig
from vlasteer.envs.tabletop.conditions import CONDITIONS
from vlasteer.envs.tabletop.tasks import COMPOSE_TASKS
from vlasteer.envs.tabletop.tasks import PERTURBATIONS
from vlasteer.envs.tabletop.tasks import TASKS
from vlasteer.envs.tabletop.tasks import TRAIN_TASKS
from vlasteer.errors import ConfigError
from vlasteer.errors import check_name
from vlasteer.improvement_head import ImprovementHeadConfig
from vlasteer.language_policy import TrainConfig
from vlasteer.language_policy import train_preset

METHODS = ("vla", "vla_sft", "base", "sft", "rft", "cp", "nr")
"""Evaluated methods: π^VLA, π^VLA-SFT, π^Base (untuned LFP), π^SFT, π^RFT (ψ ≥ 0), π^CP (ψ ≥ q̂), π^NR."""


def _check_tasks(name: str, tasks: tuple[str, ...]) -> None:
    for t in tasks:
        check_name(f"task in {name}", t, TASKS)


def _check_conditions(name: str, conditions: tuple[str, ...]) -> None:
    for c in conditions:
        check_name(f"condition in {name}", c, CONDITIONS)


def _check_perturbations(name: str, perturbations: tuple[str, ...]) -> None:
    for p in perturbations:
        check_name(f"perturbation in {name}", p, PERTURBATIONS)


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
        _check_tasks("exp.tasks", self.tasks)
        check_name("exp.condition", self.condition, CONDITIONS)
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

    def __post_init__(self) -> None:
        if self.narrator == "vlm" and not self.endpoint:
            raise ConfigError(
                "narrate.narrator is 'vlm' but narrate.endpoint is empty; pass --narrate.endpoint URL"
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


@dataclass(frozen=True)
class SearchConfig:
    """Interactive language search per (task, context)."""

    contexts: tuple[str, ...] = ("viewpoint/nominal",)
    """Contexts searched, as CONDITION/PERTURBATION (the paper searches in the LFP's training scene)."""
    candidates: int = 16
    """N: perturbations of the seed sequence (the seed itself is one more candidate)."""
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

    def __post_init__(self) -> None:
        _positive(self, "candidates")
        if not self.contexts:
            raise ConfigError("search.contexts is empty; give at least one CONDITION/PERTURBATION")
        for c in self.contexts:
            parse_context(c)
        if self.perturber == "llm" and not self.endpoint:
            raise ConfigError(
                "search.perturber is 'llm' but search.endpoint is empty; pass --search.endpoint URL"
            )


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

    def __post_init__(self) -> None:
        _positive(self, "rollouts", "round_size", "max_rounds")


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
        _check_conditions("calibrate.conditions", self.conditions)
        _check_perturbations("calibrate.perturbations", self.perturbations)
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

    def __post_init__(self) -> None:
        for m in self.methods + self.compose_methods:
            check_name("evaluate method", m, METHODS)
        _check_conditions("evaluate.conditions", self.conditions)
        _check_perturbations("evaluate.perturbations", self.perturbations)
        _check_tasks("evaluate.compose_tasks", self.compose_tasks)
        check_name("evaluate.compose_condition", self.compose_condition, CONDITIONS)
        _positive(self, "rollouts", "compose_rollouts", "sweep_splits", "ablation_rollouts")


STAGES = ("exp", "narrate", "sft", "search", "rft", "fit_head", "calibrate", "evaluate", "report")
"""Stage names in pipeline order (``fit_head`` is the ``fit-head`` command)."""


@dataclass(frozen=True)
class PipelineConfig:
    """Everything one run of the method needs; snapshotted to RUN/config.json."""

    run: Path = Path("runs/demo")
    """The run directory every stage reads from and writes to."""
    seed: int = 0
    """Offsets every episode seed and the VLA noise (a second seed is an independent replicate)."""
    batch_size: int = 32
    """Environment slots stepped together (B)."""
    executor: Literal["inprocess", "process", "ray"] = "inprocess"
    """Where rollouts run: in this process, a local process pool, or Ray."""
    workers: int = 2
    """process executor: worker processes."""
    ray_address: str = ""
    """ray executor: cluster address ('' starts a local Ray)."""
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
    vla_sft: VLASFTConfig = field(default_factory=VLASFTConfig)
    """The VLA-SFT baseline."""
    calibrate: CalibrateConfig = field(default_factory=CalibrateConfig)
    """Held-out combinations, N_cal and α."""
    evaluate: EvaluateConfig = field(default_factory=EvaluateConfig)
    """Methods, combinations and rollouts of the evaluation."""

    def __post_init__(self) -> None:
        _positive(self, "batch_size", "workers")
        if self.stop_after:
            check_name("stop_after stage", self.stop_after, STAGES)


def parse_context(text: str) -> tuple[str, str]:
    """'viewpoint/nominal' -> ('viewpoint', 'nominal'); a bare condition means the nominal instruction."""
    condition, _, perturbation = text.partition("/")
    perturbation = perturbation or "nominal"
    check_name("context condition", condition, CONDITIONS)
    check_name("context perturbation", perturbation, PERTURBATIONS)
    return condition, perturbation


def _quick() -> PipelineConfig:
    tasks = ("cube_sort", "marker_block")
    return PipelineConfig(
        run=Path("runs/quick"),
        batch_size=32,
        exp=ExpConfig(tasks=tasks, rollouts=6),
        sft=SFTStageConfig(train=replace(train_preset("builtin", "sft"), max_steps=40, checkpoint_every=20)),
        search=SearchConfig(
            candidates=3,
            arm=BestArmConfig(initial_rollouts=4, keep_top=2, extra_rollouts=4, base_rollouts=8),
        ),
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
        ),
    )


def _demo() -> PipelineConfig:
    # sized so the whole demo fits in about 20 minutes on 2 shared CPU cores (docs/pipeline.md)
    return PipelineConfig(
        run=Path("runs/demo"),
        batch_size=64,
        exp=ExpConfig(rollouts=16),
        sft=SFTStageConfig(train=replace(train_preset("builtin", "sft"), max_steps=250)),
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
        calibrate=CalibrateConfig(perturbations=("sood1", "sood2"), rollouts=6),
        evaluate=EvaluateConfig(
            methods=("vla", "vla_sft", "base", "sft", "rft", "cp", "nr"),
            conditions=("nominal", "viewpoint", "distractors", "viewpoint_distractors"),
            perturbations=("nominal", "sood3"),
            rollouts=4,
            compose_rollouts=6,
        ),
    )


def _paper() -> PipelineConfig:
    return PipelineConfig(run=Path("runs/paper"), batch_size=128, evaluate=EvaluateConfig(ablation=True))


PRESETS: dict[str, PipelineConfig] = {"demo": _demo(), "quick": _quick(), "paper": _paper()}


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
