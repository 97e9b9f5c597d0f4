"""The named presets of a run (``--preset NAME``; ``--config NAME`` is the alias docs/libero.md uses).

- ``quick``: CI sizes, the whole pipeline in a few minutes on 2 CPU cores (2 tasks, a handful of rollouts);
- ``demo``: the ``vlasteer demo`` sizes, every training task, 16:29 on 2 CPU cores on the last final run (docs/pipeline.md);
- ``paper``: the paper's sizes (K = 50, N = 16, M = 25 / G = 8 / +75, K' = 50, N_cal = 20, 50 evaluation
  rollouts per combination). Hours on a CPU; use ``--executor ray`` on a cluster.
- ``libero-ood``: the same sizes on LIBERO-OOD with pi0.5 behind an openpi server, the Qwen3-VL LFP, a VLM
  narrator and an LLM perturber; ``--vla-url``, ``--sft.model``, ``--narrate.endpoint`` and
  ``--search.endpoint`` have no defaults (docs/libero.md).

Every command that takes a run (``vlasteer pipeline``, ``demo`` and each stage) uses these names. A stage
command reads the snapshot ``RUN/config.json`` when it exists instead (``phases/snapshot.py``), so
``vlasteer search --run DIR`` uses the sizes the run was started with; flags override single fields.
The fields and what they mean are in ``phases/schema.py``.
"""

from __future__ import annotations

import os
from dataclasses import replace
from pathlib import Path

from vlasteer.improvement_head_config import ImprovementHeadConfig
from vlasteer.lfp_train_config import train_preset
from vlasteer.phases.best_arm_config import BestArmConfig
from vlasteer.phases.schema import CalibrateConfig
from vlasteer.phases.schema import ExpConfig
from vlasteer.phases.schema import HeadLabelConfig
from vlasteer.phases.schema import NarrateConfig
from vlasteer.phases.schema import PipelineConfig
from vlasteer.phases.schema import RFTConfig
from vlasteer.phases.schema import SearchConfig
from vlasteer.phases.schema import SFTConfig
from vlasteer.phases.schema import VLASFTConfig
from vlasteer.phases.schema_evaluate import AblationConfig
from vlasteer.phases.schema_evaluate import EvaluateConfig
from vlasteer.phases.schema_evaluate import LatencyConfig
from vlasteer.phases.schema_evaluate import ScalingConfig


def _quick() -> PipelineConfig:
    tasks = ("cube_sort", "marker_block")
    return PipelineConfig(
        run=Path("runs/quick"),
        batch_size=32,
        exp=ExpConfig(tasks=tasks, rollouts=6),
        sft=SFTConfig(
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
        rft=RFTConfig(
            rollouts=3,
            round_size=8,
            max_rounds=2,
            train=replace(train_preset("builtin", "rft"), max_steps=10, checkpoint_every=10),
        ),
        # an ensemble as in the demo, at CI size: the quick run covers its fit, save, load and gate
        head=ImprovementHeadConfig(max_epochs=50, ensemble=2, ensemble_spread=2.0),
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
            # E3, E5, E6 at CI sizes: E5 searches one task, E6 times 2 short episodes per arm, twice
            ablation=AblationConfig(enabled=True, tasks=("cube_sort",), rollouts=2),
            scaling=ScalingConfig(sizes=(1, 3), rollouts=1),
            latency=LatencyConfig(episodes=2, max_steps=50, repeats=2),
        ),
    )


def usable_cores() -> int:
    """The CPU cores this process may run on (the demo's executor and E6's async LFP depend on it)."""
    try:
        return len(os.sched_getaffinity(0))
    except AttributeError:  # not on Linux
        return os.cpu_count() or 1


