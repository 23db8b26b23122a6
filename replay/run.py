"""The replay loop: a logged session through :class:`toolkit.pipeline.ReplayPipeline` into a run folder.

Per synchronised frame (``toolkit.session.sync.FrameIterator``: color, registered depth, pose from
TF, latest ``/map``) the pipeline repairs the depth, detects, carries boxes with MGP and builds the
map (:mod:`toolkit.mapping`). This module owns only the loop around it: progress, checkpoints and
resume, the run record (``run.json``); the files of the map come from :mod:`replay.outputs` and the
scores (given the truth) from :mod:`replay.evaluate`.

The detector is any :class:`toolkit.pipeline.FrameDetector`: the Light_L model
(:class:`toolkit.detector.Detector`) or, for a simulated session, :class:`TruthDetector`, which
returns the ground-truth boxes (an oracle that isolates the mapping stages from detection errors).
"""

from __future__ import annotations

import json
import time
import zipfile
from collections.abc import Callable, Iterator, Mapping
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from replay.evaluate import evaluate_map, frame_eval_from
from replay.outputs import frame_record, write_outputs
from toolkit.bench.envelope import thread_budget as library_threads
from toolkit.config import PipelineConfig, config_hash, config_to_dict
from toolkit.errors import InputError, SyncError, UsageError
from toolkit.files import atomic_output, atomic_write_text, claim_output_dir, read_marker
from toolkit.pipeline import FrameDetector, ReplayPipeline
from toolkit.pipelined import ThreadBudget, apply_thread_budget, keep_freed_memory, run_frames, set_numba_threads, thread_budget
from toolkit.provenance import BackgroundChecksum, git_commit, path_checksum, peak_rss_mb, rss_mb
from toolkit.recorded import RecordedDetector
from toolkit.records import Frame
from toolkit.runfiles import read_detections_jsonl
from toolkit.semantic_map import SemanticMap
from toolkit.session.reader import open_session
from toolkit.session.sync import FrameIterator, ResumePoint
from toolkit.sim.oracle import TruthDetector, detectable, in_frame_truth
from toolkit.version import __version__

__all__ = ["ReplayResult", "TruthDetector", "detectable", "evaluate_map", "in_frame_truth", "replay"]

STATE_FILE = "state.npz"
PARTIAL_JSONL = "detections.jsonl.partial"
STATE_VERSION = 6
RSS_EVERY = 100  # frames between the resident-memory samples of run.json's rss_mb_by_frame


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
    dropped: dict[str, int] = field(default_factory=dict)
    skipped: dict[str, int] = field(default_factory=dict)


def counts(counter: Mapping[str, int]) -> str:
    """``reason: n, reason: n`` in falling count."""
    return ", ".join(f"{k}: {v}" for k, v in sorted(counter.items(), key=lambda kv: -kv[1]))


def recognise_run_dir(folder: Path) -> dict[str, Any] | None:
    """A replay run folder of a semmap version before output markers: its ``run.json``'s session."""
    try:
        run = json.loads((folder / "run.json").read_text())
    except (OSError, ValueError, UnicodeDecodeError):
        return None
    if not isinstance(run, dict) or "semmap" not in run or "frames_used" not in run:
        return None
    return {"kind": "replay", "owner": run.get("session")}


def default_run_dir(session: str | Path, root: str | Path = Path("runs") / "replay") -> Path:
    """``runs/replay/<session name>`` (dots as underscores), or ``<name>-2``, ``-3``... when that
    folder holds the run of another session with the same name: a new run never replaces another
    session's."""
    src = Path(session)
    owner = str(src.resolve())
    base = Path(root) / src.name.replace(".", "_")
    for k in range(1, 10_000):
        cand = base if k == 1 else base.with_name(f"{base.name}-{k}")
        if not cand.exists() or (cand.is_dir() and not any(cand.iterdir())):
            return cand
        info = read_marker(cand) or recognise_run_dir(cand)
        if info is not None and info.get("kind") == "replay" and info.get("owner") == owner:
            return cand
    raise UsageError(f"{base}: 10,000 run folders of sessions named {src.name}; pass --out")


