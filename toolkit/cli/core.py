"""Commands of the core library: ``config``, ``inspect``, ``bench``, ``repair``, ``simulate``."""

from __future__ import annotations

import json
import math
import os
import tempfile
from collections.abc import Callable
from pathlib import Path
from typing import Any

import click

from toolkit.cli.main import CONTEXT, PluginGroup
from toolkit.config import PipelineConfig, dump_config_yaml, load_config, write_config_file
from toolkit.files import atomic_write_text

__all__ = [
    "bench_fusion_cmd",
    "bench_group",
    "bench_mgp_cmd",
    "bench_read_cmd",
    "bench_repair_cmd",
    "bench_simulate_cmd",
    "config_group",
    "eval_group",
    "eval_repair_cmd",
    "inspect_cmd",
    "repair_cmd",
    "simulate_dataset_cmd",
    "simulate_group",
    "simulate_session_cmd",
]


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


@bench_group.command("simulate", context_settings=CONTEXT)
@click.option("--frames", default=300, show_default=True, type=click.IntRange(min=1), help="Frames per session.")
@click.option(
    "--format",
    "formats",
    multiple=True,
    type=click.Choice(["ros1", "ros2-sqlite3", "ros2-mcap", "mcap"]),
    help="Formats to time (repeatable; default all four).",
)
@click.option("--world", default="apartment", show_default=True, help="World to simulate.")
@click.option("--jpeg", is_flag=True, help="JPEG color instead of raw bgr8.")
@click.option("--json", "as_json", is_flag=True, help="Print JSON (the default when --out is not given).")
@click.option("--out", type=click.Path(dir_okay=False), default=None, help="Write the JSON here.")
def bench_simulate_cmd(frames: int, formats: tuple[str, ...], world: str, jpeg: bool, as_json: bool, out: str | None) -> None:
    """Frames/s of 'semmap simulate session' per format, beside bare ray casting in the same run.

    \b
    Example:
      semmap bench simulate --frames 300 --out bench_simulate.json
    """
    from toolkit.session.writer import SESSION_FORMATS
    from toolkit.sim.bench import bench_simulate
    from toolkit.sim.session import SimSpec

    spec = SimSpec(world=world, color_encoding="jpeg" if jpeg else "bgr8")
    write_json_or_echo(bench_simulate(frames, formats or SESSION_FORMATS, spec), out)


@bench_group.command("repair", context_settings=CONTEXT)
@config_option
@click.option("--batch", default=16, show_default=True, type=click.IntRange(min=1), help="Frames per batched call.")
@click.option("--min-seconds", default=1.0, show_default=True, type=float, help="Time each case for at least this long.")
@click.option("--no-reference", is_flag=True, help="Skip the (slow) plain-Python reference.")
@click.option("--json", "as_json", is_flag=True, help="Print JSON (the default when --out is not given).")
@click.option("--out", type=click.Path(dir_okay=False), default=None, help="Write the JSON here.")
def bench_repair_cmd(
    config_path: str | None, batch: int, min_seconds: float, no_reference: bool, as_json: bool, out: str | None
) -> None:
    """Frames/s of the repair per backend and device, batch 1 and batched, beside cv2.inpaint Telea (r5).

    Frames are simulated 512x424 Kinect depth with 15-25 % invalid pixels; the window is the
    config's (11 px by default). CUDA runs when torch sees a GPU; GPU timings synchronise the
    device and are reported with and without host-device copies.

    \b
    Example:
      semmap bench repair --out bench_repair.json
    """
    from toolkit.repair_eval import bench_repair

    write_json_or_echo(bench_repair(load_config(config_path).repair, batch, min_seconds, not no_reference), out)


@bench_group.command("mgp", context_settings=CONTEXT)
@click.option("--boxes", default=10, show_default=True, type=click.IntRange(min=1), help="Boxes per frame.")
@click.option("--min-seconds", default=2.0, show_default=True, type=float, help="Time each case for at least this long.")
@click.option("--json", "as_json", is_flag=True, help="Print JSON (the default when --out is not given).")
@click.option("--out", type=click.Path(dir_okay=False), default=None, help="Write the JSON here.")
def bench_mgp_cmd(boxes: int, min_seconds: float, as_json: bool, out: str | None) -> None:
    """Milliseconds per frame of motion-guided propagation on one core, beside the literal per-box algorithm.

    Uses the real TUM frame pair in $SEMMAP_REALDATA/depth/slambook_ch7_tum.

    \b
    Example:
      semmap bench mgp --out bench_mgp.json
    """
    from toolkit.mgp_bench import bench_mgp

    root = Path(os.environ.get("SEMMAP_REALDATA", "../shared/realdata"))
    write_json_or_echo(bench_mgp(root if root.exists() else None, boxes, min_seconds), out)


