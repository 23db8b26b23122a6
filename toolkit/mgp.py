"""Motion-guided propagation (the paper's Algorithm 1): carry boxes from frame t to t+1 with optical flow.

For each box of frame t: corners inside it (Shi-Tomasi, ``goodFeaturesToTrack``) are tracked to t+1
with pyramidal Lucas-Kanade (a corner counts as tracked when LK converges and, with ``fb_max_px``,
tracking it back lands within that distance of where it started); if the share tracked is below ``min_tracked_fraction`` the
box is dropped, else it moves by the mean flow of its tracked corners and carries its confidence
(times ``score_decay``). Class-wise NMS then merges the propagated boxes with the fresh detections
of t+1, so a missed detection is recovered and a duplicate is removed; by default
(``fresh_wins``) a fresh box always replaces the propagated box of its class it overlaps. Every box keeps a
``propagated`` flag.

:class:`Propagator` does this at the cost the replay budget allows: the frame is scaled by
``track_scale`` (half resolution by default: the flow of a box is the mean of a dozen corners, and
half resolution halves LK's pyramid work twice over); corners are searched once per frame inside
the union of the boxes (then assigned to every box containing them), and all corners go
through one LK call (OpenCV's Python binding does not take prebuilt pyramids, so LK builds them).
:func:`propagate_per_box` is the literal per-box algorithm, kept for comparison.
"""

from __future__ import annotations

import json
import math
from collections.abc import Mapping
from typing import Any

import cv2
import numpy as np
from numpy.typing import NDArray

from toolkit.config import MgpConfig
from toolkit.geometry import iou_matrix, nms
from toolkit.records import Detections

__all__ = ["Propagator", "merge", "merge_indexed", "propagate_per_box"]


def merge(fresh: Detections, propagated: Detections, iou: float, fresh_wins: bool = False) -> Detections:
    """Class-wise NMS over fresh and propagated boxes (a fresh box wins a tie).

    With ``fresh_wins`` a propagated box overlapping a fresh box of its class by more than ``iou`` is
    dropped whatever the scores: otherwise a box carried from a confident detection long ago outscores
    the detector's box of the same object now and, re-confirmed by it on every frame, lives on where
    the object no longer is (an object the robot drives past, whose box keeps its old extent)."""
    return merge_indexed(fresh, propagated, iou, fresh_wins)[0]


def merge_indexed(
    fresh: Detections, propagated: Detections, iou: float, fresh_wins: bool = False
) -> tuple[Detections, NDArray[np.int64]]:
    """:func:`merge`, with the kept boxes' indices into ``fresh`` followed by ``propagated``."""
    if len(propagated) == 0:
        return fresh, np.arange(len(fresh), dtype=np.int64)
    boxes = np.concatenate([fresh.boxes_xyxy, propagated.boxes_xyxy])
    labels = np.concatenate([fresh.labels, propagated.labels])
    # A tiny bonus makes fresh detections win exact ties with what was propagated; with fresh_wins a
    # bonus above any score puts every fresh box ahead of every propagated one in the NMS order.
    scores = np.concatenate([fresh.scores + (2.0 if fresh_wins else 1e-6), propagated.scores])
    flags = np.concatenate([fresh.propagated, np.ones(len(propagated), bool)])
    keep_a = np.sort(nms(boxes, scores, iou, labels))
    real = np.concatenate([fresh.scores, propagated.scores])
    return Detections(boxes[keep_a], labels[keep_a], real[keep_a], flags[keep_a], fresh.classes), keep_a


