"""User-facing errors: the CLI prints their message, without a traceback, and exits with status 2."""

from __future__ import annotations

import difflib
from collections.abc import Iterable


class VlasteerError(Exception):
    """Bad input or an unusable setup; the message names the problem and the fix."""


class ConfigError(VlasteerError, ValueError):
    """A configuration value that cannot work."""


class UnknownNameError(VlasteerError, KeyError):
    """A task, condition, preset or perturbation name that does not exist."""

    def __str__(self) -> str:  # KeyError would quote the message
        return str(self.args[0])


def check_name(kind: str, name: str, valid: Iterable[str]) -> str:
    """Return ``name`` if it is one of ``valid``; otherwise raise, listing them with a "did you mean"."""
    valid = list(valid)
    if name in valid:
        return name
    close = difflib.get_close_matches(name, valid, n=1, cutoff=0.5)
    hint = f" Did you mean {close[0]!r}?" if close else ""
    raise UnknownNameError(f"unknown {kind} {name!r}.{hint} Valid {kind}s: {', '.join(sorted(valid))}.")
