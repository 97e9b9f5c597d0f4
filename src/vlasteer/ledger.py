"""The sealed-run ledger: one JSON line per final run, appended to ``docs/results/sealed_runs.jsonl``.

A final run (``vlasteer demo --final``, ``vlasteer pipeline --final``, or an acceptance bench with
``--seed-block sealed``) rolls out on the sealed seed block, on which nothing may be chosen. Each one
appends a line whatever it found, misses included, so the number of looks at the sealed seeds is on record.
``sealed_runs_in_lineage`` counts the lines whose commit is an ancestor of HEAD (the report states it).

A line (``VERSION`` 1) holds:

    version      this format's version
    kind         "pipeline" (demo and pipeline) or the bench, e.g. "bench/training_condition"
    commit       git rev-parse HEAD of the checkout vlasteer runs from (null when installed)
    dirty        the checkout had changes to tracked or untracked-unignored files, the ledger aside
    command      the command line, shell-quoted
    time_utc     when the line was written, ISO 8601
    preset       the preset the run started from (null for a bench that takes none)
    seed         the run seed
    run          the run directory, absolute (null for a bench without one)
    config_sha256  sha256 of RUN/config.json (null without a run)
    vlasteer     the package version
    results      the headline results: for a pipeline run, every RUN/metrics/*.json evaluate wrote (its
                 tables, without the raw series, with the file's sha256); for a bench, its result table

The ledger path is ``--ledger PATH``; from a git checkout it defaults to the checkout's
``docs/results/sealed_runs.jsonl``. An installed vlasteer has no such file, so a final run needs ``--ledger``.
"""

from __future__ import annotations

import argparse
import datetime
import hashlib
import json
import os
import shlex
import subprocess
import sys
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from vlasteer.config import to_jsonable
from vlasteer.errors import ConfigError

VERSION = 1
LEDGER_IN_REPO = Path("docs") / "results" / "sealed_runs.jsonl"
CHECKOUT = Path(__file__).resolve().parents[2]
"""The repository root when vlasteer runs from a checkout (src/vlasteer/ledger.py -> the root)."""
FINAL_FILE = "final.json"
"""RUN/final.json: written when a final run starts (its preset and first command), read when it is recorded."""


def _git(repo: Path, *args: str) -> subprocess.CompletedProcess[str] | None:
    try:
        return subprocess.run(
            ["git", "-C", str(repo), *args], capture_output=True, text=True, timeout=30, check=False
        )
    except (OSError, subprocess.TimeoutExpired):
        return None


def in_checkout(repo: Path = CHECKOUT) -> bool:
    """``repo`` is the top of a git work tree."""
    out = _git(repo, "rev-parse", "--show-toplevel")
    return out is not None and out.returncode == 0 and Path(out.stdout.strip()).resolve() == repo.resolve()


def default_ledger(repo: Path = CHECKOUT) -> Path | None:
    """The checkout's committed ledger, or None when vlasteer is not running from a git checkout."""
    return repo / LEDGER_IN_REPO if in_checkout(repo) else None


def resolve_ledger(path: str | Path | None, repo: Path = CHECKOUT) -> Path:
    """The ledger a final run appends to: ``path``, else the checkout's; call it before rolling anything out."""
    if path:
        return Path(path)
    found = default_ledger(repo)
    if found is None:
        raise ConfigError(
            f"vlasteer is not running from a git checkout ({repo}), so there is no committed sealed-run ledger "
            "to append to; pass --ledger PATH (e.g. the checkout's docs/results/sealed_runs.jsonl)"
        )
    return found


def git_state(repo: Path = CHECKOUT) -> tuple[str | None, bool | None]:
    """(HEAD commit, dirty) of ``repo``; (None, None) outside a git checkout. The ledger's own edits are not dirt."""
    if not in_checkout(repo):
        return None, None
    head = _git(repo, "rev-parse", "HEAD")
    status = _git(repo, "status", "--porcelain", "--", ".", f":(exclude){LEDGER_IN_REPO.as_posix()}")
    if head is None or head.returncode != 0 or status is None or status.returncode != 0:
        return None, None
    return head.stdout.strip(), bool(status.stdout.strip())


def metrics_results(run: Path) -> dict[str, Any]:
    """What evaluate wrote under RUN/metrics/: each file's tables (no raw series) and its sha256."""
    metrics = Path(run) / "metrics"
    out: dict[str, Any] = {}
    for path in sorted(metrics.glob("*.json")) if metrics.is_dir() else []:
        raw = path.read_bytes()
        try:
            data = json.loads(raw)
        except json.JSONDecodeError as err:
            out[path.stem] = {"sha256": hashlib.sha256(raw).hexdigest(), "unreadable": str(err)}
            continue
        if isinstance(data, dict):
            data = {k: v for k, v in data.items() if k != "series"}
        out[path.stem] = {"sha256": hashlib.sha256(raw).hexdigest(), "content": data}
    return out


