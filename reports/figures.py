"""The report's pictures, drawn with matplotlib (Agg) at fixed pixel sizes and written atomically.

- :func:`training_curves`: losses and validation mAP per epoch from ``metrics.csv``;
- :func:`pr_curves`: per-class precision-recall curves from an evaluation's ``pr_curves``;
- :func:`repair_before_after`: raw and repaired depth of a few real frames (the paper's Fig. 8);
- :func:`mgp_strip`: consecutive frames, the detector's boxes above and the boxes after MGP below
  (the paper's Fig. 10);
- :func:`stage_bars`: milliseconds per frame and pipeline stage for each replay run.
"""

from __future__ import annotations

import struct
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from reports.document import Figure
from toolkit.files import atomic_output

__all__ = [
    "FIXED_SIZES",
    "StripFrame",
    "class_color",
    "mgp_strip",
    "png_size",
    "pr_curves",
    "repair_before_after",
    "stage_bars",
    "training_curves",
]

# Pixel sizes of the figures whose size does not depend on the data.
FIXED_SIZES = {"training": (1200, 450), "pr": (1000, 560), "repair": (1280, 600)}
DPI = 100
_PALETTE = ["#e6194b", "#3cb44b", "#4363d8", "#f58231", "#911eb4", "#00b8b8", "#9a6324", "#808000", "#f032e6", "#469990"]
STAGES = ("read", "repair", "detect", "mgp", "localise", "fusion")


def _plt() -> Any:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def class_color(label: str, classes: Sequence[str] = ()) -> str:
    """The simulator's colour for its six classes, else a fixed palette by position."""
    from toolkit.sim.preview import CLASS_COLORS

    if label in CLASS_COLORS:
        return CLASS_COLORS[label]
    k = list(classes).index(label) if label in classes else sum(label.encode())
    return _PALETTE[k % len(_PALETTE)]


def png_size(path: Path) -> tuple[int, int]:
    """``(width, height)`` from a PNG's IHDR chunk."""
    head = path.read_bytes()[:24]
    if head[:8] != b"\x89PNG\r\n\x1a\n" or head[12:16] != b"IHDR":
        raise ValueError(f"{path}: not a PNG file")
    w, h = struct.unpack(">II", head[16:24])
    return int(w), int(h)


def _new(w: int, h: int) -> Any:
    return _plt().figure(figsize=(w / DPI, h / DPI), dpi=DPI)


def _save(fig: Any, path: Path, caption: str) -> Figure:
    with atomic_output(path) as tmp:
        fig.savefig(tmp, dpi=DPI, format="png")
    _plt().close(fig)
    w, h = png_size(path)
    return Figure(path, caption, w, h)


def training_curves(rows: list[dict[str, Any]], path: Path, title: str) -> Figure:
    """Training losses (left) and validation mAP (right) per epoch."""
    w, h = FIXED_SIZES["training"]
    fig = _new(w, h)
    ax1 = fig.add_axes((0.06, 0.13, 0.40, 0.74))
    ax2 = fig.add_axes((0.56, 0.13, 0.40, 0.74))
    ep = [r["epoch"] for r in rows]
    for key, style in (("loss", "-"), ("loss_cls", "--"), ("loss_box", ":")):
        if key in rows[0]:
            ax1.plot(ep, [r[key] for r in rows], style, marker="o", ms=3, label=key)
    ax1.set_xlabel("epoch")
    ax1.set_ylabel("training loss")
    ax1.legend(fontsize=8)
    ax1.grid(alpha=0.3)
    for key, style, lab in (("val_voc_map", "o-", "val VOC mAP@0.5"), ("val_coco_map", "s-", "val COCO mAP@[.5:.95]")):
        if key in rows[0]:
            ax2.plot(ep, [r[key] for r in rows], style, ms=3, label=lab)
    ax2.set_ylim(0, 1)
    ax2.set_xlabel("epoch")
    ax2.set_ylabel("mAP")
    ax2.legend(fontsize=8, loc="lower right")
    ax2.grid(alpha=0.3)
    fig.suptitle(title, fontsize=11)
    return _save(fig, path, f"Training curves of {title}: losses per epoch (left) and validation mAP (right), from metrics.csv.")


def pr_curves(curves: dict[str, dict[str, Any]], path: Path, title: str) -> Figure:
    """Precision against recall per class (IoU 0.5), AP in the legend."""
    w, h = FIXED_SIZES["pr"]
    fig = _new(w, h)
    ax = fig.add_axes((0.08, 0.11, 0.62, 0.8))
    classes = list(curves)
    for name, c in curves.items():
        rec, prec = c.get("recall") or [], c.get("precision") or []
        ap = c.get("ap")
        lab = f"{name} (AP {ap:.3f})" if isinstance(ap, (int, float)) else name
        if rec:
            ax.plot(rec, prec, color=class_color(name, classes), label=lab)
        else:
            ax.plot([], [], color=class_color(name, classes), label=f"{name} (no detections)")
    ax.set_xlim(0, 1)
    ax.set_ylim(0, 1.02)
    ax.set_xlabel("recall")
    ax.set_ylabel("precision")
    ax.grid(alpha=0.3)
    ax.legend(fontsize=8, loc="upper left", bbox_to_anchor=(1.02, 1.0))
    ax.set_title(title, fontsize=10)
    return _save(fig, path, f"Per-class precision-recall curves (IoU 0.5), {title}.")


def _depth_rgb(depth: np.ndarray, lo: float, hi: float) -> np.ndarray:
    """Turbo colour map over [lo, hi] metres; invalid pixels black."""
    plt = _plt()
    t = np.clip((depth - lo) / max(hi - lo, 1e-6), 0, 1)
    rgb = plt.get_cmap("turbo")(t)[..., :3]
    rgb[depth <= 0] = 0
    return rgb


