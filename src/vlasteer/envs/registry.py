"""The benchmark seam of the pipeline: which tasks, conditions and perturbations exist, and how to build the env.

One frozen ``Benchmark`` record per environment the pipeline can run on:

- ``tabletop``: the built-in 2-D tabletop (``vlasteer.envs.tabletop``), what every tabletop preset uses;
- ``libero``: LIBERO-10 and LIBERO-OOD on the real MuJoCo simulator (``vlasteer.envs.libero``), for
  ``--config libero-ood`` with pi0.5 behind an openpi server.

``PipelineConfig`` checks its names against ``get_benchmark(config.env)``, and the stages take the task
instruction and the env factory from it. Names and instructions are data, so building a record imports
neither MuJoCo nor LIBERO; the env factory imports the simulator only when an env is built.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from functools import partial
from typing import Any

from vlasteer.environment import VecEnv
from vlasteer.errors import check_name


@dataclass(frozen=True)
class LiberoEnvOptions:
    """The LIBERO environment of a run (``LiberoEnvConfig`` without the batch size, which ``batch_size`` sets)."""

    max_steps: int = 520
    """Control steps after the wait steps before an episode is cut off (openpi: 520 for libero_10)."""
    wait_steps: int = 10
    """Steps of the no-motion action while objects settle at the start of each episode (openpi: 10)."""
    image_size: int = 256
    """Side of both camera renders; pi0.5-LIBERO's training data was rendered at 256."""
    env_seed: int = 7
    """Seeds LIBERO's reset-time sampling, mixed with each episode's seed; openpi uses 7."""
    work_dir: str = ""
    """Folder for rewritten BDDL files and derived initial states; empty = ``$VLASTEER_LIBERO_DIR`` or the cache."""
    gl_backend: str = ""
    """Headless GL: ``egl`` or ``osmesa``; empty = ``$MUJOCO_GL`` or ``egl``."""

    def env_config(self, num_envs: int) -> Any:
        """The ``LiberoEnvConfig`` of B = ``num_envs`` slots (validates every field)."""
        from vlasteer.envs.libero.env import LiberoEnvConfig

        return LiberoEnvConfig(
            num_envs=num_envs,
            image_size=self.image_size,
            max_steps=self.max_steps,
            wait_steps=self.wait_steps,
            env_seed=self.env_seed,
            work_dir=self.work_dir,
            gl_backend=self.gl_backend,
        )


def tabletop_env(batch_size: int) -> VecEnv:
    from vlasteer.envs.tabletop import TabletopConfig
    from vlasteer.envs.tabletop import TabletopEnv

    return TabletopEnv(batch_size, TabletopConfig())


def libero_env(batch_size: int, options: LiberoEnvOptions | None = None) -> VecEnv:
    """B LIBERO simulators; MuJoCo and LIBERO are imported here, not before."""
    from vlasteer.envs.libero import env as libero

    return libero.LiberoVecEnv((options or LiberoEnvOptions()).env_config(batch_size))


def _tabletop_instruction(task: str, perturbation: str) -> str:
    from vlasteer.envs.tabletop.tasks import get_task

    return get_task(task).instruction_for(perturbation)


def _libero_instruction(task: str, perturbation: str) -> str:
    from vlasteer.envs.libero.tasks import get_task

    return get_task(task).instruction(perturbation)