def entry(
    *,
    kind: str,
    command: Sequence[str],
    preset: str | None,
    seed: int,
    results: Any,
    run: str | Path | None = None,
    repo: Path = CHECKOUT,
) -> dict[str, Any]:
    """One ledger line as a dict (not written)."""
    from vlasteer import __version__

    commit, dirty = git_state(repo)
    config = Path(run) / "config.json" if run is not None else None
    return {
        "version": VERSION,
        "kind": kind,
        "commit": commit,
        "dirty": dirty,
        "command": shlex.join(list(command)),
        "time_utc": datetime.datetime.now(datetime.UTC).isoformat(timespec="seconds"),
        "preset": preset,
        "seed": seed,
        "run": None if run is None else str(Path(run).resolve()),
        "config_sha256": hashlib.sha256(config.read_bytes()).hexdigest()
        if config is not None and config.is_file()
        else None,
        "vlasteer": __version__,
        "results": to_jsonable(results),
    }


def append(ledger: str | Path, line: dict[str, Any]) -> Path:
    """Append ``line`` as one JSON line and fsync it (a final run's line must survive a crash right after)."""
    ledger = Path(ledger)
    ledger.parent.mkdir(parents=True, exist_ok=True)
    text = json.dumps(to_jsonable(line), sort_keys=False, allow_nan=False) + "\n"
    with ledger.open("a", encoding="utf-8") as f:
        f.write(text)
        f.flush()
        os.fsync(f.fileno())
    return ledger


def read(ledger: str | Path) -> list[dict[str, Any]]:
    """Every line of the ledger (an absent file is an empty ledger); a line that is not JSON is an error."""
    ledger = Path(ledger)
    if not ledger.is_file():
        return []
    lines = []
    for number, text in enumerate(ledger.read_text(encoding="utf-8").splitlines(), start=1):
        if not text.strip():
            continue
        try:
            lines.append(json.loads(text))
        except json.JSONDecodeError as err:
            raise ConfigError(
                f"{ledger}:{number} is not a JSON line ({err}); the ledger is append-only, restore that line "
                "from git (git checkout -- the file) rather than editing it"
            ) from err
    return lines


@dataclass(frozen=True)
class Lineage:
    """How many sealed runs the current commit's lineage has made."""

    runs: int | None
    """Ledger lines whose commit is HEAD or an ancestor of it; None when that cannot be known."""
    note: str
    """One sentence for the report: the count, or why there is none, and what was left out."""


def sealed_runs_in_lineage(ledger: str | Path | None = None, repo: Path = CHECKOUT) -> Lineage:
    """Count the ledger's runs made by HEAD or its ancestors (``git merge-base --is-ancestor``)."""
    if not in_checkout(repo):
        return Lineage(
            None,
            f"not in a git checkout ({repo}): the number of sealed runs of this code's lineage is unknown "
            "(the ledger is the checkout's docs/results/sealed_runs.jsonl)",
        )
    path = Path(ledger) if ledger else repo / LEDGER_IN_REPO
    lines = read(path)
    runs = unknown = uncommitted = 0
    verdict: dict[str, bool | None] = {}
    for line in lines:
        commit = line.get("commit")
        if not commit:
            uncommitted += 1
            continue
        if commit not in verdict:
            out = _git(repo, "merge-base", "--is-ancestor", commit, "HEAD")
            verdict[commit] = None if out is None or out.returncode not in (0, 1) else out.returncode == 0
        if verdict[commit] is None:
            unknown += 1
        elif verdict[commit]:
            runs += 1
    note = f"this commit's lineage has made {runs} sealed run{'s' if runs != 1 else ''} ({path})"
    if unknown:
        note += f"; {unknown} line(s) name commits this checkout does not have"
    if uncommitted:
        note += f"; {uncommitted} line(s) have no commit (made by an installed vlasteer)"
    return Lineage(runs, note)


# -- the --final / --ledger flags of demo and pipeline -------------------------------------------------


@dataclass(frozen=True)
class FinalFlags:
    """``--final`` and ``--ledger PATH`` taken out of a demo/pipeline command line."""

    argv: list[str]
    """The rest, for the pipeline's config parser."""
    final: bool
    ledger: Path | None


