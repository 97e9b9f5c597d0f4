"""Value checks the run schema's configs share (``phases/schema.py``, ``schema_stages.py``, ``schema_evaluate.py``)."""

from __future__ import annotations

from typing import Any

from vlasteer.envs.registry import get_benchmark
from vlasteer.errors import ConfigError
from vlasteer.errors import UnknownNameError
from vlasteer.errors import check_name


def check_names(kind: str, names: tuple[str, ...], valid: tuple[str, ...], env: str) -> None:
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


def positive(obj: Any, *names: str) -> None:
    for n in names:
        if getattr(obj, n) < 1:
            raise ConfigError(f"{type(obj).__name__}.{n} must be >= 1, got {getattr(obj, n)}")


def unit(name: str, value: float) -> None:
    if not 0 < value < 1:
        raise ConfigError(f"{name} must be in (0, 1), got {value}")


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
        check_names("context condition", (condition,), bench.conditions, env)
        check_names("context perturbation", (perturbation,), bench.perturbations, env)
    return condition, perturbation
