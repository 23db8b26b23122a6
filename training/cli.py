"""``semmap train``, ``semmap eval detect``, ``semmap export``."""

from __future__ import annotations

from typing import Any

import click

from toolkit.cli.main import CONTEXT
from toolkit.cli.options import (
    command_line,
    config_option,
    device_option,
    json_option,
    json_out_options,
    min_seconds_option,
    path_option,
    rounds_option,
    runtime_option,
    weights_option,
    write_json_or_echo,
)


@click.command("train", context_settings=CONTEXT)
@click.option(
    "--data",
    required=True,
    multiple=True,
    type=click.Path(exists=True, file_okay=False),
    help="COCO or VOC dataset folder; repeat to train on several (val: those with a val split).",
)
@path_option("--out", "Run folder.", kind="dir", default="runs/train/light_l")
@click.option("--base-net", type=click.Choice(["light_l", "vgg16"]), default="light_l", show_default=True)
@click.option("--epochs", default=120, show_default=True, type=click.IntRange(min=1))
@click.option("--batch", default=16, show_default=True, type=click.IntRange(min=1), help="Batch size (the paper: 16).")
@click.option(
    "--lr",
    default=0.001,
    show_default=True,
    type=click.FloatRange(min=0, min_open=True),
    help="Base learning rate (the paper: 0.001).",
)
@click.option("--warmup-iters", default=500, show_default=True, type=click.IntRange(min=0), help="Linear warm-up iterations.")
@click.option(
    "--input-size",
    "size",
    default=300,
    show_default=True,
    type=click.IntRange(min=32),
    help="Network input side in pixels (SSD300: 300; Light_L takes 268-331, smaller is faster).",
)
@device_option()
@click.option("--workers", default=2, show_default=True, type=click.IntRange(min=0), help="Data-loading processes.")
@click.option("--seed", default=0, show_default=True, type=int)
@click.option("--limit", default=None, type=click.IntRange(min=1), help="Use only the first N training images (smoke runs).")
@path_option("--init-weights", "Start from this checkpoint's weights (fine-tuning; same classes and base net).", exists=True)
@click.option(
    "--repeat-threshold",
    default=0.0,
    show_default=True,
    type=click.FloatRange(0, 1),
    help="Repeat-factor sampling: an image whose rarest class is in a share f of the images below this is seen "
    "sqrt(threshold / f) times an epoch on average (0 = every image once).",
)
@click.option("--resume", is_flag=True, help="Continue the run in --out from its last.pt.")
def train(data: tuple[str, ...], resume: bool, **opts: Any) -> None:
    """Train the SSD detector (Light_L base, or the VGG16 baseline) on a COCO or VOC dataset.

    SGD with momentum 0.9 and weight decay 0.0005; warm-up, then x0.1 at 2/3 and 5/6 of the
    epochs; SSD augmentation. Writes metrics.csv, last.pt (resumable) and best.pt (best val mAP).

    \b
    Examples:
      semmap train --data data/sim --epochs 120 --out runs/train/sim
      semmap train --data data/sim --out runs/train/sim --resume
      semmap train --data data/sim --base-net vgg16 --epochs 30 --out runs/train/vgg
      semmap train --data data/sim --data data/hard --init-weights best.pt --epochs 6 --out runs/train/hard
      semmap train --data data/sim --init-weights best.pt --input-size 268 --epochs 3 --out runs/train/s268
      semmap train --data data/sim --init-weights best.pt --repeat-threshold 0.2 --epochs 2 --out runs/train/rfs
    """
    from training.train import TrainSpec
    from training.train import train as run

    spec = TrainSpec(data=data[0] if len(data) == 1 else data, **opts)
    summary = run(spec, resume=resume, progress=lambda m: click.echo(m, err=True), command=command_line())
    click.echo(f"best val VOC mAP@0.5 {summary['best_val_voc_map']:.3f}; checkpoints in {summary['out']} (best.pt, last.pt)")


