"""``semmap replay``, ``semmap query``, ``semmap demo``."""

from __future__ import annotations

import click

from toolkit.cli.core import config_option, not_built
from toolkit.cli.main import CONTEXT, PLANNED
from toolkit.config import load_config


@click.command("replay", context_settings=PLANNED)
def replay() -> None:
    """Replay a session through repair, detection, MGP, fusion into a semantic map (not built yet).

    \b
    Example (once built):
      semmap replay run.bag --out runs/replay/lab --detect-every 3
    """
    not_built("replay", "replay issue")


@click.command("query", context_settings=PLANNED)
def query() -> None:
    """Map positions of every object of a label in a replay run (not built yet).

    \b
    Example (once built):
      semmap query runs/replay/lab sofa
    """
    not_built("query", "replay issue")


@click.command("demo", context_settings=CONTEXT)
@click.option("--out", "out_dir", type=click.Path(file_okay=False), default="demo_out", show_default=True, help="Output folder.")
@config_option
@click.option(
    "--frames",
    default=240,
    show_default=True,
    type=click.IntRange(min=10),
    help="Frames of the simulated session generated on the first run (cached in --out).",
)
def demo(out_dir: str, config_path: str | None, frames: int) -> None:
    """Run the main job on the embedded default input (a simulated session) and say where the results are.

    The session is simulated on the first run (about a minute) and reused afterwards.

    \b
    Example:
      semmap demo --out demo_out
    """
    from replay.demo import run_demo

    result = run_demo(out_dir, load_config(config_path), frames)
    dropped = ", ".join(f"{k}: {v}" for k, v in result.dropped.items()) or "none"
    how = "simulated now" if result.generated else "cached"
    click.echo(f"session:         {result.session} ({how}; ground truth beside it)")
    click.echo(f"frames read:     {result.frames} synchronised color+depth frames with a pose (dropped: {dropped})")
    click.echo(f"session report:  {result.inspect_json} ({result.problems} problems listed)")
    click.echo(f"picture:         {result.picture}")
    click.echo("(replay, detection and the semantic map join this demo as their issues land)")
