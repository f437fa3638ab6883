"""The validation report in Markdown (report.md): the typed view of validation.report_view, figures
referenced relative to the report (PNG shown, SVG and PDF linked)."""
from __future__ import annotations

from collections.abc import Sequence

from .report_view import ReportView, Section, Table


def md_table(columns: Sequence[str], rows: Sequence[Sequence[str]]) -> str:
    """A Markdown table; '|' inside a cell escaped."""
    def cells(r):
        return " | ".join(str(c).replace("|", "\\|") for c in r)
    lines = ["| " + cells(columns) + " |", "|" + "---|" * len(columns)]
    lines += ["| " + cells(r) + " |" for r in rows]
    return "\n".join(lines)


def _table(t: Table) -> str:
    return md_table(t.columns, t.rows)


def _section(s: Section) -> list[str]:
    lines = [f"## {s.title}", ""]
    if s.facts:
        lines += [f"- **{k}**: {v}" for k, v in s.facts] + [""]
    for t in s.tables:
        lines += [_table(t), ""]
    for note in s.notes:
        lines += [note, ""]
    for f in s.figures:
        lines += [f"![{f.stem}]({f.png_rel})", "", f"{f.stem}: [SVG]({f.svg_rel}), [PDF]({f.pdf_rel})", ""]
    return lines


def markdown(view: ReportView) -> str:
    lines = [f"# {view.title}", "", f"Verdict: **{view.verdict}** (rule: {view.rule}). Generated {view.generated_utc}.",
             "", "## Summary", "", _table(view.summary), ""]
    for note in view.summary_notes:
        lines += [note, ""]
    for s in view.sections:
        lines += _section(s)
    return "\n".join(lines)
