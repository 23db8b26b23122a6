"""``semmap bench replay``: the whole replay's speed on one session, per configuration, in one process.

Each configuration replays the same frames into a temporary folder and reports frames/s, × real
time (the session's duration from its stamps over the wall time of the replay), ms per stage and the
process's peak RSS so far. The configurations run in the order given, so the first also pays for
warming the detector; one untimed warm-up call per detector is made before any of them.
"""

from __future__ import annotations

import dataclasses
import json
import tempfile
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np

from replay.run import replay
from toolkit.bench import Goal, envelope
from toolkit.config import PipelineConfig
from toolkit.errors import UsageError
from toolkit.pipeline import make_detector
from toolkit.pipelined import thread_budget
from toolkit.provenance import path_checksum
from toolkit.sim.session import truth_path

__all__ = ["DEFAULT_CASES", "bench_replay", "parse_case"]

# (detect_every, mgp direction or "off")
DEFAULT_CASES: tuple[tuple[int, str], ...] = ((1, "forward"), (3, "forward"), (3, "both"))

GOALS_X_REAL_TIME = {"detect every frame": 2.0, "detect every 3 frames with MGP": 5.0}


def parse_case(text: str) -> tuple[int, str]:
    """``"3:both"`` -> ``(3, "both")``; ``"1"`` -> ``(1, "forward")``.

    Raises:
        UsageError: not ``N[:forward|backward|both|off]``.
    """
    every, _, mgp = text.partition(":")
    mgp = mgp or "forward"
    if not every.isdigit() or int(every) < 1 or mgp not in ("forward", "backward", "both", "off"):
        raise UsageError(f"--case {text!r}: expected N[:forward|backward|both|off] with N >= 1 (detect every N frames)")
    return int(every), mgp


def bench_replay(
    session: str | Path,
    cfg: PipelineConfig | None = None,
    weights: str | None = None,
    detector_kind: str = "model",
    cases: tuple[tuple[int, str], ...] = DEFAULT_CASES,
    limit: int | None = None,
    runtime: str | None = None,
    progress: Callable[[str], None] | None = None,
) -> dict[str, Any]:
    """Replay ``session`` once per case and return the figures (see the module doc)."""
    cfg = cfg or PipelineConfig()
    if runtime is not None:
        cfg = dataclasses.replace(cfg, detector=dataclasses.replace(cfg.detector, runtime=runtime))
    src = Path(session)
    tf = truth_path(src)
    truth = json.loads(tf.read_text()) if tf.exists() else None
    det, name = make_detector(detector_kind, cfg.detector, weights, truth, tf, thread_budget(cfg.compute).detector)
    classes = tuple(det.classes)
    if detector_kind != "truth":
        det([np.zeros((480, 640, 3), np.uint8)])  # type: ignore[operator]  # warm-up, untimed
    if truth is not None and list(truth["classes"]) != list(classes):
        truth = None  # a session from another class list: no scores, only speed
    rows = []
    with tempfile.TemporaryDirectory(prefix="semmap-bench-replay-") as tmp:
        for k, (every, mgp) in enumerate(cases):
            c = dataclasses.replace(
                cfg,
                detector=dataclasses.replace(cfg.detector, detect_every=every),
                mgp=dataclasses.replace(cfg.mgp, direction=mgp if mgp != "off" else cfg.mgp.direction),
            )
            if progress is not None:
                progress(f"case {k + 1}/{len(cases)}: detect every {every}, MGP {mgp}")
            res = replay(src, Path(tmp) / f"case{k}", c, det, classes, truth=truth, mgp=mgp != "off", limit=limit)
            run = json.loads((res.out / "run.json").read_text())
            row: dict[str, Any] = {
                "detect_every": every,
                "mgp": mgp,
                "frames": res.used,
                "seconds": run["seconds"],
                "frames_per_s": round(res.used / run["seconds"], 2),
                "session_seconds": run["session_seconds"],
                "x_real_time": run["x_real_time"],
                "ms_per_frame": run["timings_ms_per_frame"],
                "peak_rss_mb": run["peak_rss_mb"],
                "objects": run["objects"],
            }
            if res.evaluation is not None:
                fr = res.evaluation.get("frames") or {}
                row["mean_f1"] = res.evaluation["mean_f1"]
                row["frame_recall"] = (fr.get("with_mgp") or {}).get("recall")
            rows.append(row)
    goals: dict[str, Goal] = {}
    for row in rows:
        if row["detect_every"] == 1:
            key = "detect every frame"
        elif row["detect_every"] == 3 and row["mgp"] != "off":
            key = "detect every 3 frames with MGP"
        else:
            continue
        if key not in goals:
            goals[key] = Goal(key, row["x_real_time"], GOALS_X_REAL_TIME[key], "x real time")
    results = {
        "session": str(src),
        "session_checksum": path_checksum(src),
        "detector": name,
        "weights": str(weights) if weights else None,
        "cases": rows,
    }
    return envelope("replay", results, list(goals.values()))
