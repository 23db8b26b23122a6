"""Pictures of a training run and an evaluation: loss curves, per-class precision-recall, confusion
matrix, and detections drawn on images."""

from __future__ import annotations

import csv
from pathlib import Path
from typing import Any

import numpy as np

from toolkit.files import atomic_output
from training.evaluate import DetectionSet, iou_matrix, pr_curve, voc_ap

__all__ = ["confusion", "draw_detections", "plot_confusion", "plot_losses", "plot_pr_curves"]


def _plt() -> Any:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def _save(fig: Any, path: Path) -> Path:
    with atomic_output(path) as tmp:
        fig.savefig(tmp, dpi=90, format="png")
    _plt().close(fig)
    return path


def plot_losses(metrics_csv: str | Path, out: str | Path) -> Path:
    """Training losses per epoch and the validation mAP, from ``metrics.csv``."""
    plt = _plt()
    with Path(metrics_csv).open() as f:
        rows = list(csv.DictReader(f))
    ep = [int(r["epoch"]) for r in rows]
    fig, ax = plt.subplots(figsize=(8, 4.5))
    for key, style in (("loss", "-"), ("loss_cls", "--"), ("loss_box", ":")):
        ax.plot(ep, [float(r[key]) for r in rows], style, label=key)
    ax.set_xlabel("epoch")
    ax.set_ylabel("training loss")
    ax2 = ax.twinx()
    ax2.plot(ep, [float(r["val_voc_map"]) for r in rows], "o-", color="tab:red", ms=3, label="val VOC mAP@0.5")
    ax2.plot(ep, [float(r["val_coco_map"]) for r in rows], "s-", color="tab:purple", ms=3, label="val COCO mAP")
    ax2.set_ylim(0, 1)
    ax2.set_ylabel("mAP")
    lines = ax.get_legend_handles_labels()[0] + ax2.get_legend_handles_labels()[0]
    labels = ax.get_legend_handles_labels()[1] + ax2.get_legend_handles_labels()[1]
    ax.legend(lines, labels, loc="center right", fontsize=8)
    ax.set_title("training")
    fig.tight_layout()
    return _save(fig, Path(out))


def plot_pr_curves(ds: DetectionSet, classes: list[str], out: str | Path) -> Path:
    """VOC precision-recall curve (IoU 0.5) of every class, AP in the legend."""
    plt = _plt()
    fig, ax = plt.subplots(figsize=(6.5, 5))
    for k, name in enumerate(classes, 1):
        rec, prec, npos = pr_curve(ds, k)
        if npos == 0:
            continue
        ax.plot(rec, prec, label=f"{name} (AP {voc_ap(rec, prec):.3f}, {npos} GT)")
    ax.set_xlim(0, 1)
    ax.set_ylim(0, 1.02)
    ax.set_xlabel("recall")
    ax.set_ylabel("precision")
    ax.legend(fontsize=8, loc="lower left")
    ax.set_title("precision-recall, IoU 0.5")
    fig.tight_layout()
    return _save(fig, Path(out))


def confusion(ds: DetectionSet, n_classes: int, score: float = 0.5, iou: float = 0.5) -> np.ndarray:
    """``(C+1, C+1)`` counts: rows true class (last row: background = false positives), columns the
    predicted class (last column: missed). Each detection with ``score`` or more takes the best
    unmatched ground truth it overlaps by ``iou`` or more, whatever its class."""
    m = np.zeros((n_classes + 1, n_classes + 1), int)
    for (gb, gl, gd), (db, dl, dsc) in zip(ds.gt, ds.det, strict=True):
        keep = dsc >= score
        db, dl = db[keep], dl[keep]
        order = np.argsort(-dsc[keep], kind="stable")
        ious = iou_matrix(db, gb)
        used = np.zeros(len(gb), bool)
        for k in order:
            j = int(np.argmax(np.where(used, -1, ious[k]))) if len(gb) else -1
            if j >= 0 and not used[j] and ious[k, j] >= iou:
                used[j] = True
                if not gd[j]:
                    m[gl[j] - 1, dl[k] - 1] += 1
            else:
                m[n_classes, dl[k] - 1] += 1
        for j in np.nonzero(~used & ~gd)[0]:
            m[gl[j] - 1, n_classes] += 1
    return m


def plot_confusion(ds: DetectionSet, classes: list[str], out: str | Path, score: float = 0.5) -> Path:
    """The confusion matrix as a picture (counts in the cells)."""
    plt = _plt()
    m = confusion(ds, len(classes), score)
    names = [*classes, "background"]
    fig, ax = plt.subplots(figsize=(7, 6))
    ax.imshow(np.log1p(m), cmap="Blues")
    for i in range(m.shape[0]):
        for j in range(m.shape[1]):
            ax.text(j, i, str(m[i, j]), ha="center", va="center", fontsize=8, color="black")
    ax.set_xticks(range(len(names)), [*classes, "missed"], rotation=45, ha="right")
    ax.set_yticks(range(len(names)), names)
    ax.set_xlabel("predicted")
    ax.set_ylabel("true")
    ax.set_title(f"confusion at score >= {score}, IoU >= 0.5")
    fig.tight_layout()
    return _save(fig, Path(out))


def draw_detections(
    images: list[np.ndarray], dets: list[Any], out: str | Path, titles: list[str] | None = None, cols: int = 3
) -> Path:
    """A grid of RGB images with their :class:`~toolkit.records.Detections` drawn (propagated boxes dashed)."""
    plt = _plt()
    from matplotlib.patches import Rectangle

    rows = (len(images) + cols - 1) // cols
    fig, axes = plt.subplots(rows, cols, figsize=(5.2 * cols, 3.6 * rows), squeeze=False)
    palette = plt.get_cmap("tab10")
    for k, ax in enumerate(axes.ravel()):
        ax.axis("off")
        if k >= len(images):
            continue
        ax.imshow(images[k])
        d = dets[k]
        for b, lab, s, prop in zip(d.boxes_xyxy, d.names, d.scores, d.propagated, strict=True):
            c = palette(sum(map(ord, lab)) % 10)
            ax.add_patch(Rectangle((b[0], b[1]), b[2] - b[0], b[3] - b[1], fill=False, lw=2, ec=c, ls="--" if prop else "-"))
            ax.text(
                b[0] + 2, b[1] + 2, f"{lab} {s:.2f}", va="top", fontsize=7, color="white", bbox={"fc": c, "ec": "none", "pad": 1}
            )
        if titles:
            ax.set_title(titles[k], fontsize=8)
    fig.tight_layout()
    return _save(fig, Path(out))
