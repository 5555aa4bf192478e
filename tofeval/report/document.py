"""Reports: one description of a study's findings, rendered as Markdown and as self-contained HTML.

A :class:`Report` is text (a small Markdown subset: paragraphs, ``- `` bullet lists, ``**bold**``,
``*italic*``, ``` `code` ```), references to tables (by name, with the columns to show and their
formats) and references to figures (by name). ``render_markdown`` links the figures as the PNG
files next to it; ``render_html`` inlines them (base64 ``data:`` URIs) with inline CSS, so the
HTML makes no external request and can be mailed as one file. The renderers build strings;
:func:`write_report` is the edge that writes the tables (.parquet, .csv), figures (.png) and
both reports into a results folder.
"""

from __future__ import annotations

import base64
import functools
import html
import math
import re
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any


@dataclass(frozen=True)
class Column:
    """A column of a report table: source column, header, format (``{:.2f}``), scale factor."""

    name: str
    label: str | None = None
    fmt: str = "{:.4g}"
    scale: float = 1.0

    def header(self) -> str:
        return self.label or self.name

    def cell(self, value: Any) -> str:
        if value is None:
            return "-"
        if isinstance(value, bool):
            return "yes" if value else "no"
        if isinstance(value, int | float):
            v = float(value) * self.scale
            if not math.isfinite(v):
                return "-"
            return self.fmt.format(v)
        return str(value)


@dataclass(frozen=True)
class Text:
    markdown: str


@dataclass(frozen=True)
class TableRef:
    name: str
    columns: Sequence[Column] | None = None
    caption: str = ""


@dataclass(frozen=True)
class FigureRef:
    name: str
    caption: str = ""


Block = Text | TableRef | FigureRef


@dataclass
class ReportSection:
    heading: str
    blocks: list[Block] = field(default_factory=list)


@dataclass
class Report:
    """A study's report; ``run_seconds`` and ``workers`` are filled in by the runner."""

    title: str
    intro: str = ""
    sections: list[ReportSection] = field(default_factory=list)
    run_seconds: float | None = None
    cpu_seconds: float | None = None
    stage_seconds: dict[str, float] = field(default_factory=dict)
    workers: int | None = None

    def footer(self) -> str:
        parts = []
        if self.run_seconds is not None:
            parts.append(f"run time {self.run_seconds:.1f} s")
        if self.cpu_seconds is not None:
            parts.append(f"CPU {self.cpu_seconds:.1f} s (this process and its workers)")
        if self.workers is not None:
            parts.append(f"{self.workers} worker{'s' if self.workers != 1 else ''}")
        if self.stage_seconds:
            parts.append("stages: " + ", ".join(f"{k} {v:.1f} s"
                                                 for k, v in self.stage_seconds.items()))
        return "; ".join(parts)


# ---- tables ----------------------------------------------------------------------------------


def _rows(df, columns: Sequence[Column] | None) -> tuple[list[str], list[list[str]]]:
    cols = list(columns) if columns is not None else [Column(c) for c in df.columns]
    missing = [c.name for c in cols if c.name not in df.columns]
    if missing:
        msg = f"report table has no column(s) {missing}; it has {list(df.columns)}"
        raise ValueError(msg)
    header = [c.header() for c in cols]
    body = []
    for rec in df[[c.name for c in cols]].itertuples(index=False):
        body.append([c.cell(_py(v)) for c, v in zip(cols, rec, strict=True)])
    return header, body


def _py(v: Any) -> Any:
    if hasattr(v, "item"):
        try:
            return v.item()
        except (ValueError, AttributeError):
            return v
    return v


def markdown_table(df, columns: Sequence[Column] | None = None) -> str:
    header, body = _rows(df, columns)
    esc = [h.replace("|", "\\|") for h in header]
    lines = ["| " + " | ".join(esc) + " |", "|" + "|".join("---" for _ in header) + "|"]
    lines += ["| " + " | ".join(c.replace("|", "\\|") for c in row) + " |" for row in body]
    return "\n".join(lines)


def html_table(df, columns: Sequence[Column] | None = None) -> str:
    header, body = _rows(df, columns)
    head = "".join(f"<th>{html.escape(h)}</th>" for h in header)
    rows = "".join("<tr>" + "".join(f"<td>{html.escape(c)}</td>" for c in row) + "</tr>"
                   for row in body)
    return f"<table><thead><tr>{head}</tr></thead><tbody>{rows}</tbody></table>"


# ---- Markdown -> HTML (markdown-it-py, CommonMark) ---------------------------------------------


@functools.cache
def _markdown():
    from markdown_it import MarkdownIt

    # CommonMark with tables; raw HTML in a report's text is shown as text, not run
    return MarkdownIt("commonmark", {"html": False}).enable("table")


def _inline(text: str) -> str:
    """One line of Markdown (a caption) as inline HTML."""
    return _markdown().renderInline(text)


def markdown_to_html(text: str) -> str:
    """CommonMark (markdown-it-py): paragraphs, numbered and nested lists, links, emphasis,
    code, tables. HTML in the text is escaped.

    Examples
    --------
    >>> print(markdown_to_html("1. a *b*\\n   - c [d](e.md)"), end="")
    <ol>
    <li>a <em>b</em>
    <ul>
    <li>c <a href="e.md">d</a></li>
    </ul>
    </li>
    </ol>
    """
    return _markdown().render(_paragraphs_end_lists(text.strip()))


