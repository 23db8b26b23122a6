"""Commands of the core library: ``config``, ``inspect``, ``bench``, ``repair``, ``simulate``."""

from __future__ import annotations

import json
import os
import tempfile
from collections.abc import Callable
from pathlib import Path
from typing import Any

import click

from toolkit.cli.main import CONTEXT, PLANNED, PluginGroup
from toolkit.config import PipelineConfig, dump_config_yaml, load_config, write_config_file
from toolkit.errors import NotBuiltError
from toolkit.files import atomic_write_text

__all__ = ["bench_group", "bench_read_cmd", "config_group", "inspect_cmd", "not_built", "repair_cmd", "simulate_group"]


def not_built(command: str, issue: str) -> None:
    """Raise the error every command that exists only as an interface gives (exit code 2)."""
    raise NotBuiltError(f"'semmap {command}' is not built yet ({issue}); nothing was done")


def config_option(f: Callable[..., Any]) -> Callable[..., Any]:
    """``--config FILE``: the pipeline config (defaults when omitted)."""
    return click.option(
        "--config",
        "-c",
        "config_path",
        type=click.Path(dir_okay=False),
        default=None,
        help="Pipeline config YAML (see 'semmap config init').",
    )(f)


def load_effective_config(config_path: str | None, **session_overrides: Any) -> PipelineConfig:
    """The config file's values with command-line overrides of the ``session`` section applied."""
    import dataclasses

    cfg = load_config(config_path)
    overrides = {k: v for k, v in session_overrides.items() if v is not None}
    if overrides:
        cfg = dataclasses.replace(cfg, session=dataclasses.replace(cfg.session, **overrides))
    return cfg


def write_json_or_echo(data: dict[str, Any], out: str | None) -> None:
    """Print ``data`` as JSON, or write it atomically to ``out``."""
    text = json.dumps(data, indent=2, sort_keys=False, default=str)
    if out:
        atomic_write_text(Path(out), text + "\n")
        click.echo(f"wrote {out}", err=True)
    else:
        click.echo(text)


# ---------------------------------------------------------------------------------------------- config


@click.group("config", context_settings=CONTEXT)
def config_group() -> None:
    """Write, show and check pipeline config files.

    \b
    Examples:
      semmap config init semmap.yaml
      semmap config show --config semmap.yaml
    """


@config_group.command("init", context_settings=CONTEXT)
@click.argument("file", type=click.Path(dir_okay=False), default="semmap.yaml", required=False)
@click.option("--force", is_flag=True, help="Overwrite an existing file.")
def config_init(file: str, force: bool) -> None:
    """Write every default, each with a comment, to FILE (default semmap.yaml).

    \b
    Example:
      semmap config init my_robot.yaml
    """
    path = write_config_file(file, overwrite=force)
    click.echo(f"wrote {path}")


@config_group.command("show", context_settings=CONTEXT)
@config_option
@click.option("--json", "as_json", is_flag=True, help="Print JSON instead of commented YAML.")
def config_show(config_path: str | None, as_json: bool) -> None:
    """Print the effective config: the file's values over the defaults.

    \b
    Example:
      semmap config show --config my_robot.yaml
    """
    from toolkit.config import config_hash, config_to_dict

    cfg = load_config(config_path)
    if as_json:
        click.echo(json.dumps({"hash": config_hash(cfg), "config": config_to_dict(cfg)}, indent=2))
    else:
        click.echo(
            dump_config_yaml(cfg, header=f"effective config (hash {config_hash(cfg)}) from {config_path or 'defaults'}"), nl=False
        )


# ---------------------------------------------------------------------------------------------- inspect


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
@click.option("--intrinsics", type=click.Path(dir_okay=False), default=None, help="camera_calibration YAML of the color camera.")
@click.option(
    "--depth-intrinsics", type=click.Path(dir_okay=False), default=None, help="camera_calibration YAML of the depth camera."
)
@click.option("--json", "as_json", is_flag=True, help="Print the stable JSON report (schema in the README).")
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


