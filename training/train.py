"""``semmap train``: SSD training of Light_L (or the VGG16 baseline) with the paper's optimiser settings.

SGD, lr 0.001, momentum 0.9, weight decay 0.0005, batch 16 (the paper's); linear warm-up over the
first ``warmup_iters`` iterations from lr/10, then steps of x0.1 at 2/3 and 5/6 of the epochs
(SSD's schedule). The model runs in channels-last memory layout (about 1.4x faster convolutions on
the CPU). Every epoch appends a row to ``metrics.csv`` (losses, lr, validation VOC mAP@0.5)
and writes ``last.pt`` (weights, optimiser, scheduler, epoch, RNG state: what ``--resume`` reads);
the best validation mAP is kept as ``best.pt``. Several datasets (``data`` a tuple) train together:
their train splits are joined, and the val splits of those that have one (a mined set of hard
examples has none). ``init_weights`` starts from another checkpoint's weights (fine-tuning) with a
fresh optimiser; its path and checksum go into the checkpoints' metadata. At the end ``plots/`` gets the loss curves and the
best model's per-class precision-recall curves and confusion matrix on the validation split. A non-finite loss stops the run with a clear error
and leaves the last good checkpoint in place. Seeds are fixed.
"""

from __future__ import annotations

import csv
import hashlib
import json
import math
import random
import sys
import time
from collections.abc import Callable
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch

from toolkit.detector import IMAGE_MEAN, IMAGE_STD, build_model, load_checkpoint, save_checkpoint
from toolkit.detector.model import LIGHT_L_SIZE_RULE, LIGHT_L_SIZES
from toolkit.devices import resolve_device
from toolkit.errors import InputError, SemmapError, UsageError
from toolkit.files import atomic_write_text
from training.data import (
    DetectionDataset,
    RepeatFactorSampler,
    collate,
    eval_transform,
    has_split,
    load_split,
    repeat_factors,
    ssd_train_transform,
)
from training.evaluate import DetectionSet, coco_map, pr_curve, voc_ap

__all__ = ["TrainSpec", "evaluate_model", "predict_split", "train"]


#: Seconds between two progress lines of an epoch when stderr is not a terminal (a log file).
_LINE_EVERY_S = 10.0


class NonFiniteLossError(SemmapError):
    """Training diverged."""


@dataclass(frozen=True)
class TrainSpec:
    """A training run."""

    data: str | tuple[str, ...]
    out: str
    base_net: str = "light_l"
    epochs: int = 120
    batch: int = 16
    lr: float = 0.001
    momentum: float = 0.9
    weight_decay: float = 0.0005
    warmup_iters: int = 500
    size: int = 300
    device: str = "auto"
    workers: int = 2
    seed: int = 0
    val_split: str = "val"
    train_split: str = "train"
    limit: int | None = None
    init_weights: str | None = None
    repeat_threshold: float = 0.0

    @property
    def datasets(self) -> tuple[str, ...]:
        """The dataset folders (``data`` is one folder or several)."""
        return (self.data,) if isinstance(self.data, str) else tuple(self.data)


def _device(name: str) -> torch.device:
    return torch.device(resolve_device(name, "--device"))


def _seed(seed: int) -> None:
    random.seed(seed)
    np.random.seed(seed)
    torch.manual_seed(seed)


@torch.inference_mode()
def predict_split(model: Any, samples: list[Any], size: int, device: torch.device, batch: int = 16) -> DetectionSet:
    """Run ``model`` on ``samples`` (boxes mapped back to each image's pixels) and pair with their truth."""
    model.eval()
    ds = DetectionDataset(samples, eval_transform(size), keep_difficult=True)
    gts, dets = [], []
    for start in range(0, len(ds), batch):
        items = [ds[k] for k in range(start, min(len(ds), start + batch))]
        outs = model([im.to(device) for im, _ in items])
        for k, o in enumerate(outs):
            s = samples[start + k]
            sx, sy = s.width / size, s.height / size
            b = o["boxes"].cpu().numpy() * np.array([sx, sy, sx, sy])
            dets.append((b, o["labels"].cpu().numpy(), o["scores"].cpu().numpy()))
            gts.append((s.boxes, s.labels, s.difficult))
    return DetectionSet(gts, dets)