@click.command("detect", context_settings=CONTEXT)
@weights_option(exists=False)
@path_option("--data", "COCO or VOC dataset folder to score.", kind="dir", exists=True)
@click.option("--split", default="test", show_default=True)
@path_option("--images", "Unlabelled images to draw detections on (not scored).", kind="dir", dest="images_dir", exists=True)
@device_option()
@runtime_option()
@path_option("--plots", "Write PR curves and the confusion matrix here.", kind="dir", dest="plots_dir")
@path_option("--draw", "Draw detections on up to 12 images into this PNG.", dest="draw_path")
@click.option(
    "--score",
    default=0.5,
    show_default=True,
    type=click.FloatRange(0, 1),
    help="Score threshold for --draw and the confusion matrix.",
)
@click.option("--flip-tta", is_flag=True, help="Also detect on each mirror image and merge the boxes (detector.flip_tta).")
@json_out_options
def eval_cmd(**opts: Any) -> None:
    """Evaluate a detector: VOC mAP@0.5 (all-point and VOC07 11-point) per class and COCO mAP@[.5:.95].

    With --images instead of --data, the detections on unlabelled images are only drawn (--draw).

    \b
    Examples:
      semmap eval detect --weights runs/train/sim/best.pt --data data/sim --split test --json
      semmap eval detect --data data/sim --plots runs/eval/plots --draw runs/eval/test.png
      semmap eval detect --images photos/ --draw photos_detected.png
    """
    from training.evaluate_cli import run_eval

    run_eval(**opts)


@click.command("detect", context_settings=CONTEXT)
@weights_option("Trained Light_L checkpoint (default: random weights).")
@click.option("--batch", default=8, show_default=True, type=click.IntRange(min=1), help="Batched case size.")
@min_seconds_option(3.0)
@click.option("--no-vgg", is_flag=True, help="Skip the VGG16 baseline.")
@rounds_option("Time semmap's runtimes this many times, interleaved; each figure is the median (for a shared machine).")
@json_out_options
def bench_detect(
    weights: str | None, batch: int, min_seconds: float, no_vgg: bool, rounds: int, as_json: bool, out: str | None
) -> None:
    """Frames/s of Light_L and the VGG16 baseline (whole model), batch 1 and batched, with params and GFLOPs.

    \b
    Example:
      semmap bench detect --weights runs/train/sim/best.pt --out bench_detect.json
    """
    from training.bench import bench_detect as run

    write_json_or_echo(run(weights, batch, min_seconds, not no_vgg, rounds=rounds), out, as_json)


@click.command("export", context_settings=CONTEXT)
@weights_option("Checkpoint to export.", required=True)
@click.option("--format", "fmt", type=click.Choice(["onnx"]), default="onnx", show_default=True)
@path_option("--out", "Output file (default: <weights>.onnx, with --int8 <weights>.int8.onnx).")
@click.option("--opset", default=18, show_default=True, type=click.IntRange(min=13))
@click.option("--int8", is_flag=True, help="Quantise to 8 bits (int8 weights, uint8 activations), calibrated on --calibration.")
@path_option("--calibration", "Dataset (VOC or COCO layout) whose images calibrate --int8.", kind="dir", exists=True)
@click.option("--calibration-split", default="val", show_default=True, help="The dataset split the calibration images come from.")
@click.option(
    "--calibration-images",
    default=200,
    show_default=True,
    type=click.IntRange(min=1),
    help="How many images, spread evenly over the split.",
)
def export(
    weights: str,
    fmt: str,
    out: str | None,
    opset: int,
    int8: bool,
    calibration: str | None,
    calibration_split: str,
    calibration_images: int,
) -> None:
    """Export a detector checkpoint's network to ONNX (dynamic batch; classes and input size in its metadata).

    The ONNX graph is the network (normalised 300x300 input -> class logits, box offsets); semmap's
    ONNX Runtime path (--runtime onnxruntime) adds the same pre- and post-processing as torch.

    With --int8 the convolutions run on 8-bit integers (the first ones, over 3 and 8 channels, stay
    float): about 1.4x the float export's frames/s on a 2-core CPU. --runtime onnxruntime-int8 runs a
    checkpoint's <weights>.int8.onnx (--weights X.int8.onnx --runtime onnxruntime any export as it
    is). Calibrate on images like the robot's, not on the ones you evaluate on.

    \b
    Example:
      semmap export --weights runs/train/sim/best.pt --format onnx
      semmap export --weights runs/train/sim/best.pt --int8 --calibration data/sim --calibration-split val
    """
    from pathlib import Path

    from toolkit.detector import export_onnx
    from toolkit.errors import UsageError

    if not int8:
        if calibration is not None:
            raise UsageError("--calibration calibrates --int8; give --int8 too, or leave --calibration out")
        target = Path(out) if out else Path(weights).with_suffix(".onnx")
        export_onnx(weights, target, opset)
        click.echo(f"wrote {target} ({target.stat().st_size / 1e6:.1f} MB, {fmt}, opset {opset})")
        return
    if calibration is None:
        raise UsageError("--int8 needs --calibration DATASET: images to measure the activations' ranges on")
    import numpy as np

    from toolkit.detector.quantize import quantize_onnx
    from training.data import load_split, read_rgb

    _, samples, fingerprint = load_split(calibration, calibration_split)
    picks = np.unique(np.linspace(0, len(samples) - 1, min(calibration_images, len(samples))).round().astype(int))
    images = [read_rgb(samples[i].image) for i in picks]
    target = Path(out) if out else Path(weights).with_suffix(".int8.onnx")
    q = quantize_onnx(weights, target, images, opset=opset)
    click.echo(
        f"wrote {target} ({target.stat().st_size / 1e6:.1f} MB, onnx int8, opset {opset}; calibrated on {len(images)} "
        f"{calibration_split} images of {calibration} [{fingerprint}]; float: {len(q.float_convolutions)} convolutions, "
        f"int8: {q.integer_convolutions})"
    )


