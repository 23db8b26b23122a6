"""``semmap bench fusion``: frame updates/s of the Bayes fusion on a large grid, misses included.

Each frame: the camera, moving along a robot-like path, casts its visible cells in the grid (70 deg,
4.5 m); a few detections hit cells in view, and every class gets its miss update over the rest of
the view. The visibility cast and the update are timed apart.
"""

from __future__ import annotations

import math
import time
from typing import Any

import numpy as np

from toolkit.bench.envelope import Goal, envelope
from toolkit.config import FusionConfig
from toolkit.fusion import Hit, SemanticFusion, visible_cells
from toolkit.records import OccupancyGrid

__all__ = ["bench_fusion"]


def bench_fusion(
    size: int = 2000, classes: int = 10, frames: int = 300, hits_per_frame: int = 5, seed: int = 0
) -> dict[str, Any]:
    """Updates/s on a ``size`` x ``size`` grid (5 cm cells) with ``classes`` classes."""
    rng = np.random.default_rng(seed)
    data = np.zeros((size, size), np.int8)
    data[rng.random((size, size)) < 0.01] = 100  # scattered obstacles
    grid = OccupancyGrid(data, 0.05, (0.0, 0.0, 0.0), "map", 0)
    names = tuple(f"c{k}" for k in range(classes))
    fusion = SemanticFusion(names, FusionConfig())
    t0 = time.perf_counter()
    fusion.set_grid(grid)
    t_set = time.perf_counter() - t0
    span = size * 0.05
    # A robot's path, as replay sees it: 0.4 m/s and gentle turns at 30 frames/s, turning back at the
    # grid's edges, so consecutive frames look at neighbouring cells.
    poses = []
    x, y, yaw = span / 2, span / 2, 0.0
    for _ in range(frames):
        yaw += float(rng.uniform(-0.02, 0.02))
        nx, ny = x + 0.4 / 30 * math.cos(yaw), y + 0.4 / 30 * math.sin(yaw)
        if not (5 < nx < span - 5 and 5 < ny < span - 5):
            yaw += math.pi
            nx, ny = x, y
        x, y = nx, ny
        poses.append((x, y, yaw))
    hfov = math.radians(70)
    t0 = time.perf_counter()
    views = [visible_cells(grid, (x, y), yaw, hfov, 4.5) for x, y, yaw in poses]
    t_vis = (time.perf_counter() - t0) / frames
    n_cells = float(np.mean([len(v[0]) for v in views]))
    t0 = time.perf_counter()
    for rows, cols in views:
        pick = rng.integers(0, len(rows), hits_per_frame) if len(rows) else np.zeros(0, int)
        hits = [Hit(int(rng.integers(classes)), int(rows[j]), int(cols[j])) for j in pick]
        fusion.update(hits, (rows, cols))
    t_upd = (time.perf_counter() - t0) / frames
    results = {
        "grid": f"{size}x{size} cells at 0.05 m",
        "classes": classes,
        "frames": frames,
        "visible_cells_per_frame": round(n_cells, 1),
        "hits_per_frame": hits_per_frame,
        "set_grid_s": round(t_set, 3),
        "visibility_ms": round(t_vis * 1000, 3),
        "update_ms": round(t_upd * 1000, 3),
        "updates_per_s_with_visibility": round(1 / (t_vis + t_upd), 1),
        "updates_per_s": round(1 / t_upd, 1),
        "goal_updates_per_s": 1000,
    }
    goal = Goal("at least 1000 frame updates/s (hits and misses)", round(1 / t_upd, 1), 1000.0, "updates/s")
    return envelope("fusion", results, [goal])
