"""``semmap bench replay``: the whole replay's speed on one session, per configuration, in one process.

Each configuration replays the same frames into a temporary folder and reports frames/s, × real
time (the session's duration from its stamps over the wall time of the replay), ms per stage and the
process's peak RSS so far. The configurations run in the order given; an untimed replay of a few
frames first warms the detector and loads the compiled kernels, so the first case pays for neither.

Each case runs with ``compute.workers`` from the config unless it names its own: the default cases
replay every frame and every third frame once with the sequential loop (workers 0) and once as
configured, and every row has ``x_sequential``, its speed over the sequential loop's of the same run.
The goals are the configured rows': x real time detecting every frame and every third frame with MGP
(the model), or the mapping stages alone (``--detector truth``); and memory: the process's peak RSS at
most 1.5 GB, and flat within a replay (at most 64 MB gained from frame 100 to the last sample,
``rss_mb_by_frame`` every 100 frames).
"""

from __future__ import annotations

import dataclasses
import itertools
import json
import shutil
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
from toolkit.sim.session import load_truth, truth_path

__all__ = ["DEFAULT_CASES", "SCALING_GRIDS", "SCALING_SIZES", "bench_replay", "bench_replay_scaling", "parse_case"]

Case = tuple[int, str, int | None]
"""(detect_every, MGP direction or ``off``, ``compute.workers`` or ``None`` for the config's)."""

# Each case once with the sequential loop (workers 0), the baseline of the same run, and once as configured.
DEFAULT_CASES: tuple[Case, ...] = (
    (1, "forward", 0),
    (1, "forward", None),
    (3, "forward", 0),
    (3, "forward", None),
    (3, "both", None),
)

GOALS_X_REAL_TIME = {"detect every frame": 1.0, "detect every 3 frames with MGP": 2.0}
GOAL_TRUTH_X_REAL_TIME = 4.0  # --detector truth: the mapping stages alone
GOAL_PEAK_RSS_MB = 1536.0  # the process's peak over every case
GOAL_RSS_GROWTH_MB = 64.0  # resident memory from the first sample (frame 100) to the last of a replay: flat

SCALING_SIZES: tuple[tuple[int, int], ...] = ((640, 480), (960, 540), (1920, 1080))
"""Color resolutions of ``--scaling`` (each with the smallest grid)."""
SCALING_GRIDS: tuple[int, ...] = (400, 2000, 4000)
"""Occupancy-grid canvases of ``--scaling``, cells a side (each at 960x540): gmapping publishes 4000 x 4000."""
GOAL_GRID_GROWTH = 1.1  # ms per frame on the biggest canvas over the smallest: the cost must not grow with the area


def _growth(samples: list[list[float]]) -> float | None:
    """Resident MiB gained from the first sample of a replay to its last (``None`` with fewer than two)."""
    return round(samples[-1][1] - samples[0][1], 1) if len(samples) >= 2 else None


def parse_case(text: str) -> Case:
    """``"3:both"`` -> ``(3, "both", None)``; ``"1"`` -> ``(1, "forward", None)``; ``"1:forward:0"`` ->
    ``(1, "forward", 0)`` (the sequential loop).

    Raises:
        UsageError: not ``N[:forward|backward|both|off[:WORKERS]]``.
    """
    every, _, rest = text.partition(":")
    mgp, _, workers = rest.partition(":")
    mgp = mgp or "forward"
    ok = every.isdigit() and int(every) >= 1 and mgp in ("forward", "backward", "both", "off")
    if not ok or (workers and (not workers.isdigit() or int(workers) > 3)):
        raise UsageError(
            f"--case {text!r}: expected N[:forward|backward|both|off[:W]] with N >= 1 (detect every N frames) "
            "and W in 0..3 (compute.workers)"
        )
    return int(every), mgp, int(workers) if workers else None


