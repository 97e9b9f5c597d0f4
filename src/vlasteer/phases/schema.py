"""The schema of a run: ``PipelineConfig`` and one frozen sub-config per stage, each field with a default.

This file owns what a run's configuration *is* and what values are valid; the evaluation's part
(``EvaluateConfig`` and its E3/E5/E6 groups) is ``phases/schema_evaluate.py``, the named presets are in
``phases/presets.py`` and the run snapshot's loading in ``phases/snapshot.py``.

The schema is benchmark-neutral: a task or condition name left empty is filled from the chosen
benchmark's record (``envs/registry.py``) when the ``PipelineConfig`` is built, and every name is then
checked against that benchmark. Empty means: ``exp.tasks`` the benchmark's training tasks; ``exp.condition``,
``search.contexts`` and ``evaluate.compose_condition`` its LFP training scene (``lfp_condition``);
``calibrate.conditions`` its held-out conditions and ``evaluate.scaling.visual`` the first of them;
``evaluate.conditions``, ``evaluate.perturbations`` and ``evaluate.compose_tasks`` all of its own. The
snapshot holds the filled-in names. Paraphrase defaults (``sood1`` … ``sood4``) are the paper's ids, which
every benchmark has.
"""

from __future__ import annotations

import typing
from dataclasses import dataclass
from dataclasses import field
from dataclasses import replace
from pathlib import Path
from typing import Any
from typing import Literal

from vlasteer.calibration import FALLBACKS
from vlasteer.calibration import METHODS as CALIBRATION_METHODS
from vlasteer.chat.openai_chat import ChatEndpointConfig
from vlasteer.envs.registry import BENCHMARKS
from vlasteer.envs.registry import LiberoEnvOptions
from vlasteer.envs.registry import get_benchmark
from vlasteer.errors import ConfigError
from vlasteer.errors import UnknownNameError
from vlasteer.errors import check_name
from vlasteer.improvement_head import ImprovementHeadConfig
from vlasteer.language_policy import TrainConfig
from vlasteer.language_policy import train_preset
from vlasteer.phases.best_arm import BestArmConfig
from vlasteer.phases.schema_evaluate import EvaluateConfig

STAGES = ("exp", "narrate", "sft", "search", "rft", "fit_head", "calibrate", "evaluate", "report")
"""Stage names in pipeline order (``fit_head`` is the ``fit-head`` command)."""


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
                else f" (env is {env!r}: `--preset libero-ood` sets every name for it)"
            )
            raise UnknownNameError(f"{err}{hint}") from None


def _positive(obj: Any, *names: str) -> None:
    for n in names:
        if getattr(obj, n) < 1:
            raise ConfigError(f"{type(obj).__name__}.{n} must be >= 1, got {getattr(obj, n)}")


def _unit(name: str, value: float) -> None:
    if not 0 < value < 1:
        raise ConfigError(f"{name} must be in (0, 1), got {value}")


@dataclass(frozen=True)
class ExpConfig:
    """D_exp: base-VLA rollouts recorded for narration."""

    tasks: tuple[str, ...] = ()
    """Training tasks: D_exp, search, RFT and the head use these (empty: the benchmark's training tasks)."""
    condition: str = ""
    """Scene of D_exp: the LFP's training scene, visually out of distribution for the VLA (empty: the
    benchmark's, tabletop ``viewpoint``)."""
    rollouts: int = 50
    """K: base-VLA rollouts per task (the paper narrates K = 50 videos per task)."""

    def __post_init__(self) -> None:
        _positive(self, "rollouts")


@dataclass(frozen=True)
class NarrateConfig(ChatEndpointConfig):
    """Narration of D_exp into D_nar (``narrators.make_narrator`` builds the narrator from it)."""

    narrator: Literal["oracle", "vlm"] = "oracle"
    """oracle: simulator ground truth (a stand-in for a VLM); vlm: any VLM behind an OpenAI-compatible endpoint."""
    max_segment_frames: int = 8
    """Frames kept per run of one label in a video (evenly spaced; 0 keeps all): a stalled base VLA's long runs
    of one subtask would otherwise teach the LFP to repeat it (docs/lfp.md)."""

    def __post_init__(self) -> None:
        check_name("narrate.narrator", self.narrator, ("oracle", "vlm"))
        if self.max_segment_frames < 0:
            raise ConfigError(
                f"narrate.max_segment_frames must be >= 0 (0 keeps every frame), got {self.max_segment_frames}"
            )