_LIST_ITEM = re.compile(r"^\s*(?:[-*+]|\d+[.)])\s")


def _paragraphs_end_lists(text: str) -> str:
    """A blank line before an unindented plain line that follows a list item: the reports write
    a list, then a paragraph, line by line, and CommonMark would continue the last item."""
    out: list[str] = []
    in_list = False
    for line in text.split("\n"):
        if _LIST_ITEM.match(line):
            in_list = True
        elif not line.strip():
            in_list = False
        elif in_list and not line[:1].isspace():
            out.append("")
            in_list = False
        out.append(line)
    return "\n".join(out)


# ---- renderers -------------------------------------------------------------------------------

_CSS = """
body{font-family:system-ui,-apple-system,Segoe UI,Helvetica,Arial,sans-serif;max-width:62rem;
margin:2rem auto;padding:0 1rem;color:#1b1b1b;line-height:1.45}
h1{font-size:1.6rem}h2{font-size:1.25rem;margin-top:2rem;border-bottom:1px solid #ddd}
table{border-collapse:collapse;margin:.6rem 0;font-size:.86rem}
th,td{border:1px solid #ccc;padding:.2rem .5rem;text-align:right}
th{background:#f3f3f3}td:first-child,th:first-child{text-align:left}
figure{margin:1rem 0}figure img{max-width:100%}figcaption,.caption{font-size:.85rem;color:#555}
code{background:#f4f4f4;padding:0 .2rem}footer{margin-top:2rem;font-size:.8rem;color:#777}
"""


def render_markdown(report: Report, tables: Mapping[str, Any]) -> str:
    """Markdown; figures link to ``<name>.png`` beside the report."""
    parts = [f"# {report.title}", ""]
    if report.intro:
        parts += [report.intro.strip(), ""]
    for sec in report.sections:
        parts += [f"## {sec.heading}", ""]
        for b in sec.blocks:
            if isinstance(b, Text):
                parts += [b.markdown.strip(), ""]
            elif isinstance(b, TableRef):
                if b.caption:
                    parts += [f"*{b.caption}* (`{b.name}.csv`, `{b.name}.parquet`)", ""]
                parts += [markdown_table(tables[b.name], b.columns), ""]
            else:
                parts += [f"![{b.caption or b.name}]({b.name}.png)", ""]
                if b.caption:
                    parts += [f"*{b.caption}*", ""]
    if report.footer():
        parts += ["---", "", report.footer(), ""]
    return "\n".join(parts)


def render_html(report: Report, tables: Mapping[str, Any], pngs: Mapping[str, bytes]) -> str:
    """One self-contained HTML page: inline CSS, figures as base64 PNG, no external request."""
    body = [f"<h1>{html.escape(report.title)}</h1>"]
    if report.intro:
        body.append(markdown_to_html(report.intro))
    for sec in report.sections:
        body.append(f"<h2>{html.escape(sec.heading)}</h2>")
        for b in sec.blocks:
            if isinstance(b, Text):
                body.append(markdown_to_html(b.markdown))
            elif isinstance(b, TableRef):
                if b.caption:
                    body.append(f'<p class="caption">{_inline(b.caption)}</p>')
                body.append(html_table(tables[b.name], b.columns))
            else:
                data = base64.b64encode(pngs[b.name]).decode("ascii")
                cap = f"<figcaption>{_inline(b.caption)}</figcaption>" if b.caption else ""
                alt = html.escape(b.caption or b.name)
                body.append(f'<figure><img alt="{alt}" src="data:image/png;base64,{data}">'
                            f"{cap}</figure>")
    if report.footer():
        body.append(f"<footer>{html.escape(report.footer())}</footer>")
    return ("<!DOCTYPE html>\n<html lang=\"en\"><head><meta charset=\"utf-8\">"
            f"<title>{html.escape(report.title)}</title><style>{_CSS}</style></head>"
            "<body>\n" + "\n".join(body) + "\n</body></html>\n")


def write_report(folder: str | Path, report: Report, tables: Mapping[str, Any],
                 figures: Mapping[str, Any], *, dpi: int = 110) -> dict[str, bytes]:
    """Write ``<table>.parquet`` / ``.csv``, ``<figure>.png``, ``report.md``, ``report.html``.

    Tables are pandas DataFrames (written without index; the CSV with ``\\n`` line ends, so
    the same numbers give the same bytes), figures matplotlib Figures (rendered with Agg at
    ``dpi``). Returns the PNG bytes by figure name.
    """
    from metrics.plots import figure_to_png_bytes

    folder = Path(folder)
    for name, df in tables.items():
        df.to_parquet(folder / f"{name}.parquet", index=False)
        df.to_csv(folder / f"{name}.csv", index=False, lineterminator="\n")
    pngs = {}
    for name, fig in figures.items():
        pngs[name] = figure_to_png_bytes(fig, dpi=dpi)
        (folder / f"{name}.png").write_bytes(pngs[name])
    (folder / "report.md").write_text(render_markdown(report, tables), encoding="utf-8")
    (folder / "report.html").write_text(render_html(report, tables, pngs), encoding="utf-8")
    return pngs


__all__ = [
    "Column",
    "FigureRef",
    "Report",
    "ReportSection",
    "TableRef",
    "Text",
    "html_table",
    "markdown_table",
    "markdown_to_html",
    "render_html",
    "render_markdown",
    "write_report",
]
