"""``semmap bench mgp``: ms per frame of MGP for 10 boxes on a real 640x480 frame pair, on one core,
beside the literal per-box algorithm in the same run."""

from __future__ import annotations

import os
from pathlib import Path
from typing import Any

import cv2
import numpy as np

from toolkit.bench.envelope import Goal, envelope
from toolkit.bench.timing import seconds_per_call
from toolkit.config import MgpConfig
from toolkit.errors import UsageError
from toolkit.mgp import Propagator, propagate_per_box
from toolkit.records import Detections

__all__ = ["bench_mgp"]


def _pair(realdata: Path | None) -> tuple[np.ndarray, np.ndarray, str]:
    if realdata is not None:
        d = realdata / "depth" / "slambook_ch7_tum"
        if (d / "1.png").exists() and (d / "2.png").exists():
            a, b = cv2.imread(str(d / "1.png")), cv2.imread(str(d / "2.png"))
            if a is None or b is None:
                raise UsageError(f"{d}: cannot read the frame pair")
            return (
                cv2.cvtColor(a, cv2.COLOR_BGR2RGB),
                cv2.cvtColor(b, cv2.COLOR_BGR2RGB),
                "TUM fr2 pair (slambook ch7 1.png -> 2.png)",
            )
    raise UsageError("bench mgp needs $SEMMAP_REALDATA/depth/slambook_ch7_tum/{1,2}.png (a real frame pair)")


def bench_mgp(realdata: Path | None, boxes: int = 10, min_s: float = 2.0, one_core: bool = True) -> dict[str, Any]:
    """Per-frame milliseconds of :class:`Propagator` (default config) and of the literal algorithm.

    With ``one_core`` the process is pinned to one core (and OpenCV to one thread) while it measures;
    both are restored afterwards.
    """
    pinned = one_core and hasattr(os, "sched_setaffinity")
    before = os.sched_getaffinity(0) if pinned else set()
    threads = cv2.getNumThreads()
    if pinned:
        os.sched_setaffinity(0, {min(before)})
    cv2.setNumThreads(1)
    try:
        return _measure(realdata, boxes, min_s, one_core)
    finally:
        if pinned:
            os.sched_setaffinity(0, before)
        cv2.setNumThreads(threads)


def _measure(realdata: Path | None, boxes: int, min_s: float, one_core: bool) -> dict[str, Any]:
    a, b, what = _pair(realdata)
    h, w = a.shape[:2]
    rng = np.random.default_rng(0)
    xy = rng.uniform([0, 0], [w - 160, h - 140], (boxes, 2))
    wh = rng.uniform([60, 60], [160, 140], (boxes, 2))
    bx = np.concatenate([xy, xy + wh], 1).astype(np.float32)
    classes = tuple(f"c{k}" for k in range(3))
    dets = Detections(bx, np.arange(boxes) % 3, np.full(boxes, 0.9, np.float32), np.zeros(boxes, bool), classes)
    empty = Detections.empty(classes)

    def fast() -> int:
        p = Propagator(MgpConfig())
        p.step(a, dets)
        return len(p.step(b, empty))

    def time_it(fn: Any) -> float:
        return seconds_per_call(fn, min_s, min_calls=3)

    # One Propagator frame step = colour conversion, corners, forward-backward LK, merge. fast() runs
    # two steps (the first only stores the frame), so time the pair and subtract a lone first step.
    def first_only() -> None:
        Propagator(MgpConfig()).step(a, dets)

    t_pair = time_it(fast)
    t_first = time_it(first_only)
    t_literal = time_it(
        lambda: propagate_per_box(
            a, b, dets, MgpConfig(max_corners_per_box=50, lk_window_px=21, pyramid_levels=3, track_scale=1.0)
        )
    )
    ms = (t_pair - t_first) * 1000
    results = {
        "frames": what,
        "size": f"{w}x{h}",
        "boxes": boxes,
        "kept": fast(),
        "propagator_ms_per_frame": round(ms, 3),
        "literal_per_box_ms_per_frame": round(t_literal * 1000, 3),
        "speedup_vs_literal": round(t_literal * 1000 / ms, 1) if ms > 0 else None,
        "goal_ms": 3.0,
        "one_core": one_core,
        "config": {
            k: getattr(MgpConfig(), k)
            for k in ("max_corners_per_box", "track_scale", "lk_window_px", "pyramid_levels", "fb_max_px")
        },
    }
    goal = Goal(
        f"{boxes} boxes propagated in at most 3 ms per frame on one core", round(ms, 3), 3.0, "ms", higher_is_better=False
    )
    return envelope("mgp", results, [goal])
