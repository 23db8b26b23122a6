"""``semmap replay``, ``semmap query``, ``semmap demo``."""

from __future__ import annotations

import dataclasses
from collections.abc import Callable
from typing import Any

import click

from toolkit.cli.main import CONTEXT
from toolkit.cli.options import (
    config_option,
    detector_kind_option,
    device_option,
    int_option,
    json_option,
    json_out_options,
    path_option,
    rounds_option,
    runtime_option,
    weights_option,
)
from toolkit.config import load_config


@click.command("replay", context_settings=CONTEXT)
@click.argument("session", type=click.Path(exists=True))
@config_option
@path_option(
    "--out",
    "Run folder (default: runs/replay/<session name>, -2, -3... for another session of that name).",
    kind="dir",
    dest="out_dir",
)
@weights_option("Detector checkpoint (default: config, then the bundled model).", exists=False)
@detector_kind_option()
@path_option("--truth", "Ground truth (default: <SESSION>.truth.json when present).", dest="truth_file", exists=True)
@path_option(
    "--detections",
    "Give the boxes an earlier replay of this session recorded (its run folder or detections.jsonl) instead of "
    "running a detector: the session is mapped again with this config in the time of the mapping stages.",
    kind="any",
    exists=True,
)
@device_option(None)
@runtime_option(None)
@click.option("--detect-every", type=click.IntRange(min=1), default=None, help="Override detector.detect_every.")
@click.option(
    "--mgp",
    "mgp_direction",
    type=click.Choice(["forward", "backward", "both"]),
    default=None,
    help="Override mgp.direction: carry boxes to later frames, earlier ones (offline look-ahead), or both.",
)
@click.option("--no-mgp", is_flag=True, help="Do not propagate boxes between frames.")
@click.option("--limit", type=click.IntRange(min=1), default=None, help="Replay at most this many frames.")
@click.option("--resume", is_flag=True, help="Continue an interrupted run in --out from its state.npz.")
@click.option(
    "--force",
    is_flag=True,
    help="Write into --out even when it holds files semmap did not write, or another session's run (they stay).",
)
@click.option(
    "--workers",
    type=click.IntRange(0, 3),
    default=None,
    help="Override compute.workers: threads beside the main one (0 = one stage after another; 2 = reading, "
    "detection and mapping overlap; 3 = the depth's repair and registration get a thread too). The map is the same.",
)
def replay(
    session: str, config_path: str | None, mgp_direction: str | None, workers: int | None, runtime: str | None, **rest: Any
) -> None:
    """Replay a session through repair, detection, MGP, localisation and Bayes fusion into a semantic map.

    Writes semantic_map.png / semantic_map_raw.png, semantic_map.txt (id label x y w h in cells) and
    .json, map.pgm + map.yaml, layers.npz, detections.jsonl, run.json, and evaluation.json when the
    truth is known. The state is saved every 100 frames; --resume continues an interrupted run and
    ends with the same map.

    \b
    Examples:
      semmap replay run.bag --out runs/replay/lab --detect-every 3
      semmap replay sim.bag --detector truth
      semmap replay sim.bag --detect-every 3 --mgp both
      semmap replay sim.bag --runtime onnxruntime-int8
      semmap replay sim.bag --detections runs/replay/sim --config other.yaml --out runs/replay/sim-b
    """
    from replay.cli_run import ReplayRequest, run_replay

    cfg = load_config(config_path)
    if runtime is not None:
        cfg = dataclasses.replace(cfg, detector=dataclasses.replace(cfg.detector, runtime=runtime))
    if mgp_direction is not None:
        cfg = dataclasses.replace(cfg, mgp=dataclasses.replace(cfg.mgp, direction=mgp_direction))
    if workers is not None:
        cfg = dataclasses.replace(cfg, compute=dataclasses.replace(cfg.compute, workers=workers))
    run_replay(session, cfg, ReplayRequest(**rest))