class Propagator:
    """Forward MGP over a stream of frames (one instance per direction of a replay).

    Call :meth:`step` with each frame's image and its fresh detections (empty on frames where the
    detector did not run); it returns the merged boxes of that frame and remembers them for the next.
    """

    def __init__(self, cfg: MgpConfig | None = None) -> None:
        self.cfg = cfg or MgpConfig()
        self._prev: np.ndarray | None = None
        self._full_size = (0, 0)
        self._boxes: Detections | None = None
        self.ages: NDArray[np.int64] = np.zeros(0, np.int64)  # per remembered box: frames since a detection confirmed it
        self.stats = {"propagated": 0, "dropped": 0, "kept_after_nms": 0}

    def state(self) -> dict[str, Any]:
        """Everything :meth:`restore` needs to carry on from this frame (arrays for ``np.savez``). The
        arrays are not copied: the propagator replaces them on every step, it never writes into them."""
        st: dict[str, Any] = {
            "full_size": np.array(self._full_size, np.int64),
            "stats": np.array(json.dumps(self.stats)),
        }
        if self._prev is not None and self._boxes is not None:
            b = self._boxes
            st.update(
                prev=self._prev, boxes=b.boxes_xyxy, labels=b.labels, scores=b.scores, propagated=b.propagated, ages=self.ages
            )
        return st

    def restore(self, st: Mapping[str, Any], classes: tuple[str, ...]) -> None:
        """Go back to a :meth:`state` (``classes``: the names the saved boxes' labels index)."""
        self._full_size = (int(st["full_size"][0]), int(st["full_size"][1]))
        self.stats = json.loads(str(st["stats"]))
        if "prev" in st:
            self._prev = np.asarray(st["prev"]).copy()
            self._boxes = Detections(
                np.asarray(st["boxes"]).copy(),
                np.asarray(st["labels"]).copy(),
                np.asarray(st["scores"]).copy(),
                np.asarray(st["propagated"]).copy(),
                classes,
            )
            self.ages = np.asarray(st["ages"]).copy()
        else:
            self._prev, self._boxes, self.ages = None, None, np.zeros(0, np.int64)

    def tracking_image(self, rgb: NDArray[np.uint8]) -> np.ndarray:
        """The gray image at ``track_scale`` that corners are found and tracked on."""
        gray = cv2.cvtColor(rgb, cv2.COLOR_RGB2GRAY)
        sc = self.cfg.track_scale
        return gray if sc >= 1.0 else cv2.resize(gray, None, fx=sc, fy=sc, interpolation=cv2.INTER_AREA)

    def carry(self, small: np.ndarray) -> Detections | None:
        """The previous frame's boxes moved into this frame (``small``: its gray image at ``track_scale``);
        ``None`` when there is no previous frame."""
        if self._prev is None or self._boxes is None:
            return None
        return self.move(self._prev, small, self._boxes, self._full_size)

    def carry_between(self, rgb_src: NDArray[np.uint8], rgb_dst: NDArray[np.uint8], boxes: Detections) -> Detections:
        """``boxes`` of the image ``rgb_src`` moved into ``rgb_dst`` (no state kept)."""
        size = (rgb_src.shape[1], rgb_src.shape[0])
        return self.move(self.tracking_image(rgb_src), self.tracking_image(rgb_dst), boxes, size)

    def move(self, src: np.ndarray, dst: np.ndarray, boxes: Detections, full_size: tuple[int, int]) -> Detections:
        """``boxes`` of the frame whose tracking image is ``src`` moved into the frame of ``dst`` (either
        direction in time); ``full_size`` is the full-resolution ``(width, height)`` they are in."""
        return self.move_masked(src, dst, boxes, full_size)[0]

    def move_masked(
        self, src: np.ndarray, dst: np.ndarray, boxes: Detections, full_size: tuple[int, int]
    ) -> tuple[Detections, NDArray[np.bool_]]:
        """:meth:`move`, with the mask of the input boxes that survived."""
        if len(boxes) == 0:
            return boxes, np.zeros(0, bool)
        cfg = self.cfg
        sc = cfg.track_scale
        h, w = dst.shape
        full_w, full_h = full_size
        # Corners are searched only in the bounding rectangle of all boxes, masked to the boxes, and
        # found and tracked on the scaled image.
        bx = boxes.boxes_xyxy * sc
        rx0, ry0 = max(0, int(bx[:, 0].min())), max(0, int(bx[:, 1].min()))
        rx1, ry1 = min(w, int(np.ceil(bx[:, 2].max()))), min(h, int(np.ceil(bx[:, 3].max())))
        if rx1 - rx0 < 3 or ry1 - ry0 < 3:
            self.stats["dropped"] += len(boxes)
            return boxes.select(np.zeros(len(boxes), bool)), np.zeros(len(boxes), bool)
        mask = np.zeros((ry1 - ry0, rx1 - rx0), np.uint8)
        for x0, y0, x1, y1 in bx:
            mask[
                max(0, int(y0) - ry0) : max(0, int(np.ceil(y1)) - ry0), max(0, int(x0) - rx0) : max(0, int(np.ceil(x1)) - rx0)
            ] = 255
        roi = np.ascontiguousarray(src[ry0:ry1, rx0:rx1])
        n_max = cfg.max_corners_per_box * len(boxes)
        pts = cv2.goodFeaturesToTrack(roi, n_max, cfg.quality_level, max(1.0, cfg.min_distance_px * sc), mask=mask, blockSize=3)
        if pts is None:
            self.stats["dropped"] += len(boxes)
            return boxes.select(np.zeros(len(boxes), bool)), np.zeros(len(boxes), bool)
        p0 = (np.asarray(pts, np.float32).reshape(-1, 2) + np.array([rx0, ry0], np.float32)).astype(np.float32)
        win = (cfg.lk_window_px, cfg.lk_window_px)
        crit = (cv2.TERM_CRITERIA_EPS | cv2.TERM_CRITERIA_COUNT, 20, 0.03)
        lev = cfg.pyramid_levels
        p1, st, _ = cv2.calcOpticalFlowPyrLK(src, dst, p0, np.empty_like(p0), winSize=win, maxLevel=lev, criteria=crit)
        p1 = np.asarray(p1, np.float32).reshape(-1, 2)
        ok = st.reshape(-1).astype(bool) & np.isfinite(p1).all(1)
        if cfg.fb_max_px > 0:  # forward-backward check: LK's status alone accepts wrong matches
            pb, stb, _ = cv2.calcOpticalFlowPyrLK(dst, src, p1, np.empty_like(p1), winSize=win, maxLevel=lev, criteria=crit)
            back = np.linalg.norm(np.asarray(pb).reshape(-1, 2) - p0, axis=1) / sc
            ok &= stb.reshape(-1).astype(bool) & (back <= cfg.fb_max_px)
        p0f, flow = p0 / sc, (p1 - p0) / sc  # back to full-resolution pixels
        keep = np.zeros(len(boxes), bool)
        moved = boxes.boxes_xyxy.copy()
        for k, (x0, y0, x1, y1) in enumerate(boxes.boxes_xyxy):
            inside = (p0f[:, 0] >= x0) & (p0f[:, 0] < x1) & (p0f[:, 1] >= y0) & (p0f[:, 1] < y1)
            total = int(inside.sum())
            tracked = inside & ok
            if total == 0 or tracked.sum() / total < cfg.min_tracked_fraction:
                continue
            d = flow[tracked].mean(0)
            moved[k] += np.array([d[0], d[1], d[0], d[1]], np.float32)
            if cfg.max_scale_step > 1.0 and tracked.sum() >= 3:
                # The corners' spread about their mean says how much the object grew or shrank.
                a = p0f[tracked]
                b = a + flow[tracked]
                s0 = float(((a - a.mean(0)) ** 2).sum())
                if s0 > 1.0:
                    g = math.sqrt(float(((b - b.mean(0)) ** 2).sum()) / s0)
                    g = min(max(g, 1.0 / cfg.max_scale_step), cfg.max_scale_step)
                    cxy = (moved[k, :2] + moved[k, 2:]) / 2
                    half = (moved[k, 2:] - moved[k, :2]) / 2 * g
                    moved[k] = np.concatenate([cxy - half, cxy + half])
            keep[k] = True
        if cfg.keep_border:
            # A side at the image border stays there: the part of the object beyond it is still there.
            src = boxes.boxes_xyxy
            for j, limit in ((0, 0.0), (1, 0.0), (2, float(full_w)), (3, float(full_h))):
                at = np.abs(src[:, j] - limit) <= 1.0
                moved[at, j] = limit
        _clip_boxes(moved, full_w, full_h)
        keep &= (moved[:, 2] - moved[:, 0] >= 2) & (moved[:, 3] - moved[:, 1] >= 2)
        keep &= boxes.scores * cfg.score_decay >= cfg.min_score
        self.stats["propagated"] += int(keep.sum())
        self.stats["dropped"] += int((~keep).sum())
        return _propagated(boxes, moved, keep, cfg.score_decay), keep

    def step(self, rgb: NDArray[np.uint8], fresh: Detections, small: np.ndarray | None = None) -> Detections:
        """Merge ``fresh`` with the previous boxes carried into this frame; remember the result.
        ``small``: this frame's :meth:`tracking_image` when the caller already has it.

        Each remembered box has an age: frames since a detection last confirmed it (a fresh box of
        its class overlapping it by more than ``nms_iou``). Boxes older than ``max_age_frames`` are
        not carried further, so a one-off false detection cannot live on for ever."""
        small = self.tracking_image(rgb) if small is None else small
        self._full_size = (rgb.shape[1], rgb.shape[0])
        ages: NDArray[np.int64] = np.zeros(len(fresh), np.int64)
        merged = fresh
        if self._prev is not None and self._boxes is not None:
            carried, kept = self.move_masked(self._prev, small, self._boxes, self._full_size)
            c_ages = self.ages[kept] + 1
            if self.cfg.max_age_frames > 0:
                young = c_ages <= self.cfg.max_age_frames
                self.stats["dropped"] += int((~young).sum())
                carried, c_ages = carried.select(young), c_ages[young]
            merged, idx = merge_indexed(fresh, carried, self.cfg.nms_iou, self.cfg.fresh_wins)
            ages = np.concatenate([ages, c_ages]).astype(np.int64)[idx]
            if len(fresh) and ages.any():
                ov = iou_matrix(merged.boxes_xyxy.astype(np.float64), fresh.boxes_xyxy.astype(np.float64))
                same = merged.labels[:, None] == fresh.labels[None, :]
                ages[((ov > self.cfg.nms_iou) & same).any(1)] = 0
        self.stats["kept_after_nms"] += int(merged.propagated.sum())
        self._prev = small
        self._boxes = merged
        self.ages = ages
        return merged