@dataclass(frozen=True)
class Benchmark:
    """What the pipeline needs to know about one environment."""

    name: str
    """``tabletop`` or ``libero`` (``PipelineConfig.env``)."""
    tasks: tuple[str, ...]
    """Every task name (training and Compose)."""
    train_tasks: tuple[str, ...]
    """The tasks D_exp, search, RFT and the head train on by default."""
    compose_tasks: tuple[str, ...]
    """E2's unseen combinations of learned behaviours."""
    conditions: tuple[str, ...]
    """Visual condition names (``EpisodeSpec.condition``)."""
    perturbations: tuple[str, ...]
    """``nominal`` and the SOOD paraphrase ids."""
    lfp_condition: str
    """The LFP's training scene, visually out of distribution for the VLA: the default of D_exp's scene, the
    searched context, E2's scene (``PipelineConfig`` fills them in when left empty)."""
    held_out_conditions: tuple[str, ...]
    """Visual conditions neither π^RFT nor ψ trains in: calibration's default, and E3's visual setting (the first)."""
    openpi_adapter: str
    """The openpi observation adapter for this env's observations (``vla=openpi``)."""
    _instruction: Callable[[str, str], str]
    _env: Callable[..., VecEnv]
    compose_note: str = ""
    """How the Compose tasks were chosen where that goes beyond the paper (E2's report note), or empty."""

    def instruction(self, task: str, perturbation: str = "nominal") -> str:
        """The instruction of ``task`` under a semantic perturbation, with a "did you mean" for typos."""
        return self._instruction(task, perturbation)

    def env_factory(self, batch_size: int, options: Any = None) -> Callable[[], VecEnv]:
        """A picklable zero-argument factory of the vectorised env with B = ``batch_size``."""
        if self.name == "libero":
            return partial(self._env, batch_size, options)
        return partial(self._env, batch_size)

    def make_openpi_adapter(self) -> Any:
        """The observation adapter an openpi client needs for this env's observations."""
        if self.name == "libero":
            from vlasteer.envs.libero.env import openpi_adapter

            return openpi_adapter()  # LIBERO's images are already rotated here
        from vlasteer.vlas.openpi.adapters import get_adapter

        return get_adapter(self.openpi_adapter)


def _tabletop() -> Benchmark:
    from vlasteer.envs.tabletop.conditions import CONDITIONS
    from vlasteer.envs.tabletop.tasks import COMPOSE_TASKS
    from vlasteer.envs.tabletop.tasks import PERTURBATIONS
    from vlasteer.envs.tabletop.tasks import TASKS
    from vlasteer.envs.tabletop.tasks import TRAIN_TASKS

    return Benchmark(
        name="tabletop",
        tasks=tuple(TASKS),
        train_tasks=tuple(TRAIN_TASKS),
        compose_tasks=tuple(COMPOSE_TASKS),
        conditions=tuple(CONDITIONS),
        perturbations=tuple(PERTURBATIONS),
        lfp_condition="viewpoint",
        held_out_conditions=("viewpoint_distractors", "distractors", "lighting"),
        openpi_adapter="tabletop",
        _instruction=_tabletop_instruction,
        _env=tabletop_env,
        compose_note=(
            "Beyond the paper: mug_plate_reverse joined the Compose tasks on 2026-12-18, the one candidate where "
            "oracle subtasks beat the instruction by >= 10 pp with the interval above 0 on the development "
            "block (bench/compose_headroom.py); the rule looks at the VLA and the oracle only. "
            "docs/tabletop.md, 'Choosing the Compose tasks'."
        ),
    )


def _libero() -> Benchmark:
    from vlasteer.envs.libero.conditions import CONDITIONS
    from vlasteer.envs.libero.tasks import PERTURBATIONS
    from vlasteer.envs.libero.tasks import all_tasks
    from vlasteer.envs.libero.tasks import compose_tasks
    from vlasteer.envs.libero.tasks import libero10_tasks

    return Benchmark(
        name="libero",
        tasks=tuple(all_tasks()),
        train_tasks=tuple(libero10_tasks()),
        compose_tasks=tuple(compose_tasks()),
        conditions=tuple(CONDITIONS),
        perturbations=tuple(PERTURBATIONS),
        lfp_condition="visual_viewpoint",
        held_out_conditions=("visual_scene", "visual_scene_viewpoint"),
        openpi_adapter="libero",
        _instruction=_libero_instruction,
        _env=libero_env,
    )


_BUILDERS: dict[str, Callable[[], Benchmark]] = {"tabletop": _tabletop, "libero": _libero}
_BENCHMARKS: dict[str, Benchmark] = {}


def get_benchmark(name: str) -> Benchmark:
    """The benchmark record of ``name`` (``tabletop`` or ``libero``), with a "did you mean" for typos."""
    name = check_name("benchmark (env)", name, _BUILDERS)
    if name not in _BENCHMARKS:
        _BENCHMARKS[name] = _BUILDERS[name]()
    return _BENCHMARKS[name]


BENCHMARKS = tuple(_BUILDERS)
"""Environment names ``PipelineConfig.env`` accepts."""