@click.command("query", context_settings=CONTEXT)
@click.argument("run_dir", type=click.Path(exists=True, file_okay=False))
@click.argument("label")
@json_option("Print JSON.")
def query(run_dir: str, label: str, as_json: bool) -> None:
    """Map positions (metres) of every object of LABEL in a replay run.

    \b
    Example:
      semmap query runs/replay/lab sofa
    """
    import json
    from pathlib import Path

    from toolkit.errors import UsageError
    from toolkit.runfiles import read_semantic_map

    f = Path(run_dir) / "semantic_map.json"
    if not f.exists():
        raise UsageError(f"{run_dir}: no semantic_map.json (not a replay run folder)")
    data = read_semantic_map(f)
    objs = [o for o in data["objects"] if o["label"] == label]
    if as_json:
        click.echo(json.dumps(objs, indent=1))
        return
    if not objs:
        labels = sorted({o["label"] for o in data["objects"]})
        click.echo(f"no {label} in {run_dir} (labels present: {', '.join(labels) or 'none'})")
        return
    for o in objs:
        (cx, cy), (x0, y0, x1, y1) = o["centre_m"], o["world_rect_m"]
        click.echo(
            f"{o['id']:3d} {label}: centre ({cx:.2f}, {cy:.2f}) m, rectangle x {x0:.2f}..{x1:.2f} y {y0:.2f}..{y1:.2f} m, P {o['probability']:.2f}"
        )


@click.command("demo", context_settings=CONTEXT)
@path_option("--out", "Output folder.", kind="dir", dest="out_dir", default="demo_out")
@config_option
@int_option(
    "--frames",
    1000,
    "Frames (5 Hz) of the simulated apartment tour generated on the first run (cached in --out); 1000 visit every room.",
    min=10,
)
def demo(out_dir: str, config_path: str | None, frames: int) -> None:
    """Run the main job on the embedded default input (a simulated apartment tour) and say where the results are.

    The session is simulated on the first run (about 3-4 minutes on 2 cores) and reused afterwards;
    the replay with the bundled detector takes about another minute.

    \b
    Example:
      semmap demo --out demo_out
    """
    from tqdm import tqdm

    from replay.demo import run_demo

    bars: dict[str, tqdm] = {}

    def bar(name: str) -> Callable[[int, int], None]:
        def update(done: int, total: int) -> None:
            b = bars.get(name)
            if b is None:
                b = bars[name] = tqdm(
                    desc=name, total=total or None, unit="frame", dynamic_ncols=True, leave=False, mininterval=5.0
                )
            b.update(done - b.n)

        return update

    try:
        result = run_demo(out_dir, load_config(config_path), frames, progress=bar("simulate"), replay_progress=bar("replay"))
    finally:
        for b in bars.values():
            b.close()
    dropped = ", ".join(f"{k}: {v}" for k, v in result.dropped.items()) or "none"
    how = "simulated now" if result.generated else "cached"
    click.echo(f"session:         {result.session} ({how}; ground truth beside it)")
    click.echo(f"frames read:     {result.frames} synchronised color+depth frames with a pose (dropped: {dropped})")
    click.echo(f"session report:  {result.inspect_json} ({result.problems} problems listed)")
    click.echo(f"picture:         {result.picture}")
    if result.replay_dir is not None:
        click.echo(f"detector:        {result.detector}")
        click.echo(
            f"semantic map:    {result.replay_dir / 'semantic_map.png'} (description: {result.replay_dir / 'semantic_map.txt'})"
        )
        ev = result.evaluation or {}
        per = ev.get("per_class", {})
        if isinstance(per, dict):
            click.echo(f"  {'class':8s} {'true':>4s} {'map':>4s} {'match':>5s} {'F1':>5s}")
            for name, v in per.items():
                if v["true_objects"] or v["map_objects"]:
                    click.echo(f"  {name:8s} {v['true_objects']:4d} {v['map_objects']:4d} {v['matched']:5d} {v['f1']:5.2f}")
        err = ev.get("mean_position_error_m")
        click.echo(f"  mean F1 {ev.get('mean_f1', 0.0):.3f}, mean position error {'-' if err is None else f'{err:.2f} m'}")


