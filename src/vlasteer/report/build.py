"""``vlasteer report``: rebuild the run's report from its stored results, without rerunning anything.

    vlasteer report --run runs/demo            # -> runs/demo/report/report.html, report.md, *.png
    vlasteer report --run runs/example --example   # write a synthetic fixture run first, then report it
    vlasteer report --run runs/demo --summary  # print the findings block (claims, intervals, verdicts) only

Reads ``<run>/metrics/E*.json`` (``vlasteer.results.Experiment``), ``<run>/store`` (frames of stored
episodes, for base-vs-steered GIFs), ``<run>/report/media/*.gif`` (clips stages wrote) and
``<run>/stages.json``. Writes into ``<run>/report/``: ``report.html``, one self-contained file (CSS
inline, every image a base64 data URI, GIFs over ``--max-inline-mb`` linked instead), ``report.md``
(the same content, referencing the PNGs), the PNG plots, and ``claims.json``. The "claims" section
decides each of the paper's claims from the numbers with a rule it states (``claims.py``); an
experiment the run did not make gets a box saying how to run it. Layout of the views and series
keys: ``docs/report.md``.
"""

from __future__ import annotations

import json
import sys
from collections.abc import Sequence
from dataclasses import dataclass
from dataclasses import field
from pathlib import Path

from vlasteer.config import parse
from vlasteer.config import write_json
from vlasteer.errors import ConfigError
from vlasteer.errors import VlasteerError
from vlasteer.report.claims import Claim
from vlasteer.report.claims import evaluate_claims
from vlasteer.report.media import Clip
from vlasteer.report.media import clips_from_store
from vlasteer.report.media import existing_clips
from vlasteer.report.render import EXPERIMENTS
from vlasteer.report.render import Context
from vlasteer.report.render import counts_text
from vlasteer.report.render import render_html
from vlasteer.report.render import render_markdown
from vlasteer.report.summary import provenance
from vlasteer.results import Experiment


@dataclass(frozen=True)
class ReportConfig:
    run: Path = Path("runs/demo")
    """Run directory: reads metrics/, store/, report/media/; writes report/."""
    out: Path | None = None
    """Where to write the report (default: RUN/report)."""
    example: bool = False
    """First write a synthetic fixture run (made-up numbers, for looking at the report) into --run."""
    example_variant: str = "paper"
    """Fixture variant with --example: 'paper' (claims hold) or 'flipped' (they fail)."""
    clips: int = 3
    """Base-vs-steered GIFs to build from the episode store (0: none)."""
    max_inline_mb: float = 2.0
    """GIFs larger than this are linked from the HTML instead of inlined."""
    summary: bool = False
    """Print the findings block (every claim with its interval and verdict, the preset and seed block) to
    stdout and write nothing: the text the README quotes."""

    def __post_init__(self) -> None:
        if self.clips < 0:
            raise ConfigError(f"clips must be >= 0, got {self.clips}")
        if not self.max_inline_mb > 0:
            raise ConfigError(f"max_inline_mb must be > 0, got {self.max_inline_mb}")
        if self.example_variant not in ("paper", "flipped"):
            raise ConfigError(f"example_variant must be 'paper' or 'flipped', got {self.example_variant!r}")


@dataclass(frozen=True)
class Report:
    """What ``build_report`` wrote."""

    html: Path
    markdown: Path
    plots: dict[str, Path]
    claims: list[Claim]
    experiments: tuple[str, ...]
    missing: tuple[str, ...]
    clips: list[Clip] = field(default_factory=list)


# -- building ---------------------------------------------------------------------------------------------


def _is_fixture(run_dir: Path, exps: dict[str, Experiment]) -> bool:
    return (run_dir / "FIXTURE").exists() or any(
        "SYNTHETIC FIXTURE" in n for e in exps.values() for n in e.notes
    )


def _stages(run_dir: Path) -> list[tuple[str, str]]:
    """(stage, summary) rows from ``stages.json`` when present, whatever its exact layout."""
    path = run_dir / "stages.json"
    if not path.exists():
        return []
    try:
        raw = json.loads(path.read_text())
    except (OSError, ValueError):
        return [("stages.json", "unreadable")]
    items = raw.get("stages", raw) if isinstance(raw, dict) else raw
    rows = []
    if isinstance(items, dict):
        items = [{"stage": k, **(v if isinstance(v, dict) else {"value": v})} for k, v in items.items()]
    for item in items if isinstance(items, list) else []:
        if not isinstance(item, dict):
            continue
        name = str(item.get("stage", item.get("name", "?")))
        bits = []
        for key, v in item.items():
            if key in ("stage", "name", "finished_at") or isinstance(v, (dict, list)) or v is None:
                continue
            if isinstance(v, str) and "/" in v:  # paths: the name is enough
                v = Path(v).name
            if isinstance(v, float):
                v = f"{v:.3g}" if abs(v) < 0.01 else f"{v:.1f}"
            bits.append(f"{v} s" if key == "seconds" else f"{key} {v}")
        rows.append((name, ", ".join(bits)))
    return rows


