"""``semmap eval``: the group, and ``eval repair``; ``eval detect`` and ``eval map`` come from the
training and replay packages through the ``semmap.eval`` entry-point group."""

from __future__ import annotations

import click

from toolkit.cli.main import CONTEXT, PluginGroup
from toolkit.cli.options import config_option, json_out_options, write_json_or_echo
from toolkit.config import load_config
from toolkit.realdata import realdata_root

__all__ = ["eval_group", "eval_repair_cmd"]


@click.group("eval", cls=PluginGroup, entry_point_group="semmap.eval", context_settings=CONTEXT)
def eval_group() -> None:
    """Quality evaluations (JSON): the depth repair here, the detector from the training package.

    \b
    Examples:
      semmap eval repair --json
      semmap eval detect --weights best.pt --data dataset/ --split test
    """


@click.command("repair", context_settings=CONTEXT)
@config_option
@json_out_options
def eval_repair_cmd(config_path: str | None, as_json: bool, out: str | None) -> None:
    """Repair quality on real Matterport holes, masked real frames and simulated Kinect frames.

    Every range reference of the bilateral fill and the baselines (cv2.inpaint Telea and
    Navier-Stokes, radius 5; nearest valid; normalised convolution) run on the same pixels. Reads
    $SEMMAP_REALDATA for the real sources; without it only the simulated source is scored.

    \b
    Example:
      semmap eval repair --out eval_repair.json
    """
    from toolkit.repair_eval import evaluate_repair

    rep = evaluate_repair(realdata_root(), load_config(config_path).repair)
    if as_json or out:
        write_json_or_echo(rep, out, as_json)
        if as_json:
            return
    for src, d in rep["sources"].items():
        click.echo(f"{src}: {d['scored_pixels']} scored pixels ({d['common_pixels']} filled by every method)")
        click.echo(f"  {'method':20s} {'RMSE m':>8s} {'MAE m':>8s} {'REL':>7s} {'d<1.25':>7s} {'filled':>7s} | common RMSE")
        for m, v in d["methods"].items():
            o, c = v["own"], v["common"]
            click.echo(
                f"  {m:20s} {o['rmse_m']:8.4f} {o['mae_m']:8.4f} {o['rel']:7.4f} {o['delta_1.25']:7.3f} {o['filled']:7.3f} | {c['rmse_m']:.4f}"
            )
