"""The run snapshot ``RUN/config.json``: a ``PipelineConfig`` written by ``config.to_jsonable``, read back here.

``from_dict`` rebuilds any (nested) frozen config dataclass from its JSON form. A key the schema does not
know is an error that names it, with a "did you mean" (a misspelt field in a hand-edited snapshot would
otherwise be dropped and the run would go on with the default). A key missing from the snapshot takes the
field's default, so snapshots written before a field existed still load.

One older layout is read: before ``EvaluateConfig`` grouped its experiment options, they were flat
(``evaluate.ablation_rollouts``, ``evaluate.latency``, ...); ``upgrade`` moves them into
``evaluate.ablation`` / ``evaluate.scaling`` / ``evaluate.latency`` before the snapshot is rebuilt.
"""

from __future__ import annotations

import dataclasses
import json
import types
import typing
from pathlib import Path
from typing import Any

from vlasteer.errors import ConfigError
from vlasteer.errors import UnknownNameError
from vlasteer.errors import check_name
from vlasteer.phases.schema import PipelineConfig

# (flat key before the nesting, group, field in the group); the group's on/off flag had the group's name
_FLAT_EVALUATE = {
    "ablation": ("ablation", "enabled"),
    "ablation_rollouts": ("ablation", "rollouts"),
    "ablation_tasks": ("ablation", "tasks"),
    "ablation_distilled": ("ablation", "distilled"),
    "scaling_sizes": ("scaling", "sizes"),
    "scaling_visual": ("scaling", "visual"),
    "scaling_semantic": ("scaling", "semantic"),
    "scaling_rollouts": ("scaling", "rollouts"),
    "latency": ("latency", "enabled"),
    "latency_episodes": ("latency", "episodes"),
    "latency_perturbation": ("latency", "perturbation"),
    "latency_regimes": ("latency", "regimes"),
    "latency_max_steps": ("latency", "max_steps"),
}


def from_dict(cls: type, data: dict[str, Any], where: str = "") -> Any:
    """Rebuild a (nested) frozen config dataclass from its JSON form (``config.to_jsonable``).

    ``where`` is the dotted path of ``data`` in the whole config, for error messages.
    """
    if not isinstance(data, dict):
        raise ConfigError(f"{where or cls.__name__} must be a JSON object of fields, got {data!r}")
    hints = typing.get_type_hints(cls)
    names = [f.name for f in dataclasses.fields(cls)]
    kwargs = {}
    for key, value in data.items():
        path = f"{where}.{key}" if where else key
        if key not in names:
            try:
                check_name(f"field of {where or cls.__name__}", key, names)
            except UnknownNameError as err:
                raise UnknownNameError(f"config key {path!r}: {err}") from None
        kwargs[key] = _convert(hints[key], value, path)
    return cls(**kwargs)


def _convert(hint: Any, value: Any, path: str) -> Any:
    if value is None:
        return None
    origin = typing.get_origin(hint)
    args = typing.get_args(hint)
    if origin in (typing.Union, types.UnionType):
        for arg in args:
            if arg is type(None):
                continue
            try:
                return _convert(arg, value, path)
            except (TypeError, ValueError):
                continue
        return value
    if dataclasses.is_dataclass(hint) and isinstance(value, dict):
        return from_dict(hint, value, path)
    if hint is Path:
        return Path(value)
    if origin is tuple:
        inner = args[0] if args else Any
        if len(args) == 2 and args[1] is Ellipsis:
            return tuple(_convert(inner, v, path) for v in value)
        return tuple(_convert(a, v, path) for a, v in zip(args, value, strict=False))
    if hint is float and isinstance(value, (int, float, str)):
        return float(value)
    return value


def upgrade(data: dict[str, Any]) -> dict[str, Any]:
    """A snapshot in the current layout: the flat E3/E5/E6 keys of older snapshots moved into their groups."""
    evaluate = data.get("evaluate")
    if not isinstance(evaluate, dict) or not any(
        k in _FLAT_EVALUATE and not isinstance(v, dict) for k, v in evaluate.items()
    ):
        return data
    nested: dict[str, Any] = {}
    groups: dict[str, dict[str, Any]] = {}
    for key, value in evaluate.items():
        if key in _FLAT_EVALUATE and not isinstance(value, dict):
            group, name = _FLAT_EVALUATE[key]
            groups.setdefault(group, {})[name] = value
        else:
            nested[key] = value
    for group, fields in groups.items():
        nested[group] = {**(nested.get(group) or {}), **fields}
    return {**data, "evaluate": nested}


def load_snapshot(path: str | Path) -> PipelineConfig:
    """The ``PipelineConfig`` stored in RUN/config.json."""
    try:
        data = json.loads(Path(path).read_text())
    except (OSError, json.JSONDecodeError) as err:
        raise ConfigError(
            f"cannot read the run's config snapshot {path} ({err}); delete it to start afresh"
        ) from err
    try:
        return from_dict(PipelineConfig, upgrade(data))
    except UnknownNameError as err:
        raise UnknownNameError(
            f"the run's config snapshot {path}: {err} Fix or remove that key (flags override single fields)."
        ) from None
