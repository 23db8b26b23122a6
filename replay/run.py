"""The replay loop: a logged session through repair, detection, MGP, localisation and Bayes fusion into
a post-processed semantic map, with its pictures, description files and (given the truth) its scores.

Per synchronised frame (``toolkit.session.sync.FrameIterator``: color, registered depth, pose from
TF, latest ``/map``): repair the depth; detect every ``detect_every`` frames; carry boxes forward with
MGP; localise each box (centroid of its valid 3-D points), move the point to the map and to a cell;
update the per-class fusion layers with the hits and with misses over the camera's visible cells.
At the end the layers are thresholded and turned into rectangles.

The detector is any callable ``images -> list[Detections]``: the Light_L model
(:class:`toolkit.detector.Detector`) or, for a simulated session, :class:`TruthDetector`, which
returns the ground-truth boxes (an oracle that isolates the mapping stages from detection errors).
"""

from __future__ import annotations

import json
import math
import time
from collections import deque
from collections.abc import Callable
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from toolkit import __version__
from toolkit.config import PipelineConfig, config_hash, config_to_dict
from toolkit.errors import SyncError, UsageError
from toolkit.files import atomic_output, atomic_write_text
from toolkit.fusion import Hit, SemanticFusion, sector_cells, seen_in_depth, visible_cells
from toolkit.geometry import iou_matrix
from toolkit.localise import localise, to_cell, to_map
from toolkit.mgp import Propagator, merge
from toolkit.provenance import git_commit, path_checksum, peak_rss_mb
from toolkit.records import Detections, Frame, OccupancyGrid
from toolkit.repair import repair_depth
from toolkit.semantic_map import SemanticMap, extract_objects
from toolkit.session.reader import open_session
from toolkit.session.sync import FrameIterator

__all__ = ["ReplayResult", "TruthDetector", "detectable", "evaluate_map", "in_frame_truth", "replay"]

DetectFn = Callable[[list[np.ndarray]], list[Detections]]


def detectable(o: dict[str, Any], min_visible: float = 0.3, min_pixels: int = 150, plain_pixels: int = 3000) -> bool:
    """Whether a perfect detector would report a truth object of one frame: at least ``min_pixels``
    visible, and either ``min_visible`` of it in view or ``plain_pixels`` (a big object cut by the
    image edge is still plain to see)."""
    return bool(o["pixels"] >= min_pixels and (o["visible_fraction"] >= min_visible or o["pixels"] >= plain_pixels))


class TruthDetector:
    """Ground-truth boxes of a simulated session as detections (score 1), keyed by the color stamp;
    the objects :func:`detectable` keeps."""

    def __init__(self, truth: dict[str, Any], min_visible: float = 0.3, min_pixels: int = 150) -> None:
        self.classes = tuple(truth["classes"])
        self._by_stamp = {f["stamp_ns"]: f for f in truth["frames"]}
        self.min_visible, self.min_pixels = min_visible, min_pixels
        self.stamp: int | None = None

    def __call__(self, images: list[np.ndarray]) -> list[Detections]:
        fr = self._by_stamp.get(self.stamp or -1)
        if fr is None:
            return [Detections.empty(self.classes) for _ in images]
        objs = [o for o in fr["objects"] if detectable(o, self.min_visible, self.min_pixels)]
        boxes = np.array([o["box"] for o in objs], np.float32).reshape(-1, 4)
        labels = np.array([self.classes.index(o["label"]) for o in objs], np.int64)
        return [Detections(boxes, labels, np.ones(len(objs), np.float32), np.zeros(len(objs), bool), self.classes)]


@dataclass
class ReplayResult:
    """What a replay produced."""

    out: Path
    semantic_map: SemanticMap
    frames: int
    used: int
    seconds: float
    timings_ms: dict[str, float]
    evaluation: dict[str, Any] | None = None
    files: list[str] = field(default_factory=list)