@click.command("map", context_settings=CONTEXT)
@click.argument("run_dir", type=click.Path(exists=True, file_okay=False))
@click.argument("truth_file", required=False, type=click.Path(exists=True, dir_okay=False))
@click.option(
    "--seen",
    type=click.Choice(["in_view", "glimpsed", "in_depth_view"]),
    default="in_view",
    show_default=True,
    help="Which true objects count: in_view, at least 30 % of the object and 150 px in view in some frame within the "
    "depth range (the frame evaluation's rule); glimpsed, also those of which only 3,000 px were ever in view (the "
    "rule before 2026-12-18); in_depth_view, in_view inside the depth camera's field of view (what a map built from "
    "depth can place at all).",
)
@json_out_options
def eval_map_cmd(run_dir: str, truth_file: str | None, seen: str, as_json: bool, out: str | None) -> None:
    """Score a replay run's semantic map against the ground truth of its simulated session.

    TRUTH.json defaults to the truth file the run recorded, else <SESSION>.truth.json beside the
    session it replayed. Per class and overall: precision, recall and F1 under two rules (the true
    centre within 0.5 m of the map rectangle; same class and footprint IoU >= 0.25), the position
    error and the footprint IoU of matched objects, and frame-level detection recall/precision with
    and without MGP. The true objects are those the camera saw within the depth range (--seen); a
    map object on one it did not see is neither a match nor an error. Every missed true object and
    every map object that matches nothing is listed with its likeliest cause (outside the depth
    camera's view, not detected, not placed, merged with a neighbour, placed elsewhere, too little
    evidence; a confusion, a duplicate, an unlabelled object or background).

    \b
    Examples:
      semmap eval map runs/replay/apartment
      semmap eval map runs/replay/apartment sim.bag.truth.json --json
      semmap eval map runs/replay/apartment --seen glimpsed   # the rule before 2026-12-18
      semmap eval map runs/replay/apartment --seen in_depth_view   # only what the depth camera saw
    """
    import json

    from replay.evaluate import evaluate_run
    from toolkit.files import atomic_write_text

    ev = evaluate_run(run_dir, truth_file, seen)
    text = json.dumps(ev, indent=1)
    if out:
        atomic_write_text(out, text + "\n")
    if as_json:
        click.echo(text)
        return
    click.echo(f"run {ev['run']}  truth {ev['truth_file']}")
    glimpsed = ev.get("glimpsed_only") or []
    click.echo(
        f"  true objects: those seen ({ev['seen_rule']}: {ev['seen']})"
        + (f"; {len(glimpsed)} only glimpsed are left out ({', '.join(o['label'] for o in glimpsed)})" if glimpsed else "")
    )
    outside = ev.get("outside_depth_view") or []
    if outside:
        names = ", ".join(f"{o['label']} #{o['id']}" for o in outside)
        verb = "are left out" if ev["seen_rule"] == "in_depth_view" else "count, though a map from depth cannot place them"
        click.echo(f"  {len(outside)} never in the depth camera's field of view {verb} ({names})")
    click.echo(f"  {'class':8s} {'true':>4s} {'map':>4s} {'centre':>6s} {'F1':>5s} {'IoU>=.25':>8s} {'F1':>5s} {'IoU':>5s}")
    for name, v in ev["per_class"].items():
        if v["true_objects"] or v["map_objects"]:
            st = ev["strict"]["per_class"][name]
            iou = ev["footprint_iou_per_class"][name]
            click.echo(
                f"  {name:8s} {v['true_objects']:4d} {v['map_objects']:4d} {v['matched']:6d} {v['f1']:5.2f} "
                f"{st['matched']:8d} {st['f1']:5.2f} {'-' if iou is None else f'{iou:5.2f}':>5s}"
            )
    err, iou = ev["mean_position_error_m"], ev["mean_footprint_iou"]
    click.echo(
        f"  class-mean F1 {ev['mean_f1']:.3f} (strict {ev['strict']['mean_f1']:.3f}); position error "
        f"{'-' if err is None else f'{err:.2f} m'}; footprint IoU {'-' if iou is None else f'{iou:.2f}'}"
    )
    fr = ev.get("frames")
    if fr:
        a, b = fr["without_mgp"], fr["with_mgp"]
        click.echo(
            f"  frames: recall {a['recall']:.3f} -> {b['recall']:.3f} with MGP, precision {a['precision']:.3f} -> {b['precision']:.3f}"
        )
    errors = ev.get("errors") or {}
    for kind, title in (("missed", "missed true objects"), ("false", "map objects that match nothing")):
        items = errors.get(kind) or []
        if items:
            click.echo(f"  {title} ({len(items)}):")
        for e in items:
            x, y = e["centre"]
            click.echo(f"    {e['label']:8s} #{e['id']:<3d} at ({x:.2f}, {y:.2f}) m  {e['cause']}: {e['why']}")


