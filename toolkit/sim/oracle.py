"""The ground-truth oracle: a simulated session's true boxes as a detector, and the rules for which
true objects a perfect detector would report (shared by the oracle and the evaluations)."""

from __future__ import annotations

from typing import Any

import numpy as np

from toolkit.records import Detections, Frame

__all__ = ["TruthDetector", "detectable", "in_frame_truth"]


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