def _heading_and_hfov(frame: Frame) -> tuple[tuple[float, float], float, float]:
    assert frame.T_map_cam is not None
    z = frame.T_map_cam[:3, 2]
    heading = math.atan2(z[1], z[0])
    w = frame.color.shape[1]
    hfov = 2 * math.atan(w / (2 * frame.K[0, 0]))
    return (float(frame.T_map_cam[0, 3]), float(frame.T_map_cam[1, 3])), heading, hfov


def _box_bearings(frame: Frame, box: np.ndarray) -> tuple[float, float]:
    """Map-frame bearings (radians) of the rays through a box's left and right edges."""
    assert frame.T_map_cam is not None
    R = frame.T_map_cam[:3, :3]
    fx, cx = frame.K[0, 0], frame.K[0, 2]
    out = []
    for u in (float(box[0]), float(box[2])):
        d = R @ np.array([(u - 0.5 - cx) / fx, 0.0, 1.0])
        out.append(math.atan2(d[1], d[0]))
    return out[0], out[1]


def _raw_fraction(depth_m: np.ndarray, box: np.ndarray) -> float:
    """Share of a box's pixels with a valid depth in the unrepaired image."""
    h, w = depth_m.shape
    c0, r0 = max(0, int(box[0])), max(0, int(box[1]))
    c1, r1 = min(w, math.ceil(box[2])), min(h, math.ceil(box[3]))
    if c1 <= c0 or r1 <= r0:
        return 0.0
    return float(np.count_nonzero(depth_m[r0:r1, c0:c1])) / ((r1 - r0) * (c1 - c0))


STATE_FILE = "state.npz"
PARTIAL_JSONL = "detections.jsonl.partial"


def _dets_arrays(d: Detections, prefix: str) -> dict[str, np.ndarray]:
    return {
        f"{prefix}_boxes": d.boxes_xyxy,
        f"{prefix}_labels": d.labels,
        f"{prefix}_scores": d.scores,
        f"{prefix}_prop": d.propagated,
    }


def _dets_from(st: Any, prefix: str, classes: tuple[str, ...]) -> Detections:
    return Detections(st[f"{prefix}_boxes"], st[f"{prefix}_labels"], st[f"{prefix}_scores"], st[f"{prefix}_prop"], classes)


def _save_state(
    out: Path,
    next_index: int,
    used: int,
    offset: int,
    fusion: SemanticFusion,
    fwd_state: tuple[np.ndarray | None, Detections, np.ndarray] | None,
    mgp_stats: dict[str, Any],
    timings: dict[str, float],
    key: str,
    span: list[int],
) -> None:
    g = fusion.grid
    assert g is not None
    arrays: dict[str, Any] = {
        "next_index": np.int64(next_index),
        "used": np.int64(used),
        "jsonl_offset": np.int64(offset),
        "key": np.array(key),
        "span": np.array(span, np.int64),
        "timings": np.array(json.dumps(timings)),
        "logodds": fusion._lo,
        "hits": fusion._hits,
        "hits_p": fusion._hits_p,
        "fusion_frames": np.int64(fusion.frames),
        "grid_data": g.data,
        "grid_meta": np.array([g.resolution_m, *g.origin_xy_yaw, g.stamp_ns], np.float64),
        "grid_frame": np.array(g.frame_id),
        "mgp_stats": np.array(json.dumps(mgp_stats)),
    }
    if fwd_state is not None and fwd_state[0] is not None:
        arrays["mgp_prev"] = fwd_state[0]
        arrays.update(_dets_arrays(fwd_state[1], "mgp"))
        arrays["mgp_ages"] = fwd_state[2]
    with atomic_output(out / STATE_FILE) as tmp, tmp.open("wb") as f:
        np.savez(f, **arrays)


@dataclass
class _Pending:
    """A frame between detection and fusion, held while the boxes of later frames are carried back."""

    frame: Frame
    depth: np.ndarray
    fresh: Detections
    forward: Detections  # fresh merged with the boxes carried forward (fresh alone without forward MGP)
    small: np.ndarray | None  # MGP's tracking image
    fwd_stats: dict[str, int] | None  # forward MGP's counters just after this frame
    fwd_ages: np.ndarray | None = None  # forward MGP's box ages just after this frame


