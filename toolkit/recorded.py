"""A detector that replays the boxes an earlier replay recorded (its ``detections.jsonl``), so that a
session can be mapped again with other mapping, fusion or MGP settings in the time the mapping
stages take, without running the network again.

What it gives a frame is that run's ``fresh`` boxes for the same color stamp: the detector's own
output before MGP, written with every bit of its float32 values, so that with the same settings the
map is the earlier run's. (Runs written before semmap kept those bits rounded their boxes to 0.1 px
and their scores to 1e-4: their maps come back within that rounding.)

The earlier run says in its ``run.json`` how often its detector ran (``config.detector.detect_every``):
the frames it skipped hold no boxes because nothing looked, not because nothing was there, so a
replay may detect only on frames the earlier detector saw (``detect_every`` a multiple of it).
"""

from __future__ import annotations

import os
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np

from toolkit.errors import InputError, UsageError
from toolkit.provenance import path_checksum
from toolkit.records import Detections, Frame
from toolkit.runfiles import number, read_detections_jsonl, read_json_object

__all__ = ["RecordedDetector", "recorded_files"]


def recorded_files(path: str | os.PathLike[str]) -> tuple[Path, Path]:
    """``(detections.jsonl, run.json)`` of a replay run folder, or of the ``detections.jsonl`` named.

    Raises:
        UsageError: either file is missing.
    """
    p = Path(path)
    jsonl = p / "detections.jsonl" if p.is_dir() else p
    run = jsonl.parent / "run.json"
    for f in (jsonl, run):
        if not f.is_file():
            raise UsageError(f"--detections {path}: no {f} (give a finished replay run folder or its detections.jsonl)")
    return jsonl, run


class RecordedDetector:
    """The ``fresh`` boxes of an earlier replay's ``detections.jsonl``, looked up by color stamp
    (the :class:`toolkit.pipeline.FrameDetector` protocol).

    Args:
        path: the earlier run folder, or its ``detections.jsonl`` (``run.json`` must lie beside it).
        classes: the class names, when the earlier ``run.json`` does not list them (runs recorded
            before it did); they must then be given, e.g. from the session's truth.
        detect_every: how often the new replay detects; it must be a multiple of the earlier run's.

    Raises:
        UsageError: a missing file, no class names, or a ``detect_every`` the record cannot serve.
        InputError: a damaged record (naming the file, line and key).
    """

    device = "recorded"

    def __init__(self, path: str | os.PathLike[str], classes: Sequence[str] | None = None, detect_every: int = 1) -> None:
        self.path, run_file = recorded_files(path)
        run = read_json_object(run_file, "replay record")
        listed = run.get("classes")
        if listed is not None:
            if not isinstance(listed, list) or not all(isinstance(c, str) for c in listed):
                raise InputError(f"{run_file}: classes {listed!r} is not a list of names")
            if classes is not None and tuple(classes) != tuple(listed):
                raise UsageError(f"{run_file}: classes {listed} differ from {list(classes)}")
            classes = listed
        if classes is None:
            raise UsageError(f"{run_file} does not list the classes (an older run): pass the session's truth file")
        self.classes = tuple(classes)
        cfg = run.get("config")
        det = cfg.get("detector") if isinstance(cfg, dict) else None
        if not isinstance(det, dict):
            raise InputError(f"{run_file}: config.detector is missing or not an object")
        self.recorded_every = int(number(det.get("detect_every", 1), f"{run_file}: config.detector.detect_every", integer=True))
        if self.recorded_every < 1:
            raise InputError(f"{run_file}: config.detector.detect_every {self.recorded_every} is not a positive integer")
        self._check_every(detect_every)
        source = run.get("detector")
        self.source: dict[str, Any] = source if isinstance(source, dict) else {}
        self.run_file = run_file
        session, checksum = run.get("session"), run.get("session_checksum")
        self.session = str(session) if isinstance(session, str) else None
        self.session_checksum = str(checksum) if isinstance(checksum, str) else None
        self.checksum = path_checksum(self.path)
        self._by_stamp: dict[int, tuple[int, Detections]] = {}
        for r in read_detections_jsonl(self.path, self.classes):
            stamp = int(r["stamp_ns"])
            index = int(number(r.get("index"), f"{self.path}: the frame of stamp {stamp}: index", integer=True))
            if index % self.recorded_every:
                continue
            if stamp in self._by_stamp:
                raise InputError(
                    f"{self.path}: frames {self._by_stamp[stamp][0]} and {index} have the same color stamp {stamp}, "
                    "so their boxes cannot be told apart by stamp"
                )
            self._by_stamp[stamp] = (index, self._detections(r["fresh"]))
        if not self._by_stamp:
            raise InputError(f"{self.path}: no frame the recorded detector ran on")

    def _check_every(self, detect_every: int) -> None:
        if detect_every % self.recorded_every:
            raise UsageError(
                f"--detections {self.path}: its detector ran every {self.recorded_every} frames, so it cannot serve "
                f"detecting every {detect_every} (use a multiple of {self.recorded_every})"
            )

    def check(self, session: str | os.PathLike[str], out: str | os.PathLike[str], detect_every: int) -> None:
        """Refuse a replay the record cannot serve: of another session (another path whose checksum
        differs from the recorded one), into the record's own run folder (it would replace the
        boxes it reads), or detecting on frames the recorded detector skipped.

        Raises:
            UsageError: naming the record and the reason.
        """
        self._check_every(detect_every)
        if Path(out).resolve() == self.path.parent.resolve():
            raise UsageError(
                f"--out {out} is the run the recorded boxes come from (replaying into it would replace them); give another --out"
            )
        if self.session is not None and Path(self.session).resolve() == Path(session).resolve():
            return
        if self.session_checksum is None or path_checksum(session) != self.session_checksum:
            raise UsageError(
                f"--detections {self.path}: recorded from {self.session or 'an unnamed session'}, not {session} "
                "(the boxes of another session would be put on this one's frames)"
            )

    def _detections(self, items: list[dict[str, Any]]) -> Detections:
        return Detections(
            np.array([b["box"] for b in items], np.float32).reshape(-1, 4),
            np.array([self.classes.index(b["label"]) for b in items], np.int64),
            np.array([b["score"] for b in items], np.float32),
            np.zeros(len(items), bool),
            self.classes,
        )

    def __len__(self) -> int:
        return len(self._by_stamp)

    def detect(self, frame: Frame) -> Detections:
        """The recorded boxes of ``frame``'s color stamp.

        Raises:
            UsageError: the record has no frame with that stamp on which its detector ran (another
                session, a shorter run, or a frame it skipped).
        """
        hit = self._by_stamp.get(frame.stamp_ns)
        if hit is None:
            raise UsageError(
                f"{self.path}: no recorded detections for frame {frame.index} (color stamp {frame.stamp_ns}); "
                f"the record holds {len(self)} frames its detector ran on (another session, or a shorter run?)"
            )
        return hit[1]

    def record(self) -> dict[str, Any]:
        """What ``run.json`` says detected: this record, and what had detected there."""
        return {
            "kind": "recorded",
            "detections": str(self.path.resolve()),
            "detections_checksum": self.checksum,
            "recorded_detect_every": self.recorded_every,
            "source": self.source,
        }
