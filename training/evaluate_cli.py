"""The work behind ``semmap eval detect`` (scoring a dataset split, or drawing on unlabelled images)."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import click
import numpy as np

from toolkit.cli.options import write_json_or_echo
from toolkit.detector import BUNDLED_WEIGHTS, Detector
from toolkit.devices import resolve_device
from toolkit.errors import UsageError
from toolkit.records import Detections
from training.data import load_split, read_rgb
from training.evaluate import DetectionSet, pr_curve
from training.plots import draw_detections, plot_confusion, plot_pr_curves
from training.train import evaluate_model

__all__ = ["evaluate_detector", "run_eval", "score_split"]

Raw = tuple[np.ndarray, np.ndarray, np.ndarray]


def _run(det: Detector, paths: list[Path]) -> list[Raw]:
    res = []
    for start in range(0, len(paths), 8):
        res.extend(det.candidates([read_rgb(p) for p in paths[start : start + 8]]))
    return res


def _as_dets(det: Detector, raw: Raw, score: float) -> Detections:
    b, lab, s = raw
    keep = s >= score
    return Detections(
        b[keep].astype(np.float32),
        lab[keep].astype(np.int64) - 1,
        s[keep].astype(np.float32),
        np.zeros(int(keep.sum()), bool),
        tuple(det.classes),
    )


def score_split(
    det: Detector, data: str | Path, split: str, weights: str | Path, runtime: str
) -> tuple[dict[str, Any], DetectionSet, list[Any], list[Raw]]:
    """The detector on one split of a dataset: the ``eval detect`` report (VOC and COCO mAP,
    per-class AP; then the weights, runtime, data, split, images and the dataset fingerprint), the
    detections, the samples and the raw candidates."""
    classes, samples, fingerprint = load_split(data, split)
    if classes != det.classes:
        raise UsageError(f"{data}: classes {classes} differ from the checkpoint's {det.classes}")
    raws = _run(det, [s.image for s in samples])
    ds = DetectionSet([(s.boxes, s.labels, s.difficult) for s in samples], raws)
    rep = evaluate_model(ds, classes)
    rep.update(
        {
            "weights": str(weights),
            "runtime": runtime,
            "flip_tta": det.flip_tta,
            "data": str(data),
            "split": split,
            "images": len(samples),
            "dataset_fingerprint": fingerprint,
        }
    )
    return rep, ds, samples, raws


def evaluate_detector(weights: str | Path, data: str | Path, split: str = "test", runtime: str = "torch") -> dict[str, Any]:
    """What ``semmap eval detect --json`` reports, plus ``pr_curves``: per class the VOC
    precision-recall curve at IoU 0.5 (at most 200 points)."""
    det = Detector(weights, "auto", 0.0, runtime)
    rep, ds, _, _ = score_split(det, data, split, weights, runtime)
    curves = {}
    for k, name in enumerate(det.classes, 1):
        rec, prec, _ = pr_curve(ds, k)
        idx = np.unique(np.linspace(0, len(rec) - 1, min(len(rec), 200)).round().astype(int)) if len(rec) else np.zeros(0, int)
        curves[name] = {
            "recall": [round(float(rec[i]), 4) for i in idx],
            "precision": [round(float(prec[i]), 4) for i in idx],
            "ap": rep["per_class"][name]["ap"],
        }
    rep["pr_curves"] = curves
    return rep


def run_eval(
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
    flip_tta: bool = False,
) -> None:
    """See ``semmap eval detect --help``."""
    if (data is None) == (images_dir is None):
        raise UsageError("give exactly one of --data (score a dataset) or --images (draw on unlabelled images)")
    path = weights or str(BUNDLED_WEIGHTS)
    det = Detector(path, resolve_device(device, "--device"), 0.0, runtime, flip_tta=flip_tta)
    if images_dir is not None:
        paths = sorted(p for p in Path(images_dir).rglob("*") if p.suffix.lower() in (".jpg", ".jpeg", ".png"))[:12]
        if not paths:
            raise UsageError(f"{images_dir}: no .jpg or .png images")
        raws = _run(det, paths)
        target = Path(draw_path or "detections.png")
        draw_detections([read_rgb(p) for p in paths], [_as_dets(det, r, score) for r in raws], target, [p.name for p in paths])
        click.echo(f"wrote {target} ({len(paths)} images, score >= {score})")
        return
    assert data is not None
    rep, ds, samples, raws = score_split(det, data, split, path, runtime)
    classes = det.classes
    if plots_dir:
        Path(plots_dir).mkdir(parents=True, exist_ok=True)
        plot_pr_curves(ds, classes, Path(plots_dir) / f"pr_{split}.png")
        plot_confusion(ds, classes, Path(plots_dir) / f"confusion_{split}.png", score)
    if draw_path:
        n = min(12, len(samples))
        dets = [_as_dets(det, r, score) for r in raws[:n]]
        draw_detections([read_rgb(s.image) for s in samples[:n]], dets, Path(draw_path), [s.image.name for s in samples[:n]])
    if as_json or out:
        write_json_or_echo(rep, out, as_json)
        return
    click.echo(f"{path} on {data} [{split}, {len(samples)} images, {runtime}]")
    click.echo(f"  {'class':10s} {'AP@0.5':>7s} {'AP07':>7s} {'GT':>6s}")
    for name, v in rep["per_class"].items():
        click.echo(f"  {name:10s} {v['ap']:7.3f} {v['ap_07']:7.3f} {v['positives']:6d}")
    click.echo(f"  VOC mAP@0.5 {rep['voc_map']:.3f}  VOC07 {rep['voc07_map']:.3f}  COCO mAP@[.5:.95] {rep['coco_map']:.3f}")
