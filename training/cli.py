"""``semmap train``, ``semmap eval detect``, ``semmap export``."""

from __future__ import annotations

import sys

import click

from toolkit.cli.core import write_json_or_echo
from toolkit.cli.main import CONTEXT


@click.command("train", context_settings=CONTEXT)
@click.option("--data", required=True, type=click.Path(exists=True, file_okay=False), help="COCO or VOC dataset folder.")
@click.option("--out", default="runs/train/light_l", show_default=True, type=click.Path(file_okay=False), help="Run folder.")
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
@click.option("--device", type=click.Choice(["auto", "cpu", "cuda"]), default="auto", show_default=True)
@click.option("--workers", default=2, show_default=True, type=click.IntRange(min=0), help="Data-loading processes.")
@click.option("--seed", default=0, show_default=True, type=int)
@click.option("--limit", default=None, type=click.IntRange(min=1), help="Use only the first N training images (smoke runs).")
@click.option("--resume", is_flag=True, help="Continue the run in --out from its last.pt.")
def train(
    data: str,
    out: str,
    base_net: str,
    epochs: int,
    batch: int,
    lr: float,
    warmup_iters: int,
    device: str,
    workers: int,
    seed: int,
    limit: int | None,
    resume: bool,
) -> None:
    """Train the SSD detector (Light_L base, or the VGG16 baseline) on a COCO or VOC dataset.

    SGD with momentum 0.9 and weight decay 0.0005; warm-up, then x0.1 at 2/3 and 5/6 of the
    epochs; SSD augmentation. Writes metrics.csv, last.pt (resumable) and best.pt (best val mAP).

    \b
    Examples:
      semmap train --data data/sim --epochs 120 --out runs/train/sim
      semmap train --data data/sim --out runs/train/sim --resume
      semmap train --data data/sim --base-net vgg16 --epochs 30 --out runs/train/vgg
    """
    from training.train import TrainSpec
    from training.train import train as run

    spec = TrainSpec(
        data=data, out=out, base_net=base_net, epochs=epochs, batch=batch, lr=lr, warmup_iters=warmup_iters,
        device=device, workers=workers, seed=seed, limit=limit,
    )  # fmt: skip
    summary = run(spec, resume=resume, progress=lambda m: click.echo(m, err=True), command=" ".join(["semmap", *sys.argv[1:]]))
    click.echo(f"best val VOC mAP@0.5 {summary['best_val_voc_map']:.3f}; checkpoints in {summary['out']} (best.pt, last.pt)")


@click.command("detect", context_settings=CONTEXT)
@click.option("--weights", default=None, type=click.Path(dir_okay=False), help="Checkpoint (default: the bundled model).")
@click.option("--data", default=None, type=click.Path(exists=True, file_okay=False), help="COCO or VOC dataset folder to score.")
@click.option("--split", default="test", show_default=True)
@click.option(
    "--images",
    "images_dir",
    default=None,
    type=click.Path(exists=True, file_okay=False),
    help="Unlabelled images to draw detections on (not scored).",
)
@click.option("--device", type=click.Choice(["auto", "cpu", "cuda"]), default="auto", show_default=True)
@click.option(
    "--runtime", type=click.Choice(["torch", "onnxruntime"]), default="torch", show_default=True, help="Inference runtime."
)
@click.option(
    "--plots", "plots_dir", default=None, type=click.Path(file_okay=False), help="Write PR curves and the confusion matrix here."
)
@click.option(
    "--draw", "draw_path", default=None, type=click.Path(dir_okay=False), help="Draw detections on up to 12 images into this PNG."
)
@click.option(
    "--score",
    default=0.5,
    show_default=True,
    type=click.FloatRange(0, 1),
    help="Score threshold for --draw and the confusion matrix.",
)
@click.option("--json", "as_json", is_flag=True, help="Print the report as JSON.")
@click.option("--out", type=click.Path(dir_okay=False), default=None, help="Write the JSON report here.")
def eval_cmd(
    weights: str | None,
    data: str | None,
    split: str,
    images_dir: str | None,
    device: str,
    runtime: str,
    plots_dir: str | None,
    draw_path: str | None,
    score: float,
    as_json: bool,
    out: str | None,
) -> None:
    """Evaluate a detector: VOC mAP@0.5 (all-point and VOC07 11-point) per class and COCO mAP@[.5:.95].

    With --images instead of --data, the detections on unlabelled images are only drawn (--draw).

    \b
    Examples:
      semmap eval detect --weights runs/train/sim/best.pt --data data/sim --split test --json
      semmap eval detect --data data/sim --plots runs/eval/plots --draw runs/eval/test.png
      semmap eval detect --images photos/ --draw photos_detected.png
    """
    from training.evaluate_cli import run_eval

    run_eval(weights, data, split, images_dir, device, runtime, plots_dir, draw_path, score, as_json, out)


@click.command("detect", context_settings=CONTEXT)
@click.option(
    "--weights",
    default=None,
    type=click.Path(exists=True, dir_okay=False),
    help="Trained Light_L checkpoint (default: random weights).",
)
@click.option("--batch", default=8, show_default=True, type=click.IntRange(min=1), help="Batched case size.")
@click.option("--min-seconds", default=3.0, show_default=True, type=float, help="Time each case for at least this long.")
@click.option("--no-vgg", is_flag=True, help="Skip the VGG16 baseline.")
@click.option("--json", "as_json", is_flag=True, help="Print JSON (the default when --out is not given).")
@click.option("--out", type=click.Path(dir_okay=False), default=None, help="Write the JSON here.")
def bench_detect(weights: str | None, batch: int, min_seconds: float, no_vgg: bool, as_json: bool, out: str | None) -> None:
    """Frames/s of Light_L and the VGG16 baseline (whole model), batch 1 and batched, with params and GFLOPs.

    \b
    Example:
      semmap bench detect --weights runs/train/sim/best.pt --out bench_detect.json
    """
    from training.bench import bench_detect as run

    write_json_or_echo(run(weights, batch, min_seconds, not no_vgg), out)


@click.command("export", context_settings=CONTEXT)
@click.option("--weights", required=True, type=click.Path(exists=True, dir_okay=False), help="Checkpoint to export.")
@click.option("--format", "fmt", type=click.Choice(["onnx"]), default="onnx", show_default=True)
@click.option("--out", default=None, type=click.Path(dir_okay=False), help="Output file (default: <weights>.onnx).")
@click.option("--opset", default=18, show_default=True, type=click.IntRange(min=13))
def export(weights: str, fmt: str, out: str | None, opset: int) -> None:
    """Export a detector checkpoint's network to ONNX (dynamic batch; classes and input size in its metadata).

    The ONNX graph is the network (normalised 300x300 input -> class logits, box offsets); semmap's
    ONNX Runtime path (--runtime onnxruntime) adds the same pre- and post-processing as torch.

    \b
    Example:
      semmap export --weights runs/train/sim/best.pt --format onnx
    """
    from pathlib import Path

    from toolkit.detector import export_onnx

    target = Path(out) if out else Path(weights).with_suffix(".onnx")
    export_onnx(weights, target, opset)
    click.echo(f"wrote {target} ({target.stat().st_size / 1e6:.1f} MB, {fmt}, opset {opset})")
