"""The schema of a run: ``PipelineConfig`` and one frozen sub-config per stage, each field with a default.

This file owns what a run's configuration *is* and what values are valid; the evaluation's part
(``EvaluateConfig`` and its E3/E5/E6 groups) is ``phases/schema_evaluate.py``, the Phase 2 and 3 stage
configs (search, rft, head labels, VLA-SFT, calibrate) are ``phases/schema_stages.py`` (re-exported here),
the value checks they share ``phases/schema_checks.py``, the named presets are in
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

from vlasteer.chat.chat_config import ChatEndpointConfig
from vlasteer.envs.registry import BENCHMARKS
from vlasteer.envs.registry import LiberoEnvOptions
from vlasteer.envs.registry import get_benchmark
from vlasteer.errors import ConfigError
from vlasteer.errors import check_name
from vlasteer.improvement_head_config import ImprovementHeadConfig
from vlasteer.lfp_train_config import TrainConfig
from vlasteer.lfp_train_config import train_preset
from vlasteer.phases.schema_checks import check_names as _check_names
from vlasteer.phases.schema_checks import parse_context
from vlasteer.phases.schema_checks import positive as _positive
from vlasteer.phases.schema_evaluate import EvaluateConfig
from vlasteer.phases.schema_stages import CalibrateConfig
from vlasteer.phases.schema_stages import HeadLabelConfig
from vlasteer.phases.schema_stages import RFTConfig
from vlasteer.phases.schema_stages import SearchConfig
from vlasteer.phases.schema_stages import VLASFTConfig

STAGES = ("exp", "narrate", "sft", "search", "rft", "fit_head", "calibrate", "evaluate", "report")
"""Stage names in pipeline order (``fit_head`` is the ``fit-head`` command)."""


SeedBlock = Literal["development", "evaluation", "sealed"]
SEED_BLOCKS: tuple[str, ...] = typing.get_args(SeedBlock)
"""The seed namespaces (``phases/rundir.py`` owns their offsets; docs/pipeline.md says what each is for)."""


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
    onpolicy_error_repeat: int = 1
    """How many times each on-policy row appears whose label differs from what π^SFT said there (the
    steps the narrator corrects); 1 is plain DAgger. A data-mix change beyond the paper (docs/lfp.md, "Proprioception and history")."""
    proprio: bool = False
    """builtin only: the LFP also reads the robot's proprioceptive state (the environment's
    ``observations["state"]``, recorded with D_exp) as one more prompt token. A change beyond the paper,
    whose LFP sees images only (docs/lfp.md, "Proprioception and history")."""

    history: bool = False
    """builtin only: the LFP also reads the line said at the previous replan step (its own, in closed loop;
    the narrator's label there, in D_nar), as more prompt tokens. Beyond the paper (docs/lfp.md, "Proprioception and history")."""
    history_dropout: float = 0.0
    """With ``history``: the share of training rows whose previous line is hidden (``BuiltinLFPConfig``)."""
    augment_shift: int = 0
    """builtin only: π^SFT trains on views shifted at random by up to this many pixels
    (``BuiltinLFPConfig.augment_shift``). Beyond the paper (docs/lfp.md, "Random shifts and a cosine schedule")."""
    initial_view: bool = False
    """builtin only: the LFP also reads the agent view at the episode's first replan step, as 16 more prompt
    tokens, so whether an object has left its start spot is a comparison of two views. Beyond the paper
    (docs/lfp.md, "The first view")."""
    initial_fusion: Literal["tokens", "channels"] = "tokens"
    """With ``initial_view``: ``tokens``, 16 more prompt tokens; ``channels``, three more input channels of the
    agent encoder's first convolution, zero at the start (``BuiltinLFPConfig.initial_fusion``)."""
    fit_target: float = 0.0
    """After the last round: while some task's open-loop fit on that round's training rows (greedy line ==
    label) is below this, fine-tune again with ``onpolicy_train`` (``phases/row_fit.py``). 0: off. Beyond
    the paper (docs/lfp.md, "Train on until the rows fit")."""
    fit_chunks: int = 2
    """With ``fit_target``: at most this many extra fine-tunes."""

    def __post_init__(self) -> None:
        check_name("sft.backend", self.backend, ("builtin", "qwen3vl"))
        if not 0 <= self.history_dropout < 1:
            raise ConfigError(f"sft.history_dropout must be in [0, 1), got {self.history_dropout}")
        if self.augment_shift < 0:
            raise ConfigError(f"sft.augment_shift must be >= 0 pixels, got {self.augment_shift}")
        for name in ("proprio", "history", "augment_shift", "initial_view"):
            if getattr(self, name) and self.backend != "builtin":
                raise ConfigError(
                    f"sft.{name} is for the builtin LFP; the qwen3vl LFP reads images and the task only"
                )
        check_name("sft.initial_fusion", self.initial_fusion, ("tokens", "channels"))
        if self.initial_fusion != "tokens" and not self.initial_view:
            raise ConfigError(
                f"sft.initial_fusion {self.initial_fusion} says how the first view is read; set sft.initial_view too"
            )
        if self.onpolicy_rounds < 0:
            raise ConfigError(f"sft.onpolicy_rounds must be >= 0, got {self.onpolicy_rounds}")
        _positive(self, "onpolicy_rollouts")
        _positive(self, "onpolicy_error_repeat")
        if not 0 <= self.fit_target <= 1:
            raise ConfigError(f"sft.fit_target is a share of rows in [0, 1] (0: off), got {self.fit_target}")
        if self.fit_chunks < 0:
            raise ConfigError(f"sft.fit_chunks must be >= 0, got {self.fit_chunks}")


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
