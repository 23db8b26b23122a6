"""``semmap inspect``: the session doctor."""

from __future__ import annotations

import json
from typing import Any

import click

from toolkit.cli.main import CONTEXT
from toolkit.cli.options import config_option, json_option, load_effective_config, path_option

__all__ = ["inspect_cmd"]


def _print_report(report: dict[str, Any]) -> None:
    echo = click.echo
    echo(
        f"{report['path']}  [{report['format']}]  {report['size_bytes'] / 1e6:.1f} MB  {report['duration_s']:.1f} s  {report['message_count']} messages"
    )
    echo("")
    echo(f"{'topic':<44} {'type':<36} {'count':>7} {'rate Hz':>8}")
    for t in report["topics"]:
        rate = f"{t['rate_hz']:.2f}" if t["rate_hz"] else "-"
        mark = "" if t["decodable"] else "  (not decodable)"
        echo(f"{t['name']:<44} {t['type']:<36} {t['count']:>7} {rate:>8}{mark}")
    echo("")
    roles = report["roles"]
    echo("roles: " + ", ".join(f"{k}={v}" for k, v in roles.items() if v))
    for role, img in report["images"].items():
        extra = f", {img['depth_unit_m']} m/unit" if "depth_unit_m" in img else ""
        echo(f"{role}: {img.get('encoding')} {img.get('width')}x{img.get('height')} in {img.get('frame_id')}{extra}")
    s = report["sync"]
    echo(
        f"sync: {s['pairs']} color-depth pairs of {s['color']} color / {s['depth']} depth within {s['tolerance_ms']} ms ({s['stamp_source']} stamps), {s['pairs_with_pose']} with a pose"
    )
    tf = report["tf"]
    if tf["edges"]:
        echo("tf: " + ", ".join(f"{e['parent']}->{e['child']}{' (static)' if e['static'] else ''}" for e in tf["edges"]))
        if tf["camera_chain"]:
            echo(
                f"camera chain: {' -> '.join(tf['camera_chain'])} ({'connected' if tf['connected'] else 'NOT connected'} to the map)"
            )
    if report["problems"]:
        echo("")
        echo("problems:")
        for p in report["problems"]:
            fix = f"  -> {p['fix']}" if p["fix"] else ""
            echo(f"  [{p['severity']}] {p['message']}{fix}")
    else:
        echo("no problems found")


@click.command("inspect", context_settings=CONTEXT)
@click.argument("session", type=click.Path())
@config_option
@path_option("--intrinsics", "camera_calibration YAML of the color camera.")
@path_option("--depth-intrinsics", "camera_calibration YAML of the depth camera.")
@json_option("Print the stable JSON report (schema in the README).")
@click.option("--strict", is_flag=True, help="Exit 1 when the report lists an error.")
def inspect_cmd(
    session: str, config_path: str | None, intrinsics: str | None, depth_intrinsics: str | None, as_json: bool, strict: bool
) -> None:
    """The session doctor: topics, roles, encodings, sync, TF, and what to fix.

    SESSION is a ROS1 .bag, a ROS2 bag folder (sqlite3 or mcap), a .db3 or an .mcap file.

    \b
    Examples:
      semmap inspect run.bag
      semmap inspect rosbag2_2024_05_01/ --json > report.json
      semmap inspect run.mcap --intrinsics kinect2_color.yaml
    """
    from toolkit.session.inspect import inspect_session

    cfg = load_effective_config(config_path, intrinsics_file=intrinsics, depth_intrinsics_file=depth_intrinsics)
    report = inspect_session(session, cfg)
    data = report.as_dict()
    if as_json:
        click.echo(json.dumps(data, indent=2))
    else:
        _print_report(data)
    if strict and report.errors:
        raise click.exceptions.Exit(1)