@click.command("replay", context_settings=CONTEXT)
@click.argument("session", type=click.Path(exists=True), required=False)
@config_option
@weights_option("Detector checkpoint (default: config, then the bundled model).")
@detector_kind_option(help="'truth' times the mapping stages alone with the ground-truth oracle.")
@click.option(
    "--scaling",
    is_flag=True,
    help="Instead of SESSION: ms per frame against color resolution (640x480, 960x540, 1920x1080) and grid size "
    "(400^2, 2000^2, 4000^2 cells) on simulated sessions.",
)
@click.option(
    "--scaling-frames", type=click.IntRange(min=5), default=60, show_default=True, help="Frames of each --scaling session."
)
@click.option(
    "--cache",
    type=click.Path(file_okay=False),
    default=None,
    help="Keep the --scaling sessions in this folder and reuse them (default: a temporary folder).",
)
@click.option(
    "--case",
    "cases",
    multiple=True,
    metavar="N[:MGP[:W]]",
    help="Detect every N frames, MGP forward|backward|both|off, W threads beside the main one (compute.workers; "
    "0 = the sequential loop). Repeatable; default 1:forward:0 1:forward 3:forward:0 3:forward 3:both.",
)
@runtime_option(None)
@click.option("--limit", type=click.IntRange(min=1), default=None, help="Replay at most this many frames per case.")
@rounds_option("Run every case this many times, the cases interleaved; each row is its median round (for a shared machine).")
@json_out_options
def bench_replay_cmd(
    session: str | None,
    config_path: str | None,
    weights: str | None,
    detector_kind: str,
    scaling: bool,
    scaling_frames: int,
    cache: str | None,
    cases: tuple[str, ...],
    runtime: str | None,
    limit: int | None,
    rounds: int,
    as_json: bool,
    out: str | None,
) -> None:
    """Frames/s, x real time, ms per stage and peak RSS of whole replays of SESSION.

    Goals on 2 CPU cores, 30 Hz session: >= 1x real time detecting every frame, >= 2x with
    --case 3 (detect every 3 frames, MGP on), >= 4x with --detector truth (the mapping stages).
    Each default case runs once with the sequential loop too, as the baseline of the same run.
    With --scaling (no SESSION): ms per frame against color resolution and occupancy-grid size; the
    per-frame cost must not grow with the grid's area (goal: 4000^2 cells at most 1.1x 400^2).

    \b
    Examples:
      semmap bench replay demo_out/sim_apartment_tour_1000.bag --limit 300 --out bench_replay.json
      semmap bench replay --scaling --cache bench_sessions/ --out bench_scaling.json
    """
    from replay.bench import DEFAULT_CASES, bench_replay, bench_replay_scaling, parse_case
    from toolkit.cli.options import write_json_or_echo

    if scaling:
        if session is not None or cases or limit is not None:
            raise click.UsageError("--scaling simulates its own sessions: give no SESSION, --case or --limit")
        res = bench_replay_scaling(
            load_config(config_path),
            weights,
            detector_kind,
            scaling_frames,
            cache=cache,
            runtime=runtime,
            progress=lambda m: click.echo(m, err=True),
            rounds=rounds,
        )
        write_json_or_echo(res, out, as_json)
        return
    if session is None:
        raise click.UsageError("Missing argument 'SESSION' (or give --scaling).")
    parsed = tuple(parse_case(c) for c in cases) or DEFAULT_CASES
    res = bench_replay(
        session,
        load_config(config_path),
        weights,
        detector_kind,
        parsed,
        limit,
        runtime,
        progress=lambda m: click.echo(m, err=True),
        rounds=rounds,
    )
    write_json_or_echo(res, out, as_json)
