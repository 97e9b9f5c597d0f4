"""The report's HTML and markdown: the experiment catalogue, CSS and both renderers (cell formatting: ``tables.py``).

``build.build_report`` gathers a run's experiments, claims, plots and clips into a ``Context`` and hands
it to ``render_html`` (one self-contained file: CSS inline, every image a data URI, no script) and
``render_markdown`` (the same content, referencing the PNGs next to it).
"""

from __future__ import annotations

import base64
import datetime
from collections.abc import Sequence
from dataclasses import dataclass
from dataclasses import field
from pathlib import Path

from vlasteer.report.claims import CONTRADICTED
from vlasteer.report.claims import HELD
from vlasteer.report.claims import NOT_MEASURED
from vlasteer.report.claims import NOT_RESOLVED
from vlasteer.report.claims import VERDICTS
from vlasteer.report.claims import Claim
from vlasteer.report.media import Clip
from vlasteer.report.media import size_mb
from vlasteer.report.tables import escape
from vlasteer.report.tables import inline_code
from vlasteer.report.tables import md_cell
from vlasteer.report.tables import table_html
from vlasteer.report.tables import table_md
from vlasteer.results import Experiment

# id -> (title, where it is in the paper, how to produce it)
EXPERIMENTS: dict[str, tuple[str, str, str]] = {
    "E1": (
        "Baselines by visual condition",
        "Table “baselines by visual perturbation” (Fig. “Simulation”)",
        "`vlasteer evaluate --run DIR` (stage 8 of `vlasteer pipeline`): every method on identical seeds, "
        "over conditions × (nominal + SOOD paraphrases) × training tasks.",
    ),
    "E2": (
        "Novel task composition",
        "Table “novel task composition” (Fig. “Compose”)",
        "`vlasteer evaluate --run DIR` with the Compose tasks included (see docs/pipeline.md).",
    ),
    "E3": (
        "Data scaling",
        "Figure “ftdata”",
        "`vlasteer evaluate --run DIR` with `--evaluate.scaling.sizes 10 30 50` (each at most `--rft.rollouts`): "
        "π^RFT and π^VLA-SFT fine-tuned on the first s successful ℓ* rollouts of D_RFT, closed loop in the "
        "nominal, visual and semantic settings; `--evaluate.scaling.sizes` empty turns it off.",
    ),
    "E4": (
        "Refusal and conformal calibration",
        "Table “confusion”, Figure “refusal”",
        "`vlasteer calibrate --run DIR`, then `vlasteer evaluate --run DIR` (NR, RFT and CP, the confusion "
        "matrix and the α sweep over 5 splits).",
    ),
    "E5": (
        "Search ablations",
        "Table “search ablations”",
        "`vlasteer evaluate --run DIR --evaluate.ablation.enabled` (on in every preset): static-rewrite and "
        "phrase-level searches beside the trajectory-level one, each ℓ* replayed on fresh seeds; with "
        "`--evaluate.ablation.distilled` each variant is also distilled into its own π^RFT, head and q̂ "
        "and its calibrated policy run closed loop (success and refusal %, the paper's table).",
    ),
    "E6": (
        "Inference latency",
        "Table “inference time”",
        "`vlasteer evaluate --run DIR` (`--evaluate.latency.enabled`, on by default): the VLA alone and steered by the "
        "run's π^RFT, synchronous and asynchronous, free-running and paced; also `bench/steering_latency.py`.",
    ),
    "E7": (
        "Successful trajectory length",
        "Table “trajectory length”",
        "`vlasteer evaluate --run DIR` (it records episode lengths).",
    ),
    "E8": (
        "Search efficiency",
        "beyond the paper",
        "successive halving against the adaptive best-arm method: a preset that runs both, or "
        "`python bench/search_efficiency.py --json PATH`; see docs/pipeline.md.",
    ),
}

QUESTIONS = {
    "Q1": "Why steer a VLA with language? (vs. the base VLA and direct VLA fine-tuning: ID, OOD, sample cost)",
    "Q2": "When should we not steer? (refusal and conformal calibration)",
    "Q3": "Is closed-loop language feedback necessary? (vs. open-loop prompt search)",
}