def replay(
    session: str | Path,
    out: str | Path,
    cfg: PipelineConfig,
    detector: DetectFn,
    classes: tuple[str, ...],
    truth: dict[str, Any] | None = None,
    mgp: bool = True,
    limit: int | None = None,
    progress: Callable[[int, int], None] | None = None,
    resume: bool = False,
    checkpoint_every: int = 100,
    truth_file: str | Path | None = None,
) -> ReplayResult:
    """Replay ``session`` into ``out`` (created). See the module doc for the stages.

    Every ``checkpoint_every`` frames the state (fusion layers, MGP's last frame and boxes, counters,
    the length of ``detections.jsonl`` so far) is saved atomically to ``state.npz``; ``resume``
    continues from it and ends with the same map as an uninterrupted run.

    Raises:
        SyncError: the session has no usable frame (no color/depth pair with a pose and a map).
        UsageError: ``resume`` with a state saved by another session, config or options.
    """
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    t_start = time.perf_counter()
    timings = dict.fromkeys(("read", "repair", "detect", "mgp", "localise", "fusion"), 0.0)
    fusion = SemanticFusion(classes, cfg.fusion)
    direction = cfg.mgp.direction if mgp and cfg.mgp.enabled else None
    fwd = Propagator(cfg.mgp) if direction in ("forward", "both") else None
    bwd = Propagator(cfg.mgp) if direction in ("backward", "both") else None
    tracker = fwd or bwd
    lookahead = cfg.mgp.backward_frames if bwd is not None else 0
    key = json.dumps(
        {
            "session": str(Path(session).resolve()),
            "config": config_hash(cfg),
            "classes": list(classes),
            "mgp": direction,
            "limit": limit,
        }
    )
    frames = used = start_index = 0
    span = [0, 0]  # first and last stamp of the used frames
    grid: OccupancyGrid | None = None
    state_path = out / STATE_FILE
    partial = out / PARTIAL_JSONL
    if resume and state_path.exists():
        with np.load(state_path) as st:
            if str(st["key"]) != key:
                raise UsageError(f"{state_path}: saved by a run of another session, config or options; start without --resume")
            start_index, used = int(st["next_index"]), int(st["used"])
            span = [int(v) for v in st["span"]]
            timings = json.loads(str(st["timings"]))
            m = st["grid_meta"]
            grid = OccupancyGrid(
                st["grid_data"], float(m[0]), (float(m[1]), float(m[2]), float(m[3])), str(st["grid_frame"]), int(m[4])
            )
            fusion.set_grid(grid)
            fusion._lo, fusion._hits, fusion._hits_p = st["logodds"].copy(), st["hits"].copy(), st["hits_p"].copy()
            fusion.frames = int(st["fusion_frames"])
            if fwd is not None and "mgp_prev" in st.files:
                fwd._prev = st["mgp_prev"].copy()
                fwd._boxes = _dets_from(st, "mgp", classes)
                fwd.ages = st["mgp_ages"].copy()
            stats = json.loads(str(st["mgp_stats"]))
            for prop, name in ((fwd, "forward"), (bwd, "backward")):
                if prop is not None and name in stats:
                    prop.stats = stats[name]
            offset = int(st["jsonl_offset"])
        with partial.open("r+b") as f:
            f.truncate(offset)
    else:
        partial.write_bytes(b"")
        state_path.unlink(missing_ok=True)
    pending: deque[_Pending] = deque()
    emitted = 0

    def emit(jl: Any) -> None:
        """Localise and fuse the oldest pending frame, with the boxes of the pending frames after it
        carried back to it (direction backward or both)."""
        nonlocal grid, emitted
        e = pending[0]
        frame, boxes = e.frame, e.forward
        if bwd is not None and len(pending) > 1:
            t = time.perf_counter()
            size = (frame.color.shape[1], frame.color.shape[0])
            later = list(pending)[1:]
            back = later[-1].fresh
            for j in range(len(later) - 1, 0, -1):
                back = merge(later[j - 1].fresh, bwd.move(later[j].small, later[j - 1].small, back, size), cfg.mgp.nms_iou)
            assert e.small is not None
            assert later[0].small is not None
            boxes = merge(boxes, bwd.move(later[0].small, e.small, back, size), cfg.mgp.nms_iou)
            timings["mgp"] += time.perf_counter() - t
        t = time.perf_counter()
        assert frame.grid is not None
        assert frame.T_map_cam is not None
        if grid is None or (frame.grid is not grid and not _same_grid(frame.grid, grid)):
            grid = frame.grid
            fusion.set_grid(grid)
        hits = []
        records = []
        xy, heading, hfov = _heading_and_hfov(frame)
        visible = visible_cells(grid, xy, heading, hfov, cfg.fusion.max_range_m)
        if cfg.fusion.view_heights_m:
            fc = cfg.fusion
            visible = seen_in_depth(
                visible, grid, frame.T_map_cam, frame.K, e.depth, tuple(fc.view_heights_m), fc.view_tolerance_m
            )
        shielded = []
        for b, lab, sc, pr in zip(boxes.boxes_xyxy, boxes.labels, boxes.scores, boxes.propagated, strict=True):
            p_cam = None
            m = cfg.localise.edge_margin_px
            hh, ww = e.depth.shape
            cut = m >= 0 and (b[0] <= m or b[1] <= m or b[2] >= ww - m or b[3] >= hh - m)
            if not cut and _raw_fraction(frame.depth_m, b) >= cfg.localise.min_raw_fraction:
                p_cam = localise(e.depth, frame.K, b, cfg.localise.method, cfg.localise.min_points)
            reach = cfg.fusion.max_range_m
            if p_cam is not None:
                reach = min(reach, math.hypot(p_cam[0], p_cam[2]) + cfg.fusion.box_margin_m)
            shielded.append((int(lab), sector_cells(visible, grid, xy, _box_bearings(frame, b), reach)))
            rec: dict[str, Any] = {
                "box": [round(float(v), 1) for v in b],
                "label": classes[int(lab)],
                "score": round(float(sc), 4),
                "propagated": bool(pr),
            }
            if p_cam is not None and p_cam[2] <= cfg.fusion.max_range_m:
                p_map = to_map(p_cam, frame.T_map_cam)
                cell = to_cell(p_map, grid)
                rec.update(
                    point_cam=[round(float(v), 4) for v in p_cam],
                    point_map=[round(float(v), 4) for v in p_map],
                    cell=list(cell) if cell else None,
                )
                if cell is not None:
                    hits.append(Hit(int(lab), cell[0], cell[1], bool(pr)))
            records.append(rec)
        timings["localise"] += time.perf_counter() - t
        t = time.perf_counter()
        fusion.update(hits, visible, shielded)
        timings["fusion"] += time.perf_counter() - t
        fresh_rec = [
            {"box": [round(float(v), 1) for v in b], "label": classes[int(lab)], "score": round(float(sc), 4)}
            for b, lab, sc in zip(e.fresh.boxes_xyxy, e.fresh.labels, e.fresh.scores, strict=True)
        ]
        jl.write(json.dumps({"index": frame.index, "stamp_ns": frame.stamp_ns, "boxes": records, "fresh": fresh_rec}) + "\n")
        emitted += 1
        if checkpoint_every and emitted % checkpoint_every == 0:
            jl.flush()
            # Resuming re-reads the frames still pending, so the state is the one just after this frame.
            nxt = pending[1].frame.index if len(pending) > 1 else frame.index + 1
            mgp_stats = {"forward": e.fwd_stats, "backward": dict(bwd.stats) if bwd is not None else None}
            fwd_state = (e.small, e.forward, e.fwd_ages) if fwd is not None and e.fwd_ages is not None else None
            _save_state(
                out, nxt, used - len(pending) + 1, partial.stat().st_size, fusion, fwd_state, mgp_stats, timings, key, span
            )
        pending.popleft()

    with open_session(session) as s, partial.open("a") as jl:
        it = FrameIterator(s, cfg, require_pose=True, limit=limit)
        total = limit or 0
        t_read = time.perf_counter()
        for frame in it:
            frames += 1
            if frame.index < start_index:
                t_read = time.perf_counter()
                continue
            timings["read"] += time.perf_counter() - t_read
            if frame.T_map_cam is None or frame.grid is None:
                t_read = time.perf_counter()
                continue
            used += 1
            span = [span[0] or frame.stamp_ns, frame.stamp_ns]
            t = time.perf_counter()
            depth = repair_depth(frame.depth_m, cfg.repair).depth if cfg.repair.enabled else frame.depth_m
            timings["repair"] += time.perf_counter() - t
            t = time.perf_counter()
            if isinstance(detector, TruthDetector):
                detector.stamp = frame.stamp_ns
            fresh = detector([frame.color])[0] if (frame.index % cfg.detector.detect_every == 0) else Detections.empty(classes)
            timings["detect"] += time.perf_counter() - t
            t = time.perf_counter()
            small = tracker.tracking_image(frame.color) if tracker is not None else None
            forward = fwd.step(frame.color, fresh, small) if fwd is not None else fresh
            timings["mgp"] += time.perf_counter() - t
            pending.append(
                _Pending(
                    frame,
                    depth,
                    fresh,
                    forward,
                    small,
                    dict(fwd.stats) if fwd is not None else None,
                    fwd.ages.copy() if fwd is not None else None,
                )
            )
            if len(pending) > lookahead:
                emit(jl)
            if progress is not None:
                progress(frames, total)
            t_read = time.perf_counter()
        while pending:
            emit(jl)
        stats = it.stats
    if used == 0:
        raise SyncError(
            f"{session}: no usable frame (color+depth pair with a pose and a /map); read {frames}, dropped {dict(stats.dropped)}"
        )
    assert grid is not None
    partial.replace(out / "detections.jsonl")
    smap = extract_objects(
        fusion.labelled(), fusion.probabilities(), grid, classes, cfg.postprocess, fusion.hits, fusion.hits_propagated
    )
    files = _write_outputs(out, smap, fusion, grid, classes)
    seconds = time.perf_counter() - t_start
    # The session's duration from the used frames' stamps (one frame period added for the last one).
    session_s = (span[1] - span[0]) / 1e9 * used / (used - 1) if used > 1 else 0.0
    evaluation = None
    if truth is not None:
        evaluation = evaluate_map(
            smap, truth, _frame_eval_from(out / "detections.jsonl", classes), max_range_m=cfg.fusion.max_range_m
        )
        atomic_write_text(out / "evaluation.json", json.dumps(evaluation, indent=1) + "\n")
        files.append("evaluation.json")
    run = {
        "semmap": __version__,
        "session": str(Path(session).resolve()),
        "detector": _detector_record(detector),
        "truth_file": str(Path(truth_file).resolve()) if truth_file else None,
        "limit": limit,
        "config": config_to_dict(cfg),
        "config_hash": config_hash(cfg),
        "frames_read": frames,
        "frames_used": used,
        "resumed_at_frame": start_index if resume else None,
        "dropped": dict(stats.dropped),
        "seconds": round(seconds, 3),
        "timings_ms_per_frame": {k: round(v * 1000 / max(used, 1), 3) for k, v in timings.items()},
        "session_seconds": round(session_s, 3),
        "x_real_time": round(session_s / seconds, 3) if seconds > 0 and not resume else None,
        "mgp": asdict(cfg.mgp) if direction is not None else None,
        "mgp_stats": {"forward": fwd.stats if fwd else None, "backward": bwd.stats if bwd else None} if direction else None,
        "objects": len(smap.objects),
        "device": {
            "detector": str(getattr(detector, "device", "truth" if isinstance(detector, TruthDetector) else "?")),
            "runtime": getattr(detector, "runtime", None),
            "repair": f"{cfg.repair.backend} on {cfg.repair.device}",
        },
        "peak_rss_mb": peak_rss_mb(),
        "commit": git_commit(),
        "session_checksum": path_checksum(session),
    }
    atomic_write_text(out / "run.json", json.dumps(run, indent=1, default=str) + "\n")
    state_path.unlink(missing_ok=True)
    files += ["run.json", "detections.jsonl"]
    return ReplayResult(out, smap, frames, used, seconds, run["timings_ms_per_frame"], evaluation, files)