def propagate_per_box(
    prev_rgb: NDArray[np.uint8], rgb: NDArray[np.uint8], boxes: Detections, cfg: MgpConfig | None = None
) -> Detections:
    """The literal Algorithm 1: per box, corners in its ROI and one LK call each."""
    cfg = cfg or MgpConfig()
    g0 = cv2.cvtColor(prev_rgb, cv2.COLOR_RGB2GRAY)
    g1 = cv2.cvtColor(rgb, cv2.COLOR_RGB2GRAY)
    h, w = g0.shape
    keep = np.zeros(len(boxes), bool)
    moved = boxes.boxes_xyxy.copy()
    win = (cfg.lk_window_px, cfg.lk_window_px)
    for k, (x0, y0, x1, y1) in enumerate(boxes.boxes_xyxy):
        mask = np.zeros((h, w), np.uint8)
        mask[max(0, int(y0)) : max(0, int(np.ceil(y1))), max(0, int(x0)) : max(0, int(np.ceil(x1)))] = 255
        pts = cv2.goodFeaturesToTrack(g0, cfg.max_corners_per_box, cfg.quality_level, cfg.min_distance_px, mask=mask, blockSize=3)
        if pts is None:
            continue
        p1, st, _ = cv2.calcOpticalFlowPyrLK(g0, g1, pts, np.empty_like(pts), winSize=win, maxLevel=cfg.pyramid_levels)
        ok = st.reshape(-1).astype(bool)
        if cfg.fb_max_px > 0:
            pb, stb, _ = cv2.calcOpticalFlowPyrLK(g1, g0, p1, np.empty_like(p1), winSize=win, maxLevel=cfg.pyramid_levels)
            ok &= stb.reshape(-1).astype(bool) & (np.linalg.norm((pb - pts).reshape(-1, 2), axis=1) <= cfg.fb_max_px)
        if ok.sum() / len(ok) < cfg.min_tracked_fraction:
            continue
        d = (p1 - pts).reshape(-1, 2)[ok].mean(0)
        moved[k] += np.array([d[0], d[1], d[0], d[1]], np.float32)
        keep[k] = True
    _clip_boxes(moved, w, h)
    return _propagated(boxes, moved, keep, cfg.score_decay)


def _clip_boxes(boxes: NDArray[np.float32], width: int, height: int) -> None:
    """Clip XYXY boxes to the image, in place."""
    boxes[:, [0, 2]] = np.clip(boxes[:, [0, 2]], 0, width)
    boxes[:, [1, 3]] = np.clip(boxes[:, [1, 3]], 0, height)


def _propagated(
    boxes: Detections, moved: NDArray[np.float32], keep: NDArray[np.bool_], decay: float, min_score: float = 0.0
) -> Detections:
    """The kept boxes at their moved positions, flagged propagated, scores times ``decay``; boxes whose
    decayed score falls below ``min_score`` are dropped (so a box lives a number of frames that grows
    with its confidence)."""
    scores = boxes.scores * decay
    keep = keep & (scores >= min_score)
    n = int(keep.sum())
    return Detections(moved[keep], boxes.labels[keep], scores[keep], np.ones(n, bool), boxes.classes)