VERDICT_CLASS = {HELD: "held", NOT_RESOLVED: "unresolved", CONTRADICTED: "failed", NOT_MEASURED: "missing"}


# -- formatting -------------------------------------------------------------------------------------------


def _data_uri(path: Path, mime: str) -> str:
    return f"data:{mime};base64,{base64.b64encode(path.read_bytes()).decode('ascii')}"


CSS = """
body{font-family:-apple-system,Segoe UI,Helvetica,Arial,sans-serif;max-width:1100px;margin:24px auto;padding:0 16px;
color:#222;line-height:1.45}
h1{margin-bottom:4px}h2{border-bottom:1px solid #ddd;padding-bottom:4px;margin-top:36px}
.meta{color:#666;font-size:13px}.banner{background:#fff3cd;border:1px solid #e0c36a;padding:8px 12px;border-radius:4px}
table{border-collapse:collapse;margin:10px 0 4px;font-size:13px}caption{text-align:left;font-weight:600;padding:4px 0}
th,td{border:1px solid #ddd;padding:4px 8px;text-align:right}thead th{background:#f4f4f4;text-align:center}
td.text{text-align:left}tbody th{text-align:left;font-weight:500;background:#fafafa}.caption{color:#666;font-size:12px;margin:0 0 10px}
.badge{display:inline-block;padding:1px 8px;border-radius:10px;font-size:12px;font-weight:600;white-space:nowrap}
.held{background:#d4edda;color:#155724}.unresolved{background:#fff3cd;color:#856404}.failed{background:#f8d7da;color:#721c24}.missing{background:#e2e3e5;color:#383d41}
table.claims td{text-align:left;vertical-align:top}table.claims td.ev{font-size:12px}table.claims td.rule{font-size:11px;color:#555}
.notrun{background:#f4f4f4;border-left:4px solid #999;padding:8px 12px;margin:8px 0}
.paper{color:#666;font-size:13px;margin-top:-6px}img.plot{max-width:100%;border:1px solid #eee}
.clips{display:flex;flex-wrap:wrap;gap:16px}.clip{max-width:520px}.clip p{font-size:12px;color:#444}
.notes li{font-size:13px;color:#444}code{background:#f4f4f4;padding:0 3px;border-radius:3px}
.summary span{margin-right:10px}
"""


@dataclass(frozen=True)
class Context:
    run_dir: Path
    out: Path
    exps: dict[str, Experiment]
    ids: list[str]
    missing: tuple[str, ...]
    plots: dict[str, Path]
    claims: list[Claim]
    clips: list[Clip]
    fixture: bool
    stages: list[tuple[str, str]]
    max_inline_mb: float
    unreadable: dict[str, str] = field(default_factory=dict)
    provenance: str = ""
    """The run's preset and seed block, and how many sealed runs this code's lineage has made."""


def _counts(claims: Sequence[Claim]) -> dict[str, int]:
    return {v: sum(c.verdict == v for c in claims) for v in VERDICTS}


def counts_text(claims: Sequence[Claim]) -> str:
    """E.g. "9 held, 3 not resolved, 0 contradicted, 1 not measured"."""
    counts = _counts(claims)
    return ", ".join(f"{counts[v]} {v}" for v in VERDICTS)


FIXTURE_BANNER = (
    "This run directory is a synthetic fixture: its numbers are made up to exercise the report. "
    "Nothing below is a measurement."
)