def _detector_record(detector: Any) -> dict[str, Any]:
    """What detected: the oracle, or a model with its weights file and checksum."""
    if isinstance(detector, TruthDetector):
        return {"kind": "truth"}
    weights = getattr(detector, "weights_path", None)
    if weights is None:
        return {"kind": type(detector).__name__}
    return {
        "kind": "model",
        "weights": str(Path(weights).resolve()),
        "weights_checksum": path_checksum(weights),
        "base_net": getattr(detector, "meta", {}).get("base_net"),
        "runtime": getattr(detector, "runtime", None),
        "score_threshold": getattr(detector, "score_threshold", None),
    }


def in_frame_truth(o: dict[str, Any]) -> bool:
    """Whether a truth object of one frame counts in the frame-level evaluation: at least 150 pixels
    and 30 % of it in view (less visible objects are ignore regions)."""
    return detectable(o, plain_pixels=1 << 62)


def _same_grid(a: OccupancyGrid, b: OccupancyGrid) -> bool:
    return a.stamp_ns == b.stamp_ns and a.data.shape == b.data.shape and a.origin_xy_yaw == b.origin_xy_yaw


def _frame_eval_from(jsonl: Path, classes: tuple[str, ...]) -> list[dict[str, Any]]:
    """Per frame, the fresh and the merged boxes, read back from ``detections.jsonl``."""

    def dets(items: list[dict[str, Any]], propagated: bool) -> Detections:
        n = len(items)
        return Detections(
            np.array([i["box"] for i in items], np.float32).reshape(-1, 4),
            np.array([classes.index(i["label"]) for i in items], np.int64),
            np.array([i["score"] for i in items], np.float32),
            np.array([i.get("propagated", False) for i in items], bool) if propagated else np.zeros(n, bool),
            classes,
        )

    out = []
    with jsonl.open() as f:
        for line in f:
            r = json.loads(line)
            out.append({"stamp_ns": r["stamp_ns"], "fresh": dets(r["fresh"], False), "merged": dets(r["boxes"], True)})
    return out