def repair_before_after(samples: list[tuple[str, np.ndarray, np.ndarray]], path: Path) -> Figure:
    """Raw depth (top) and repaired depth (bottom) of each ``(name, raw, repaired)``; invalid pixels black."""
    w, h = FIXED_SIZES["repair"]
    fig = _new(w, h)
    n = len(samples)
    cw = 0.96 / n
    for k, (name, raw, fixed) in enumerate(samples):
        valid = raw[raw > 0]
        lo, hi = (float(np.percentile(valid, 2)), float(np.percentile(valid, 98))) if valid.size else (0.0, 1.0)
        for row, (img, what) in enumerate(((raw, "raw"), (fixed, "repaired"))):
            ax = fig.add_axes((0.02 + k * cw, 0.5 - row * 0.47, cw - 0.01, 0.38))
            ax.imshow(_depth_rgb(img, lo, hi), interpolation="nearest")
            ax.set_xticks([])
            ax.set_yticks([])
            ax.set_title(f"{what}: {100 * float(np.mean(img <= 0)):.1f} % invalid", fontsize=8)
            if row == 0:
                ax.text(0, 1.13, name, transform=ax.transAxes, fontsize=7, va="bottom")
    return _save(fig, path, "")


@dataclass
class StripFrame:
    """One frame of the MGP strip: the image, the detector's boxes, the boxes after MGP, and the
    recovered object's true box (when the truth is known)."""

    index: int
    image: np.ndarray
    fresh: list[dict[str, Any]]
    merged: list[dict[str, Any]]
    target: list[float] | None
    target_label: str
    recovered: bool


def mgp_strip(frames: list[StripFrame], path: Path, classes: Sequence[str], cell_w: int = 300) -> Figure:
    """Two rows over consecutive frames: the detector alone (top) and after MGP (bottom).

    Detected boxes are solid, propagated ones dashed; the object MGP recovers is outlined in white
    dashes in the top row (the true box) where the detector missed it.
    """
    from matplotlib.patches import Rectangle

    ih, iw = frames[0].image.shape[:2]
    cell_h = round(cell_w * ih / iw)
    n = len(frames)
    left = 22
    W, top, gap, bottom = left + cell_w * n + 8 * n, 30, 34, 34
    H = top + 2 * cell_h + gap + bottom
    fig = _new(W, H)
    for k, fr in enumerate(frames):
        for row, boxes in enumerate((fr.fresh, fr.merged)):
            x0 = (left + k * (cell_w + 8)) / W
            y0 = (bottom + (1 - row) * (cell_h + gap)) / H
            ax = fig.add_axes((x0, y0, cell_w / W, cell_h / H))
            ax.imshow(fr.image, interpolation="bilinear")
            ax.set_xlim(0, iw)
            ax.set_ylim(ih, 0)
            ax.set_xticks([])
            ax.set_yticks([])
            for b in boxes:
                x_a, y_a, x_b, y_b = b["box"]
                col = class_color(b["label"], classes)
                dashed = bool(b.get("propagated"))
                ax.add_patch(Rectangle((x_a, y_a), x_b - x_a, y_b - y_a, fill=False, ec=col, lw=2, ls="--" if dashed else "-"))
                ax.text(x_a, y_a, b["label"] + (" (MGP)" if dashed else ""), color="white", fontsize=6, va="bottom",
                        bbox={"fc": col, "ec": "none", "pad": 0.5})  # fmt: skip
            if row == 0 and fr.recovered and fr.target is not None:
                x_a, y_a, x_b, y_b = fr.target
                ax.add_patch(Rectangle((x_a, y_a), x_b - x_a, y_b - y_a, fill=False, ec="white", lw=1.5, ls=":"))
                ax.text(x_b, y_b, f"missed {fr.target_label}", color="white", fontsize=6, ha="right", va="top",
                        bbox={"fc": "black", "ec": "none", "pad": 0.5, "alpha": 0.7})  # fmt: skip
            if row == 0:
                ax.set_title(f"frame {fr.index}" + (" (missed)" if fr.recovered else ""), fontsize=8)
    fig.text(0.005, (bottom + cell_h + gap + cell_h / 2) / H, "detector", rotation=90, va="center", fontsize=8)
    fig.text(0.005, (bottom + cell_h / 2) / H, "with MGP", rotation=90, va="center", fontsize=8)
    return _save(fig, path, "")


def stage_bars(names: list[str], ms: list[dict[str, float]], path: Path) -> Figure:
    """Stacked horizontal bars: milliseconds per frame of each pipeline stage, one bar per run."""
    W, H = 1100, 110 + 44 * len(names)
    fig = _new(W, H)
    ax = fig.add_axes((0.22, 70 / H, 0.62, 1 - 100 / H))
    y = np.arange(len(names))
    left = np.zeros(len(names))
    for k, stage in enumerate(STAGES):
        vals = np.array([float(m.get(stage, 0.0) or 0.0) for m in ms])
        ax.barh(y, vals, left=left, color=_PALETTE[k % len(_PALETTE)], label=stage, height=0.6)
        left += vals
    ax.set_yticks(y)
    ax.set_yticklabels(names, fontsize=8)
    ax.invert_yaxis()
    ax.set_xlabel("milliseconds per frame")
    ax.legend(fontsize=8, loc="upper left", bbox_to_anchor=(1.01, 1.0))
    ax.grid(axis="x", alpha=0.3)
    return _save(fig, path, "Milliseconds per frame of each pipeline stage (run.json timings_ms_per_frame).")