def render_html(ctx: Context) -> str:
    now = datetime.datetime.now(datetime.timezone.utc).strftime("%Y-%m-%d %H:%M UTC")
    parts = [
        "<!DOCTYPE html><html lang='en'><head><meta charset='utf-8'>",
        f"<title>vlasteer report: {escape(ctx.run_dir.name)}</title><style>{CSS}</style></head><body>",
        "<h1>vlasteer report</h1>",
        f"<p class='meta'>run <code>{escape(ctx.run_dir)}</code> · generated {now} from stored results "
        f"(<code>vlasteer report --run {escape(ctx.run_dir)}</code> rebuilds it)</p>",
        f"<p class='meta'>{escape(ctx.provenance)}</p>",
    ]
    if ctx.fixture:
        parts.append(f"<p class='banner'><b>Synthetic fixture.</b> {escape(FIXTURE_BANNER)}</p>")
    counts = _counts(ctx.claims)
    present = ", ".join(ctx.ids) or "none"
    parts.append(
        "<p class='summary'>"
        f"<span>experiments in this run: <b>{escape(present)}</b></span>"
        + (f"<span>not run: <b>{escape(', '.join(ctx.missing))}</b></span>" if ctx.missing else "")
        + "".join(f"<span class='badge {VERDICT_CLASS[v]}'>{counts[v]} {escape(v)}</span>" for v in VERDICTS)
        + "</p>"
    )
    # Claims.
    parts.append("<h2 id='claims'>Claims: did the paper's findings hold on this run?</h2>")
    parts.append(
        "<p>Each claim is a paired difference on the seeds both methods ran, with its 95 % interval, "
        "decided by the rule beside it: <b>held</b> (the interval lies on the claimed side), <b>not "
        "resolved</b> (it contains the bound), <b>contradicted</b> (it lies on the other side). "
        "“Not measured” means the experiment it needs was not run.</p>"
    )
    for q, text in QUESTIONS.items():
        rows = [c for c in ctx.claims if c.question == q]
        parts.append(f"<h3>{escape(q)}: {escape(text)}</h3><table class='claims'><thead><tr>")
        parts.append(
            "<th>Claim</th><th>Verdict</th><th>Numbers on this run</th><th>Rule</th></tr></thead><tbody>"
        )
        for c in rows:
            parts.append(
                f"<tr id='claim-{escape(c.id)}'><td>{escape(c.statement)}</td>"
                f"<td><span class='badge {VERDICT_CLASS[c.verdict]}'>{escape(c.verdict)}</span></td>"
                f"<td class='ev'>{escape(c.evidence)} <span class='meta'>({escape(', '.join(c.experiments))})</span></td>"
                f"<td class='rule'>{escape(c.rule)}</td></tr>"
            )
        parts.append("</tbody></table>")
    # Experiments.
    for eid in [*EXPERIMENTS, *(e for e in ctx.ids if e not in EXPERIMENTS)]:
        title, paper, how = EXPERIMENTS.get(eid, ("", "", ""))
        exp = ctx.exps.get(eid)
        heading = exp.title if exp is not None and exp.title else title
        parts.append(f"<h2 id='{escape(eid)}'>{escape(eid)} · {escape(heading)}</h2>")
        if paper:
            parts.append(f"<p class='paper'>In the paper: {escape(paper)}</p>")
        if eid in ctx.unreadable:
            parts.append(
                f"<div class='notrun'><b>Unreadable:</b> metrics/{escape(eid)}.json could not be read "
                f"({escape(ctx.unreadable[eid])}). Rerun the stage that writes it.</div>"
            )
        if exp is None:
            parts.append(
                f"<div class='notrun' id='notrun-{escape(eid)}'><b>Not run in this run.</b> "
                f"How to run it: {inline_code(how)} Then rebuild this report with "
                f"<code>vlasteer report --run {escape(ctx.run_dir)}</code>.</div>"
            )
            continue
        if exp.notes:
            parts.append("<ul class='notes'>" + "".join(f"<li>{escape(n)}</li>" for n in exp.notes) + "</ul>")
        if not exp.tables:
            parts.append("<div class='notrun'>This experiment stored no tables.</div>")
        parts += [table_html(t) for t in exp.tables]
        if eid in ctx.plots:
            parts.append(
                f"<p><img class='plot' alt='{escape(eid)} plot' src='{_data_uri(ctx.plots[eid], 'image/png')}'></p>"
            )
        elif eid in _plotted():
            parts.append("<div class='notrun'>No plot: the stored results lack the series it needs.</div>")
    # Rollouts.
    parts.append("<h2 id='rollouts'>Rollouts: base VLA against steered</h2>")
    if not ctx.clips:
        parts.append(
            "<div class='notrun'>No rollout clips in this run: the episode store has no recorded frames "
            "(<code>record_frames</code>) for an episode run both on the plain instruction and under the gate, "
            "and <code>report/media/</code> has no GIFs. Stages can write one with "
            "<code>vlasteer.report.media.make_side_by_side</code>.</div>"
        )
    else:
        parts.append("<div class='clips'>")
        for clip in ctx.clips:
            mb = size_mb(clip.path)
            if clip.path.suffix == ".gif" and mb <= ctx.max_inline_mb:
                media = f"<img alt='{escape(clip.title)}' src='{_data_uri(clip.path, 'image/gif')}'>"
            else:
                rel = _relative(clip.path, ctx.out)
                media = f"<p><a href='{escape(rel)}'>{escape(clip.path.name)}</a> ({mb:.1f} MB, linked, not inlined)</p>"
            parts.append(
                f"<div class='clip'><b>{escape(clip.title)}</b><br>{media}<p>{escape(clip.caption)}</p></div>"
            )
        parts.append("</div>")
    if ctx.stages:
        parts.append("<h2 id='stages'>Stages of this run</h2><table><tbody>")
        parts += [f"<tr><th scope='row'>{escape(s)}</th><td>{escape(t)}</td></tr>" for s, t in ctx.stages]
        parts.append("</tbody></table>")
    parts.append("</body></html>")
    return "\n".join(parts)