def _write_outputs(
    out: Path, smap: SemanticMap, fusion: SemanticFusion, grid: OccupancyGrid, classes: tuple[str, ...]
) -> list[str]:
    import cv2

    atomic_write_text(out / "semantic_map.txt", smap.description())
    atomic_write_text(out / "semantic_map.json", smap.as_json() + "\n")
    # map_server format: PGM rows top-down (the grid's last row first), 254 free, 0 occupied, 205 unknown.
    pgm = np.where(grid.data < 0, 205, np.where(grid.data >= 65, 0, 254)).astype(np.uint8)[::-1]
    ok, buf = cv2.imencode(".pgm", pgm)
    if not ok:
        raise UsageError("cannot encode map.pgm")
    with atomic_output(out / "map.pgm") as tmp:
        tmp.write_bytes(buf.tobytes())
    ox, oy, oyaw = grid.origin_xy_yaw
    atomic_write_text(
        out / "map.yaml",
        f"image: map.pgm\nresolution: {grid.resolution_m}\norigin: [{ox}, {oy}, {oyaw}]\nnegate: 0\noccupied_thresh: 0.65\nfree_thresh: 0.196\n",
    )
    with atomic_output(out / "layers.npz") as tmp, tmp.open("wb") as f:
        np.savez_compressed(
            f,
            probabilities=fusion.probabilities(),
            classes=np.array(classes),
            resolution=grid.resolution_m,
            origin=np.array(grid.origin_xy_yaw),
        )
    _draw(out, smap, fusion, grid, classes)
    return [
        "semantic_map.txt",
        "semantic_map.json",
        "map.pgm",
        "map.yaml",
        "layers.npz",
        "semantic_map.png",
        "semantic_map_raw.png",
    ]