def replay(
    session: str | Path,
    out: str | Path,
    cfg: PipelineConfig,
    detector: FrameDetector,
    classes: tuple[str, ...] | None = None,
    truth: dict[str, Any] | None = None,
    mgp: bool = True,
    limit: int | None = None,
    progress: Callable[[int, int], None] | None = None,
    resume: bool = False,
    checkpoint_every: int = 100,
    truth_file: str | Path | None = None,
    force: bool = False,
) -> ReplayResult:
    """Replay ``session`` into ``out`` (created and marked as this session's run folder; a folder
    holding anything else is refused unless ``force``, see :func:`toolkit.files.claim_output_dir`).
    See the module doc for the stages.

    Every ``checkpoint_every`` frames the state (the pipeline's :meth:`~ReplayPipeline.state`, the
    counters, the length of ``detections.jsonl`` so far) is saved atomically to ``state.npz``;
    ``resume`` continues from it and ends with the same map as an uninterrupted run.

    Raises:
        SyncError: the session has no usable frame (no color/depth pair with a pose and a map).
        UsageError: ``resume`` with a state saved by another session, config, detector or options; ``classes``
            other than the detector's.
    """
    if isinstance(detector, RecordedDetector):
        detector.check(session, out, cfg.detector.detect_every)
    out = claim_output_dir(out, "replay", str(Path(session).resolve()), force=force, recognise=recognise_run_dir)
    t_start = time.perf_counter()
    if classes is not None and tuple(classes) != tuple(detector.classes):
        raise UsageError(f"classes {list(classes)} differ from the detector's {list(detector.classes)}")
    pipe = ReplayPipeline(cfg, detector, mgp)
    classes = pipe.classes
    key = json.dumps(
        {
            "session": str(Path(session).resolve()),
            "config": config_hash(cfg),
            "classes": list(classes),
            "mgp": pipe.direction,
            "limit": limit,
            "state": STATE_VERSION,
            "detector": _detector_record(detector),  # a run goes on with the detector it began with
        }
    )
    frames = used = start_index = 0
    resume_at: ResumePoint | None = None  # where the reader picks the session up again
    read_s = 0.0  # reading before this run (resumed): decoding, pairing, registration
    sensor_repair_s = 0.0  # the sensor depth's repair in the reader before this run
    span = [0, 0]  # first and last stamp of the used frames
    rss: list[list[float]] = []  # [frames used, resident MiB] every RSS_EVERY frames (this process's; not kept on resume)
    state_path = out / STATE_FILE
    partial = out / PARTIAL_JSONL
    if resume and state_path.exists():
        try:
            with np.load(state_path, allow_pickle=False) as st:
                if str(st["key"]) != key:
                    raise UsageError(
                        f"{state_path}: saved by a run of another session, config, detector or options; start without --resume"
                    )
                pipe.restore(st)
                start_index, used = pipe.next_index, int(st["used"])
                span = [int(v) for v in st["span"]]
                read_s = float(st["read_s"])
                sensor_repair_s = float(st["sensor_repair_s"])
                offset = int(st["jsonl_offset"])
                text = st["sync_resume"].tobytes().decode("utf-8")
                resume_at = ResumePoint.from_json(text) if text else None
                if (resume_at.index if resume_at else 0) != start_index:
                    raise ValueError(
                        f"the reader resumes at frame {resume_at.index if resume_at else 0}, the map at {start_index}"
                    )
        except (OSError, EOFError, ValueError, KeyError, TypeError, IndexError, zipfile.BadZipFile) as err:
            why = " ".join(str(err).split())[:100]
            raise InputError(
                f"{state_path}: the resume state is damaged ({type(err).__name__}: {why}); start again without --resume"
            ) from None
        if not (partial.exists() and 0 <= offset <= partial.stat().st_size):
            raise InputError(f"{partial}: missing or shorter than the resume state says; start again without --resume")
        with partial.open("r+b") as f:
            f.truncate(offset)
    else:
        partial.write_bytes(b"")
        state_path.unlink(missing_ok=True)

    def net_read() -> float:
        """This run's reading seconds without the sensor depth's repair and the waits for the
        registering thread, with registration (which that thread does) counted in."""
        threaded = it.register_ahead > 0
        return reading.seconds - it.wait_s - it.repair_s + (it.register_s if threaded else 0.0)

    def checkpoint(jl: Any) -> None:
        jl.flush()
        if limit is not None and pipe.next_index >= limit:
            # The reader stopped at the limit, part-way through the pairs it had read ahead: the
            # earlier state resumes to the same counts, this one would not.
            return
        at = it.resume_point(pipe.next_index)
        arrays = {
            **pipe.state(),
            "sync_resume": np.frombuffer((at.to_json() if at is not None else "").encode("utf-8"), np.uint8),
            "key": np.array(key),
            "used": np.int64(used - pipe.pending),
            "span": np.array(span, np.int64),
            "read_s": np.float64(read_s + net_read()),
            "sensor_repair_s": np.float64(sensor_repair_s + it.repair_s),
            "jsonl_offset": np.int64(partial.stat().st_size),
        }
        with atomic_output(state_path) as tmp, tmp.open("wb") as f:
            np.savez(f, **arrays)

    budget = thread_budget(cfg.compute)
    apply_thread_budget(budget, torch_detector=getattr(detector, "runtime", None) == "torch")
    malloc = keep_freed_memory(cfg.compute.keep_freed_mb)
    reading = _Reading()  # counted where the session is read (a thread when pipelined)

    t_frames = [0.0, 0.0]  # when the first usable frame came out of the reader, and when the last reached the map

    def usable(source: FrameIterator) -> Iterator[Frame]:
        frames_in = iter(source)
        while True:
            t = time.perf_counter()
            frame = next(frames_in, None)
            if frame is None:
                return
            reading.seconds += time.perf_counter() - t
            if frame.grid is None:
                source.drop_frame(frame, "no /map yet")
            elif frame.T_map_cam is not None:
                t_frames[0] = t_frames[0] or time.perf_counter()
                yield frame

    # The session is hashed beside the replay (needed only for run.json); a failed replay stops it.
    with BackgroundChecksum(session) as checksum:
        with open_session(session) as s, partial.open("a") as jl:
            it = FrameIterator(
                s,
                cfg,
                require_pose=True,
                limit=limit,
                repair=True,
                register_ahead=cfg.compute.queue_frames if budget.workers >= 3 else 0,
                thread_setup=lambda: set_numba_threads(budget.repair),
                resume=resume_at,
            )
            total = limit or 0
            for frame, results in run_frames(pipe, usable(it), budget, cfg.compute):
                used += 1
                if used % RSS_EVERY == 0:
                    rss.append([used, rss_mb()])
                span = [span[0] or frame.stamp_ns, frame.stamp_ns]
                for res in results:
                    jl.write(json.dumps(frame_record(res, classes)) + "\n")
                    if checkpoint_every and pipe.emitted % checkpoint_every == 0:
                        checkpoint(jl)
                if progress is not None:
                    progress(frame.index + 1, total)  # frames read up to this one (the reading thread may be ahead)
            for res in pipe.drain():
                jl.write(json.dumps(frame_record(res, classes)) + "\n")
            t_frames[1] = time.perf_counter()
            frames = it.stats.frames  # with the frames before the resume point, which this run did not read
            read_s += net_read()
            sensor_repair_s += it.repair_s
            stats = it.stats
        if used == 0:
            left_out = f"; messages left out: {counts(stats.skipped)}" if stats.skipped else ""
            first = f" (first: {stats.notes[0]})" if stats.notes else ""
            raise SyncError(
                f"{session}: no usable frame (color+depth pair with a pose and a /map); read {frames}, "
                f"dropped {counts(stats.dropped) or 'none'}{left_out}{first}"
            )
        partial.replace(out / "detections.jsonl")
        smap = pipe.finish()
        grid = pipe.builder.grid
        assert grid is not None
        files = write_outputs(out, smap, pipe.builder.fusion, grid, classes)
        seconds = time.perf_counter() - t_start
        # The session's duration from the used frames' stamps (one frame period added for the last one).
        session_s = (span[1] - span[0]) / 1e9 * used / (used - 1) if used > 1 else 0.0
        evaluation = None
        if truth is not None:
            records = read_detections_jsonl(out / "detections.jsonl", classes)
            evaluation = evaluate_map(
                smap, truth, frame_eval_from(records, classes), max_range_m=cfg.fusion.max_range_m, records=records
            )
            atomic_write_text(out / "evaluation.json", json.dumps(evaluation, indent=1) + "\n")
            files.append("evaluation.json")
        # Depth repaired while it was read (before registration) counts as repair, not reading (a
        # resumed run adds the earlier runs' figures to its own).
        timings = {**pipe.timings, "read": read_s}
        timings["repair"] += sensor_repair_s
        run: dict[str, Any] = {
            "semmap": __version__,
            "session": str(Path(session).resolve()),
            "detector": _detector_record(detector),
            "classes": list(classes),
            "truth_file": str(Path(truth_file).resolve()) if truth_file else None,
            "limit": limit,
            "config": config_to_dict(cfg),
            "config_hash": config_hash(cfg),
            "frames_read": frames,
            "frames_used": used,
            "resumed_at_frame": start_index if resume else None,
            "dropped": dict(stats.dropped),
            "skipped_messages": dict(stats.skipped),
            "read_notes": stats.notes[:20],
            "seconds": round(seconds, 3),
            # of them: before the first frame (opening the session, TF, camera info; on --resume also
            # pairing the messages before the resume point, which are not decoded) and after the last
            # (post-processing, the output files)
            "setup_seconds": round(t_frames[0] - t_start, 3) if t_frames[0] else None,
            "outputs_seconds": round(t_start + seconds - t_frames[1], 3),
            "timings_ms_per_frame": {k: round(v * 1000 / max(used, 1), 3) for k, v in timings.items()},
            "session_seconds": round(session_s, 3),
            "x_real_time": round(session_s / seconds, 3) if seconds > 0 and not resume else None,
            "mgp": asdict(cfg.mgp) if pipe.direction is not None else None,
            "mgp_stats": pipe.mgp_stats(),
            "objects": len(smap.objects),
            "instances": pipe.builder.instances,
            "threads": _threads_record(budget, detector),
            "malloc": malloc,
            "device": {
                "detector": str(getattr(detector, "device", "?")),
                "runtime": getattr(detector, "runtime", None),
                "repair": f"{cfg.repair.backend} on {cfg.repair.device}",
            },
            "peak_rss_mb": max([peak_rss_mb(), *(mb for _, mb in rss)]),  # the kernel's peak is updated lazily
            "rss_mb_by_frame": rss,
            "commit": git_commit(),
            "session_checksum": checksum.result(),
        }
    atomic_write_text(out / "run.json", json.dumps(run, indent=1, default=str) + "\n")
    state_path.unlink(missing_ok=True)
    files += ["run.json", "detections.jsonl"]
    return ReplayResult(
        out, smap, frames, used, seconds, run["timings_ms_per_frame"], evaluation, files, dict(stats.dropped), dict(stats.skipped)
    )


