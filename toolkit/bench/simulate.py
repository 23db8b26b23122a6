"""``semmap bench simulate``: frames/s of writing a simulated session in every format.

The baseline measured in the same run is the bare ray casting a frame needs (one ray per color and
depth pixel, no shading, no defects, no writing), so the ratio ``pipeline / cast-only`` says how much
of the budget the rest takes, independently of how fast or busy the machine is.
"""

from __future__ import annotations

import shutil
import tempfile
import time
from pathlib import Path
from typing import Any

import numpy as np

from toolkit.bench.envelope import Goal, envelope
from toolkit.geometry import quat_from_yaw, transform_from_tq
from toolkit.session.writer import SESSION_FORMATS
from toolkit.sim.render import Renderer
from toolkit.sim.session import SimSpec, simulate_session
from toolkit.sim.world import make_world

__all__ = ["bench_simulate"]


def _size_of(path: Path) -> int:
    return sum(p.stat().st_size for p in path.rglob("*") if p.is_file()) if path.is_dir() else path.stat().st_size


def bench_simulate(frames: int = 300, formats: tuple[str, ...] = SESSION_FORMATS, spec: SimSpec | None = None) -> dict[str, Any]:
    """Time :func:`simulate_session` for ``frames`` frames in each of ``formats`` (written to a temp folder)."""
    spec = spec or SimSpec()
    spec = SimSpec(**{**spec.__dict__, "frames": frames})
    world = make_world(spec.world, spec.seed)
    renderer = Renderer(world)
    cam_c, cam_d = spec.rig.color_camera(), spec.rig.depth_camera()
    x, y, yaw = world.start
    T = transform_from_tq([x, y, 0.0], quat_from_yaw(yaw)) @ spec.rig.T_base_color()
    n_cast = min(frames, 60)
    t = time.perf_counter()
    for i in range(n_cast):
        Ti = T.copy()
        Ti[:3, 3] += np.array([0.002 * i, 0.0, 0.0])
        renderer.view(cam_c, Ti)
        renderer.view(cam_d, Ti)
    cast_fps = n_cast / (time.perf_counter() - t)
    runs = {}
    with tempfile.TemporaryDirectory(prefix="semmap-bench-sim-") as tmp:
        for fmt in formats:
            out = Path(tmp) / ("sim.bag" if fmt == "ros1" else "sim.mcap" if fmt == "mcap" else "sim_ros2")
            res = simulate_session(out, fmt, spec, world=world)
            fps = frames / res.seconds
            runs[fmt] = {
                "seconds": round(res.seconds, 3),
                "frames_per_s": round(fps, 2),
                "bytes": _size_of(out),
                "messages": sum(res.messages.values()),
                "ratio_to_cast_only": round(fps / cast_fps, 3),
                "goal_5_fps_met": fps >= 5.0,
            }
            shutil.rmtree(out) if out.is_dir() else out.unlink()
            res.truth.unlink()
    results = {
        "frames": frames,
        "world": spec.world,
        "color": f"{cam_c.width}x{cam_c.height} {spec.color_encoding}",
        "depth": f"{cam_d.width}x{cam_d.height} 16UC1",
        "baseline": {"what": "ray casting only (color + depth rays per frame)", "frames_per_s": round(cast_fps, 2)},
        "formats": runs,
    }
    goals = [Goal(f"{fmt}: at least 5 frames/s, writing included", r["frames_per_s"], 5.0, "frames/s") for fmt, r in runs.items()]
    return envelope("simulate", results, goals)