def _demo() -> PipelineConfig:
    # the LFP (and π^VLA-SFT) train in the driver while the process workers wait: on 2 cores the loop takes both
    # (1.58x the steps/s of one thread on dev-r1's D_nar, docs/results/lfp_train_threads.json). Weights
    # differ in their last bits between thread counts, so a one-core machine's run differs from a two-core one's.
    threads = 2 if usable_cores() >= 2 else 1
    return PipelineConfig(
        run=Path("runs/demo"),
        batch_size=64,
        # 2 process workers ran an evaluation-like mix 1.60x as fast as 1 (docs/results/executor_scaling.json);
        # results are the same on every executor (tests/rollouts/test_executor.py)
        executor="process" if usable_cores() >= 2 else "inprocess",
        exp=ExpConfig(rollouts=16),
        # three on-policy narration rounds: π^SFT's closed-loop label accuracy on CubeSort 0.47 -> 0.77 after one
        # (docs/lfp.md, "On-policy narration"); a third round over a second gained +3.6 pp [+1.0, +6.3] over six
        # training seeds on the development block, for +34 s (docs/lfp.md, "The LFP levers over training seeds")
        sft=SFTConfig(
            train=replace(train_preset("builtin", "sft"), max_steps=250, threads=threads),
            onpolicy_rounds=3,
            onpolicy_train=replace(SFTConfig().onpolicy_train, threads=threads),
        ),
        # π^SFT closed loop is an arm of the search, and RFT distils only contexts whose Δ̂(ℓ*) has a positive
        # lower 95 % bound: on the development block π^RFT (never refusing) then gains +11.0 pp [+2.8, +19.1]
        # over the VLA, where distilling every ℓ* gained −0.5 [−9.1, +8.1] (docs/lfp.md, the ablation table)
        search=SearchConfig(
            candidates=6,
            arm=BestArmConfig(initial_rollouts=8, keep_top=3, extra_rollouts=12, base_rollouts=24),
            sft_arm=True,
        ),
        rft=RFTConfig(
            rollouts=10,
            round_size=24,
            max_rounds=3,
            train=replace(train_preset("builtin", "rft"), max_steps=80, threads=threads),
            distil="lcb",
            # beside each D_RFT row one row of π^SFT's own training data from a task RFT does not distil:
            # on the development block π^RFT never refusing (NR) lost 10.0 pp [-14.8, -5.2] to π^SFT in the
            # training scene without it (bowl_drawer 72 -> 52 %), and +0.6 [-2.5, +3.6] with it; RFT - VLA
            # +7.4 -> +11.1, CP - VLA +0.0 -> +6.6 there (docs/lfp.md, "Replay: RFT without forgetting")
            replay=1.0,
        ),
        # the gate learns π^RFT's own improvement: with the search's Δ̂ of ℓ* it let π^RFT steer where it
        # hurt (docs/lfp.md, "What the head should predict"); 24 + 24 rollouts per (task, context)
        # ... and learns it in the training scene under the nominal instruction and two paraphrase families, so
        # it sees where steering helps (paraphrases the VLA fails) instead of one label per task: on the
        # development block its leave-one-context-out r went from -0.17 (7 contexts) to 0.78 (21), and
        # RFT - NR from +2.4 pp [-2.1, +6.9] to +5.1 [+0.9, +9.2] (docs/lfp.md, "Head labels in more contexts")
        # ... and, since 2026-12-18, in the VLA's own scene too (nominal), at half the rollouts for the same cost:
        # with labels from the LFP's scene only, the head scored harmful calibration rows in the nominal-camera
        # conditions high, q̂ came out at 1.07 and CP never steered (CP - VLA +0.0); with these 42 labels, on the
        # same π^RFT and calibration rows, q̂ = 0.27 and CP - VLA = +6.5 pp [+3.1, +10.0] (development block,
        # docs/lfp.md, "Head labels in the VLA's scene too")
        head_labels=HeadLabelConfig(
            source="rft",
            rollouts=24,
            contexts=(
                "viewpoint/sood1",
                "viewpoint/sood2",
                "nominal/nominal",
                "nominal/sood1",
                "nominal/sood2",
            ),
        ),
        # beyond the paper: five heads, ψ = mean - 2 sd (improvement_ensemble). On a development replicate the
        # single head's seed alone decided the verdicts: over 30 seeds CP - VLA was held 13 times and CP - RFT
        # contradicted 18 times (median CP - VLA +1.8 pp); six 5-head ensembles: held 6 of 6, contradicted 1,
        # median +4.0. On the other replicate both were held every time (+6.5 / +6.8): docs/lfp.md, "How
        # stable is the gate?", bench/gate_stability.py
        head=ImprovementHeadConfig(ensemble=5, ensemble_spread=2.0),
        calibrate=CalibrateConfig(perturbations=("sood1", "sood2"), rollouts=5),
        vla_sft=VLASFTConfig(threads=threads),
        evaluate=EvaluateConfig(
            methods=("vla", "vla_sft", "base", "sft", "rft", "cp", "nr"),
            conditions=("nominal", "viewpoint", "distractors", "viewpoint_distractors"),
            perturbations=("nominal", "sood3"),
            # 6 x 8 combinations = 336 paired episodes per method on the training tasks (the power target)
            rollouts=6,
            # Compose: 96 paired seeds per task for π^RFT and CP against the VLA (π^SFT's column left out,
            # as in the quick preset: no claim uses it); at 12 the one task besides cube_sort_reverse where
            # language has room (mug_plate_reverse) read -8.3 pp [-33.3, +16.7], at 96 +17.7 [+6.9, +28.6], held,
            # on the development block (docs/lfp.md, "Compose: more seeds, one more task")
            compose_rollouts=96,
            compose_methods=("vla", "rft", "cp"),
            # E3, E5, E6 sized to add about 3 minutes (docs/pipeline.md)
            ablation=AblationConfig(enabled=True, tasks=("cube_sort", "marker_block"), rollouts=4),
            scaling=ScalingConfig(sizes=(3, 10), rollouts=2),
            # three interleaved runs per arm: one free-running arm lasts about a second (docs/deployment.md)
            latency=LatencyConfig(episodes=4, max_steps=150, repeats=3),
        ),
    )


