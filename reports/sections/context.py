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

__all__ = ["BENCH_MEASURES", "BuildContext", "copy_png", "detector_name", "measures_table", "safe_name", "session_name"]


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
    if r.detector == "recorded":
        rec = r.run.data.get("detector") or {}
        src = rec.get("source") if isinstance(rec.get("source"), dict) else {}
        made = "the ground-truth oracle" if src.get("kind") == "truth" else f"Light_L ({src.get('runtime', '?')})"
        return f"boxes recorded by {made} in {Path(str(rec.get('detections', '?'))).parent.name}"
    dev = r.run.data.get("device") or {}
    return f"Light_L ({dev.get('runtime', '?')}, {dev.get('detector', '?')})"


BENCH_MEASURES: tuple[tuple[str, str, str, str], ...] = (
    ("mgp", "boxes per frame", "/boxes", "d"),
    ("mgp", "ms per frame, semmap Propagator", "/propagator_ms_per_frame", ".3f"),
    ("mgp", "ms per frame, literal per-box algorithm", "/literal_per_box_ms_per_frame", ".3f"),
    ("mgp", "speed-up over the literal algorithm", "/speedup_vs_literal?", ".1f"),
    ("mgp", "goal ms per frame", "/goal_ms?", ".1f"),
    ("fusion", "frame updates/s with the visibility cast", "/updates_per_s_with_visibility", ".1f"),
    ("fusion", "frame updates/s, update alone", "/updates_per_s", ".1f"),
    ("fusion", "visibility cast ms", "/visibility_ms", ".3f"),
    ("fusion", "update ms", "/update_ms", ".3f"),
    ("fusion", "visible cells per frame", "/visible_cells_per_frame?", ".1f"),
    ("fusion", "goal updates/s", "/goal_updates_per_s?", "d"),
    ("read", "image payload MB/s, semmap decoding", "/images/mb_per_s?", ".1f"),
    ("read", "MB/s, rosbags AnyReader loop (baseline)", "/baseline_anyreader/mb_per_s?", ".1f"),
    ("read", "images vs baseline", "/images_vs_baseline?", ".3f"),
    ("read", "synchronised frames/s", "/frames/frames_per_s?", ".1f"),
)
"""The rows of the two-column tables of benchmarks' own figures: ``(benchmark, label, JSON pointer,
format)``, in the schema's notation (a pointer ending in ``?`` prints a dash when absent)."""


def measures_table(ctx: BuildContext, caption: str, src: Source, bench: str) -> Table:
    """The :data:`BENCH_MEASURES` table of benchmark ``bench`` for the envelope ``src``."""
    t = ctx.table(caption, ["measure", "value"])
    for _, label, ptr, fmt in (row for row in BENCH_MEASURES if row[0] == bench):
        t.add(label, [num(src, ptr.rstrip("?"), fmt, optional=ptr.endswith("?"))])
    return t
