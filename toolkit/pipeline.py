"""The whole pipeline as a Python object: repair, detection, MGP and map building, one frame at a time.

Example (a notebook user's loop)::

    from toolkit.config import DetectorConfig, PipelineConfig
    from toolkit.detector import Detector
    from toolkit.pipeline import ReplayPipeline
    from toolkit.session.reader import open_session
    from toolkit.session.sync import FrameIterator

    cfg = PipelineConfig()
    pipe = ReplayPipeline(cfg, Detector.from_config(cfg.detector))
    with open_session("run.bag") as s:
        for frame in FrameIterator(s, cfg, require_pose=True, repair=True):
            if frame.T_map_cam is not None and frame.grid is not None:
                for r in pipe.step(frame):
                    print(r.index, len(r.boxes), [o.skipped for o in r.observations.observations])
    print(pipe.finish().description())

Per frame :meth:`ReplayPipeline.step` repairs the depth (unless the iterator repaired it before
registering it, ``repair=True``), runs the detector every
``detector.detect_every`` frames, carries boxes forward with MGP, and hands the frame with its boxes
to :class:`toolkit.mapping.MapBuilder`. With backward MGP (``mgp.direction`` ``backward`` or
``both``) the boxes of the next ``mgp.backward_frames`` frames are carried back to each frame first,
so a frame reaches the map that many steps later: ``step`` returns the frames that reached the map
(none, one, or after :meth:`ReplayPipeline.drain` the rest).

Any object with ``classes`` and ``detect(frame) -> Detections`` is a detector
(:class:`FrameDetector`; one that also has ``detect_many(frames)`` is given several frames at a time
when :meth:`ReplayPipeline.prepare` gets several): the Light_L model (:class:`toolkit.detector.Detector`) and the simulator's
ground-truth oracle (:class:`toolkit.sim.oracle.TruthDetector`) both are.
"""

from __future__ import annotations

import json
import os
import time
from collections import deque
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Protocol

import numpy as np
from numpy.typing import NDArray

from toolkit.config import DetectorConfig, PipelineConfig
from toolkit.errors import UsageError
from toolkit.mapping import FrameObservations, MapBuilder
from toolkit.mgp import Propagator, merge
from toolkit.records import Detections, Frame
from toolkit.repair import repair_depth
from toolkit.semantic_map import SemanticMap

__all__ = ["STAGES", "FrameDetector", "FrameResult", "Prepared", "ReplayPipeline", "detector_kind", "make_detector"]

STAGES = ("repair", "detect", "mgp", "localise", "fusion")
"""The timed stages of :attr:`ReplayPipeline.timings` (seconds, summed over frames)."""


class FrameDetector(Protocol):
    """What the pipeline needs of a detector: the class names its labels index, and one frame's boxes."""

    @property
    def classes(self) -> Sequence[str]: ...

    def detect(self, frame: Frame) -> Detections: ...


def detector_kind(kind: str, weights: Path, *, have_truth: bool) -> str:
    """``model`` or ``truth``: what the asked ``kind`` (``model``, ``truth`` or ``auto``) runs with.

    ``auto`` is the model when its ``weights`` file exists, and the ground-truth oracle when it does
    not and the session has ground truth (a fresh checkout without the bundled weights, a simulated
    session); without either it stays ``model``, whose loading then says what is missing.
    """
    if kind not in ("model", "truth", "auto"):
        raise UsageError(f"--detector {kind!r}: choose model, truth or auto")
    if kind == "auto":
        return "model" if weights.exists() or not have_truth else "truth"
    return kind


def make_detector(
    kind: str,
    cfg: DetectorConfig,
    weights: str | Path | None = None,
    truth: Mapping[str, Any] | None = None,
    truth_file: str | os.PathLike[str] | None = None,
    threads: int = 0,
    recorded: str | os.PathLike[str] | None = None,
) -> tuple[FrameDetector, str]:
    """The detector a command asked for, and a name for it in reports.

    ``kind`` is ``model`` (the Light_L checkpoint ``weights``, else ``cfg.weights``, else the bundled
    model), ``truth`` (the simulated session's ground-truth oracle; needs ``truth``, which
    ``truth_file`` names in the error when it is missing) or ``auto`` (the model when its weights
    exist, else the oracle). ``threads``: ONNX Runtime's intra-op threads (0 = its default; torch's
    pool is process-wide, see :func:`toolkit.pipelined.apply_thread_budget`). ``recorded``: an earlier
    replay's run folder or ``detections.jsonl``, whose boxes are given again instead of running any
    detector (:class:`toolkit.recorded.RecordedDetector`; ``kind`` must then be ``model`` or ``auto``
    and no ``weights`` be given)."""
    from toolkit.detector.constants import BUNDLED_WEIGHTS  # without torch: the oracle needs none

    if recorded is not None:
        if kind == "truth" or weights is not None:
            raise UsageError("--detections replays recorded boxes: it takes neither --detector truth nor --weights")
        from toolkit.recorded import RecordedDetector

        rec = RecordedDetector(recorded, truth["classes"] if truth is not None else None, cfg.detect_every)
        return rec, f"recorded boxes ({rec.path})"

    kind = detector_kind(kind, Path(weights or cfg.weights or BUNDLED_WEIGHTS), have_truth=truth is not None)
    if kind == "truth":
        if truth is None:
            where = f" ({truth_file} is missing)" if truth_file is not None else ""
            raise UsageError(f"--detector truth needs the ground truth of a simulated session{where}")
        from toolkit.sim.oracle import TruthDetector

        return TruthDetector(dict(truth)), "ground-truth oracle"
    from toolkit.detector import Detector

    model = Detector.from_config(cfg, weights, threads)
    precision = "" if model.precision == "float32" else f" {model.precision}"
    return model, f"Light_L ({model.runtime}{precision} on {model.device})"


