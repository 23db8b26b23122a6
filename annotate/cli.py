"""``semmap annotate``: label robot-view frames on a Label Studio server and turn the labels into a dataset."""

from __future__ import annotations

import json

import click

from annotate.cli_common import nonnegative_option, open_client, parse_labels, print_dataset, server_options
from toolkit.cli.main import CONTEXT
from toolkit.cli.options import Progress, config_option, device_option, fraction_option, int_option, json_option, path_option
from toolkit.config import load_config


@click.group("annotate", context_settings=CONTEXT)
def annotate() -> None:
    """Label robot-view images with Label Studio: extract frames, push, pull a dataset, convert, propose.

    The key comes from LABEL_STUDIO_API_KEY (or --api-key): a personal access token or a legacy
    token from Label Studio's Account & Settings. It is never printed or logged.

    \b
    Examples:
      semmap annotate extract run.bag --out frames/ --every-m 0.5
      semmap annotate push frames/ --url http://127.0.0.1:8080 --project lab --weights best.pt
      semmap annotate pull --url http://127.0.0.1:8080 --project lab --out data/lab
      semmap train --data data/lab --out runs/train/lab
    """


@annotate.command("extract", context_settings=CONTEXT)
@click.argument("session", type=click.Path(exists=True))
@path_option("--out", "Frames folder (images/ + manifest.jsonl).", kind="dir", dest="out_dir", required=True)
@nonnegative_option("--every-m", 0.5, "Camera travel between frames, metres (0 = off).")
@nonnegative_option("--every-deg", 15.0, "Camera rotation between frames, degrees (0 = off).")
@nonnegative_option("--every-s", 0.0, "Time between frames, seconds (0 = off; frames without a pose are taken every 1 s).")
@click.option("--max", "max_frames", default=None, type=click.IntRange(min=1), help="At most this many new frames.")
@click.option(
    "--min-sharpness",
    default=100.0,
    show_default=True,
    type=click.FloatRange(min=0),
    help="Skip frames whose variance of the Laplacian (gray, at most 640 px wide) is below this (0 = keep all).",
)
@click.option(
    "--max-dup-bits",
    default=4,
    show_default=True,
    type=click.IntRange(min=-1, max=64),
    help="Skip frames whose 64-bit image hash is this close to a frame already taken (-1 = keep all).",
)
@config_option
@json_option()
def extract_cmd(
    session: str,
    out_dir: str,
    every_m: float,
    every_deg: float,
    every_s: float,
    max_frames: int | None,
    min_sharpness: float,
    max_dup_bits: int,
    config_path: str | None,
    as_json: bool,
) -> None:
    """Choose frames worth labelling from a session: by distance, turn or time; skip blurred and near-duplicate ones.

    Poses come from TF (map, else odom) or the odometry topic. Writes OUT/images/<key>.jpg and
    OUT/manifest.jsonl (session, topic, stamp, pose). Re-running adds only new frames; several
    sessions can share one folder.

    \b
    Examples:
      semmap annotate extract run.bag --out frames/ --every-m 0.5 --every-deg 15
      semmap annotate extract run2.mcap --out frames/ --every-s 2 --max 200
    """
    from annotate.extract import ExtractSpec, extract_frames

    spec = ExtractSpec(every_m, every_deg, every_s, max_frames, min_sharpness, max_dup_bits)
    bar = Progress("extract", "frame")
    try:
        res = extract_frames(session, out_dir, spec, load_config(config_path), progress=bar)
    finally:
        bar.close()
    if as_json:
        click.echo(json.dumps(res.as_dict(), indent=2))
        return
    why = ", ".join(f"{k} {v}" for k, v in sorted(res.reasons.items())) or "none"
    click.echo(
        f"{res.session}: {res.frames_read} color frames read from {res.topic}; {len(res.new)} new frames ({why}), "
        f"{res.already} already there, {res.blurred} blurred, {res.duplicates} near-duplicates skipped"
        + (f", {res.no_pose} without a pose" if res.no_pose else "")
        + (" (stopped at --max)" if res.stopped_at_max else "")
    )
    click.echo(f"{out_dir}: {res.total_in_folder} frames in manifest.jsonl")