def _draw(out: Path, smap: SemanticMap, fusion: SemanticFusion, grid: OccupancyGrid, classes: tuple[str, ...]) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from matplotlib.patches import Patch, Rectangle

    palette = plt.get_cmap("tab10")
    ox, oy, _ = grid.origin_xy_yaw
    extent = (ox, ox + grid.width * grid.resolution_m, oy, oy + grid.height * grid.resolution_m)
    shade = np.where(grid.data < 0, 0.7, np.where(grid.data >= 65, 0.0, 1.0))
    lab = fusion.labelled()
    for name, with_rects in (("semantic_map_raw.png", False), ("semantic_map.png", True)):
        fig, ax = plt.subplots(figsize=(9, 9 * grid.height / max(grid.width, 1) + 0.8))
        ax.imshow(shade, cmap="gray", vmin=0, vmax=1, origin="lower", extent=extent, interpolation="nearest")
        if with_rects:
            for o in smap.objects:
                c = palette(classes.index(o.label) % 10)
                x0, y0, x1, y1 = o.world_rect
                ax.add_patch(Rectangle((x0, y0), x1 - x0, y1 - y0, fc=(*c[:3], 0.45), ec=c, lw=2))
                ax.text(x0, y1, str(o.id), fontsize=7, color="black", va="bottom")
        else:
            rgba = np.zeros((*grid.data.shape, 4))
            for k in range(len(classes)):
                rgba[lab[k]] = (*palette(k % 10)[:3], 1.0)
            ax.imshow(rgba, origin="lower", extent=extent, interpolation="nearest")
        ax.legend(
            handles=[Patch(color=palette(k % 10), label=c) for k, c in enumerate(classes)],
            loc="upper left",
            bbox_to_anchor=(1, 1),
            fontsize=8,
        )
        ax.set_title("semantic map" if with_rects else "labelled cells before post-processing")
        ax.set_xlabel("x (m)")
        ax.set_ylabel("y (m)")
        fig.tight_layout()
        with atomic_output(out / name) as tmp:
            fig.savefig(tmp, dpi=90, format="png")
        plt.close(fig)