def _median_round(rounds: list[dict[str, Any]], key: str) -> dict[str, Any]:
    """The round of one case with the median ``key`` (the lower middle one of an even count), with every
    round's ``key`` beside it as ``<key>_rounds``."""
    row = dict(sorted(rounds, key=lambda r: r[key] or 0.0)[(len(rounds) - 1) // 2])
    row[f"{key}_rounds"] = [r[key] for r in rounds]
    return row


def bench_replay(
    session: str | Path,
    cfg: PipelineConfig | None = None,
    weights: str | None = None,
    detector_kind: str = "model",
    cases: tuple[Case | tuple[int, str], ...] = DEFAULT_CASES,
    limit: int | None = None,
    runtime: str | None = None,
    progress: Callable[[str], None] | None = None,
    rounds: int = 1,
) -> dict[str, Any]:
    """Replay ``session`` once per case (``rounds`` times, the cases interleaved: round 1 runs every
    case, then round 2...; a row holds the round with the median x real time and ``x_real_time_rounds``)
    and return the figures (see the module doc)."""
    cfg = cfg or PipelineConfig()
    if runtime is not None:
        cfg = dataclasses.replace(cfg, detector=dataclasses.replace(cfg.detector, runtime=runtime))
    src = Path(session)
    tf = truth_path(src)
    truth = load_truth(tf) if tf.exists() else None
    det, name = make_detector(detector_kind, cfg.detector, weights, truth, tf, thread_budget(cfg.compute).detector)
    classes = tuple(det.classes)
    if detector_kind != "truth":
        det([np.zeros((480, 640, 3), np.uint8)])  # type: ignore[operator]  # warm-up, untimed
    if truth is not None and list(truth["classes"]) != list(classes):
        truth = None  # a session from another class list: no scores, only speed
    full: list[Case] = [(c[0], c[1], c[2] if len(c) > 2 else None) for c in cases]
    runs: list[list[dict[str, Any]]] = [[] for _ in full]
    with tempfile.TemporaryDirectory(prefix="semmap-bench-replay-") as tmp:
        replay(src, Path(tmp) / "warm-up", cfg, det, classes, mgp=True, limit=5)
        for rnd, (k, (every, mgp, workers)) in itertools.product(range(rounds), enumerate(full)):
            c = dataclasses.replace(
                cfg,
                detector=dataclasses.replace(cfg.detector, detect_every=every),
                mgp=dataclasses.replace(cfg.mgp, direction=mgp if mgp != "off" else cfg.mgp.direction),
                compute=dataclasses.replace(cfg.compute, workers=cfg.compute.workers if workers is None else workers),
            )
            if progress is not None:
                where = f"round {rnd + 1}/{rounds}, " if rounds > 1 else ""
                progress(f"{where}case {k + 1}/{len(full)}: detect every {every}, MGP {mgp}, workers {c.compute.workers}")
            res = replay(src, Path(tmp) / f"case{k}-{rnd}", c, det, classes, truth=truth, mgp=mgp != "off", limit=limit)
            run = json.loads((res.out / "run.json").read_text())
            row: dict[str, Any] = {
                "detect_every": every,
                "mgp": mgp,
                "workers": c.compute.workers,
                "threads": run["threads"],
                "malloc": run["malloc"],
                "frames": res.used,
                "seconds": run["seconds"],
                "setup_seconds": run["setup_seconds"],
                "outputs_seconds": run["outputs_seconds"],
                "frames_per_s": round(res.used / run["seconds"], 2),
                "session_seconds": run["session_seconds"],
                "x_real_time": run["x_real_time"],
                "ms_per_frame": run["timings_ms_per_frame"],
                "peak_rss_mb": run["peak_rss_mb"],
                "rss_mb_by_frame": run["rss_mb_by_frame"],
                "rss_growth_mb": _growth(run["rss_mb_by_frame"]),
                "objects": run["objects"],
            }
            if res.evaluation is not None:
                fr = res.evaluation.get("frames") or {}
                row["mean_f1"] = res.evaluation["mean_f1"]
                row["frame_recall"] = (fr.get("with_mgp") or {}).get("recall")
            runs[k].append(row)
            shutil.rmtree(res.out, ignore_errors=True)
    rows = []
    for done in runs:
        rows.append(_median_round(done, "x_real_time"))
    for row in rows:  # against the sequential loop of the same case in this run
        base = next(
            (r for r in rows if r["workers"] == 0 and (r["detect_every"], r["mgp"]) == (row["detect_every"], row["mgp"])), None
        )
        row["x_sequential"] = round(row["x_real_time"] / base["x_real_time"], 3) if base and base["x_real_time"] else None
    goals: dict[str, Goal] = {}
    for row in rows:
        if row["workers"] == 0 and any(r["workers"] != 0 for r in rows):
            continue  # a baseline row: the goal is the configured pipeline's
        if detector_kind == "truth":
            key, goal = "mapping stages alone (truth detector)", GOAL_TRUTH_X_REAL_TIME
        elif row["detect_every"] == 1:
            key, goal = "detect every frame", GOALS_X_REAL_TIME["detect every frame"]
        elif row["detect_every"] == 3 and row["mgp"] != "off":
            key, goal = "detect every 3 frames with MGP", GOALS_X_REAL_TIME["detect every 3 frames with MGP"]
        else:
            continue
        if key not in goals:
            goals[key] = Goal(key, row["x_real_time"], goal, "x real time")
    peak = max((r["peak_rss_mb"] for r in rows), default=None)
    goals["peak RSS"] = Goal("peak RSS", peak, GOAL_PEAK_RSS_MB, "MB", higher_is_better=False)
    growth = [r["rss_growth_mb"] for r in rows if r["rss_growth_mb"] is not None]
    goals["RSS growth within a replay"] = Goal(
        "RSS growth within a replay", max(growth) if growth else None, GOAL_RSS_GROWTH_MB, "MB", higher_is_better=False
    )
    results = {
        "session": str(src),
        "session_checksum": path_checksum(src),
        "detector": name,
        "weights": str(weights) if weights else None,
        "cases": rows,
    }
    return envelope("replay", results, list(goals.values()))


def _pgm_size(path: Path) -> tuple[int, int]:
    """(width, height) from a binary PGM's header."""
    parts = path.read_bytes()[:64].split()
    return int(parts[1]), int(parts[2])


def bench_replay_scaling(
    cfg: PipelineConfig | None = None,
    weights: str | None = None,
    detector_kind: str = "model",
    frames: int = 60,
    sizes: tuple[tuple[int, int], ...] = SCALING_SIZES,
    grids: tuple[int, ...] = SCALING_GRIDS,
    grid_size: tuple[int, int] = (960, 540),
    cache: str | Path | None = None,
    runtime: str | None = None,
    progress: Callable[[str], None] | None = None,
    rounds: int = 1,
) -> dict[str, Any]:
    """ms per frame of a replay against color resolution and occupancy-grid size, on simulated
    sessions of ``frames`` frames (apartment, seed 0, JPEG color, detecting every frame): every size
    of ``sizes`` with the smallest grid, every grid of ``grids`` (a canvas of unknown cells around
    the explored map, :attr:`~toolkit.sim.session.SimSpec.map_min_cells`) at ``grid_size``. The sessions
    are written into ``cache`` (kept, and reused when their spec matches) or a temporary folder.
    With ``rounds`` > 1 the cases run that many times, interleaved, and each row is its median round.
    The goal: ms per frame on the biggest canvas at most 1.1x the smallest's.
    """
    from toolkit.sim.session import KinectRig, SimSpec, simulate_session

    cfg = cfg or PipelineConfig()
    if runtime is not None:
        cfg = dataclasses.replace(cfg, detector=dataclasses.replace(cfg.detector, runtime=runtime))
    small = min(grids)
    settings = [(w, h, small) for w, h in sizes]
    settings += [(*grid_size, g) for g in grids if (*grid_size, g) not in settings]
    det: Any = None
    name = "ground-truth oracle"
    if detector_kind != "truth":  # the oracle is made per session, from its truth file
        det, name = make_detector(detector_kind, cfg.detector, weights, None, None, thread_budget(cfg.compute).detector)
        det([np.zeros((480, 640, 3), np.uint8)])  # warm-up, untimed
    rows: list[dict[str, Any]] = []
    with tempfile.TemporaryDirectory(prefix="semmap-bench-scaling-") as tmp:
        where = Path(cache) if cache is not None else Path(tmp)
        where.mkdir(parents=True, exist_ok=True)
        sessions = []
        for w, h, cells in settings:
            spec = SimSpec(
                frames=frames, color_encoding="jpeg", rig=dataclasses.replace(KinectRig(), color_size=(w, h)), map_min_cells=cells
            )
            sess = where / f"scaling_{w}x{h}_grid{cells}_{frames}.bag"
            stamp = sess.with_name(sess.name + ".spec.json")
            key = json.dumps({"frames": frames, "size": [w, h], "grid": cells, "semmap_sim": 1})
            if not (sess.exists() and stamp.exists() and stamp.read_text() == key):
                if progress is not None:
                    progress(f"simulating {sess.name} ({frames} frames)")
                simulate_session(sess, "ros1", spec, overwrite=True)
                stamp.write_text(key)
            d = det
            if detector_kind == "truth":
                d, _ = make_detector("truth", cfg.detector, None, json.loads(truth_path(sess).read_text()), truth_path(sess))
            sessions.append((sess, d))
        runs: list[list[dict[str, Any]]] = [[] for _ in settings]
        for rnd, (k, (w, h, cells)) in itertools.product(range(rounds), enumerate(settings)):
            sess, d = sessions[k]
            classes = tuple(d.classes)
            if progress is not None:
                where_r = f"round {rnd + 1}/{rounds}, " if rounds > 1 else ""
                progress(f"{where_r}case {k + 1}/{len(settings)}: color {w}x{h}, grid {cells}x{cells} cells")
            replay(sess, Path(tmp) / "warm-up", cfg, d, classes, mgp=True, limit=3)
            shutil.rmtree(Path(tmp) / "warm-up", ignore_errors=True)
            res = replay(sess, Path(tmp) / f"case{k}", cfg, d, classes, mgp=True)
            run = json.loads((res.out / "run.json").read_text())
            mw, mh = _pgm_size(res.out / "map.pgm")
            runs[k].append(
                {
                    "color_size": [w, h],
                    "grid_cells": cells,
                    "map_cells": [mw, mh],
                    "frames": res.used,
                    "ms_per_frame": round(1000 * run["seconds"] / max(res.used, 1), 2),
                    "frames_per_s": round(res.used / run["seconds"], 2),
                    "x_real_time": run["x_real_time"],
                    "stage_ms_per_frame": run["timings_ms_per_frame"],
                    "peak_rss_mb": run["peak_rss_mb"],
                    "workers": cfg.compute.workers,
                    "threads": run["threads"],
                    "malloc": run["malloc"],
                }
            )
            shutil.rmtree(res.out, ignore_errors=True)
    rows = []
    for done in runs:
        rows.append(_median_round(done, "ms_per_frame"))
    at = {r["grid_cells"]: r["ms_per_frame"] for r in rows if tuple(r["color_size"]) == tuple(grid_size)}
    growth = round(at[max(grids)] / at[small], 3) if max(grids) in at and small in at and at[small] else None
    results = {
        "detector": name,
        "weights": str(weights) if weights else None,
        "frames": frames,
        "cases": rows,
        "grid_growth": growth,
    }
    goals = [
        Goal(f"ms per frame, {max(grids)}^2-cell grid over {small}^2", growth, GOAL_GRID_GROWTH, "x", higher_is_better=False)
    ]
    return envelope("replay_scaling", results, goals)