@annotate.command("push", context_settings=CONTEXT)
@click.argument("frames_dir", type=click.Path(exists=True, file_okay=False))
@server_options
@click.option(
    "--labels",
    default=None,
    help="Class list, comma-separated (default: the project's, else the checkpoint's, else the six simulated classes).",
)
@path_option("--weights", "Detector checkpoint: its boxes become predictions (pre-annotations).", exists=True)
@click.option(
    "--score", default=0.5, show_default=True, type=click.FloatRange(0, 1), help="Lowest detector score kept as a pre-annotation."
)
@click.option(
    "--storage",
    type=click.Choice(["auto", "local", "upload"]),
    default="auto",
    show_default=True,
    help="local: the server serves the folder from its LOCAL_FILES_DOCUMENT_ROOT; upload: send the images; auto: local when the folder is under LOCAL_FILES_DOCUMENT_ROOT.",
)
@path_option(
    "--document-root",
    "The server's LOCAL_FILES_DOCUMENT_ROOT as seen from here (default: that environment variable).",
    kind="dir",
)
@device_option()
@click.option("--batch", default=50, show_default=True, type=click.IntRange(1, 100), help="Tasks per import request.")
@json_option()
def push_cmd(
    frames_dir: str,
    url: str,
    project: str,
    api_key: str | None,
    retries: int,
    labels: str | None,
    weights: str | None,
    score: float,
    storage: str,
    document_root: str | None,
    device: str,
    batch: int,
    as_json: bool,
) -> None:
    """Push a frames folder to a Label Studio project, with the detector's boxes as pre-annotations.

    Creates the project (RectangleLabels config from the class list) or reuses the one with that
    exact title. Pushing the same folder again creates no duplicate tasks; a push that failed
    half-way is finished by running it again.

    \b
    Examples:
      export LABEL_STUDIO_API_KEY=...   # Account & Settings in Label Studio
      semmap annotate push frames/ --url http://127.0.0.1:8080 --project lab --labels sofa,chair,desk
      semmap annotate push frames/ --url http://127.0.0.1:8080 --project lab --weights runs/train/sim/best.pt
    """
    from annotate.push import PushSpec, push_frames

    spec = PushSpec(project, parse_labels(labels), weights, storage, document_root, score, batch, device)
    bar = Progress("push", "task")
    with open_client(url, api_key, retries) as client:
        try:
            res = push_frames(frames_dir, client, spec, progress=bar)
        finally:
            bar.close()
    if as_json:
        click.echo(json.dumps(res.as_dict(), indent=2))
        return
    how = "created" if res.created_project else "reused"
    click.echo(f"project {res.project_title!r} (id {res.project_id}, {how}) at {res.url}: labels {', '.join(res.labels)}")
    if res.labels_added:
        click.echo(f"  labels added to its config: {', '.join(res.labels_added)}")
    click.echo(f"  {res.tasks_new} new tasks, {res.tasks_existing} already there ({res.frames} frames; images via {res.storage})")
    if res.model_version:
        left = f", {res.boxes_left_out} boxes of other classes left out" if res.boxes_left_out else ""
        click.echo(
            f"  predictions {res.model_version}: {res.predictions_new} new ({res.boxes} boxes{left}), {res.predictions_kept} kept"
        )
    click.echo(f"  label at {res.url}/projects/{res.project_id}/data")


@annotate.command("pull", context_settings=CONTEXT)
@server_options
@path_option("--out", "Dataset folder to write (replaced if semmap wrote it).", kind="dir", dest="out_dir", required=True)
@click.option("--format", "fmt", type=click.Choice(["coco", "voc"]), default="coco", show_default=True)
@fraction_option("--val", 0.1, "Share of each session's frames for validation (the later ones).", dest="val_fraction")
@fraction_option("--test", 0.1, "Share of each session's frames for testing (the last ones).", dest="test_fraction")
@path_option(
    "--images-root",
    "Where local-files images are on this machine (default: LOCAL_FILES_DOCUMENT_ROOT); else they are downloaded.",
    kind="dir",
)
@json_option()
def pull_cmd(
    url: str,
    project: str,
    api_key: str | None,
    retries: int,
    out_dir: str,
    fmt: str,
    val_fraction: float,
    test_fraction: float,
    images_root: str | None,
    as_json: bool,
) -> None:
    """Export a project's annotations into a COCO or VOC dataset that 'semmap train' reads.

    Keeps the raw export as OUT/labelstudio_export.json; images without boxes stay as negatives;
    splits are contiguous in time per session. Prints the per-class counts and how many tasks are
    still unlabelled.

    \b
    Examples:
      semmap annotate pull --url http://127.0.0.1:8080 --project lab --out data/lab
      semmap annotate pull --url http://127.0.0.1:8080 --project lab --out data/lab_voc --format voc
    """
    from annotate.pull import PullSpec, pull_dataset

    with open_client(url, api_key, retries) as client:
        res, proj = pull_dataset(client, out_dir, PullSpec(project, fmt, val_fraction, test_fraction, images_root))
    if as_json:
        click.echo(json.dumps(res.as_dict(), indent=2))
        return
    click.echo(f"project {proj['title']!r} (id {proj['id']}) at {url.rstrip('/')}:")
    print_dataset(res)
    click.echo(f"raw export: {res.out / 'labelstudio_export.json'}")
    if res.images and res.splits.get("val"):
        click.echo(f"train with: semmap train --data {res.out} --out runs/train/{res.out.name}")
    else:
        click.echo("not enough labelled frames for training yet (it needs a train and a val image)")


