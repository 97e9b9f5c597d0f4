"""BDDL rewriting: Compose goals and Visual-Scene distractors, written to a work folder.

The package's BDDL files are read, never edited: a rewritten problem is written under
``<work_dir>/bddl/`` (atomically, named after its content, so concurrent workers and reruns agree)
and LIBERO is pointed at that copy. Only whole top-level blocks are replaced or extended, found by
matching parentheses rather than by regular expressions over the whole file, so object names and
region ranges elsewhere in the file are never touched.

Rewrites used by LIBERO-OOD:
- ``rewrite_task``: a new ``(:language ...)``, ``(:goal ...)`` and ``(:obj_of_interest ...)``
  (Compose tasks 10-22; the scene and its objects stay as they are);
- ``add_distractors``: new objects with their own init regions on the scene's table
  (Visual-Scene). New objects change the simulator state vector, so their fixed initial states
  are derived in ``initial_states.py``.
"""

from __future__ import annotations

import hashlib
import os
import re
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

from vlasteer.errors import VlasteerError

_INSTANCE = re.compile(r"^[a-z][a-z0-9_]*_\d+$")
_TABLE_FIXTURE = re.compile(r"\b(\w+_table)\s+-\s+\w+")


class BDDLError(VlasteerError):
    """A BDDL file that cannot be rewritten as asked."""


@dataclass(frozen=True)
class Distractor:
    """One novel object added to a scene, placed on the scene's table."""

    name: str
    """BDDL instance name, ``<category>_<n>`` (e.g. ``bbq_sauce_1``); must be new to the scene."""
    category: str
    """LIBERO object category (e.g. ``bbq_sauce``, ``white_bowl``)."""
    ranges: tuple[float, float, float, float] = (-0.25, -0.3, 0.2, 0.3)
    """(x_min, y_min, x_max, y_max) in the table's frame where it may be placed."""

    def __post_init__(self) -> None:
        if not _INSTANCE.match(self.name):
            raise BDDLError(
                f"distractor name {self.name!r} must look like <category>_<n>, e.g. 'bbq_sauce_1'"
            )
        x0, y0, x1, y1 = self.ranges
        if not (x0 < x1 and y0 < y1):
            raise BDDLError(
                f"distractor {self.name}: ranges must be (x_min, y_min, x_max, y_max), got {self.ranges}"
            )


def block_span(text: str, head: str) -> tuple[int, int]:
    """(start, end) of the top-level block ``(<head> ...)``, end exclusive, by matching parentheses."""
    match = re.search(r"\(\s*" + re.escape(head) + r"\b", text)
    if match is None:
        raise BDDLError(f"the BDDL problem has no ({head} ...) block")
    depth = 0
    for i in range(match.start(), len(text)):
        if text[i] == "(":
            depth += 1
        elif text[i] == ")":
            depth -= 1
            if depth == 0:
                return match.start(), i + 1
    raise BDDLError(f"the ({head} ...) block is not closed: unbalanced parentheses")


def block_body(text: str, head: str) -> str:
    """The inside of ``(<head> ...)`` without the head and the outer parentheses."""
    start, end = block_span(text, head)
    inner = text[start + 1 : end - 1]
    return inner[inner.index(head) + len(head) :]


def _replace_block(text: str, head: str, block: str) -> str:
    start, end = block_span(text, head)
    return text[:start] + block + text[end:]


def _check_balanced(expr: str, what: str) -> None:
    depth = 0
    for ch in expr:
        depth += {"(": 1, ")": -1}.get(ch, 0)
        if depth < 0:
            break
    if depth != 0:
        raise BDDLError(f"{what} has unbalanced parentheses: {expr!r}")


def declared_names(text: str) -> set[str]:
    """Instance names declared under ``(:objects ...)`` and ``(:fixtures ...)``."""
    names: set[str] = set()
    for head in (":objects", ":fixtures"):
        for line in block_body(text, head).splitlines():
            if " - " in line:
                names.update(line.split(" - ")[0].split())
    return names


def language(text: str) -> str:
    """The instruction in ``(:language ...)``."""
    return " ".join(block_body(text, ":language").split())


def table_fixture(text: str) -> str:
    """The scene's table fixture (``living_room_table``, ``kitchen_table``, ``study_table``, ...)."""
    match = _TABLE_FIXTURE.search(block_body(text, ":fixtures"))
    if match is None:
        raise BDDLError("the BDDL problem has no *_table fixture to place distractors on")
    return match.group(1)


def rewrite_task(
    text: str, instruction: str, goal: str | None = None, objects_of_interest: Sequence[str] = ()
) -> str:
    """The problem with a new language instruction and, if given, a new goal and objects of interest."""
    if not instruction.strip() or any(c in instruction for c in "()\n"):
        raise BDDLError(f"instruction must be one non-empty line without parentheses, got {instruction!r}")
    text = _replace_block(text, ":language", f"(:language {instruction.strip()})")
    if goal is not None:
        _check_balanced(goal, "goal")
        text = _replace_block(text, ":goal", f"(:goal\n    {goal.strip()}\n  )")
    if objects_of_interest:
        unknown = sorted(set(objects_of_interest) - declared_names(text))
        if unknown:
            raise BDDLError(
                f"objects of interest {unknown} are not declared in the scene; declared: {sorted(declared_names(text))}"
            )
        body = "\n".join(f"    {name}" for name in objects_of_interest)
        text = _replace_block(text, ":obj_of_interest", f"(:obj_of_interest\n{body}\n  )")
    return text


def add_distractors(text: str, distractors: Sequence[Distractor]) -> str:
    """The problem with each distractor declared, given an init region on the table, and placed there."""
    if not distractors:
        return text
    table = table_fixture(text)
    declared = declared_names(text)
    clash = [d.name for d in distractors if d.name in declared]
    if clash:
        raise BDDLError(f"distractors {clash} already exist in this scene; give them other instance names")
    regions, objects, inits = [], [], []
    for d in distractors:
        x0, y0, x1, y1 = d.ranges
        regions.append(
            f"      ({d.name}_init_region\n"
            f"          (:target {table})\n"
            f"          (:ranges (\n              ({x0} {y0} {x1} {y1})\n            )\n          )\n"
            f"          (:yaw_rotation (\n              (0.0 0.0)\n            )\n          )\n      )\n"
        )
        objects.append(f"    {d.name} - {d.category}\n")
        inits.append(f"    (On {d.name} {table}_{d.name}_init_region)\n")
    for head, extra in ((":regions", regions), (":objects", objects), (":init", inits)):
        _, end = block_span(text, head)
        # insert just before the block's closing parenthesis
        text = text[: end - 1].rstrip() + "\n" + "".join(extra) + "  " + text[end - 1 :]
    return text


def write_bddl(text: str, folder: str | Path, stem: str) -> Path:
    """Write ``text`` to ``<folder>/<stem>-<hash>.bddl`` once (atomic), and return the path.

    The content hash in the name means a changed rewrite never reuses a stale file, and two
    processes writing the same rewrite write the same bytes.
    """
    digest = hashlib.sha256(text.encode()).hexdigest()[:12]
    folder = Path(folder)
    path = folder / f"{stem}-{digest}.bddl"
    if path.is_file():
        return path
    folder.mkdir(parents=True, exist_ok=True)
    tmp = path.with_suffix(f".tmp{os.getpid()}")
    tmp.write_text(text)
    tmp.replace(path)
    return path
