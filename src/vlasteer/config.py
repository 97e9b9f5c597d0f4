"""Configs are frozen dataclasses; the CLI is generated from them by tyro.

Every stage defines a dataclass whose fields carry a default and a one-line docstring, and a dict
of named presets. ``parse`` reads ``--preset NAME`` first (with a "did you mean" for typos), then
lets tyro override any field from the command line. ``--config NAME`` is an alias of ``--preset NAME``
in every command (docs/libero.md uses it).
"""

from __future__ import annotations

import dataclasses
import json
import math
from collections.abc import Mapping
from collections.abc import Sequence
from pathlib import Path
from typing import Any
from typing import TypeVar

import numpy as np

from vlasteer.errors import check_name

T = TypeVar("T")


def get_preset(presets: Mapping[str, T], name: str, kind: str = "preset") -> T:
    return presets[check_name(kind, name, presets)]


PRESET_FLAGS = ("--preset", "--config")
"""The flag that names a preset, and its alias."""


def names_a_preset(argv: Sequence[str]) -> bool:
    """Whether ``argv`` names a preset (``--preset NAME``, ``--preset=NAME`` or the ``--config`` alias)."""
    return any(a in PRESET_FLAGS or a.startswith(tuple(f + "=" for f in PRESET_FLAGS)) for a in argv)


def _take_preset(argv: list[str]) -> str | None:
    """Remove the last preset flag (and its value) from ``argv``; return the name it gave."""
    name = None
    out: list[str] = []
    i = 0
    while i < len(argv):
        arg = argv[i]
        if arg in PRESET_FLAGS and i + 1 < len(argv):
            name = argv[i + 1]
            i += 2
            continue
        flag, eq, value = arg.partition("=")
        if eq and flag in PRESET_FLAGS:
            name = value
        else:
            out.append(arg)
        i += 1
    argv[:] = out
    return name


def parse(
    config_type: type[T],
    argv: Sequence[str] | None,
    *,
    prog: str,
    description: str,
    presets: Mapping[str, T] | None = None,
    default_preset: str | None = None,
) -> T:
    """Parse ``argv`` into ``config_type``, starting from ``--preset`` if the stage has presets."""
    import tyro

    argv = list(argv or [])
    default: T | None = None
    if presets:
        name = _take_preset(argv) or default_preset or next(iter(presets))
        default = get_preset(presets, name)
        description += (
            f"\n\nPresets (--preset NAME, alias --config NAME; now {name!r}): {', '.join(presets)}."
        )
    return tyro.cli(config_type, args=argv, prog=prog, description=description, default=default)


def to_jsonable(obj: Any) -> Any:
    """Dataclasses, numpy scalars/arrays, paths and non-finite floats as plain JSON values."""
    if dataclasses.is_dataclass(obj) and not isinstance(obj, type):
        return {f.name: to_jsonable(getattr(obj, f.name)) for f in dataclasses.fields(obj)}
    if isinstance(obj, Mapping):
        return {str(k): to_jsonable(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [to_jsonable(v) for v in obj]
    if isinstance(obj, np.ndarray):
        return to_jsonable(obj.tolist())
    if isinstance(obj, np.generic):
        return to_jsonable(obj.item())
    if isinstance(obj, float) and not math.isfinite(obj):
        return None if math.isnan(obj) else ("inf" if obj > 0 else "-inf")
    if isinstance(obj, Path):
        return str(obj)
    return obj


def write_json(path: str | Path, obj: Any) -> Path:
    """Write ``obj`` as indented JSON atomically (a crash never leaves half a file)."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_suffix(path.suffix + ".tmp")
    tmp.write_text(json.dumps(to_jsonable(obj), indent=2) + "\n")
    tmp.replace(path)
    return path
