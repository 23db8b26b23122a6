"""The picture of a simulated session, drawn from what was written (read back through the session reader).

Three panels: a color frame with its ground-truth boxes; the raw Kinect depth of that frame with the
invalid pixels black; the last ``/map`` of the session with the ground-truth object footprints, the
true robot path and the SLAM camera path (from TF) drawn on it.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import numpy as np

from toolkit.config import PipelineConfig
from toolkit.files import atomic_output
from toolkit.session.decode import decode_depth, decode_occupancy_grid, header_stamp_ns
from toolkit.session.reader import open_session
from toolkit.session.sync import FrameIterator
from toolkit.sim.world import CLASSES

__all__ = ["CLASS_COLORS", "draw_session_preview"]

CLASS_COLORS = {
    "sofa": "#e6194b",
    "chair": "#3cb44b",
    "desk": "#4363d8",
    "cabinet": "#f58231",
    "bed": "#911eb4",
    "tv": "#00b8b8",
}


def _pick_frame(truth: dict[str, Any]) -> int:
    """The frame showing the most well-visible labelled objects (earliest on ties)."""
    best, best_score = 0, -1.0
    for k, fr in enumerate(truth["frames"]):
        score = sum(1.0 + o["visible_fraction"] for o in fr["objects"] if o["visible_fraction"] > 0.4 and o["pixels"] > 400)
        if score > best_score:
            best, best_score = k, score
    return best


def draw_session_preview(session_path: str | Path, truth_file: str | Path, out_png: str | Path, frame: int | None = None) -> Path:
    """Draw the three panels into ``out_png`` (written atomically) and return its path."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from matplotlib.patches import Polygon, Rectangle

    truth = json.loads(Path(truth_file).read_text())
    k = _pick_frame(truth) if frame is None else frame
    tf = truth["frames"][k]
    cfg = PipelineConfig()
    color = None
    cam_path = []
    depth_raw = None
    grid = None
    with open_session(session_path) as s:
        for f in FrameIterator(s, cfg):
            if f.T_map_cam is not None:
                cam_path.append(f.T_map_cam[:2, 3].copy())
            if f.stamp_ns == tf["stamp_ns"]:
                color = f.color
        depth_topic = truth["topics"]["depth"]
        for msg in s.messages([depth_topic, truth["topics"]["map"]]):
            obj = s.decode(msg)
            if msg.topic == depth_topic:
                if header_stamp_ns(obj) == tf["depth_stamp_ns"]:
                    depth_raw = decode_depth(obj)
            else:
                grid = decode_occupancy_grid(obj)
    if color is None or depth_raw is None:
        raise ValueError(f"{session_path}: frame {k} of the truth file is not in the session")
    fig, axes = plt.subplots(1, 3, figsize=(17, 4.6), gridspec_kw={"width_ratios": [1.25, 1.0, 1.15]})
    ax = axes[0]
    ax.imshow(color)
    for o in tf["objects"]:
        if o["pixels"] < 150:
            continue
        x0, y0, x1, y1 = o["box"]
        c = CLASS_COLORS.get(o["label"], "white")
        ax.add_patch(Rectangle((x0, y0), x1 - x0, y1 - y0, fill=False, lw=2, ec=c))
        ax.text(
            x0 + 2,
            y0 + 2,
            f"{o['label']} {o['visible_fraction']:.2f}",
            color="white",
            fontsize=8,
            va="top",
            bbox={"fc": c, "ec": "none", "pad": 1},
        )
    ax.set_title(f"color frame {k}: ground-truth boxes (visible fraction)")
    ax = axes[1]
    masked = np.ma.masked_equal(depth_raw, 0.0)
    cmap = plt.get_cmap("turbo").with_extremes(bad="black")
    im = ax.imshow(masked, cmap=cmap, vmin=0.5, vmax=4.5)
    fig.colorbar(im, ax=ax, label="m", fraction=0.04)
    ax.set_title(f"Kinect depth 512x424, black = invalid ({(depth_raw == 0).mean():.0%})")
    for a in axes[:2]:
        a.set_xticks([])
        a.set_yticks([])
    ax = axes[2]
    if grid is not None:
        shade = np.where(grid.data < 0, 0.75, np.where(grid.data >= 65, 0.0, 1.0))
        ox, oy, _ = grid.origin_xy_yaw
        extent = (ox, ox + grid.width * grid.resolution_m, oy, oy + grid.height * grid.resolution_m)
        ax.imshow(shade, cmap="gray", vmin=0, vmax=1, origin="lower", extent=extent, interpolation="nearest")
    for o in truth["world"]["objects"]:
        if o["label"] is None:
            continue
        c = CLASS_COLORS.get(o["label"], "k")
        ax.add_patch(Polygon(np.array(o["footprint"]), closed=True, fc=c, ec=c, alpha=0.45, lw=1))
    rows = np.array(truth["robot_poses"]["rows"], dtype=float)
    ax.plot(rows[:, 1], rows[:, 2], "-", color="tab:red", lw=2, label="true robot path")
    if cam_path:
        cp = np.array(cam_path)
        ax.plot(cp[:, 0], cp[:, 1], "--", color="tab:blue", lw=1, label="camera (SLAM TF)")
    for label in CLASSES:
        ax.plot([], [], "s", color=CLASS_COLORS[label], alpha=0.6, label=label)
    b = truth["world"]["bounds"]
    ax.set_xlim(b[0] - 0.5, b[2] + 0.5)
    ax.set_ylim(b[1] - 0.5, b[3] + 0.5)
    ax.set_aspect("equal")
    ax.set_xlabel("x (m)")
    ax.set_ylabel("y (m)")
    ax.set_title(f"last /map and ground-truth objects: {truth['world']['name']}")
    ax.legend(loc="upper left", bbox_to_anchor=(1.0, 1.0), fontsize=8)
    fig.tight_layout()
    out = Path(out_png)
    with atomic_output(out) as tmp:
        fig.savefig(tmp, dpi=80, format="png")
    plt.close(fig)
    return out
