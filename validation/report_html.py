"""The validation report as one self-contained HTML page (report.html): the typed view of
validation.report_view, every figure's PNG inlined at the page's full width with links to its SVG and PDF
(relative to the report)."""
from __future__ import annotations

import base64
import html
from collections.abc import Sequence
from pathlib import Path

from .report_view import ReportView, Section, Table

STYLE = ("body{font-family:sans-serif;max-width:1100px;margin:auto;padding:1em}"
         "table{border-collapse:collapse;font-size:12px}td,th{border:1px solid #bbb;padding:2px 6px;text-align:right}"
         "figure{margin:8px 0}img{width:100%;height:auto;display:block}figcaption{font-size:11px}"
         ".pass{color:#080}.fail{color:#b00}.note{font-size:12px}")


def html_table(columns: Sequence[str], rows: Sequence[Sequence[str]], css_class: str = "") -> str:
    head = "".join(f"<th>{html.escape(str(c))}</th>" for c in columns)
    body = "".join("<tr>" + "".join(f"<td>{html.escape(str(v))}</td>" for v in r) + "</tr>" for r in rows)
    cls = f" class='{css_class}'" if css_class else ""
    return f"<table{cls}><thead><tr>{head}</tr></thead><tbody>{body}</tbody></table>"


def img_tag(path: Path) -> str:
    """The PNG inlined as a data URI."""
    data = base64.b64encode(Path(path).read_bytes()).decode("ascii")
    return f'<img alt="{html.escape(Path(path).stem)}" src="data:image/png;base64,{data}">'


def _table(t: Table, css_class: str = "") -> str:
    return html_table(t.columns, t.rows, css_class)


def _section(s: Section) -> str:
    parts = [f"<h2>{html.escape(s.title)}</h2>"]
    if s.facts:
        parts.append("<ul>" + "".join(f"<li><b>{html.escape(k)}</b>: {html.escape(v)}</li>" for k, v in s.facts)
                     + "</ul>")
    parts += [_table(t, "scores") for t in s.tables]
    parts += [f"<p class='note'>{html.escape(n)}</p>" for n in s.notes]
    for f in s.figures:
        parts.append(f"<figure>{img_tag(f.png)}<figcaption>{html.escape(f.stem)}: "
                     f"<a href='{html.escape(f.svg_rel)}'>SVG</a>, <a href='{html.escape(f.pdf_rel)}'>PDF</a>"
                     f"</figcaption></figure>")
    return "".join(parts)


def html_page(view: ReportView) -> str:
    verdict = "pass" if view.passed else "fail"
    parts = [f"<h1>{html.escape(view.title)}</h1>",
             f"<p id='verdict'>Verdict: <b class='{verdict}'>{html.escape(view.verdict)}</b> "
             f"(rule: {html.escape(view.rule)}). Generated {html.escape(view.generated_utc)}.</p>",
             "<h2>Summary</h2>", _table(view.summary, "summary")]
    parts += [f"<p class='note'>{html.escape(n)}</p>" for n in view.summary_notes]
    parts += [_section(s) for s in view.sections]
    return (f"<!DOCTYPE html><html><head><meta charset='utf-8'><title>{html.escape(view.title)}</title>"
            f"<style>{STYLE}</style></head><body>{''.join(parts)}</body></html>\n")
