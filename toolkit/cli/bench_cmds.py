"""``semmap bench``: the group, and the benchmarks of the core library (read, simulate, repair, mgp,
fusion). Every benchmark, these and the feature packages' ones, is registered through the
``semmap.bench`` entry-point group in ``setup.cfg``."""

from __future__ import annotations

import os
import tempfile
from pathlib import Path

import click

from toolkit.cli.main import CONTEXT, PluginGroup
from toolkit.cli.options import config_option, json_out_options, min_seconds_option, write_json_or_echo
from toolkit.config import load_config
from toolkit.realdata import realdata_root

__all__ = ["bench_fusion_cmd", "bench_group", "bench_mgp_cmd", "bench_read_cmd", "bench_repair_cmd", "bench_simulate_cmd"]


@click.group("bench", cls=PluginGroup, entry_point_group="semmap.bench", context_settings=CONTEXT)
def bench_group() -> None:
    """Benchmarks that write JSON (speed goals are met here, not in tests).

    \b
    Examples:
      semmap bench read run.bag --json
      semmap bench read --out bench_read.json
    """


@click.command("read", context_settings=CONTEXT)
@click.argument("session", type=click.Path(), required=False)
@config_option
@click.option("--frames", default=300, show_default=True, help="Frames of the sample session written when SESSION is omitted.")
@click.option("--repeats", default=3, show_default=True, help="Timed repetitions (the best is kept).")
@click.option("--all-cores", is_flag=True, help="Do not pin the process to one core.")
@json_out_options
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

    from toolkit.bench.read import bench_read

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
    write_json_or_echo(result, out, as_json)


@click.command("simulate", context_settings=CONTEXT)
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
@json_out_options
def bench_simulate_cmd(frames: int, formats: tuple[str, ...], world: str, jpeg: bool, as_json: bool, out: str | None) -> None:
    """Frames/s of 'semmap simulate session' per format, beside bare ray casting in the same run.

    \b
    Example:
      semmap bench simulate --frames 300 --out bench_simulate.json
    """
    from toolkit.bench.simulate import bench_simulate
    from toolkit.session.writer import SESSION_FORMATS
    from toolkit.sim.session import SimSpec

    spec = SimSpec(world=world, color_encoding="jpeg" if jpeg else "bgr8")
    write_json_or_echo(bench_simulate(frames, formats or SESSION_FORMATS, spec), out, as_json)


@click.command("repair", context_settings=CONTEXT)
@config_option
@click.option("--batch", default=16, show_default=True, type=click.IntRange(min=1), help="Frames per batched call.")
@min_seconds_option(1.0)
@click.option("--no-reference", is_flag=True, help="Skip the (slow) plain-Python reference.")
@json_out_options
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
    from toolkit.bench.repair import bench_repair

    write_json_or_echo(bench_repair(load_config(config_path).repair, batch, min_seconds, not no_reference), out, as_json)


@click.command("mgp", context_settings=CONTEXT)
@click.option("--boxes", default=10, show_default=True, type=click.IntRange(min=1), help="Boxes per frame.")
@min_seconds_option(2.0)
@json_out_options
def bench_mgp_cmd(boxes: int, min_seconds: float, as_json: bool, out: str | None) -> None:
    """Milliseconds per frame of motion-guided propagation on one core, beside the literal per-box algorithm.

    Uses the real TUM frame pair in $SEMMAP_REALDATA/depth/slambook_ch7_tum.

    \b
    Example:
      semmap bench mgp --out bench_mgp.json
    """
    from toolkit.bench.mgp import bench_mgp

    write_json_or_echo(bench_mgp(realdata_root(), boxes, min_seconds), out, as_json)


@click.command("fusion", context_settings=CONTEXT)
@click.option("--size", default=2000, show_default=True, type=click.IntRange(min=100), help="Grid side, cells.")
@click.option("--classes", default=10, show_default=True, type=click.IntRange(min=1), help="Classes (probability layers).")
@click.option("--frames", default=300, show_default=True, type=click.IntRange(min=1), help="Frame updates timed.")
@json_out_options
def bench_fusion_cmd(size: int, classes: int, frames: int, as_json: bool, out: str | None) -> None:
    """Frame updates/s of the per-class Bayes fusion (hits and misses), beside the visibility cast alone.

    \b
    Example:
      semmap bench fusion --out bench_fusion.json
    """
    from toolkit.bench.fusion import bench_fusion

    write_json_or_echo(bench_fusion(size, classes, frames), out, as_json)


def _bench_sample(folder: Path, frames: int) -> Path:
    from toolkit.session.sample import SampleSpec, write_sample_session

    spec = SampleSpec(frames=frames, color_size=(640, 480), depth_size=(512, 424))
    return write_sample_session(folder / "bench.bag", "ros1", spec)