@click.command("mine", context_settings=CONTEXT)
@click.argument("sessions", nargs=-1, required=True, type=click.Path(exists=True))
@path_option("--out", "Dataset folder to write the hard frames into.", kind="dir", required=True)
@weights_option()
@config_option
@click.option("--score", default=0.5, show_default=True, type=click.FloatRange(0, 1), help="Boxes at least this confident count.")
@click.option(
    "--kinds", type=click.Choice(["both", "fp", "miss"]), default="both", show_default=True, help="Errors that make a frame hard."
)
@click.option("--min-gap", default=5, show_default=True, type=click.IntRange(min=1), help="Frames between two kept frames.")
@click.option("--max-per-session", default=100, show_default=True, type=click.IntRange(min=1), help="Frames kept per session.")
@click.option("--every", default=1, show_default=True, type=click.IntRange(min=1), help="Look at every N-th frame.")
@device_option()
@runtime_option()
@click.option("--force", is_flag=True, help="Replace OUT if it holds something else.")
@json_option()
def mine(
    sessions: tuple[str, ...],
    out: str,
    weights: str | None,
    config_path: str | None,
    device: str,
    runtime: str,
    force: bool,
    as_json: bool,
    **spec_opts: Any,
) -> None:
    """Mine hard examples from simulated sessions: the frames where the detector is wrong, with their true boxes.

    Every frame of each SESSION (with its SESSION.truth.json) goes through the detector; frames
    with false positives or missed objects are written to OUT as a dataset (VOC and COCO, one train
    split, every true object annotated), at least --min-gap frames apart. Fine-tune on it together
    with the original images. An interrupted run resumes.

    \b
    Examples:
      semmap mine sim/r1.bag sim/r2.bag --out data/hard
      semmap train --data data/sim --data data/hard --init-weights toolkit/data/light_l_sim.pt \\
          --epochs 6 --lr 0.001 --out runs/train/hard
    """
    import hashlib
    import json
    import sys

    from tqdm import tqdm

    from toolkit.config import load_config
    from toolkit.detector import BUNDLED_WEIGHTS, Detector
    from training.mine import MineSpec, mine_sessions

    cfg = load_config(config_path)
    wpath = weights or str(BUNDLED_WEIGHTS)
    spec = MineSpec(**spec_opts)
    det = Detector(wpath, device, spec.score, runtime, cfg.detector.nms_iou, cfg.detector.max_detections)
    wid = hashlib.sha256(open(wpath, "rb").read()).hexdigest()[:16]  # noqa: SIM115
    bar = tqdm(desc="mine", unit="frame", dynamic_ncols=True, leave=False, mininterval=0.1 if sys.stderr.isatty() else 10.0)
    try:
        res = mine_sessions(
            list(sessions), out, det, spec, config=cfg, weights_id=wid, overwrite=force,
            progress=lambda m: tqdm.write(m, file=sys.stderr), tick=lambda: bar.update(1),
            command=command_line(),
        )  # fmt: skip
    finally:
        bar.close()
    d = res.as_dict()
    if as_json:
        click.echo(json.dumps(d, indent=2))
        return
    t = d["totals"]
    click.echo(
        f"{t['hard_frames']} of {t['frames']} frames wrong in {len(d['sessions'])} sessions; kept {d['images']} images "
        f"({d['objects']} boxes) in {out}: {t['fp_background']} background and {t['fp_class']} confusion false positives, "
        f"{t['missed']} misses"
    )