@dataclass
class _Reading:
    """Seconds spent reading the frames (the reader counts the frames themselves)."""

    seconds: float = 0.0


def _threads_record(budget: ThreadBudget, detector: Any) -> dict[str, Any]:
    """The thread budget the run asked for and what each library had while it ran."""
    rec: dict[str, Any] = {"budget": budget.as_dict(), **library_threads(load_torch=False)}
    if getattr(detector, "runtime", None) == "onnxruntime":
        rec["onnxruntime"] = getattr(detector, "threads", 0) or "default"
    return rec


def _detector_record(detector: Any) -> dict[str, Any]:
    """What detected: the oracle, recorded boxes (:meth:`toolkit.recorded.RecordedDetector.record`),
    or a model with its weights file and checksum."""
    if isinstance(detector, TruthDetector):
        return {"kind": "truth"}
    if isinstance(detector, RecordedDetector):
        return detector.record()
    weights = getattr(detector, "weights_path", None)
    if weights is None:
        return {"kind": type(detector).__name__}
    return {
        "kind": "model",
        "weights": str(Path(weights).resolve()),
        "weights_checksum": path_checksum(weights),
        "base_net": getattr(detector, "meta", {}).get("base_net"),
        "runtime": getattr(detector, "runtime", None),
        "precision": getattr(detector, "precision", None),
        "score_threshold": getattr(detector, "score_threshold", None),
        "flip_tta": getattr(detector, "flip_tta", None),
    }