@bench_group.command("fusion", context_settings=CONTEXT)
@click.option("--size", default=2000, show_default=True, type=click.IntRange(min=100), help="Grid side, cells.")
@click.option("--classes", default=10, show_default=True, type=click.IntRange(min=1), help="Classes (probability layers).")
@click.option("--frames", default=300, show_default=True, type=click.IntRange(min=1), help="Frame updates timed.")
@click.option("--json", "as_json", is_flag=True, help="Print JSON (the default when --out is not given).")
@click.option("--out", type=click.Path(dir_okay=False), default=None, help="Write the JSON here.")
def bench_fusion_cmd(size: int, classes: int, frames: int, as_json: bool, out: str | None) -> None:
    """Frame updates/s of the per-class Bayes fusion (hits and misses), beside the visibility cast alone.

    \b
    Example:
      semmap bench fusion --out bench_fusion.json
    """
    from toolkit.fusion_bench import bench_fusion

    write_json_or_echo(bench_fusion(size, classes, frames), out)


def _bench_sample(folder: Path, frames: int) -> Path:
    from toolkit.session.sample import SampleSpec, write_sample_session

    spec = SampleSpec(frames=frames, color_size=(640, 480), depth_size=(512, 424))
    return write_sample_session(folder / "bench.bag", "ros1", spec)


# ---------------------------------------------------------------------------------------------- repair


def _repair_options(f: Callable[..., Any]) -> Callable[..., Any]:
    for opt in reversed(
        [
            click.option(
                "--range-ref", type=click.Choice(["median", "guide", "none"]), default=None, help="Override repair.range_ref."
            ),
            click.option("--backend", type=click.Choice(["numba", "torch"]), default=None, help="Override repair.backend."),
            click.option("--device", type=click.Choice(["auto", "cpu", "cuda"]), default=None, help="Override repair.device."),
        ]
    ):
        f = opt(f)
    return f


def _repair_cfg(config_path: str | None, **over: Any) -> Any:
    import dataclasses

    cfg = load_config(config_path).repair
    return dataclasses.replace(cfg, **{k: v for k, v in over.items() if v is not None})


@click.command("repair", context_settings=CONTEXT)
@click.argument("input_path", metavar="INPUT", type=click.Path(exists=True))
@click.argument("out", type=click.Path())
@config_option
@_repair_options
@click.option("--depth-scale", type=float, default=None, help="Units per metre of integer depth (default 1000 = mm; TUM: 5000).")
@click.option(
    "--guide",
    "guide_path",
    type=click.Path(exists=True),
    default=None,
    help="Registered gray/color image or folder (range_ref=guide).",
)
@click.option("--topic", default=None, help="Depth topic of a session INPUT (default: the detected depth role).")
@click.option("--limit", type=int, default=None, help="Repair at most this many images/messages.")
@click.option("--preview", is_flag=True, help="Also write a colour-mapped before/after picture per image (<name>_preview.png).")
@click.option("--force", is_flag=True, help="Overwrite existing outputs.")
def repair_cmd(
    input_path: str,
    out: str,
    config_path: str | None,
    range_ref: str | None,
    backend: str | None,
    device: str | None,
    depth_scale: float | None,
    guide_path: str | None,
    topic: str | None,
    limit: int | None,
    preview: bool,
    force: bool,
) -> None:
    """Fill invalid depth pixels with the paper's bilateral repair (window 11, range term).

    INPUT is a depth image (16-bit PNG/PGM, float TIFF/EXR in metres, .npy), a folder of them, or a
    session (bag, ROS2 folder, MCAP) whose depth topic is repaired. OUT is a 16-bit PNG in mm for one
    image, else a folder (one PNG per image or message, named by the image or the header stamp).

    \b
    Examples:
      semmap repair frame_depth.png repaired.png --preview
      semmap repair tum/depth/ repaired/ --depth-scale 5000
      semmap repair sim.bag repaired/ --limit 100
    """
    from toolkit.cli.repair import run_repair

    cfg = _repair_cfg(config_path, range_ref=range_ref, backend=backend, device=device)
    run_repair(input_path, out, cfg, load_config(config_path), depth_scale, guide_path, topic, limit, preview, force)


@click.group("eval", cls=PluginGroup, entry_point_group="semmap.eval", context_settings=CONTEXT)
def eval_group() -> None:
    """Quality evaluations (JSON): the depth repair here, the detector from the training package.

    \b
    Examples:
      semmap eval repair --json
      semmap eval detect --weights best.pt --data dataset/ --split test
    """