def _load(run_dir: Path) -> tuple[dict[str, Experiment], dict[str, str]]:
    """The readable experiments by id, and for each unreadable file why (one bad file sinks nothing)."""
    exps, bad = {}, {}
    for path in sorted((run_dir / "metrics").glob("E*.json")):
        try:
            exps[path.stem] = Experiment.load(path)
        except (OSError, ValueError, KeyError, TypeError, IndexError) as err:
            bad[path.stem] = f"{type(err).__name__}: {err}"
            print(f"vlasteer report: could not read {path}: {err}", file=sys.stderr)
    return exps, bad


def build_report(
    run_dir: str | Path,
    out_dir: str | Path | None = None,
    *,
    clips: int = 3,
    max_inline_mb: float = 2.0,
) -> Report:
    """Write ``report.html``, ``report.md``, the PNGs and ``claims.json`` for ``run_dir``; return what was written."""
    from vlasteer.report import plots as report_plots

    run_dir = Path(run_dir)
    if not run_dir.is_dir():
        raise VlasteerError(
            f"run directory {run_dir} does not exist. Pass the --run DIR that `vlasteer pipeline` or "
            "`vlasteer demo` wrote, or add --example to write a synthetic one there."
        )
    out = Path(out_dir) if out_dir is not None else run_dir / "report"
    out.mkdir(parents=True, exist_ok=True)
    exps, unreadable = _load(run_dir)
    known = [e for e in EXPERIMENTS if e in exps]
    extra = [e for e in exps if e not in EXPERIMENTS]
    missing = tuple(e for e in EXPERIMENTS if e not in exps)

    plots: dict[str, Path] = {}
    for eid, plot in report_plots.PLOTS.items():
        if eid in exps:
            try:
                path = plot(exps[eid], out)
            except (ValueError, TypeError, KeyError) as err:  # a malformed series must not sink the report
                print(f"vlasteer report: could not plot {eid}: {err}", file=sys.stderr)
                path = None
            if path is not None:
                plots[eid] = path

    claims = evaluate_claims(exps)
    media_dir = run_dir / "report" / "media"
    clip_list = existing_clips(media_dir) if media_dir.is_dir() else []
    if clips:
        try:
            clip_list += clips_from_store(run_dir, out / "media" / "store", limit=clips)
        except (VlasteerError, OSError, ValueError, KeyError) as err:
            print(f"vlasteer report: no clips from the episode store: {err}", file=sys.stderr)
    fixture = _is_fixture(run_dir, exps)
    stages = _stages(run_dir)
    write_json(
        out / "claims.json",
        {"run": str(run_dir), "claims": claims, "experiments": known + extra, "missing": list(missing)},
    )

    ctx = Context(
        run_dir,
        out,
        exps,
        known + extra,
        missing,
        plots,
        claims,
        clip_list,
        fixture,
        stages,
        max_inline_mb,
        unreadable,
        provenance=provenance(run_dir),
    )
    html_path = out / "report.html"
    md_path = out / "report.md"
    _write_atomic(html_path, render_html(ctx))
    _write_atomic(md_path, render_markdown(ctx))
    return Report(html_path, md_path, plots, claims, tuple(known + extra), missing, clip_list)


def _write_atomic(path: Path, text: str) -> None:
    tmp = path.with_name(path.name + ".tmp")
    tmp.write_text(text, encoding="utf-8")
    tmp.replace(path)


def main(argv: Sequence[str] | None = None) -> int:
    cfg = parse(ReportConfig, argv, prog="vlasteer report", description=__doc__.split("\n\n")[0])
    if cfg.example:
        from vlasteer.report.fixture import write_fixture

        write_fixture(cfg.run, variant=cfg.example_variant)
        print(f"wrote a synthetic fixture run (made-up numbers) to {cfg.run}", file=sys.stderr)
    if cfg.summary:
        from vlasteer.report.summary import findings

        if not Path(cfg.run).is_dir():
            raise VlasteerError(
                f"run directory {cfg.run} does not exist. Pass the --run DIR of a finished run."
            )
        exps, _ = _load(Path(cfg.run))
        ids = [e for e in EXPERIMENTS if e in exps] + [e for e in exps if e not in EXPERIMENTS]
        print(findings(cfg.run, evaluate_claims(exps), ids), end="")
        return 0
    report = build_report(cfg.run, cfg.out, clips=cfg.clips, max_inline_mb=cfg.max_inline_mb)
    if report.missing:
        print(
            f"not run in this run: {', '.join(report.missing)} (the report says how to run them)",
            file=sys.stderr,
        )
    print(f"claims: {counts_text(report.claims)}", file=sys.stderr)
    print(f"report: {report.html}")
    print(f"markdown: {report.markdown}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
