"""``semmap annotate``: Label Studio workflow (the labelling issue builds it)."""

from __future__ import annotations

import click

from toolkit.cli.core import not_built
from toolkit.cli.main import PLANNED


@click.command("annotate", context_settings=PLANNED)
def annotate() -> None:
    """Label robot-view images with a Label Studio server (not built yet).

    \b
    Examples (once built):
      semmap annotate extract run.bag --out frames/ --every-m 0.5
      semmap annotate push frames/ --url http://127.0.0.1:8080 --project lab
      semmap annotate pull --url http://127.0.0.1:8080 --project lab --out dataset/
    """
    not_built("annotate", "labelling issue")