def evaluate_model(ds: DetectionSet, classes: list[str]) -> dict[str, Any]:
    """VOC AP@0.5 (all-point and 11-point) per class, their means, and COCO mAP@[.5:.95]."""
    per = {}
    for k, name in enumerate(classes, 1):
        rec, prec, npos = pr_curve(ds, k)
        per[name] = {"ap": voc_ap(rec, prec), "ap_07": voc_ap(rec, prec, use_07=True), "positives": npos}
    have = [v for v in per.values() if v["positives"] > 0]
    coco = coco_map(ds, list(range(1, len(classes) + 1)))
    return {
        "voc_map": float(np.mean([v["ap"] for v in have])) if have else 0.0,
        "voc07_map": float(np.mean([v["ap_07"] for v in have])) if have else 0.0,
        "coco_map": coco["map"],
        "coco_ap50": coco["ap50"],
        "coco_ap75": coco["ap75"],
        "per_class": per,
    }


def _load_data(spec: TrainSpec) -> tuple[list[str], list[Any], str, list[Any], str]:
    """Train samples of every dataset and val samples of those that have a val split (at least one
    must), with their combined fingerprints; every dataset must list the same classes."""
    classes: list[str] | None = None
    train_samples: list[Any] = []
    val_samples: list[Any] = []
    fps_train, fps_val = [], []
    for d in spec.datasets:
        c, samples, fp = load_split(d, spec.train_split)
        if classes is None:
            classes = c
        elif c != classes:
            raise UsageError(f"{d}: classes {c} differ from {classes} of {spec.datasets[0]}")
        train_samples += samples
        fps_train.append(fp)
        if has_split(d, spec.val_split):
            vc, vs, vfp = load_split(d, spec.val_split)
            if vc != classes:
                raise UsageError(f"{d}: the {spec.val_split} split's classes {vc} differ from {classes}")
            val_samples += vs
            fps_val.append(vfp)
    if not val_samples:
        raise UsageError(f"{', '.join(spec.datasets)}: no {spec.val_split} split to validate on")
    assert classes is not None
    return classes, train_samples, "+".join(fps_train), val_samples, "+".join(fps_val)


def _init_from(model: Any, spec: TrainSpec, classes: list[str]) -> dict[str, Any]:
    """Start ``model`` from the weights of ``spec.init_weights`` (fine-tuning); returns what the
    checkpoint's metadata records about it."""
    assert spec.init_weights is not None
    src, src_meta, _ = load_checkpoint(spec.init_weights)
    p = spec.init_weights
    if list(src_meta["classes"]) != list(classes):
        raise UsageError(f"{p}: --init-weights classes {list(src_meta['classes'])} differ from the dataset's {classes}")
    # Light_L's layers do not depend on the input side (only its default boxes do), so a Light_L
    # checkpoint can be fine-tuned at another size in LIGHT_L_SIZES; VGG16's SSD300 cannot.
    size_ok = int(src_meta["input_size"]) == spec.size or spec.base_net == "light_l"
    if src_meta["base_net"] != spec.base_net or not size_ok:
        raise UsageError(
            f"{p}: --init-weights is a {src_meta['base_net']} model at {src_meta['input_size']} px, "
            f"not {spec.base_net} at {spec.size}"
        )
    model.load_state_dict(src.state_dict())
    digest = hashlib.sha256(Path(p).read_bytes()).hexdigest()[:16]
    return {
        "path": str(p),
        "sha256_16": digest,
        "epoch": src_meta.get("epoch"),
        "dataset": src_meta.get("dataset"),
        "input_size": int(src_meta["input_size"]),
    }


def _check_size(spec: TrainSpec) -> None:
    if spec.base_net == "light_l" and spec.size not in LIGHT_L_SIZES:
        raise UsageError(f"--input-size {spec.size}: {LIGHT_L_SIZE_RULE}")
    if spec.base_net == "vgg16" and spec.size != 300:
        raise UsageError(f"--input-size {spec.size}: the VGG16 baseline is SSD300 and takes 300 pixels only")


