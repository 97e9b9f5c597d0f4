"""``vlasteer demo``: the whole method on the built-in tabletop, ending with a report.

    vlasteer demo                         # the `demo` preset into runs/demo (about 34-39 minutes on 2 CPU cores)
    vlasteer demo --quick                 # the `quick` preset into runs/quick (a few minutes; what CI runs)
    vlasteer demo --run runs/mine --evaluate.rollouts 20     # any pipeline flag works here too
    vlasteer demo --preset paper --run runs/paper             # any preset (--config NAME is its alias)
    vlasteer demo --run runs/demo-final --final   # a final run: the sealed seed block, one ledger line

First the scripted expert runs a couple of episodes of every task (``RUN/expert/expert_success.json``,
a sanity check of the benchmark, seconds), then ``vlasteer pipeline`` with the preset: D_exp, narrate,
sft, search, rft, fit-head, calibrate, evaluate, report. Every stage resumes: kill it and run the same
command again. It ends by printing where the report is.

``run_expert_demo`` (the scripted expert on every task, with videos) is still here for ``--expert-only``.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from vlasteer.config import names_a_preset
from vlasteer.config import parse
from vlasteer.config import write_json
from vlasteer.environment import EpisodeSpec
from vlasteer.envs.tabletop.conditions import get_condition
from vlasteer.envs.tabletop.env import TabletopConfig
from vlasteer.envs.tabletop.env import TabletopEnv
from vlasteer.envs.tabletop.expert import ScriptedExpert
from vlasteer.envs.tabletop.tasks import TASKS
from vlasteer.envs.tabletop.tasks import get_task
from vlasteer.envs.tabletop.video import save_video
from vlasteer.envs.tabletop.video import tile
from vlasteer.errors import ConfigError


@dataclass(frozen=True)
class DemoConfig:
    out: Path = Path("runs/demo")
    """Run directory (expert_success.json, videos/)."""
    episodes: int = 10
    """Episodes per task."""
    condition: str = "nominal"
    """Visual condition of every episode."""
    noise: float = 0.3
    """Scripted expert's velocity noise."""
    seed: int = 0
    """First episode seed; episode j of a task uses seed + j."""
    videos: bool = True
    """Write one video per task (its first episode)."""
    video_format: str = "mp4"
    """mp4 or gif."""
    tasks: tuple[str, ...] = ()
    """Tasks to run (empty: every task)."""

    def __post_init__(self) -> None:
        if self.episodes < 1:
            raise ConfigError(f"episodes must be >= 1, got {self.episodes}")
        if self.video_format not in ("mp4", "gif"):
            raise ConfigError(f"video_format must be 'mp4' or 'gif', got {self.video_format!r}")
        get_condition(self.condition)
        for name in self.tasks:
            get_task(name)


def run_expert_demo(config: DemoConfig) -> dict:
    from tqdm.auto import tqdm

    names = list(config.tasks) or list(TASKS)
    n = config.episodes
    specs = [
        EpisodeSpec(task=t, condition=config.condition, seed=config.seed + j) for t in names for j in range(n)
    ]
    env = TabletopEnv(len(specs), TabletopConfig())
    env.reset(specs)
    expert = ScriptedExpert(noise=config.noise, seed=config.seed)
    recorded = [i * n for i in range(len(names))] if config.videos else []
    frames: list[np.ndarray] = []
    steps = int(env.max_steps.max())
    for _ in tqdm(range(steps), desc="expert demo", unit="step"):
        if recorded:
            obs = env.observe(recorded)
            frames.append(tile(obs["agent_image"], obs["wrist_image"]))
        result = env.step(expert.act(env))
        if result.done.all():
            break
    success = env.success().reshape(len(names), n)
    length = env.t.reshape(len(names), n)
    per_task = {}
    for k, name in enumerate(names):
        rate = float(success[k].mean())
        per_task[name] = {
            "split": TASKS[name].split,
            "success_rate": rate,
            "stderr": float(np.sqrt(rate * (1 - rate) / n)),
            "episodes": n,
            "mean_steps": float(length[k].mean()),
            "max_steps": int(env.max_steps[k * n]),
        }
    out = Path(config.out)
    videos = {}
    if recorded:
        clip = np.stack(frames, 1)  # (tasks, T, H, W, 3)
        for k, name in enumerate(names):
            T = int(length[k, 0]) + 1
            path = out / "videos" / f"{name}.{config.video_format}"
            videos[name] = str(save_video(clip[k, :T], path, fps=20, scale=3))
    report = {
        "config": config,
        "overall_success_rate": float(success.mean()),
        "per_task": per_task,
        "videos": videos,
    }
    write_json(out / "expert_success.json", report)
    return report


def main(argv: Sequence[str] | None = None) -> int:
    argv = list(argv or [])
    if "--expert-only" in argv:
        argv.remove("--expert-only")
        return _expert_main(argv)
    from vlasteer.ledger import final_flags
    from vlasteer.ledger import resolve_ledger
    from vlasteer.phases.pipeline import run_pipeline
    from vlasteer.phases.pipeline import start_final
    from vlasteer.phases.rundir import open_run
    from vlasteer.phases.rundir import stage_config

    command = ["vlasteer", "demo", *argv]
    flags = final_flags(argv)
    ledger = resolve_ledger(flags.ledger) if flags.final else None
    argv = flags.argv
    quick = "--quick" in argv  # `--quick` is `--preset quick`, as the README has always said
    argv = [a for a in argv if a != "--quick"]
    preset = "quick" if quick else "demo"
    if not names_a_preset(argv):
        argv = ["--preset", preset, *argv]
    cfg = stage_config(argv, "vlasteer demo", __doc__.split("\n\n")[0], require_run=False, final=flags.final)
    run = open_run(cfg, final=flags.final)
    if ledger is not None:
        start_final(run, argv, command, preset)
    expert = run.path("expert", "expert_success.json")
    if not expert.is_file():
        report = run_expert_demo(
            DemoConfig(
                out=run.path("expert"), episodes=2, condition=cfg.exp.condition, videos=False, seed=cfg.seed
            )
        )
        print(
            f"[0/9] scripted expert sanity check: success {report['overall_success_rate']:.2f} over every task"
        )
    run_pipeline(run, ledger, command)
    html = run.path("report", "report.html")
    if html.is_file():
        print(f"\nvlasteer demo: the report is {html} (markdown: {run.path('report', 'report.md')})")
    else:
        print(f"\nvlasteer demo: the experiments are in {run.path('metrics')} (no HTML report was written)")
    return 0


def _expert_main(argv: Sequence[str]) -> int:
    config = parse(DemoConfig, argv, prog="vlasteer demo --expert-only", description=__doc__.split("\n\n")[0])
    report = run_expert_demo(config)
    print(f"\nScripted expert (noise {config.noise}) on the tabletop, condition {config.condition!r}:")
    print(f"{'task':<20} {'split':<8} {'success':>14} {'steps':>7}")
    for name, r in report["per_task"].items():
        print(
            f"{name:<20} {r['split']:<8} {r['success_rate']:>8.2f} ± {r['stderr']:.2f} "
            f"{r['mean_steps']:>7.0f}"
        )
    print(
        f"overall {report['overall_success_rate']:.3f}; results in {Path(config.out) / 'expert_success.json'}"
    )
    return 0
