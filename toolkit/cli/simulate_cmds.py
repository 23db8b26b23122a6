"""``semmap simulate``: simulated robot sessions and labelled datasets with ground truth."""

from __future__ import annotations

import json
import math
from pathlib import Path

import click

from toolkit.cli.main import CONTEXT
from toolkit.cli.options import Progress, command_line, json_option

__all__ = ["simulate_dataset_cmd", "simulate_group", "simulate_session_cmd"]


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
@click.option(
    "--map-cells",
    default=0,
    show_default=True,
    type=click.IntRange(min=0, max=20000),
    help="Pad every /map to at least N x N cells with unknown ones (a big SLAM canvas; 0 = the explored part).",
)
@click.option("--jpeg", is_flag=True, help="Publish color as a JPEG CompressedImage instead of raw bgr8.")
@click.option("--rgb8", is_flag=True, help="Raw color in rgb8 instead of bgr8.")
@click.option("--registered-depth", is_flag=True, help="Also publish depth registered to the color camera.")
@click.option("--preview", is_flag=True, help="Also draw <OUT>.preview.png (a frame with boxes, its depth, the map).")
@click.option("--force", is_flag=True, help="Replace existing outputs.")
@json_option()
def simulate_session_cmd(
    out: str,
    fmt: str,
    world: str,
    frames: int,
    rate_hz: float,
    seed: int,
    color_size: str,
    map_cells: int,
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
        map_min_cells=map_cells,
    )
    bar = Progress("simulate", "frame")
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
    type=click.FloatRange(min=0.0, max=180.0),
    help="Degrees either side of an object's front that its views come from (180: every side).",
)
@click.option(
    "--min-distance",
    default=0.8,
    show_default=True,
    type=click.FloatRange(min=0.05, max=50.0),
    help="Nearest view to an object's face, metres.",
)
@click.option("--force", is_flag=True, help="Replace OUT_DIR if it holds something else.")
@json_option()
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
    from toolkit.sim.dataset import DatasetSpec, simulate_dataset

    spec = DatasetSpec(
        images=images,
        seed=seed,
        size=_size(size),
        per_world=per_world,
        view_spread=math.radians(view_spread),
        min_distance=min_distance,
    )
    bar = Progress("dataset", "img")
    try:
        result = simulate_dataset(out_dir, spec, overwrite=force, progress=bar, command=command_line())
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
