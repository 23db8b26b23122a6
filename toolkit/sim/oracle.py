"""The ground-truth oracle: a simulated session's true boxes as a detector, and the rules for which
true objects a perfect detector would report (shared by the oracle and the evaluations)."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np

from toolkit.geometry import iou_matrix
from toolkit.records import Detections, Frame

__all__ = ["FrameMatch", "TruthDetector", "detectable", "in_frame_truth", "match_frame"]


def detectable(o: dict[str, Any], min_visible: float = 0.3, min_pixels: int = 150, plain_pixels: int = 3000) -> bool:
    """Whether a perfect detector would report a truth object of one frame: at least ``min_pixels``
    visible, and either ``min_visible`` of it in view or ``plain_pixels`` (a big object cut by the
    image edge is still plain to see)."""
    return bool(o["pixels"] >= min_pixels and (o["visible_fraction"] >= min_visible or o["pixels"] >= plain_pixels))


def in_frame_truth(o: dict[str, Any]) -> bool:
    """Whether a truth object of one frame counts in the frame-level evaluation: at least 150 pixels
    and 30 % of it in view (less visible objects are ignore regions)."""
    return detectable(o, plain_pixels=1 << 62)


class TruthDetector:
    """Ground-truth boxes of a simulated session as detections (score 1), looked up by the frame's
    color stamp; the objects :func:`detectable` keeps. A frame the truth does not know gets no box."""

    def __init__(self, truth: dict[str, Any], min_visible: float = 0.3, min_pixels: int = 150) -> None:
        self.classes = tuple(truth["classes"])
        self._by_stamp = {f["stamp_ns"]: f for f in truth["frames"]}
        self.min_visible, self.min_pixels = min_visible, min_pixels
        self.device = "truth"

    def detect(self, frame: Frame) -> Detections:
        """The true boxes of ``frame`` (the :class:`toolkit.pipeline.FrameDetector` protocol)."""
        fr = self._by_stamp.get(frame.stamp_ns)
        if fr is None:
            return Detections.empty(self.classes)
        objs = [o for o in fr["objects"] if detectable(o, self.min_visible, self.min_pixels)]
        boxes = np.array([o["box"] for o in objs], np.float32).reshape(-1, 4)
        labels = np.array([self.classes.index(o["label"]) for o in objs], np.int64)
        return Detections(boxes, labels, np.ones(len(objs), np.float32), np.zeros(len(objs), bool), self.classes)


@dataclass(frozen=True)
class FrameMatch:
    """One frame's boxes against its truth (IoU >= 0.5, same class, highest score first).

    Attributes:
        tp: indices of the boxes that matched a counted truth object.
        fp: indices of the boxes that are wrong: neither matched nor lying on an ignored object.
        fp_kind: per ``fp`` entry, ``"class"`` when the box has IoU >= 0.5 with a true object of
            another class (a confusion), ``"duplicate"`` when only with one of its class that another
            box already matched, else ``"background"``.
        missed: indices into the frame's truth ``objects`` of the counted ones no box matched.
    """

    tp: tuple[int, ...]
    fp: tuple[int, ...]
    fp_kind: tuple[str, ...]
    missed: tuple[int, ...]


def match_frame(truth_frame: dict[str, Any], dets: Detections, classes: list[str] | tuple[str, ...]) -> FrameMatch:
    """Match ``dets`` to one truth frame. The truth that counts is :func:`in_frame_truth`'s; objects
    less visible are like VOC's "difficult": a box lying at least half on one of its class (COCO's
    ignore rule) is neither right nor wrong."""
    objs = truth_frame["objects"]
    counted = [k for k, o in enumerate(objs) if in_frame_truth(o)]
    hard = [k for k, o in enumerate(objs) if not in_frame_truth(o)]

    def boxes(ks: list[int]) -> np.ndarray:
        return np.array([objs[k]["box"] for k in ks], np.float64).reshape(-1, 4)

    def labels(ks: list[int]) -> np.ndarray:
        return np.array([list(classes).index(objs[k]["label"]) for k in ks], int)

    gb, gl, hb, hl = boxes(counted), labels(counted), boxes(hard), labels(hard)
    db = dets.boxes_xyxy.astype(np.float64)
    ious = iou_matrix(db, gb)
    hious = iou_matrix(db, hb, over_a=True)
    all_ious = iou_matrix(db, boxes(list(range(len(objs)))))
    all_labels = labels(list(range(len(objs))))
    used = np.zeros(len(gb), bool)
    tp: list[int] = []
    fp: list[int] = []
    kind: list[str] = []
    for k in np.argsort(-dets.scores, kind="stable"):
        lab = int(dets.labels[k])
        cand = np.where((gl == lab) & ~used, ious[k], 0.0) if len(gb) else np.zeros(0)
        if cand.size and cand.max() >= 0.5:
            used[int(np.argmax(cand))] = True
            tp.append(int(k))
        elif not (len(hb) and np.any((hl == lab) & (hious[k] >= 0.5))):
            fp.append(int(k))
            over = all_ious[k] >= 0.5 if len(objs) else np.zeros(0, bool)
            if np.any(over & (all_labels != lab)):
                kind.append("class")
            elif np.any(over & (all_labels == lab)):
                kind.append("duplicate")
            else:
                kind.append("background")
    missed = tuple(counted[j] for j in np.flatnonzero(~used))
    return FrameMatch(tuple(tp), tuple(fp), tuple(kind), missed)
