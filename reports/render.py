"""The report as one self-contained HTML file (inline CSS, figures as data URIs) and as Markdown.

Both are rendered from the same :class:`~reports.document.Section` list, so their tables hold the
same text cell for cell. In the HTML each data cell carries ``data-refs`` (JSON list of
``[source id, JSON pointer]``), ``data-op``, ``data-fmt`` and ``data-value``; the sources table at
the end maps the ids to files (``data-id``, ``data-path``, ``data-kind``).
"""

from __future__ import annotations

import base64
import html
import json
from collections.abc import Sequence
from pathlib import Path

from reports.collect import Source
from reports.document import Cell, Figure, FigureRow, Para, Section, Table

__all__ = ["render_html", "render_markdown"]

CSS = """
body{font-family:system-ui,-apple-system,"Segoe UI",Roboto,"DejaVu Sans",sans-serif;margin:0 auto;max-width:1280px;
padding:24px 32px;color:#1d2733;background:#fff;line-height:1.45}
h1{font-size:1.9em;margin:0 0 .2em}h2{border-bottom:2px solid #d5dde6;padding-bottom:.2em;margin-top:2em}
h3{margin-top:1.4em}p.meta{color:#56687a;margin-top:0}
nav ol{columns:2;background:#f4f7fa;padding:12px 12px 12px 36px;border-radius:6px}
table{border-collapse:collapse;margin:.6em 0 1.2em;font-size:.92em}
caption{caption-side:top;text-align:left;font-weight:600;padding:4px 0}
th,td{border:1px solid #ccd6e0;padding:3px 8px;vertical-align:top}
thead th{background:#e9eff5}tbody th{text-align:left;font-weight:500;background:#f7f9fb}
td.num{text-align:right;font-variant-numeric:tabular-nums}td.best{font-weight:700;background:#eef8ee}
td.mono,td.id{font-family:ui-monospace,Menlo,Consolas,monospace;font-size:.85em;word-break:break-all}
p.note{background:#fff6e0;border-left:4px solid #e0a800;padding:6px 10px}
p.tnote{color:#56687a;font-size:.88em;margin-top:-.8em}
figure{margin:.8em 0 1.4em}figure img{max-width:100%;height:auto;border:1px solid #e3e8ee}
figcaption{color:#3c4b5a;font-size:.9em}
.row{display:flex;gap:12px;flex-wrap:wrap;align-items:flex-start}.row figure{flex:1 1 45%;margin:0}
"""


def _attrs(cell: Cell) -> str:
    if not cell.refs:
        return ""
    refs = json.dumps([[r.source.id, r.ptr] for r in cell.refs])
    value = json.dumps(cell.value)
    return (
        f' data-refs="{html.escape(refs)}" data-op="{cell.op}" data-fmt="{html.escape(cell.fmt)}"'
        f' data-value="{html.escape(value)}"'
    )


def _cell_html(cell: Cell) -> str:
    cls = []
    if isinstance(cell.value, (int, float)) and not isinstance(cell.value, bool):
        cls.append("num")
    elif cell.value is not None and len(cell.text) > 24 and " " not in cell.text:
        cls.append("mono")
    if cell.best:
        cls.append("best")
    c = f' class="{" ".join(cls)}"' if cls else ""
    return f"<td{c}{_attrs(cell)}>{html.escape(cell.text)}</td>"


def _table_html(t: Table) -> str:
    head = "".join(f'<th scope="col">{html.escape(c)}</th>' for c in t.columns)
    body = "".join(
        f'<tr><th scope="row">{html.escape(h)}</th>{"".join(_cell_html(c) for c in cells)}</tr>' for h, cells in t.rows
    )
    out = f'<table class="data" id="{t.id}"><caption>{html.escape(t.caption)}</caption><thead><tr>{head}</tr></thead><tbody>{body}</tbody></table>'
    if t.note:
        out += f'<p class="tnote">{html.escape(t.note)}</p>'
    return out


def _img_html(f: Figure) -> str:
    data = base64.b64encode(f.path.read_bytes()).decode("ascii")
    return (
        f'<figure><img src="data:image/png;base64,{data}" width="{f.width}" height="{f.height}"'
        f' alt="{html.escape(f.caption)}" data-file="figures/{html.escape(f.path.name)}">'
        f"<figcaption>{html.escape(f.caption)}</figcaption></figure>"
    )