def _plotted() -> set[str]:
    from vlasteer.report import plots as report_plots

    return set(report_plots.PLOTS)


def _relative(path: Path, start: Path) -> str:
    import os

    return os.path.relpath(path.resolve(), start.resolve())


def render_markdown(ctx: Context) -> str:
    lines = [
        "# vlasteer report",
        "",
        f"Run `{ctx.run_dir}`, rebuilt from stored results by `vlasteer report --run {ctx.run_dir}`.",
        "",
        ctx.provenance,
        "",
    ]
    if ctx.fixture:
        lines += [f"> **Synthetic fixture.** {FIXTURE_BANNER}", ""]
    lines += [
        f"Experiments in this run: {', '.join(ctx.ids) or 'none'}"
        + (f"; not run: {', '.join(ctx.missing)}" if ctx.missing else "")
        + f". Claims: {counts_text(ctx.claims)}.",
        "",
        "## Claims",
        "",
    ]
    for q, text in QUESTIONS.items():
        lines += [
            f"### {q}: {text}",
            "",
            "| Claim | Verdict | Numbers on this run | Rule |",
            "|---|---|---|---|",
        ]
        for c in (c for c in ctx.claims if c.question == q):
            lines.append(
                f"| {md_cell(c.statement)} | **{c.verdict}** | {md_cell(c.evidence)} ({', '.join(c.experiments)}) | {md_cell(c.rule)} |"
            )
        lines.append("")
    for eid in [*EXPERIMENTS, *(e for e in ctx.ids if e not in EXPERIMENTS)]:
        title, paper, how = EXPERIMENTS.get(eid, ("", "", ""))
        exp = ctx.exps.get(eid)
        lines += [f"## {eid} · {exp.title if exp is not None and exp.title else title}", ""]
        if paper:
            lines += [f"*In the paper: {paper}*", ""]
        if eid in ctx.unreadable:
            lines += [f"> **Unreadable:** metrics/{eid}.json ({ctx.unreadable[eid]}).", ""]
        if exp is None:
            lines += [f"> **Not run in this run.** How to run it: {how}", ""]
            continue
        lines += [f"- {n}" for n in exp.notes] + ([""] if exp.notes else [])
        for t in exp.tables:
            lines += [table_md(t), ""]
        if eid in ctx.plots:
            lines += [f"![{eid}]({_relative(ctx.plots[eid], ctx.out)})", ""]
    lines += ["## Rollouts: base VLA against steered", ""]
    if not ctx.clips:
        lines += ["No rollout clips in this run.", ""]
    for clip in ctx.clips:
        lines += [
            f"**{clip.title}**",
            "",
            f"![{clip.title}]({_relative(clip.path, ctx.out)})",
            "",
            clip.caption,
            "",
        ]
    if ctx.stages:
        lines += ["## Stages of this run", "", "| stage | |", "|---|---|"]
        lines += [f"| {md_cell(s)} | {md_cell(t)} |" for s, t in ctx.stages]
        lines.append("")
    return "\n".join(lines)
