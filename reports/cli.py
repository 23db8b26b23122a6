"""``semmap report`` (the reports issue builds it)."""

from __future__ import annotations

import click

from toolkit.cli.core import not_built
from toolkit.cli.main import PLANNED


@click.command("report", context_settings=PLANNED)
def report() -> None:
    """Write an HTML/Markdown report from runs, benchmarks and evaluations (not built yet).

    \b
    Examples (once built):
      semmap report runs/replay/lab bench_repair.json --out report/
      semmap report paper --out report/ --quick
    """
    not_built("report", "reports issue")
