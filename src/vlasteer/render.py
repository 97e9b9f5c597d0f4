"""``vlasteer render [--env tabletop|libero] ...``: a contact sheet of every task in every condition.

Dispatches on ``--env`` to the backend's own sheet writer, so each backend keeps its own options
(``vlasteer render --env libero --help``).
"""

from __future__ import annotations

import importlib
from collections.abc import Sequence

from vlasteer.errors import check_name

SHEETS = {
    "tabletop": "vlasteer.envs.tabletop.render_sheet",
    "libero": "vlasteer.envs.libero.render_sheet",
}


def split_env_flag(argv: Sequence[str]) -> tuple[str, list[str]]:
    """Take ``--env NAME`` / ``--env=NAME`` out of ``argv``; the default is the built-in tabletop."""
    rest, env = [], "tabletop"
    args = iter(argv)
    for arg in args:
        if arg == "--env":
            env = next(args, "")
        elif arg.startswith("--env="):
            env = arg.split("=", 1)[1]
        else:
            rest.append(arg)
    return check_name("environment", env, SHEETS), rest


def main(argv: Sequence[str] | None = None) -> int:
    env, rest = split_env_flag(list(argv or []))
    return int(importlib.import_module(SHEETS[env]).main(rest) or 0)