@annotate.command("convert", context_settings=CONTEXT)
@click.argument("export_file", type=click.Path(exists=True, dir_okay=False))
@path_option("--out", "Dataset folder to write.", kind="dir", dest="out_dir", required=True)
@click.option("--format", "fmt", type=click.Choice(["coco", "voc"]), default="coco", show_default=True)
@click.option(
    "--images-root",
    envvar="LOCAL_FILES_DOCUMENT_ROOT",
    show_envvar=True,
    default=None,
    type=click.Path(file_okay=False),
    help="Where /data/local-files/?d=PATH images live (Label Studio's LOCAL_FILES_DOCUMENT_ROOT); uploads are looked for under it too.",
)
@click.option("--labels", default=None, help="Class order, comma-separated (default: from --label-config, else sorted names).")
@path_option("--label-config", "The project's labelling config XML (class order, image field).", exists=True)
@fraction_option("--val", 0.1, "Share of each session's frames for validation (the later ones).", dest="val_fraction")
@fraction_option("--test", 0.1, "Share of each session's frames for testing (the last ones).", dest="test_fraction")
@json_option()
def convert_cmd(
    export_file: str,
    out_dir: str,
    fmt: str,
    images_root: str | None,
    labels: str | None,
    label_config: str | None,
    val_fraction: float,
    test_fraction: float,
    as_json: bool,
) -> None:
    """Offline: a Label Studio JSON export -> a COCO or VOC dataset (what 'pull' writes, without a server).

    \b
    Examples:
      semmap annotate convert project-3-export.json --out data/lab --images-root /srv/frames
      semmap annotate convert export.json --out data/lab_voc --format voc --labels sofa,chair,desk
    """
    from annotate.convert import ConvertSpec, convert_export

    spec = ConvertSpec(fmt, val_fraction, test_fraction, parse_labels(labels))
    res = convert_export(export_file, out_dir, spec, images_root, label_config)
    if as_json:
        click.echo(json.dumps(res.as_dict(), indent=2))
        return
    click.echo(f"{export_file}:")
    print_dataset(res)


@annotate.command("propose", context_settings=CONTEXT)
@click.argument("session", type=click.Path(exists=True))
@click.argument("frames_dir", type=click.Path(file_okay=False))
@server_options
@int_option("--span", 15, "Session frames to carry boxes forward and backward.")
@click.option("--every", default=5, show_default=True, type=click.IntRange(min=1), help="Propose every this many session frames.")
@click.option("--storage", type=click.Choice(["auto", "local", "upload"]), default="auto", show_default=True, help="As for push.")
@path_option("--document-root", "As for push.", kind="dir")
@config_option
@json_option()
def propose_cmd(
    session: str,
    frames_dir: str,
    url: str,
    project: str,
    api_key: str | None,
    retries: int,
    span: int,
    every: int,
    storage: str,
    document_root: str | None,
    config_path: str | None,
    as_json: bool,
) -> None:
    """Carry a labeller's boxes to neighbouring frames with MGP and push them as pre-annotations.

    Every labelled task of SESSION seeds frames up to --span frames before and after it; every
    --every-th becomes a task (added to FRAMES_DIR) with the carried boxes as a prediction
    (model version semmap-mgp). Labelled frames are never touched.

    \b
    Example:
      semmap annotate propose run.bag frames/ --url http://127.0.0.1:8080 --project lab --span 15 --every 5
    """
    from annotate.propose import ProposeSpec, propose_frames

    spec = ProposeSpec(project, span, every, storage, document_root)
    bar = Progress("propose", "seed")
    with open_client(url, api_key, retries) as client:
        try:
            res = propose_frames(session, frames_dir, client, spec, load_config(config_path), progress=bar)
        finally:
            bar.close()
    if as_json:
        click.echo(json.dumps(res.as_dict(), indent=2))
        return
    click.echo(
        f"{res.session}: {res.seeds} labelled frames seeded {res.proposals} frames ({res.boxes} boxes); "
        f"{res.tasks_new} new tasks, {res.predictions_new} MGP predictions pushed; "
        f"left alone: {res.skipped_labelled} labelled, {res.skipped_proposed} already proposed"
    )
    if res.frames_added:
        click.echo(f"{frames_dir}: {res.frames_added} proposal frames added to manifest.jsonl")