# ---------------------------------------------------------------------------------------------- bench


@click.group("bench", cls=PluginGroup, entry_point_group="semmap.bench", context_settings=CONTEXT)
def bench_group() -> None:
    """Benchmarks that write JSON (speed goals are met here, not in tests).

    \b
    Examples:
      semmap bench read run.bag --json
      semmap bench read --out bench_read.json
    """


@bench_group.command("read", context_settings=CONTEXT)
@click.argument("session", type=click.Path(), required=False)
@config_option
@click.option("--frames", default=300, show_default=True, help="Frames of the sample session written when SESSION is omitted.")
@click.option("--repeats", default=3, show_default=True, help="Timed repetitions (the best is kept).")
@click.option("--all-cores", is_flag=True, help="Do not pin the process to one core.")
@click.option("--json", "as_json", is_flag=True, help="Print JSON (the default when --out is not given).")
@click.option("--out", type=click.Path(dir_okay=False), default=None, help="Write the JSON here.")
def bench_read_cmd(
    session: str | None, config_path: str | None, frames: int, repeats: int, all_cores: bool, as_json: bool, out: str | None
) -> None:
    """MB/s of image payload and synchronised frames/s, beside a plain AnyReader loop.

    Without SESSION, an uncompressed ROS1 sample session (640x480 rgb8 color, 512x424 16UC1 depth,
    --frames frames) is written to a temp folder and measured.

    \b
    Example:
      semmap bench read --frames 300 --out bench_read.json
    """
    import cv2

    from toolkit.session.bench import bench_read

    cfg = load_config(config_path)
    if not all_cores and hasattr(os, "sched_setaffinity"):
        os.sched_setaffinity(0, {sorted(os.sched_getaffinity(0))[0]})
        cv2.setNumThreads(1)
    with tempfile.TemporaryDirectory(prefix="semmap-bench-") as tmp:
        path = Path(session) if session else _bench_sample(Path(tmp), frames)
        result = bench_read(path, cfg, repeats=repeats)
    result["pinned_to_one_core"] = not all_cores
    if session is None:
        result["session"] = f"sample ros1 bag, {frames} frames (640x480 rgb8, 512x424 16UC1)"
    write_json_or_echo(result, out)


def _bench_sample(folder: Path, frames: int) -> Path:
    from toolkit.session.sample import SampleSpec, write_sample_session

    spec = SampleSpec(frames=frames, color_size=(640, 480), depth_size=(512, 424))
    return write_sample_session(folder / "bench.bag", "ros1", spec)


# ---------------------------------------------------------------------------------------------- planned


@click.command("repair", context_settings=PLANNED)
@click.pass_context
def repair_cmd(ctx: click.Context) -> None:
    """Fill invalid depth pixels with the paper's bilateral repair (not built yet).

    \b
    Example (once built):
      semmap repair depth/ repaired/ --preview
    """
    not_built("repair", "depth repair issue")


@click.group("simulate", context_settings=CONTEXT)
def simulate_group() -> None:
    """Simulated robot sessions and labelled datasets with ground truth (not built yet).

    \b
    Examples (once built):
      semmap simulate session sim.bag --format ros1 --frames 300
      semmap simulate dataset data/ --images 2000
    """


@simulate_group.command("session", context_settings=PLANNED)
def simulate_session() -> None:
    """Render a session with ground truth (not built yet).

    \b
    Example (once built):
      semmap simulate session sim.bag --format ros1
    """
    not_built("simulate session", "simulation issue")


@simulate_group.command("dataset", context_settings=PLANNED)
def simulate_dataset() -> None:
    """Render a labelled robot-view image dataset (not built yet).

    \b
    Example (once built):
      semmap simulate dataset data/ --images 2000
    """
    not_built("simulate dataset", "simulation issue")