@eval_group.command("repair", context_settings=CONTEXT)
@config_option
@click.option("--json", "as_json", is_flag=True, help="Print the whole report as JSON.")
@click.option("--out", type=click.Path(dir_okay=False), default=None, help="Write the JSON report here.")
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

    root = os.environ.get("SEMMAP_REALDATA", "../shared/realdata")
    rep = evaluate_repair(root if Path(root).exists() else None, load_config(config_path).repair)
    if as_json or out:
        write_json_or_echo(rep, out)
        if not out:
            return
    for src, d in rep["sources"].items():
        click.echo(f"{src}: {d['scored_pixels']} scored pixels ({d['common_pixels']} filled by every method)")
        click.echo(f"  {'method':20s} {'RMSE m':>8s} {'MAE m':>8s} {'REL':>7s} {'d<1.25':>7s} {'filled':>7s} | common RMSE")
        for m, v in d["methods"].items():
            o, c = v["own"], v["common"]
            click.echo(
                f"  {m:20s} {o['rmse_m']:8.4f} {o['mae_m']:8.4f} {o['rel']:7.4f} {o['delta_1.25']:7.3f} {o['filled']:7.3f} | {c['rmse_m']:.4f}"
            )


@click.group("simulate", context_settings=CONTEXT)
def simulate_group() -> None:
    """Simulated robot sessions and labelled datasets with ground truth.

    \b
    Examples:
      semmap simulate session sim.bag --format ros1 --frames 300
      semmap simulate dataset data/ --images 2000
    """


def _size(value: str) -> tuple[int, int]:
    try:
        w, h = (int(v) for v in value.lower().split("x"))
    except ValueError:
        raise click.BadParameter(f"{value!r} is not WIDTHxHEIGHT (e.g. 960x540)") from None
    return w, h


class _Progress:
    """A tqdm bar on stderr, driven by the library's ``progress(done, total)`` callback."""

    def __init__(self, desc: str, unit: str) -> None:
        self.desc, self.unit = desc, unit
        self.bar: Any = None

    def __call__(self, done: int, total: int) -> None:
        from tqdm import tqdm

        if self.bar is None:
            self.bar = tqdm(total=total, desc=self.desc, unit=self.unit, dynamic_ncols=True, leave=False)
        self.bar.n = done
        self.bar.refresh()

    def close(self) -> None:
        if self.bar is not None:
            self.bar.close()


@simulate_group.command("session", context_settings=CONTEXT)
@click.argument("out", type=click.Path())
@click.option(
    "--format",
    "fmt",
    type=click.Choice(["ros1", "ros2-sqlite3", "ros2-mcap", "mcap"]),
    required=True,
    help="Session format to write.",
)
@click.option("--world", default="apartment", show_default=True, help="apartment, lab, or random (drawn from --seed).")
@click.option("--frames", default=300, show_default=True, type=click.IntRange(min=1), help="Color frames at --rate-hz.")
@click.option(
    "--rate-hz",
    default=30.0,
    show_default=True,
    type=click.FloatRange(min=0.5, max=60.0),
    help="Camera frame rate (a lower rate covers a longer tour in as many frames, as a throttled log does).",
)
@click.option("--seed", default=0, show_default=True, type=int, help="Random world, sensor noise and odometry errors.")
@click.option("--color-size", default="960x540", show_default=True, help="Color image WIDTHxHEIGHT.")
@click.option("--jpeg", is_flag=True, help="Publish color as a JPEG CompressedImage instead of raw bgr8.")
@click.option("--rgb8", is_flag=True, help="Raw color in rgb8 instead of bgr8.")
@click.option("--registered-depth", is_flag=True, help="Also publish depth registered to the color camera.")
@click.option("--preview", is_flag=True, help="Also draw <OUT>.preview.png (a frame with boxes, its depth, the map).")
@click.option("--force", is_flag=True, help="Replace existing outputs.")
@click.option("--json", "as_json", is_flag=True, help="Print the summary as JSON.")
def simulate_session_cmd(
    out: str,
    fmt: str,
    world: str,
    frames: int,
    rate_hz: float,
    seed: int,
    color_size: str,
    jpeg: bool,
    rgb8: bool,
    registered_depth: bool,
    preview: bool,
    force: bool,
    as_json: bool,
) -> None:
    """Render a robot exploring a world into a session, with <OUT>.truth.json beside it.

    The session carries a Kinect v2-like camera (30 Hz color, 512x424 16UC1 depth with the sensor's
    holes, CameraInfo), a Hokuyo-like LaserScan, TF map->odom->base_link with static camera and laser
    mounts, Odometry and a growing /map, as a real robot logs them. The truth file lists every
    object (class, centre, footprint, yaw), the true robot and camera poses, and per frame the
    visible objects' boxes and visible fractions.

    \b
    Examples:
      semmap simulate session sim.bag --format ros1 --frames 300
      semmap simulate session sim_ros2 --format ros2-mcap --world lab --jpeg --preview
      semmap simulate session rnd.mcap --format mcap --world random --seed 7
      semmap simulate session tour.bag --format ros1 --frames 1000 --rate-hz 5 --jpeg
    """
    import dataclasses

    from toolkit.sim.session import KinectRig, SimSpec, simulate_session

    if jpeg and rgb8:
        raise click.UsageError("--jpeg and --rgb8 exclude each other")
    spec = SimSpec(
        world=world,
        seed=seed,
        frames=frames,
        rate_hz=rate_hz,
        rig=dataclasses.replace(KinectRig(), color_size=_size(color_size)),
        color_encoding="jpeg" if jpeg else "rgb8" if rgb8 else "bgr8",
        registered_depth=registered_depth,
    )
    bar = _Progress("simulate", "frame")
    try:
        result = simulate_session(out, fmt, spec, overwrite=force, progress=bar)
    finally:
        bar.close()
    summary = result.as_dict()
    if preview:
        from toolkit.sim.preview import draw_session_preview

        pic = draw_session_preview(result.session, result.truth, Path(str(result.session).rstrip("/") + ".preview.png"))
        summary["preview"] = str(pic)
    if as_json:
        click.echo(json.dumps(summary, indent=2))
    else:
        n = sum(result.messages.values())
        click.echo(
            f"wrote {result.session} [{fmt}]: {result.frames} frames, {n} messages, world {result.world}, "
            f"path {result.path_length_m:.1f} m, {result.seconds:.1f} s ({result.frames / result.seconds:.1f} frames/s)"
        )
        click.echo(f"wrote {result.truth}")
        if preview:
            click.echo(f"wrote {summary['preview']}")


