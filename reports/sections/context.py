"""What the section builders share: the build context and small naming and copying helpers."""

from __future__ import annotations

import re
import shutil
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path

from reports import figures as figs
from reports.collect import Inputs, ReplayRun, Source
from reports.document import Figure, Table, num
from toolkit.files import atomic_output

__all__ = ["BuildContext", "copy_png", "detector_name", "measures_table", "safe_name", "session_name"]


@dataclass
class BuildContext:
    """What the section builders share: the inputs, the figures folder and the notes they collect."""

    inputs: Inputs
    fig_dir: Path
    paper_src: Source
    env_src: Source
    realdata: Path | None = None
    progress: Callable[[str], None] | None = None
    figures: list[Figure] = field(default_factory=list)
    warnings: list[str] = field(default_factory=list)
    _tables: int = 0

    def table(self, caption: str, columns: list[str], note: str = "") -> Table:
        self._tables += 1
        return Table(f"t{self._tables}", caption, columns, note=note)

    def fig(self, f: Figure) -> Figure:
        self.figures.append(f)
        return f

    def say(self, msg: str) -> None:
        if self.progress is not None:
            self.progress(msg)


def safe_name(name: str) -> str:
    return re.sub(r"[^A-Za-z0-9_.-]+", "_", name).strip("_") or "x"


def copy_png(src: Path, dst: Path, caption: str) -> Figure:
    with atomic_output(dst) as tmp:
        shutil.copyfile(src, tmp)
    w, h = figs.png_size(dst)
    return Figure(dst, caption, w, h)


def session_name(r: ReplayRun) -> str:
    return Path(str(r.run.data.get("session", "?"))).name


def detector_name(r: ReplayRun) -> str:
    if r.detector == "truth":
        return "ground-truth oracle"
    dev = r.run.data.get("device") or {}
    return f"Light_L ({dev.get('runtime', '?')}, {dev.get('detector', '?')})"


def measures_table(
    ctx: BuildContext, caption: str, src: Source, rows: list[tuple[str, str, str]], optional: tuple[str, ...] = ()
) -> Table:
    """A two-column table of one source's figures: ``(label, JSON pointer, format)`` per row; the
    pointers in ``optional`` print a dash when absent."""
    t = ctx.table(caption, ["measure", "value"])
    for label, ptr, fmt in rows:
        t.add(label, [num(src, ptr, fmt, optional=ptr in optional)])
    return t