def _rect_distance(rect: tuple[float, float, float, float], p: tuple[float, float]) -> float:
    x0, y0, x1, y1 = rect
    dx = max(x0 - p[0], 0.0, p[0] - x1)
    dy = max(y0 - p[1], 0.0, p[1] - y1)
    return math.hypot(dx, dy)


def evaluate_map(
    smap: SemanticMap,
    truth: dict[str, Any],
    frame_eval: list[dict[str, Any]] | None = None,
    radius_m: float = 0.5,
    max_range_m: float = 4.5,
) -> dict[str, Any]:
    """Object-level precision/recall/F1 per class and position error; frame-level detection recall and
    precision with and without MGP.

    Matching rule: a map object matches a true object of the same class whose footprint centre lies
    within ``radius_m`` of the object's rectangle; pairs are taken greedily by that distance, one to
    one. Only true objects the camera saw count: :func:`detectable` in at least one frame, within
    ``max_range_m`` (the depth range: farther objects cannot be placed). Position error is the
    distance from the rectangle's centre to the true centre, over matched pairs.
    """
    seen_ids = {
        o["id"] for f in truth["frames"] for o in f["objects"] if detectable(o) and o.get("distance_m", 0.0) <= max_range_m
    }
    gts = [o for o in truth["world"]["objects"] if o["label"] and o["id"] in seen_ids]
    classes = list(truth["classes"])
    per: dict[str, Any] = {}
    errors = []
    for c in classes:
        g = [o for o in gts if o["label"] == c]
        m = [o for o in smap.objects if o.label == c]
        pairs = sorted(
            ((_rect_distance(mo.world_rect, tuple(go["centre"][:2])), i, j) for i, mo in enumerate(m) for j, go in enumerate(g)),
        )
        used_m: set[int] = set()
        used_g: set[int] = set()
        for d, i, j in pairs:
            if d > radius_m or i in used_m or j in used_g:
                continue
            used_m.add(i)
            used_g.add(j)
            cx, cy = m[i].centre_m
            errors.append(math.hypot(cx - g[j]["centre"][0], cy - g[j]["centre"][1]))
        tp = len(used_m)
        prec = tp / len(m) if m else (1.0 if not g else 0.0)
        rec = tp / len(g) if g else (1.0 if not m else 0.0)
        f1 = 2 * prec * rec / (prec + rec) if prec + rec else 0.0
        per[c] = {"true_objects": len(g), "map_objects": len(m), "matched": tp, "precision": prec, "recall": rec, "f1": f1}
    present = [v for v in per.values() if v["true_objects"] or v["map_objects"]]
    result: dict[str, Any] = {
        "rule": f"same class, true centre within {radius_m} m of the map rectangle, greedy one-to-one; true objects the camera saw",
        "per_class": per,
        "mean_f1": float(np.mean([v["f1"] for v in present])) if present else 0.0,
        "mean_position_error_m": float(np.mean(errors)) if errors else None,
    }
    if frame_eval:
        result["frames"] = _frame_scores(truth, frame_eval)
    return result


