"""The one console entry point: ``vlasteer <command> [options]``.

Each command is a ``main(argv)`` in the module that owns it; this file only dispatches, so that
``vlasteer --help`` stays fast (no torch import) and every command can also be run as a function.
"""

from __future__ import annotations

import importlib
import sys
from collections.abc import Sequence

from vlasteer.errors import VlasteerError
from vlasteer.errors import check_name

# command -> (module with main(argv), one-line summary)
COMMANDS: dict[str, tuple[str, str]] = {
    "demo": ("vlasteer.demo", "run the method end to end on the built-in tabletop and write a report"),
    "render": ("vlasteer.render", "write a picture of every task and condition (--env tabletop|libero)"),
    "serve-vla": (
        "vlasteer.deploy.serve_vla",
        "serve the built-in VLA (or any VLA) over the openpi websocket protocol",
    ),
    "train-vla": ("vlasteer.vlas.builtin.train", "behaviour-clone the built-in VLA on scripted-expert demos"),
    "probe-vla": (
        "vlasteer.vlas.builtin.probe",
        "measure the built-in VLA per task under prompts and scenes",
    ),
    "sft": (
        "vlasteer.phases.sft",
        "narrated fine-tuning of the LFP on D_nar, then on-policy narration rounds",
    ),
    "proxy": (
        "vlasteer.deploy.proxy",
        "steering proxy between an openpi robot client and an openpi policy server",
    ),
    "narrate": ("vlasteer.phases.narrate", "D_exp base-VLA rollouts, narrated into D_nar"),
    "search": ("vlasteer.phases.search", "interactive language search per (task, context): Δ̂ and ℓ*"),
    "rft": ("vlasteer.phases.rft", "rejection fine-tuning of the LFP on successful rollouts of ℓ*"),
    "fit-head": ("vlasteer.phases.fit_head", "fit the improvement head ψ on D_Δ"),
    "calibrate": ("vlasteer.phases.calibrate", "conformal steering threshold on held-out perturbations"),
    "evaluate": (
        "vlasteer.phases.evaluate",
        "every method on identical seeds; experiments E1, E2, E4, E7, E8",
    ),
    "pipeline": ("vlasteer.phases.pipeline", "run every stage in order, resumably"),
    "export-lerobot": (
        "vlasteer.rollouts.lerobot_export",
        "export successful stored episodes as a LeRobot v2.1 dataset",
    ),
    "report": ("vlasteer.report", "rebuild a run's report and claim verdicts from stored results"),
}


def _usage() -> str:
    width = max(map(len, COMMANDS))
    lines = [
        "usage: vlasteer <command> [options]   (vlasteer <command> --help for its options)",
        "",
        "commands:",
    ]
    lines += [f"  {name:<{width}}  {summary}" for name, (_, summary) in COMMANDS.items()]
    return "\n".join(lines)


def main(argv: Sequence[str] | None = None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    if not argv or argv[0] in ("-h", "--help", "help"):
        print(_usage())
        return 0
    if argv[0] == "--version":
        from vlasteer import __version__

        print(__version__)
        return 0
    try:
        name = check_name("command", argv[0], COMMANDS)
        module = importlib.import_module(COMMANDS[name][0])
        return int(module.main(argv[1:]) or 0)
    except VlasteerError as err:
        print(f"vlasteer: error: {err}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print(
            "vlasteer: interrupted; finished work is kept, run the same command again to resume.",
            file=sys.stderr,
        )
        return 130


if __name__ == "__main__":
    sys.exit(main())