@dataclass(frozen=True)
class SFTConfig:
    """Narrated fine-tuning (π^SFT, ``phases/sft.py``), then on-policy narration rounds (``phases/onpolicy.py``)."""

    backend: Literal["builtin", "qwen3vl"] = "builtin"
    """LFP backend: the built-in small VLM, or Qwen3-VL with LoRA."""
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
        check_name("sft.backend", self.backend, ("builtin", "qwen3vl"))
        if self.onpolicy_rounds < 0:
            raise ConfigError(f"sft.onpolicy_rounds must be >= 0, got {self.onpolicy_rounds}")
        _positive(self, "onpolicy_rollouts")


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
    """The benchmark: the built-in tabletop, or LIBERO-10/LIBERO-OOD on MuJoCo (``--preset libero-ood``)."""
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
    sft: SFTConfig = field(default_factory=SFTConfig)
    """LFP backend, SFT hyperparameters and on-policy rounds."""
    search: SearchConfig = field(default_factory=SearchConfig)
    """Contexts, perturber and best-arm allocation."""
    rft: RFTConfig = field(default_factory=RFTConfig)
    """K' and RFT hyperparameters."""
    head: ImprovementHeadConfig = field(default_factory=ImprovementHeadConfig)
    """The improvement head (the paper's defaults)."""
    head_labels: HeadLabelConfig = field(default_factory=HeadLabelConfig)
    """The head's targets: the search's Δ̂ of ℓ* (the paper) or π^RFT's own measured improvement."""
    vla_sft: VLASFTConfig = field(default_factory=VLASFTConfig)
    """The VLA-SFT baseline."""
    calibrate: CalibrateConfig = field(default_factory=CalibrateConfig)
    """Held-out combinations, N_cal, α and the calibration rule."""
    evaluate: EvaluateConfig = field(default_factory=EvaluateConfig)
    """Methods, combinations and rollouts of the evaluation."""
    libero: LiberoEnvOptions = field(default_factory=LiberoEnvOptions)
    """env=libero only: episode length, renders and work folder of the LIBERO simulators."""

    def __post_init__(self) -> None:
        check_name("seed block", self.seed_block, SEED_BLOCKS)
        _positive(self, "batch_size", "workers", "vla_connections")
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
                "--vla-url ws://HOST:PORT (pi0.5-LIBERO behind openpi's serve_policy.py), or use --preset libero-ood"
            )
        if self.env == "libero" and self.narrate.narrator == "oracle":
            raise ConfigError(
                "narrate.narrator is 'oracle' but env is 'libero': the oracle reads the simulator's ground-truth "
                "subtasks, which LIBERO does not provide. Pass --narrate.narrator vlm --narrate.endpoint URL"
            )
        self._fill_benchmark_names()
        self._check_benchmark_names()

    def _fill_benchmark_names(self) -> None:
        """Empty names become the benchmark's (frozen dataclasses, so the filled copies are set through ``object``)."""
        bench = get_benchmark(self.env)
        scene = self.exp.condition or bench.lfp_condition

        def fill(section: str, **defaults: Any) -> None:
            current = getattr(self, section)
            empty = {k: v for k, v in defaults.items() if not getattr(current, k)}
            if empty:
                object.__setattr__(self, section, replace(current, **empty))

        fill("exp", tasks=bench.train_tasks, condition=scene)
        fill("search", contexts=(f"{scene}/nominal",))
        fill("calibrate", conditions=bench.held_out_conditions)
        fill(
            "evaluate",
            conditions=bench.conditions,
            perturbations=bench.perturbations,
            compose_tasks=bench.compose_tasks,
            compose_condition=scene,
        )
        if not self.evaluate.scaling.visual:
            scaling = replace(self.evaluate.scaling, visual=bench.held_out_conditions[0])
            object.__setattr__(self, "evaluate", replace(self.evaluate, scaling=scaling))

    def _check_benchmark_names(self) -> None:
        bench = get_benchmark(self.env)
        env = self.env
        _check_names("task in exp.tasks", self.exp.tasks, bench.tasks, env)
        _check_names("exp.condition", (self.exp.condition,), bench.conditions, env)
        for context in self.search.contexts + self.head_labels.contexts:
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
        if e.scaling.sizes:
            _check_names("evaluate.scaling.visual", (e.scaling.visual,), bench.conditions, env)
            _check_names("evaluate.scaling.semantic", (e.scaling.semantic,), bench.perturbations, env)
        if e.latency.enabled:
            _check_names("evaluate.latency.perturbation", (e.latency.perturbation,), bench.perturbations, env)
        if e.ablation.enabled:
            _check_names("task in evaluate.ablation.tasks", e.ablation.tasks, self.exp.tasks, env)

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
