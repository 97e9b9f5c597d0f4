"""Turn an instruction into goals for the scripted expert (the expert only, never a learned model).

The expert has to follow any task or subtask instruction the benchmark produces. A task's nominal
instruction or paraphrase maps to that task's goals; anything else is read with the small grammar
the subtask instructions are generated from: clauses such as "pick up the X", "put the X in/on
(top of) the Y", "put the X to the right of the Y", "close the X (door)" / "close it", joined by
"and", "then" or commas, with the verb carried over into elliptical clauses ("... and the red cube
in the orange basket").
"""

from __future__ import annotations

import functools
import re

from vlasteer.envs.tabletop import world as w
from vlasteer.envs.tabletop.tasks import TASKS
from vlasteer.errors import VlasteerError

_SPLIT = re.compile(r",? and then |,? then |,? and |, ")
_PICK = re.compile(r"^(?:pick up|pick|grab|lift) (?:up )?the (?P<obj>.+?)$")
_RIGHT = re.compile(r"^(?:(?P<verb>put|place|move|set) )?the (?P<obj>.+?) to the right of the (?P<ref>.+?)$")
_PLACE = re.compile(
    r"^(?:(?P<verb>put|place|move|set|drop) )?the (?P<obj>.+?) (?:in|into|inside|on top of|onto|on) the (?P<ref>.+?)$"
)
_FIXTURE = re.compile(r"^(?P<verb>close|shut|open) (?:the (?P<obj>.+?)|it)$")

Goals = list[tuple[int, int, int]]


class InstructionError(VlasteerError):
    """The scripted expert cannot read this instruction."""


def _resolve(name: str, names: list[str]) -> int:
    name = name.strip()
    for candidate in (name, name.removesuffix(" door")):
        if candidate in names:
            return names.index(candidate)
    raise InstructionError(f"no object called {name!r} in this scene; objects: {', '.join(names)}")


def parse(instruction: str, names: list[str]) -> Goals:
    """Goals (kind, obj slot, ref slot) for ``instruction`` in a scene whose slots are called ``names``."""
    return list(_parse(instruction, tuple(names)))


@functools.lru_cache(maxsize=4096)
def _parse(instruction: str, names: tuple[str, ...]) -> tuple[tuple[int, int, int], ...]:
    names = list(names)
    text = " ".join(instruction.lower().strip().rstrip(".").split())
    for task in TASKS.values():
        if text in (task.instruction, *task.paraphrases.values()) and all(
            o.name in names for o in task.scene.objects
        ):
            return tuple((g.kind, names.index(g.obj), names.index(g.ref) if g.ref else 0) for g in task.goals)
    goals: Goals = []
    last_fixture: int | None = None
    for clause in (c.strip() for c in _SPLIT.split(text) if c.strip()):
        if m := _PICK.match(clause):
            goals.append((w.GOAL_PICK, _resolve(m["obj"], names), 0))
        elif m := _RIGHT.match(clause):
            goals.append((w.GOAL_RIGHT_OF, _resolve(m["obj"], names), _resolve(m["ref"], names)))
        elif m := _PLACE.match(clause):
            ref = _resolve(m["ref"], names)
            goals.append((w.GOAL_PLACE, _resolve(m["obj"], names), ref))
            last_fixture = ref
        elif m := _FIXTURE.match(clause):
            if m["obj"] is None:
                if last_fixture is None:
                    raise InstructionError(f"{instruction!r}: 'it' refers to nothing before it")
                obj = last_fixture
            else:
                obj = _resolve(m["obj"], names)
            goals.append((w.GOAL_OPEN if m["verb"] == "open" else w.GOAL_CLOSE, obj, 0))
        else:
            raise InstructionError(
                f"the scripted expert cannot read {clause!r} in {instruction!r}; use clauses like "
                "'pick up the X', 'put the X in the Y', 'put the X to the right of the Y', 'close the X'"
            )
    if not goals:
        raise InstructionError(f"empty instruction {instruction!r}")
    if len(goals) > w.MAX_GOALS:
        raise InstructionError(
            f"{instruction!r} has {len(goals)} steps; the expert follows at most {w.MAX_GOALS}"
        )
    return goals