def _sources_html(sources: Sequence[Source], root: Path) -> str:
    rows = []
    for s in sources:
        shown = _rel(s.path, root)
        rows.append(
            f'<tr data-id="{s.id}" data-path="{html.escape(str(s.path.resolve()))}"'
            f' data-kind="{s.kind}"><th scope="row">{s.id}</th><td>{html.escape(s.label)}</td><td class="id">{html.escape(shown)}</td>'
            f"<td>{s.kind}</td></tr>"
        )
    return (
        '<table class="sources" id="sources"><caption>Sources: the files every number above comes from</caption>'
        '<thead><tr><th scope="col">id</th><th scope="col">what</th><th scope="col">file</th><th scope="col">kind</th></tr></thead>'
        f"<tbody>{''.join(rows)}</tbody></table>"
    )


def _rel(path: Path, root: Path) -> str:
    try:
        return str(path.resolve().relative_to(root.resolve()))
    except ValueError:
        return str(path)


def render_html(title: str, meta: str, sections: Sequence[Section], sources: Sequence[Source], out_dir: Path) -> str:
    """The whole report as one HTML document (no external requests)."""
    parts = [
        "<!doctype html>",
        '<html lang="en"><head><meta charset="utf-8">',
        '<meta name="viewport" content="width=device-width, initial-scale=1">',
        f"<title>{html.escape(title)}</title><style>{CSS}</style></head><body>",
        f'<header><h1>{html.escape(title)}</h1><p class="meta">{html.escape(meta)}</p>',
        "<nav><ol>"
        + "".join(f'<li><a href="#{s.id}">{html.escape(s.title)}</a></li>' for s in sections)
        + "</ol></nav></header>",
    ]
    for s in sections:
        parts.append(f'<section id="{s.id}"><h2>{html.escape(s.title)}</h2>')
        for b in s.blocks:
            if isinstance(b, Para):
                cls = ' class="note"' if b.note else ""
                parts.append(f"<p{cls}>{html.escape(b.text)}</p>")
            elif isinstance(b, Table):
                parts.append(_table_html(b))
            elif isinstance(b, Figure):
                parts.append(_img_html(b))
            elif isinstance(b, FigureRow):
                parts.append('<div class="row">' + "".join(_img_html(f) for f in b.figures) + "</div>")
                if b.caption:
                    parts.append(f'<p class="tnote">{html.escape(b.caption)}</p>')
        parts.append("</section>")
    parts.append(f'<section id="sources-section"><h2>Sources</h2>{_sources_html(sources, out_dir)}</section>')
    parts.append("</body></html>")
    return "\n".join(parts) + "\n"


def _md_cell(text: str) -> str:
    return text.replace("|", "\\|").replace("\n", " ")


def _table_md(t: Table) -> str:
    lines = [f"**{t.caption}**", "", "| " + " | ".join(_md_cell(c) for c in t.columns) + " |"]
    lines.append("|" + "|".join("---" for _ in t.columns) + "|")
    for h, cells in t.rows:
        shown = [f"**{_md_cell(c.text)}**" if c.best else _md_cell(c.text) for c in cells]
        lines.append("| " + " | ".join([_md_cell(h), *shown]) + " |")
    if t.note:
        lines += ["", f"*{t.note}*"]
    return "\n".join(lines)


def render_markdown(title: str, meta: str, sections: Sequence[Section], sources: Sequence[Source], out_dir: Path) -> str:
    """The report as Markdown; figures are linked from ``figures/``."""
    parts = [f"# {title}", "", meta, ""]
    for s in sections:
        parts += [f"## {s.title}", ""]
        for b in s.blocks:
            if isinstance(b, Para):
                parts += [f"> {b.text}" if b.note else b.text, ""]
            elif isinstance(b, Table):
                parts += [_table_md(b), ""]
            elif isinstance(b, Figure):
                parts += [f"![{b.caption}](figures/{b.path.name})", "", f"*{b.caption}*", ""]
            elif isinstance(b, FigureRow):
                parts += [" ".join(f"![{f.caption}](figures/{f.path.name})" for f in b.figures), ""]
                parts += [f"*{f.caption}*  " for f in b.figures]
                if b.caption:
                    parts.append(f"*{b.caption}*")
                parts.append("")
    parts += ["## Sources", "", "| id | what | file | kind |", "|---|---|---|---|"]
    parts += [f"| {s.id} | {_md_cell(s.label)} | {_md_cell(_rel(s.path, out_dir))} | {s.kind} |" for s in sources]
    return "\n".join(parts) + "\n"
