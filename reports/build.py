"""``semmap report INPUT… --out DIR``: read the inputs, draw the figures, write report.html and report.md.

Output folder:

- ``report.html``: one self-contained file (inline CSS, figures as ``data:`` URIs, no script, no
  request outside the file);
- ``report.md``: the same text and tables, figures linked from ``figures/``;
- ``figures/*.png``: every figure (figures an earlier build drew and this one did not are removed, as
  ``figures/.drawn.json`` lists them; no other file there is touched);
- ``environment.json``: the machine and libraries the report was built with (a source like the others).

Every file is written atomically.
"""

from __future__ import annotations

import json
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from datetime import UTC, datetime
from pathlib import Path
from typing import Any

from reports import paper_values
from reports.collect import Inputs, collect_inputs
from reports.document import Figure, Para, Section, Table
from reports.render import render_html, render_markdown
from reports.sections import BuildContext, build_sections
from toolkit.errors import UsageError
from toolkit.files import atomic_write_text, claim_output_dir
from toolkit.provenance import environment
from toolkit.version import __version__

__all__ = ["ReportResult", "build_report"]


@dataclass(frozen=True)
class ReportResult:
    """What a report build wrote."""

    out: Path
    html: Path
    markdown: Path
    figures: list[Figure]
    sections: list[str]
    tables: int
    sources: int
    notes: list[str]
    seconds: float


DRAWN_FILE = ".drawn.json"
"""In ``figures/``: the figures the last build drew (the only files a later build may remove)."""


def recognise_report_dir(folder: Path) -> dict[str, Any] | None:
    """A report folder of a semmap version before output markers: ``report.html`` beside ``figures/``."""
    if (folder / "report.html").is_file() and (folder / "figures" / DRAWN_FILE).is_file():
        return {"kind": "report", "owner": None}
    return None


def build_report(
    inputs: Sequence[str | Path] | Inputs,
    out: str | Path,
    title: str | None = None,
    realdata: str | Path | None = None,
    progress: Callable[[str], None] | None = None,
    force: bool = False,
) -> ReportResult:
    """Build the report of ``inputs`` (paths, or what :func:`~reports.collect.collect_inputs` read) into ``out``.

    A folder that holds files semmap did not write is not written into without ``force`` (and even
    then only the report's own files are replaced).

    Raises:
        UsageError: no inputs, a missing path, inputs with nothing to report, or ``out`` holds other files.
        ReportInputError: an input of no known kind or missing what its kind needs.
    """
    t0 = time.perf_counter()
    inp = inputs if isinstance(inputs, Inputs) else collect_inputs(inputs)
    if inp.empty:
        raise UsageError("the inputs hold no run, benchmark or evaluation to report on")
    out = claim_output_dir(out, "report", None, force=force, recognise=recognise_report_dir)
    fig_dir = out / "figures"
    fig_dir.mkdir(parents=True, exist_ok=True)
    stamp = datetime.now(UTC).strftime("%Y-%m-%d %H:%M UTC")
    env_path = out / "environment.json"
    env = {"built": stamp, "semmap": __version__, "environment": environment()}
    atomic_write_text(env_path, json.dumps(env, indent=1) + "\n")
    env_src = inp.sources.add(env_path, "json", env, "the machine this report was built on", "environment")
    paper_src = inp.sources.add(
        Path(paper_values.__file__),
        "paper",
        paper_values.PAPER,
        "the paper's Tables 2-4 (reports.paper_values.PAPER)",
        "paper_values",
    )
    ctx = BuildContext(inp, fig_dir, paper_src, env_src, Path(realdata) if realdata else None, progress)
    sections: list[Section] = build_sections(ctx)
    keep = {f.path.name for f in ctx.figures}
    drawn = fig_dir / DRAWN_FILE  # what the previous build drew: only those may go (never a file of the user's)
    try:
        before = json.loads(drawn.read_text())
        before = [n for n in before if isinstance(n, str)] if isinstance(before, list) else []
    except (OSError, ValueError, UnicodeDecodeError):
        before = []
    for name in before:
        old = fig_dir / Path(name).name
        if old.name not in keep and old.suffix == ".png" and old.is_file():
            old.unlink()
    atomic_write_text(drawn, json.dumps(sorted(keep)) + "\n")
    n_in = len(inp.replays) + len(inp.trains) + sum(map(len, inp.benches.values())) + len(inp.eval_repair) + len(inp.eval_detect)
    title = title or ("semmap: the paper's experiments reproduced" if inp.paper is not None else "semmap experiment report")
    meta = f"Built {stamp} by semmap {__version__} from {n_in} input(s); every table number cites its source file (see Sources)."
    html_path, md_path = out / "report.html", out / "report.md"
    atomic_write_text(html_path, render_html(title, meta, sections, inp.sources.sources, out))
    atomic_write_text(md_path, render_markdown(title, meta, sections, inp.sources.sources, out))
    n_tables = sum(1 for s in sections for b in s.blocks if isinstance(b, Table))
    notes = [b.text for s in sections for b in s.blocks if isinstance(b, Para) and b.note]
    return ReportResult(
        out, html_path, md_path, list(ctx.figures), [s.title for s in sections], n_tables, len(inp.sources.sources), notes,
        time.perf_counter() - t0,
    )  # fmt: skip
