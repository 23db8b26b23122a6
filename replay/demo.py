"""``semmap demo``: the main job on the embedded sample session, as far as it is built.

Today (foundation only) it writes the sample session once (cached in the output folder), runs the
session doctor on it, streams its synchronised frames and draws what was read: a color frame, its
registered depth with the holes black, and the occupancy grid with the camera's path from TF. It grows
into the full replay (repair, detection, MGP, fusion, semantic map) as those stages land.
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from toolkit.config import PipelineConfig
from toolkit.files import atomic_output, atomic_write_text
from toolkit.records import Frame
from toolkit.session.inspect import inspect_session
from toolkit.session.reader import open_session
from toolkit.session.sample import SampleSpec, write_sample_session
from toolkit.session.sync import FrameIterator

__all__ = ["DemoResult", "run_demo"]

SAMPLE_SPEC = SampleSpec(frames=90, color_size=(320, 240), depth_size=(256, 212))


@dataclass(frozen=True)
class DemoResult:
    """Where the demo put things, and what it read."""

    session: Path
    inspect_json: Path
    picture: Path
    frames: int
    dropped: dict[str, int]
    problems: int


def run_demo(out_dir: str | Path, config: PipelineConfig | None = None) -> DemoResult:
    """Run the demo into ``out_dir`` (created; the sample session is reused when present)."""
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    cfg = config or PipelineConfig()
    session_path = out / "sample_session.bag"
    if not session_path.exists():
        write_sample_session(session_path, "ros1", SAMPLE_SPEC)
    report = inspect_session(session_path, cfg)
    inspect_json = out / "inspect.json"
    atomic_write_text(inspect_json, json.dumps(report.as_dict(), indent=2) + "\n")
    path_xy = []
    shown: Frame | None = None
    with open_session(session_path) as s:
        it = FrameIterator(s, cfg)
        for frame in it:
            assert frame.T_map_cam is not None
            path_xy.append(frame.T_map_cam[:2, 3].copy())
            if frame.index == 30:
                shown = frame
            last = frame
        stats = it.stats
    picture = out / "sample_overview.png"
    _draw(picture, shown or last, np.array(path_xy))
    return DemoResult(session_path, inspect_json, picture, stats.frames, dict(stats.dropped), len(report.problems))


def _draw(path: Path, frame: Frame, path_xy: np.ndarray) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, 3, figsize=(14, 4.2))
    axes[0].imshow(frame.color)
    axes[0].set_title(f"color, frame {frame.index}")
    depth = np.ma.masked_equal(frame.depth_m, 0.0)
    cmap = plt.get_cmap("viridis").with_extremes(bad="black")
    im = axes[1].imshow(depth, cmap=cmap)
    axes[1].set_title("depth registered to color (black = invalid)")
    fig.colorbar(im, ax=axes[1], label="m", fraction=0.04)
    g = frame.grid
    if g is not None:
        shade = np.where(g.data < 0, 0.6, np.where(g.data >= 65, 0.0, 1.0))
        ox, oy, _ = g.origin_xy_yaw
        extent = (ox, ox + g.width * g.resolution_m, oy, oy + g.height * g.resolution_m)
        axes[2].imshow(shade, cmap="gray", vmin=0, vmax=1, origin="lower", extent=extent)
    axes[2].plot(path_xy[:, 0], path_xy[:, 1], "r-", lw=2, label="camera path (TF)")
    if frame.T_map_cam is not None:
        p = frame.T_map_cam[:3, 3]
        z = frame.T_map_cam[:3, 2]
        axes[2].arrow(p[0], p[1], z[0] * 0.6, z[1] * 0.6, width=0.03, color="tab:blue", label="view direction")
    axes[2].set_title("occupancy grid (/map) and camera path")
    axes[2].set_xlabel("x (m)")
    axes[2].set_ylabel("y (m)")
    axes[2].legend(loc="lower right", fontsize=8)
    for ax in axes[:2]:
        ax.set_xticks([])
        ax.set_yticks([])
    fig.tight_layout()
    with atomic_output(path) as tmp:
        fig.savefig(tmp, dpi=90, format="png")
    plt.close(fig)