@dataclass(frozen=True)
class FrameResult:
    """One frame after it reached the map.

    Attributes:
        index: the frame's position in the synchronised stream.
        stamp_ns: its color stamp.
        fresh: the detector's boxes (empty on frames it did not run).
        boxes: what reached the map: ``fresh`` merged with the boxes MGP carried in.
        observations: what each of ``boxes`` became in the map.
    """

    index: int
    stamp_ns: int
    fresh: Detections
    boxes: Detections
    observations: FrameObservations


@dataclass
class Prepared:
    """One frame after :meth:`ReplayPipeline.prepare`: its repaired depth, the detector's boxes (empty
    on frames it skips), MGP's tracking image, and the seconds each of that took."""

    frame: Frame
    depth: NDArray[np.float32]
    fresh: Detections
    small: np.ndarray | None
    seconds: dict[str, float]


@dataclass
class _Pending:
    """A frame between detection and the map, held while the boxes of later frames are carried back."""

    frame: Frame
    depth: NDArray[np.float32]
    fresh: Detections
    forward: Detections  # fresh merged with the boxes carried forward (fresh alone without forward MGP)
    small: np.ndarray | None  # MGP's tracking image
    fwd_state: dict[str, Any] | None  # forward MGP just after this frame


class ReplayPipeline:
    """Frames in, semantic map out (see the module doc)."""

    def __init__(self, cfg: PipelineConfig, detector: FrameDetector, mgp: bool = True) -> None:
        self.cfg = cfg
        self.detector = detector
        self.classes = tuple(detector.classes)
        self.builder = MapBuilder(self.classes, cfg)
        self.direction = cfg.mgp.direction if mgp and cfg.mgp.enabled else None
        self.forward = Propagator(cfg.mgp) if self.direction in ("forward", "both") else None
        self.backward = Propagator(cfg.mgp) if self.direction in ("backward", "both") else None
        self.lookahead = cfg.mgp.backward_frames if self.backward is not None else 0
        self._times = dict.fromkeys(("repair", "detect", "mgp"), 0.0)
        self._pending: deque[_Pending] = deque()
        self._last_fwd: dict[str, Any] | None = None
        self._next_index = 0
        self.emitted = 0

    @property
    def timings(self) -> dict[str, float]:
        """Seconds spent per stage (:data:`STAGES`) so far."""
        return {**self._times, **self.builder.timings}

    @property
    def pending(self) -> int:
        """Frames stepped that have not reached the map yet (backward MGP's look-ahead)."""
        return len(self._pending)

    @property
    def next_index(self) -> int:
        """The index of the first frame a resumed replay has to step again."""
        return self._pending[0].frame.index if self._pending else self._next_index

    # ------------------------------------------------------------------------------------------ frames
    def step(self, frame: Frame) -> list[FrameResult]:
        """Take one frame (with a pose and a grid); return the frames that reached the map.

        The same as ``advance(prepare([frame])[0])``: :meth:`prepare` is the per-frame work that
        depends on nothing before it (repair, detection, MGP's tracking image), :meth:`advance` the
        rest in stream order; the pipelined replay (:mod:`toolkit.pipelined`) runs them in different
        threads.

        Raises:
            UsageError: the frame has no pose or no grid.
        """
        return self.advance(self.prepare([frame])[0])

    def needs_detection(self, frame: Frame) -> bool:
        """Whether the detector runs on this frame (every ``detector.detect_every``-th)."""
        return frame.index % self.cfg.detector.detect_every == 0

    def prepare(self, frames: Sequence[Frame]) -> list[Prepared]:
        """Repair, detect (one detector call for all of ``frames`` that need it, when the detector
        takes several) and make MGP's tracking image; touches no pipeline state, so any thread may
        call it, in any grouping, ahead of :meth:`advance`.

        Raises:
            UsageError: a frame has no pose or no grid.
        """
        cfg = self.cfg
        out = []
        for frame in frames:
            if frame.T_map_cam is None or frame.grid is None:
                raise UsageError(f"frame {frame.index} (stamp {frame.stamp_ns}): the pipeline needs a pose and an occupancy grid")
            t = time.perf_counter()
            if frame.depth_repaired_m is not None:
                depth = frame.depth_repaired_m
            else:
                depth = repair_depth(frame.depth_m, cfg.repair).depth if cfg.repair.enabled else frame.depth_m
            out.append(Prepared(frame, depth, Detections.empty(self.classes), None, {"repair": time.perf_counter() - t}))
        todo = [p for p in out if self.needs_detection(p.frame)]
        if todo:
            t = time.perf_counter()
            many = getattr(self.detector, "detect_many", None)
            if many is not None and len(todo) > 1:
                found = list(many([p.frame for p in todo]))
            else:
                found = [self.detector.detect(p.frame) for p in todo]
            share = (time.perf_counter() - t) / len(todo)
            for p, d in zip(todo, found, strict=True):
                p.fresh = d
                p.seconds["detect"] = share
        tracker = self.forward or self.backward
        if tracker is not None:
            for p in out:
                t = time.perf_counter()
                p.small = tracker.tracking_image(p.frame.color)
                p.seconds["mgp"] = time.perf_counter() - t
        return out

    def advance(self, prep: Prepared) -> list[FrameResult]:
        """Take one :meth:`prepare`-d frame, the next in stream order; return the frames that reached the map."""
        t = time.perf_counter()
        fwd_state = None
        forward = prep.fresh
        if self.forward is not None:
            forward = self.forward.step(prep.frame.color, prep.fresh, prep.small)
            fwd_state = self.forward.state()
        self._times["mgp"] += time.perf_counter() - t
        for k, v in prep.seconds.items():
            self._times[k] += v
        self._pending.append(_Pending(prep.frame, prep.depth, prep.fresh, forward, prep.small, fwd_state))
        out = []
        while len(self._pending) > self.lookahead:
            out.append(self._emit())
        return out

    def drain(self) -> list[FrameResult]:
        """Fold the frames still held for backward MGP into the map (at the end of a session)."""
        return [self._emit() for _ in range(len(self._pending))]

    def _emit(self) -> FrameResult:
        """The oldest pending frame into the map, with the boxes of the pending frames after it carried back."""
        e = self._pending[0]
        boxes = e.forward
        bwd = self.backward
        tracker = self.forward or bwd
        if bwd is not None and len(self._pending) > 1:
            t = time.perf_counter()
            size = (e.frame.color.shape[1], e.frame.color.shape[0])
            later = list(self._pending)[1:]
            back = later[-1].fresh
            iou, wins = self.cfg.mgp.nms_iou, self.cfg.mgp.fresh_wins
            smalls = [p.small for p in later if p.small is not None]
            assert e.small is not None
            assert len(smalls) == len(later)
            for j in range(len(later) - 1, 0, -1):
                back = merge(later[j - 1].fresh, bwd.move(smalls[j], smalls[j - 1], back, size), iou, wins)
            boxes = merge(boxes, bwd.move(smalls[0], e.small, back, size), iou, wins)
            self._times["mgp"] += time.perf_counter() - t
        ran = self.needs_detection(e.frame)
        obs = self.builder.observe(e.frame, boxes, e.depth, detector_ran=ran, complete=ran or tracker is not None)
        self._pending.popleft()
        self._last_fwd = e.fwd_state
        self._next_index = e.frame.index + 1
        self.emitted += 1
        return FrameResult(e.frame.index, e.frame.stamp_ns, e.fresh, boxes, obs)

    def finish(self) -> SemanticMap:
        """The semantic map (frames still pending are folded in first; call :meth:`drain` before to
        get their results)."""
        self.drain()
        return self.builder.finish()

    # ------------------------------------------------------------------------------------------ resume
    def state(self) -> dict[str, Any]:
        """The pipeline just after the last frame that reached the map (arrays, for ``np.savez``);
        frames still pending are not in it: a resumed run steps them again from :attr:`next_index`."""
        st = {f"map_{k}": v for k, v in self.builder.state().items()}
        st["next_index"] = np.int64(self.next_index)
        st["emitted"] = np.int64(self.emitted)
        st["timings"] = np.array(json.dumps(self._times))
        if self._last_fwd is not None:
            st.update({f"fwd_{k}": v for k, v in self._last_fwd.items()})
        if self.backward is not None:
            st["bwd_stats"] = np.array(json.dumps(self.backward.stats))
        return st

    def restore(self, st: Mapping[str, Any]) -> None:
        """Go back to a :meth:`state` of a pipeline with the same config, detector classes and MGP."""
        self.builder.restore({k.removeprefix("map_"): v for k, v in st.items() if k.startswith("map_")})
        self._next_index = int(st["next_index"])
        self.emitted = int(st["emitted"])
        self._times = json.loads(str(st["timings"]))
        self._pending.clear()
        fwd = {k.removeprefix("fwd_"): v for k, v in st.items() if k.startswith("fwd_")}
        if self.forward is not None and fwd:
            self.forward.restore(fwd, self.classes)
            self._last_fwd = self.forward.state()
        if self.backward is not None and "bwd_stats" in st:
            self.backward.stats = json.loads(str(st["bwd_stats"]))

    def mgp_stats(self) -> dict[str, dict[str, int] | None] | None:
        """MGP's counters per direction (``None`` without MGP)."""
        if self.direction is None:
            return None
        fwd = json.loads(str(self._last_fwd["stats"])) if self._last_fwd is not None else None
        return {"forward": fwd, "backward": dict(self.backward.stats) if self.backward is not None else None}
