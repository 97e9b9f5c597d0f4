"""LIBERO-OOD's task list: the ten LIBERO-10 tasks with SOOD 1-4, and the Compose tasks 10-22.

Everything here is data from ``data/libero_ood.json`` (transcribed from the paper's appendix
tables), so this module imports neither MuJoCo nor LIBERO.

Task names follow the paper's numbering: ``task0`` ... ``task9`` are LIBERO-10 in the package's
``libero_10`` order (which is the paper's), ``compose10`` ... ``compose22`` are the novel
compositions. A Compose task lives in the scene of its ``base_task``: same BDDL objects, same fixed
initial states, only the ``(:goal ...)``, ``(:language ...)`` and ``(:obj_of_interest ...)`` blocks
are rewritten (see ``bddl.py``). All 13 Compose tasks are expressible with LIBERO's existing
predicates (``In``, ``On``, ``Close``) and regions, so none is left out.

Semantic perturbations: ``nominal`` and ``sood1`` ... ``sood4`` for the ten LIBERO-10 tasks; the
paper defines none for Compose tasks, which take ``nominal`` only.
"""

from __future__ import annotations

import functools
import json
from dataclasses import dataclass
from dataclasses import field
from importlib import resources

from vlasteer.errors import UnknownNameError
from vlasteer.errors import check_name

PERTURBATIONS = ("nominal", "sood1", "sood2", "sood3", "sood4")
"""Semantic perturbation ids of a LIBERO-10 task, in the paper's order."""

SUITE = "libero_10"
"""The package's benchmark suite the base tasks, BDDL files and initial states come from."""


@dataclass(frozen=True)
class LiberoTask:
    """One LIBERO-OOD task: where it lives in the package and what the VLA is told."""

    name: str
    """``task0``-``task9`` (LIBERO-10) or ``compose10``-``compose22``."""
    index: int
    """The paper's task number (0-22)."""
    base_task: int
    """Index of the LIBERO-10 task whose scene, BDDL objects and initial states this task uses."""
    libero_name: str
    """The base task's file stem in the package's ``libero_10`` suite."""
    instructions: dict[str, str] = field(default_factory=dict)
    """Perturbation id -> instruction; always has ``nominal``."""
    goal: str | None = None
    """BDDL goal expression replacing the base task's; None keeps it (LIBERO-10 tasks)."""
    objects_of_interest: tuple[str, ...] = ()
    """BDDL instance names the rewritten goal is about (Compose tasks only)."""

    @property
    def is_compose(self) -> bool:
        return self.goal is not None

    @property
    def nominal(self) -> str:
        return self.instructions["nominal"]

    def instruction(self, perturbation: str = "nominal") -> str:
        """The instruction under a semantic perturbation (``nominal``, ``sood1`` ... ``sood4``)."""
        if perturbation not in self.instructions:
            if self.is_compose and perturbation in PERTURBATIONS:
                raise UnknownNameError(
                    f"task {self.name!r} is a Compose task and has only the nominal instruction; "
                    f"the paper defines SOOD 1-4 for task0-task9 only. Use perturbation='nominal'."
                )
            check_name(f"perturbation of {self.name}", perturbation, self.instructions)
        return self.instructions[perturbation]


@functools.cache
def _load() -> dict[str, LiberoTask]:
    text = resources.files("vlasteer.envs.libero").joinpath("data/libero_ood.json").read_text()
    data = json.loads(text)
    tasks: dict[str, LiberoTask] = {}
    base_names: dict[int, str] = {}
    for row in data["libero10"]:
        index = int(row["index"])
        base_names[index] = row["libero_name"]
        tasks[f"task{index}"] = LiberoTask(
            name=f"task{index}",
            index=index,
            base_task=index,
            libero_name=row["libero_name"],
            instructions={p: row[p] for p in PERTURBATIONS},
        )
    for row in data["compose"]:
        index = int(row["index"])
        base = int(row["base_task"])
        tasks[f"compose{index}"] = LiberoTask(
            name=f"compose{index}",
            index=index,
            base_task=base,
            libero_name=base_names[base],
            instructions={"nominal": row["instruction"]},
            goal=row["goal"],
            objects_of_interest=tuple(row["objects_of_interest"]),
        )
    return tasks


def all_tasks() -> dict[str, LiberoTask]:
    """Every task by name: ``task0``-``task9`` then ``compose10``-``compose22``."""
    return dict(_load())


def libero10_tasks() -> list[str]:
    """The ten LIBERO-10 task names, in the paper's order."""
    return [name for name, task in _load().items() if not task.is_compose]


def compose_tasks() -> list[str]:
    """The thirteen Compose task names (10-22)."""
    return [name for name, task in _load().items() if task.is_compose]


def get_task(name: str) -> LiberoTask:
    """A task by name, with a "did you mean" for typos."""
    tasks = _load()
    return tasks[check_name("LIBERO task", name, tasks)]