def _lr_at(it: int, epoch: int, spec: TrainSpec) -> float:
    lr = spec.lr
    if epoch >= math.ceil(spec.epochs * 5 / 6):
        lr *= 0.01
    elif epoch >= math.ceil(spec.epochs * 2 / 3):
        lr *= 0.1
    if it < spec.warmup_iters:
        lr *= 0.1 + 0.9 * it / spec.warmup_iters
    return lr


def train(
    spec: TrainSpec, resume: bool = False, progress: Callable[[str], None] | None = None, command: str | None = None
) -> dict[str, Any]:
    """Train; returns the final summary (also written to ``OUT/summary.json``).

    Raises:
        UsageError: bad dataset or options, ``OUT`` holds a run and ``resume`` is false.
        NonFiniteLossError: the loss became NaN or infinite.
    """
    from tqdm import tqdm

    _check_size(spec)
    out = Path(spec.out)
    last = out / "last.pt"
    if last.exists() and not resume:
        raise UsageError(f"{out}: holds a run (last.pt); pass --resume to continue it or choose another --out")
    out.mkdir(parents=True, exist_ok=True)
    _seed(spec.seed)
    dev = _device(spec.device)
    classes, train_samples, fp_train, val_samples, fp_val = _load_data(spec)
    if spec.limit:
        train_samples, val_samples = train_samples[: spec.limit], val_samples[: max(1, spec.limit // 4)]
    model = build_model(len(classes), spec.base_net, spec.size).to(dev).to(memory_format=torch.channels_last)
    opt = torch.optim.SGD(model.parameters(), lr=spec.lr, momentum=spec.momentum, weight_decay=spec.weight_decay)
    start_epoch, it, best = 0, 0, -1.0
    meta = {
        "classes": classes,
        "input_size": spec.size,
        "mean": IMAGE_MEAN,
        "std": IMAGE_STD,
        "base_net": spec.base_net,
        "command": command,
        "dataset": {"path": str(spec.data) if isinstance(spec.data, str) else list(spec.data), "train": fp_train, "val": fp_val},
        "spec": asdict(spec),
    }
    if spec.init_weights and not (resume and last.exists()):
        meta["init_weights"] = _init_from(model, spec, classes)
    if resume and last.exists():
        model, _, payload = load_checkpoint(last, dev)
        model = model.to(dev).to(memory_format=torch.channels_last)
        opt = torch.optim.SGD(model.parameters(), lr=spec.lr, momentum=spec.momentum, weight_decay=spec.weight_decay)
        try:
            opt.load_state_dict(payload["optimizer"])
            start_epoch, it, best = int(payload["epoch"]) + 1, int(payload["iteration"]), float(payload["best_map"])
            torch.set_rng_state(payload["rng_torch"])
            trained_on = payload["meta"]["dataset"]["train"]
        except (KeyError, TypeError, ValueError, RuntimeError, IndexError) as err:
            why = " ".join(str(err).split())[:100]
            raise InputError(f"{last}: the resume state is damaged ({type(err).__name__}: {why}); start a new run") from None
        if trained_on != fp_train:
            raise UsageError(f"{spec.data}: the dataset changed since {last} was written; start a new run")
    gen = torch.Generator().manual_seed(spec.seed + start_epoch)
    sampler = None
    if spec.repeat_threshold > 0:
        factors, share, per_class = repeat_factors(train_samples, len(classes), spec.repeat_threshold)
        sampler = RepeatFactorSampler(factors, gen)
        if progress:
            shares = ", ".join(f"{c} {s:.3f} x{r:.2f}" for c, s, r in zip(classes, share, per_class, strict=True))
            progress(
                f"repeat-factor sampling (threshold {spec.repeat_threshold:g}): image share and factor per class: {shares}; "
                f"about {factors.sum():.0f} images an epoch instead of {len(train_samples)}"
            )
    loader = torch.utils.data.DataLoader(
        DetectionDataset(train_samples, ssd_train_transform(spec.size)),
        batch_size=spec.batch,
        shuffle=sampler is None,
        sampler=sampler,
        num_workers=spec.workers,
        collate_fn=collate,
        drop_last=len(train_samples) > spec.batch,
        generator=gen,
        persistent_workers=False,
    )
    csv_path = out / "metrics.csv"
    fields = ["epoch", "iterations", "lr", "loss", "loss_cls", "loss_box", "val_voc_map", "val_coco_map", "seconds"]
    if not csv_path.exists():
        atomic_write_text(csv_path, ",".join(fields) + "\n")
    for epoch in range(start_epoch, spec.epochs):
        model.train()
        t0 = time.perf_counter()
        sums = {"loss": 0.0, "loss_cls": 0.0, "loss_box": 0.0}
        n = 0
        # A bar on a terminal; in a log, a plain line at most every _LINE_EVERY_S seconds instead.
        tty = sys.stderr.isatty()
        bar = tqdm(
            loader, desc=f"epoch {epoch + 1}/{spec.epochs}", unit="batch", leave=False, dynamic_ncols=True, disable=not tty
        )
        last_line = time.monotonic()
        for images, targets in bar:
            lr = _lr_at(it, epoch, spec)
            for g in opt.param_groups:
                g["lr"] = lr
            images = [im.to(dev) for im in images]
            targets = [{"boxes": t["boxes"].as_subclass(torch.Tensor).to(dev), "labels": t["labels"].to(dev)} for t in targets]
            losses = model(images, targets)
            loss = losses["classification"] + losses["bbox_regression"]
            if not torch.isfinite(loss):
                raise NonFiniteLossError(
                    f"non-finite loss at epoch {epoch + 1}, iteration {it} (lr {lr:g}); {last if last.exists() else 'no checkpoint'} "
                    "holds the last good state: lower --lr or raise the warm-up"
                )
            opt.zero_grad(set_to_none=True)
            loss.backward()
            opt.step()
            it += 1
            n += 1
            sums["loss"] += float(loss.detach())
            sums["loss_cls"] += float(losses["classification"].detach())
            sums["loss_box"] += float(losses["bbox_regression"].detach())
            bar.set_postfix(loss=f"{sums['loss'] / n:.3f}", lr=f"{lr:.2g}")
            if not tty and progress and time.monotonic() - last_line >= _LINE_EVERY_S:
                last_line = time.monotonic()
                progress(f"epoch {epoch + 1}/{spec.epochs}: batch {n}/{bar.total}, loss {sums['loss'] / n:.3f}, lr {lr:.2g}")
        bar.close()
        ev = evaluate_model(predict_split(model, val_samples, spec.size, dev), classes)
        row = [epoch + 1, it, f"{lr:.6g}"] + [f"{sums[k] / max(n, 1):.5f}" for k in ("loss", "loss_cls", "loss_box")]
        row += [f"{ev['voc_map']:.5f}", f"{ev['coco_map']:.5f}", f"{time.perf_counter() - t0:.1f}"]
        with csv_path.open("a") as f:
            csv.writer(f).writerow(row)
        extra = {
            "optimizer": opt.state_dict(),
            "epoch": epoch,
            "iteration": it,
            "best_map": max(best, ev["voc_map"]),
            "rng_torch": torch.get_rng_state(),
            "val": {k: v for k, v in ev.items() if k != "per_class"},
        }
        if ev["voc_map"] > best:
            best = ev["voc_map"]
            save_checkpoint(out / "best.pt", model, {**meta, "epoch": epoch + 1, "val": extra["val"]})
        save_checkpoint(last, model, meta, extra)
        if progress:
            progress(f"epoch {epoch + 1}: loss {sums['loss'] / max(n, 1):.3f}, val VOC mAP {ev['voc_map']:.3f} (best {best:.3f})")
    best_model, _, _ = load_checkpoint(out / "best.pt", dev)
    ds_val = predict_split(best_model.to(dev), val_samples, spec.size, dev)
    from training.plots import plot_confusion, plot_losses, plot_pr_curves

    plots = out / "plots"
    plots.mkdir(exist_ok=True)
    plot_losses(csv_path, plots / "losses.png")
    plot_pr_curves(ds_val, classes, plots / "pr_val.png")
    plot_confusion(ds_val, classes, plots / "confusion_val.png")
    summary = {"out": str(out), "epochs": spec.epochs, "iterations": it, "best_val_voc_map": best, "classes": classes}
    atomic_write_text(out / "summary.json", json.dumps(summary, indent=1) + "\n")
    return summary