def final_flags(argv: Sequence[str]) -> FinalFlags:
    """Split off ``--final`` and ``--ledger``; ``--ledger`` without ``--final``, or a non-sealed block with it, is an error."""
    rest: list[str] = []
    final = False
    ledger: Path | None = None
    args = list(argv)
    i = 0
    while i < len(args):
        arg = args[i]
        if arg == "--final":
            final = True
        elif arg == "--ledger":
            if i + 1 >= len(args):
                raise ConfigError("--ledger needs a PATH (the sealed-run ledger, a .jsonl file)")
            ledger = Path(args[i + 1])
            i += 1
        elif arg.startswith("--ledger="):
            ledger = Path(arg.split("=", 1)[1])
        else:
            rest.append(arg)
        i += 1
    if ledger is not None and not final:
        raise ConfigError("--ledger is where a final run is recorded; it needs --final")
    for i, arg in enumerate(rest):
        block = rest[i + 1] if arg == "--seed-block" and i + 1 < len(rest) else None
        if arg.startswith("--seed-block="):
            block = arg.split("=", 1)[1]
        if final and block is not None and block != "sealed":
            raise ConfigError(
                f"--final runs on the sealed seed block, and --seed-block {block} asks for another; drop one of them"
            )
    return FinalFlags(rest, final, ledger)


def preset_of(argv: Sequence[str], default: str) -> str:
    """The ``--preset``/``--config`` name on a command line, else ``default``."""
    for i, arg in enumerate(argv):
        if arg in ("--preset", "--config") and i + 1 < len(argv):
            return argv[i + 1]
        for flag in ("--preset=", "--config="):
            if arg.startswith(flag):
                return arg[len(flag) :]
    return default


def start_final(run: Path, preset: str, command: Sequence[str]) -> None:
    """Write RUN/final.json when a final run starts (kept on resume): the preset its line will name."""
    from vlasteer.config import write_json

    path = Path(run) / FINAL_FILE
    if not path.is_file():
        write_json(
            path,
            {
                "preset": preset,
                "command": shlex.join(list(command)),
                "started_utc": datetime.datetime.now(datetime.UTC).isoformat(timespec="seconds"),
            },
        )


def record_pipeline_run(
    ledger: str | Path, run: str | Path, *, command: Sequence[str], seed: int, repo: Path = CHECKOUT
) -> dict[str, Any] | None:
    """Append the final pipeline run ``run``'s line, once its evaluate stage has finished.

    Returns the line, or None when evaluate has not finished (nothing sealed was measured yet) or this
    run's results are on the ledger already (a resumed run that found nothing left to do).
    """
    run = Path(run)
    stages = run / "stages.json"
    if not stages.is_file() or "evaluate" not in json.loads(stages.read_text()):
        return None
    results = metrics_results(run)
    where = str(run.resolve())
    for old in read(ledger):
        if (
            old.get("kind") == "pipeline"
            and old.get("run") == where
            and old.get("results") == to_jsonable(results)
        ):
            return None
    started = run / FINAL_FILE
    preset = json.loads(started.read_text()).get("preset") if started.is_file() else None
    line = entry(
        kind="pipeline", command=command, preset=preset, seed=seed, results=results, run=run, repo=repo
    )
    append(ledger, line)
    return line


# -- the --seed-block / --ledger flags of the acceptance benches ----------------------------------------


def add_seed_block_flags(parser: argparse.ArgumentParser) -> None:
    """``--seed-block`` (default evaluation: the bench's seeds before blocks had names) and ``--ledger``."""
    from vlasteer.phases.presets import SEED_BLOCKS

    parser.add_argument(
        "--seed-block",
        choices=SEED_BLOCKS,
        default="evaluation",
        help="seed namespace: development (to choose designs on), evaluation (default) or sealed (a final "
        "run, recorded in the sealed-run ledger; choose nothing by it)",
    )
    parser.add_argument(
        "--ledger",
        type=Path,
        default=None,
        help="sealed only: the sealed-run ledger to append to (default: the checkout's "
        "docs/results/sealed_runs.jsonl)",
    )


def bench_ledger(parser: argparse.ArgumentParser, args: argparse.Namespace) -> Path | None:
    """The ledger a sealed bench run appends to, resolved before any rollout; None on the other blocks."""
    try:
        if args.seed_block != "sealed":
            if args.ledger is not None:
                raise ConfigError("--ledger is where a sealed run is recorded; it needs --seed-block sealed")
            return None
        return resolve_ledger(args.ledger)
    except ConfigError as err:
        parser.error(str(err))


def record_bench(
    ledger: Path | None,
    kind: str,
    results: Any,
    *,
    seed: int,
    run: str | Path | None = None,
    argv: Sequence[str] | None = None,
) -> dict[str, Any] | None:
    """Append a sealed bench run's line (``ledger`` from ``bench_ledger``; None: not sealed, nothing written)."""
    if ledger is None:
        return None
    preset = None
    if run is not None and (Path(run) / FINAL_FILE).is_file():
        preset = json.loads((Path(run) / FINAL_FILE).read_text()).get("preset")
    command = ["python", *(sys.argv if argv is None else argv)]
    line = entry(kind=kind, command=command, preset=preset, seed=seed, results=results, run=run)
    append(ledger, line)
    print(
        f"ledger: this sealed run is line {len(read(ledger))} of {ledger}; commit it with the code",
        file=sys.stderr,
    )
    return line
