"""The report as data: sections of paragraphs, tables and figures, before it becomes HTML or Markdown.

Every number in a table is a :class:`Cell` that remembers where it came from: one or more
``(source, JSON pointer)`` references and an operation (``value``, ``sub``, ``div``, ``sum``) that
turns the referenced values into the printed one, and the format spec used to print it. The HTML
carries these as ``data-`` attributes, so anyone can check a printed number against its file.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from reports.collect import Source

__all__ = [
    "NA",
    "Cell",
    "Figure",
    "FigureRow",
    "Para",
    "Ref",
    "Section",
    "Table",
    "apply_op",
    "derived",
    "fmt_value",
    "num",
    "text",
]

NA = "—"


@dataclass(frozen=True)
class Ref:
    """A value in a source file."""

    source: Source
    ptr: str

    @property
    def value(self) -> Any:
        return self.source.get(self.ptr)


@dataclass
class Cell:
    """One table cell: the printed text and, for data, where it came from.

    Attributes:
        text: what is printed.
        refs: the values it is computed from.
        op: ``value`` (the one reference), ``sub`` (first minus second), ``div`` (first over
            second) or ``sum`` (all).
        fmt: the Python format spec that printed it (``""``: ``str``).
        value: the value before formatting.
        best: marked as the best of its column (bold).
    """

    text: str
    refs: tuple[Ref, ...] = ()
    op: str = "value"
    fmt: str = ""
    value: Any = None
    best: bool = False


def fmt_value(value: Any, fmt: str = "") -> str:
    """How a value is printed: ``None`` as a dash, booleans as yes/no, else ``format(value, fmt)``."""
    if value is None:
        return NA
    if isinstance(value, bool):
        return "yes" if value else "no"
    if fmt == "":
        return str(value)
    if isinstance(value, (int, float)):
        return format(value, fmt)
    return str(value)


def apply_op(op: str, values: list[Any]) -> Any:
    """The value of a derived cell (``None`` when an input is missing or a division is by zero)."""
    if any(v is None for v in values):
        return None
    if op == "value":
        return values[0]
    if op == "sub":
        return values[0] - values[1]
    if op == "div":
        return values[0] / values[1] if values[1] else None
    if op == "sum":
        return sum(values)
    raise ValueError(f"unknown cell operation {op!r}")


def num(source: Source | None, ptr: str, fmt: str = "", *, optional: bool = False) -> Cell:
    """A cell printing the value at ``ptr`` in ``source``; with ``optional``, a missing key prints a dash."""
    if source is None:
        return Cell(NA)
    if optional:
        value = source.get(ptr, None)
        if value is None:
            return Cell(NA)
    else:
        value = source.get(ptr)
    return Cell(fmt_value(value, fmt), (Ref(source, ptr),), "value", fmt, value)


def derived(op: str, refs: list[tuple[Source, str]], fmt: str = "") -> Cell:
    """A cell computed from several values (see :func:`apply_op`)."""
    rs = tuple(Ref(s, p) for s, p in refs)
    try:
        value = apply_op(op, [r.source.get(r.ptr, None) for r in rs])
    except TypeError:
        value = None
    if value is None:
        return Cell(NA)
    return Cell(fmt_value(value, fmt), rs, op, fmt, value)


def text(s: str) -> Cell:
    """A cell of words (no data behind it)."""
    return Cell(s)


@dataclass
class Table:
    """A table: a header, rows of (row header, cells), a caption and an optional note below."""

    id: str
    caption: str
    columns: list[str]
    rows: list[tuple[str, list[Cell]]] = field(default_factory=list)
    note: str = ""

    def add(self, header: str, cells: list[Cell]) -> None:
        assert len(cells) == len(self.columns) - 1, (self.id, header, len(cells), len(self.columns))
        self.rows.append((header, cells))

    def mark_best(self, column: int, lowest: bool = False) -> None:
        """Bold the best value of a data column (0 = the first after the row header)."""
        vals = [(c[column].value, i) for i, (_, c) in enumerate(self.rows) if isinstance(c[column].value, (int, float))]
        if len(vals) < 2:
            return
        best = min(v for v, _ in vals) if lowest else max(v for v, _ in vals)
        for v, i in vals:
            if v == best:
                self.rows[i][1][column].best = True


@dataclass
class Para:
    """A paragraph; ``note`` paragraphs stand out (caveats, missing inputs)."""

    text: str
    note: bool = False


@dataclass
class Figure:
    """A PNG written under the report's ``figures/`` folder, and its pixel size."""

    path: Path
    caption: str
    width: int
    height: int


@dataclass
class FigureRow:
    """Figures shown side by side."""

    figures: list[Figure]
    caption: str = ""


Block = Para | Table | Figure | FigureRow


@dataclass
class Section:
    """A titled part of the report."""

    id: str
    title: str
    blocks: list[Block] = field(default_factory=list)
