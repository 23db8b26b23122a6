"""Finding the frames where MGP recovers an object the detector missed (the paper's Fig. 10).

A replay's ``detections.jsonl`` holds, per frame, the detector's own boxes (``fresh``) and the boxes
after MGP (``boxes``, each flagged ``propagated``). With the session's ground truth, an object of a
frame is *hit* when a fresh box of its class overlaps it with IoU >= 0.5, *recovered* when only a box
after MGP does, and *missed* otherwise: the same rule as the replay's frame-level recall. Without
the truth, a frame counts as recovered for a class when a propagated box has no fresh box of that
class at IoU >= 0.5 beside it (MGP added a box the detector did not give; nothing confirms it).

The strip shows ``width`` consecutive frames around the longest run of recovered frames of one
object, preferring runs with a hit on both sides, as in the paper's figure.
"""

from __future__ import annotations

from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from reports.figures import StripFrame
from toolkit.geometry import iou_matrix
from toolkit.runfiles import json_lines

__all__ = ["Recovery", "counted", "find_recovery", "read_detections", "strip_frames"]


@dataclass(frozen=True)
class Recovery:
    """Where the strip is: positions in ``detections.jsonl`` and the object recovered."""

    run_start: int
    run_length: int
    label: str
    object_id: int | None
    confirmed: bool
    window: tuple[int, ...]
    recovered: tuple[bool, ...]
    targets: tuple[tuple[float, float, float, float] | None, ...]


def read_detections(path: Path) -> list[dict[str, Any]]:
    """The records of a ``detections.jsonl``."""
    return [rec for _, rec in json_lines(path)]


def counted(o: dict[str, Any]) -> bool:
    """Whether a true object of a frame counts for the frame-level recall: the rule of
    ``replay.run._frame_scores`` (at least 30 % in view and 150 pixels)."""
    from replay.run import detectable

    return detectable(o, plain_pixels=1 << 62)


def _hit(boxes: list[dict[str, Any]], label: str, box: list[float]) -> bool:
    cand = [b["box"] for b in boxes if b["label"] == label]
    if not cand:
        return False
    iou = iou_matrix(np.array(cand, np.float64), np.array([box], np.float64))
    return bool(iou.max() >= 0.5)


def _states(records: list[dict[str, Any]], truth: dict[str, Any] | None) -> list[dict[Any, tuple[str, list[float]]]]:
    """Per record: object key -> (state, the box to outline)."""
    out: list[dict[Any, tuple[str, list[float]]]] = []
    if truth is not None:
        by_stamp = {f["stamp_ns"]: f for f in truth["frames"]}
        for r in records:
            fr = by_stamp.get(r["stamp_ns"])
            st: dict[Any, tuple[str, list[float]]] = {}
            for o in fr["objects"] if fr else []:
                if not counted(o):
                    continue
                if _hit(r["fresh"], o["label"], o["box"]):
                    st[(o["id"], o["label"])] = ("hit", o["box"])
                elif _hit(r["boxes"], o["label"], o["box"]):
                    st[(o["id"], o["label"])] = ("recovered", o["box"])
                else:
                    st[(o["id"], o["label"])] = ("missed", o["box"])
            out.append(st)
        return out
    for r in records:
        st = {}
        for b in r["fresh"]:
            st[(None, b["label"])] = ("hit", b["box"])
        for b in r["boxes"]:
            key = (None, b["label"])
            if b.get("propagated") and not _hit(r["fresh"], b["label"], b["box"]) and key not in st:
                st[key] = ("recovered", b["box"])
        out.append(st)
    return out


def find_recovery(records: list[dict[str, Any]], truth: dict[str, Any] | None, width: int = 5) -> Recovery | None:
    """The window to draw (see the module doc), or ``None`` when MGP recovered nothing."""
    states = _states(records, truth)
    keys = {k for st in states for k, (s, _) in st.items() if s == "recovered"}
    best: tuple[tuple[int, int, int], Any, int, int] | None = None
    for key in sorted(keys, key=str):
        i = 0
        while i < len(states):
            if states[i].get(key, ("", []))[0] != "recovered":
                i += 1
                continue
            j = i
            while j + 1 < len(states) and states[j + 1].get(key, ("", []))[0] == "recovered":
                j += 1
            flanks = int(i > 0 and states[i - 1].get(key, ("", []))[0] == "hit") + int(
                j + 1 < len(states) and states[j + 1].get(key, ("", []))[0] == "hit"
            )
            score = (flanks, min(j - i + 1, width - 2), -i)
            if best is None or score > best[0]:
                best = (score, key, i, j - i + 1)
            i = j + 1
    if best is None:
        return None
    _, key, start, length = best
    n = len(records)
    first = max(0, min(start - 1, n - width))
    window = tuple(range(first, min(n, first + width)))
    rec = tuple(states[p].get(key, ("", []))[0] == "recovered" for p in window)
    targets = tuple(tuple(states[p][key][1]) if key in states[p] else None for p in window)
    return Recovery(start, length, key[1], key[0], truth is not None, window, rec, targets)  # type: ignore[arg-type]


def _frames(session: Path, cfg: Any, stamps: set[int]) -> Iterator[Any]:
    from toolkit.session.reader import open_session
    from toolkit.session.sync import FrameIterator

    with open_session(session) as s:
        left = set(stamps)
        for frame in FrameIterator(s, cfg, require_pose=True):
            if frame.stamp_ns in left:
                left.discard(frame.stamp_ns)
                yield frame
                if not left:
                    return


def strip_frames(session: Path, cfg: Any, records: list[dict[str, Any]], rec: Recovery) -> list[StripFrame]:
    """Read the window's color images from the session and pair them with their boxes."""
    stamps = {records[p]["stamp_ns"]: p for p in rec.window}
    images = {f.stamp_ns: f.color for f in _frames(session, cfg, set(stamps))}
    out = []
    for k, p in enumerate(rec.window):
        r = records[p]
        img = images.get(r["stamp_ns"])
        if img is None:
            continue
        t = rec.targets[k]
        out.append(StripFrame(r["index"], img, r["fresh"], r["boxes"], list(t) if t else None, rec.label, rec.recovered[k]))
    return out