def _paper() -> PipelineConfig:
    return PipelineConfig(
        run=Path("runs/paper"),
        batch_size=128,
        evaluate=EvaluateConfig(ablation=AblationConfig(enabled=True, distilled=True)),
    )


def _libero_ood() -> PipelineConfig:
    """LIBERO-OOD with pi0.5 at the paper's sizes (docs/libero.md); the outside services have no defaults."""
    scene = "visual_viewpoint"  # the LFP's training scene, visually out of distribution for pi0.5-LIBERO
    return PipelineConfig(
        run=Path("runs/libero-ood"),
        env="libero",
        vla="openpi",
        batch_size=8,
        device="auto",
        # tasks, evaluate's conditions, perturbations and Compose tasks: LIBERO's own (schema.py fills them)
        exp=ExpConfig(condition=scene, rollouts=50),
        narrate=NarrateConfig(narrator="vlm"),
        sft=SFTConfig(backend="qwen3vl", model="", train=train_preset("qwen3vl", "sft")),
        search=SearchConfig(contexts=(f"{scene}/nominal",), candidates=16, perturber="llm"),
        # the paper trains "only on language sequences with positive expected improvement"
        rft=RFTConfig(rollouts=50, train=train_preset("qwen3vl", "rft"), distil="positive"),
        # held out from π^RFT and ψ (both trained in visual_viewpoint on the nominal instruction)
        calibrate=CalibrateConfig(
            conditions=("visual_scene", "visual_scene_viewpoint"),
            perturbations=("sood1", "sood2", "sood3", "sood4"),
            rollouts=20,
        ),
        evaluate=EvaluateConfig(
            conditions=("libero10", "visual_scene", "visual_viewpoint", "visual_scene_viewpoint"),
            rollouts=50,
            compose_condition=scene,
            compose_rollouts=50,
            # E3 and E6 fine-tune and time the built-in VLA on the tabletop; they do not apply to pi0.5 here
            scaling=ScalingConfig(sizes=()),
            latency=LatencyConfig(enabled=False),
        ),
    )


PRESETS: dict[str, PipelineConfig] = {
    "demo": _demo(),
    "quick": _quick(),
    "paper": _paper(),
    "libero-ood": _libero_ood(),
}
"""Every preset by name; the first (``demo``) is what a command without ``--preset`` or a snapshot starts from."""