def _frame_scores(truth: dict[str, Any], frame_eval: list[dict[str, Any]]) -> dict[str, Any]:
    """Detection recall/precision per frame (IoU >= 0.5, same class) for fresh boxes and after MGP.
    The truth is the objects at least 30 % in view with 150 pixels; an unmatched box whose area lies at
    least half on a less visible object of its class is ignored."""
    by = {f["stamp_ns"]: f for f in truth["frames"]}
    classes = list(truth["classes"])
    out = {}
    for key in ("fresh", "merged"):
        tp = fp = fn = 0
        for fe in frame_eval:
            fr = by.get(fe["stamp_ns"])
            if fr is None:
                continue
            # Objects less than 30 % in view (cut by the image edge or hidden) are like VOC's
            # "difficult": a box lying mostly on one (COCO's ignore rule) is neither right nor wrong.
            gt = [o for o in fr["objects"] if in_frame_truth(o)]
            hard = [o for o in fr["objects"] if not in_frame_truth(o)]
            gb = np.array([o["box"] for o in gt], np.float64).reshape(-1, 4)
            gl = np.array([classes.index(o["label"]) for o in gt], int)
            hb = np.array([o["box"] for o in hard], np.float64).reshape(-1, 4)
            hl = np.array([classes.index(o["label"]) for o in hard], int)
            d: Detections = fe[key]
            ious = iou_matrix(d.boxes_xyxy.astype(np.float64), gb)
            hious = iou_matrix(d.boxes_xyxy.astype(np.float64), hb, over_a=True)
            used = np.zeros(len(gb), bool)
            for k in np.argsort(-d.scores, kind="stable"):
                cand = np.where((gl == d.labels[k]) & ~used, ious[k], 0.0) if len(gb) else np.zeros(0)
                if cand.size and cand.max() >= 0.5:
                    used[int(np.argmax(cand))] = True
                    tp += 1
                elif not (len(hb) and np.any((hl == d.labels[k]) & (hious[k] >= 0.5))):
                    fp += 1
            fn += int((~used).sum())
        out["without_mgp" if key == "fresh" else "with_mgp"] = {
            "recall": tp / (tp + fn) if tp + fn else 0.0,
            "precision": tp / (tp + fp) if tp + fp else 0.0,
            "tp": tp,
            "fp": fp,
            "fn": fn,
        }
    return out
