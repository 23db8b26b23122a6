"""``semmap train``, ``semmap eval detect``, ``semmap export`` (the detector issue builds them)."""

from __future__ import annotations

import click

from toolkit.cli.core import not_built
from toolkit.cli.main import PLANNED


@click.command("train", context_settings=PLANNED)
def train() -> None:
    """Train the Light_L SSD detector on a COCO or VOC dataset (not built yet).

    \b
    Example (once built):
      semmap train --data dataset/ --base-net light_l --epochs 120 --out runs/train/lab
    """
    not_built("train", "detector issue")


@click.command("detect", context_settings=PLANNED)
def eval_cmd() -> None:
    """Evaluate a detector: VOC and COCO mAP (not built yet).

    \b
    Example (once built):
      semmap eval detect --weights best.pt --data dataset/ --split test --json
    """
    not_built("eval detect", "detector issue")


@click.command("export", context_settings=PLANNED)
def export() -> None:
    """Export a detector checkpoint to ONNX (not built yet).

    \b
    Example (once built):
      semmap export --weights best.pt --format onnx
    """
    not_built("export", "detector issue")
