"""Formatting a report table: cell text (mean ± s.e. with the digits its error shows), escaping, and one
``results.Table`` as HTML or as markdown (``render.py`` lays the report out around them)."""

from __future__ import annotations

import html
import math
from typing import Any

from vlasteer.results import Cell
from vlasteer.results import Table


def format_value(value: Any, percent: bool) -> str:
    """A table entry as text: cells as mean ± s.e., rates in percent when the table is in percent."""
    if isinstance(value, Cell):
        if percent:
            return value.format(percent=True)
        if value.mean is None or not math.isfinite(value.mean):
            return "n/a"
        digits = _digits(value.mean, value.se)
        text = f"{value.mean:.{digits}f}"
        return text + (f" ± {value.se:.{digits}f}" if value.se else "")
    if isinstance(value, bool) or value is None:
        return "—" if value is None else str(value)
    if isinstance(value, int):
        return str(value)
    if isinstance(value, float):
        if not math.isfinite(value):
            return "n/a"
        if percent and abs(value) <= 1.0:
            return f"{100 * value:.1f}"
        return f"{value:.{_digits(value, 0.0)}f}"
    return str(value)


def _digits(mean: float, se: float) -> int:
    """Decimals that show the standard error's leading digit (1 to 3), so 0.80 ± 0.02 is not 0.8 ± 0.0."""
    ref = se if se and math.isfinite(se) and se > 0 else abs(mean)
    if ref == 0 or not math.isfinite(ref):
        return 1
    return int(min(3, max(1, -math.floor(math.log10(ref)) + (0 if se else 1))))


def is_text(value: Any) -> bool:
    return isinstance(value, str) and value not in ("—", "-", "n/a")


def escape(text: Any) -> str:
    return html.escape(str(text))


def md_cell(text: Any) -> str:
    return str(text).replace("|", "\\|").replace("\n", " ")


def inline_code(text: str) -> str:
    """`x` spans in the how-to-run text as <code> (HTML-escaped)."""
    parts = escape(text).split("`")
    return "".join(f"<code>{p}</code>" if i % 2 else p for i, p in enumerate(parts))


def table_html(table: Table) -> str:
    unit = " (%)" if table.percent and "%" not in table.title else ""
    head = "".join(f"<th>{escape(c)}</th>" for c in table.columns)
    body = "".join(
        "<tr>"
        + f"<th scope='row'>{escape(row[0])}</th>"
        + "".join(
            f"<td{' class=text' if is_text(v) else ''}>{escape(format_value(v, table.percent))}</td>"
            for v in row[1:]
        )
        + "</tr>"
        for row in table.rows
    )
    cap = f"<p class='caption'>{escape(table.caption)}</p>" if table.caption else ""
    return (
        f"<table><caption>{escape(table.title)}{unit}</caption><thead><tr>{head}</tr></thead>"
        f"<tbody>{body}</tbody></table>{cap}"
    )


def table_md(table: Table) -> str:
    unit = " (%)" if table.percent and "%" not in table.title else ""
    lines = [f"**{md_cell(table.title)}{unit}**", ""]
    lines.append("| " + " | ".join(md_cell(c) for c in table.columns) + " |")
    lines.append("|" + "|".join("---" for _ in table.columns) + "|")
    for row in table.rows:
        cells = [md_cell(row[0])] + [md_cell(format_value(v, table.percent)) for v in row[1:]]
        lines.append("| " + " | ".join(cells) + " |")
    if table.caption:
        lines += ["", f"*{md_cell(table.caption)}*"]
    return "\n".join(lines)