@simulate_group.command("dataset", context_settings=CONTEXT)
@click.argument("out_dir", type=click.Path(file_okay=False))
@click.option("--images", default=2000, show_default=True, type=click.IntRange(min=1), help="Number of images.")
@click.option("--seed", default=0, show_default=True, type=int, help="Seeds the worlds, viewpoints and noise.")
@click.option("--size", default="640x360", show_default=True, help="Image WIDTHxHEIGHT.")
@click.option("--per-world", default=40, show_default=True, type=click.IntRange(min=1), help="Images per random world.")
@click.option(
    "--view-spread",
    default=math.degrees(1.3),
    show_default="74.5",
    type=float,
    help="Degrees either side of an object's front that its views come from (180: every side).",
)
@click.option("--min-distance", default=0.8, show_default=True, type=float, help="Nearest view to an object's face, metres.")
@click.option("--force", is_flag=True, help="Replace OUT_DIR if it holds something else.")
@click.option("--json", "as_json", is_flag=True, help="Print the summary as JSON.")
def simulate_dataset_cmd(
    out_dir: str,
    images: int,
    seed: int,
    size: str,
    per_world: int,
    view_spread: float,
    min_distance: float,
    force: bool,
    as_json: bool,
) -> None:
    """Render labelled robot-view images from random worlds, in COCO and Pascal VOC layout.

    Train, val and test splits are by world (about 80/10/10), so test worlds are never seen in
    training. An interrupted run resumes where it stopped when rerun with the same options.

    \b
    Examples:
      semmap simulate dataset data/sim --images 2000
      semmap simulate dataset data/small --images 200 --size 480x270 --seed 3
      semmap simulate dataset data/around --images 1200 --seed 7 --view-spread 180 --min-distance 0.3
    """
    import sys

    from toolkit.sim.dataset import DatasetSpec, simulate_dataset

    spec = DatasetSpec(
        images=images,
        seed=seed,
        size=_size(size),
        per_world=per_world,
        view_spread=math.radians(view_spread),
        min_distance=min_distance,
    )
    bar = _Progress("dataset", "img")
    try:
        result = simulate_dataset(out_dir, spec, overwrite=force, progress=bar, command=" ".join(["semmap", *sys.argv[1:]]))
    finally:
        bar.close()
    if as_json:
        click.echo(json.dumps(result.as_dict(), indent=2))
    else:
        for split in ("train", "val", "test"):
            click.echo(
                f"{split:5s}: {result.images[split]:5d} images, {result.objects[split]:6d} objects, "
                f"{len(result.worlds[split])} worlds"
            )
        click.echo(
            f"wrote {out_dir} (COCO in coco/, VOC in JPEGImages/ Annotations/ ImageSets/){' - resumed ' + str(result.resumed) if result.resumed else ''}"
        )
