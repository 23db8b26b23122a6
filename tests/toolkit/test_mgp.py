"""Motion-guided propagation: boxes follow the image motion, fail safe where tracking fails, and merge
with fresh detections by class-wise NMS."""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np
import pytest

from toolkit.config import MgpConfig
from toolkit.geometry import nms
from toolkit.mgp import Propagator, merge, merge_indexed, propagate_per_box
from toolkit.records import Detections

CLASSES = ("sofa", "chair", "tv")


def _textured(seed: int = 0) -> np.ndarray:
    rng = np.random.default_rng(seed)
    g = cv2.GaussianBlur((rng.random((540, 720)) * 255).astype(np.uint8), (0, 0), 2)
    return cv2.cvtColor(g, cv2.COLOR_GRAY2RGB)


def _dets(boxes: list[list[float]], labels: list[int] | None = None, scores: list[float] | None = None) -> Detections:
    n = len(boxes)
    return Detections(
        np.array(boxes, np.float32).reshape(-1, 4),
        np.array(labels if labels is not None else [0] * n, np.int64),
        np.array(scores if scores is not None else [0.9] * n, np.float32),
        np.zeros(n, bool),
        CLASSES,
    )


def test_boxes_follow_a_shift_and_carry_their_score() -> None:
    base = _textured()
    a, b = base[20:500, 30:670], base[17:497, 25:665]  # the content moves by (+5, +3)
    boxes = [[60 + 50 * i, 40 + 30 * i, 130 + 50 * i, 120 + 30 * i] for i in range(8)]
    p = Propagator(MgpConfig(score_decay=0.9))
    p.step(np.ascontiguousarray(a), _dets(boxes, [i % 3 for i in range(8)]))
    out = p.step(np.ascontiguousarray(b), Detections.empty(CLASSES))
    assert len(out) == 8
    assert out.propagated.all()
    assert np.abs(out.boxes_xyxy - np.array(boxes) - np.array([5, 3, 5, 3])).max() < 0.1
    assert np.allclose(out.scores, 0.81)  # 0.9 carried with one decay
    assert out.labels.tolist() == [i % 3 for i in range(8)]


def test_a_box_whose_content_vanishes_is_dropped() -> None:
    a = _textured(0)
    b = _textured(1)  # an unrelated image: LK fails for most corners
    flat = np.full_like(a, 128)
    p = Propagator(MgpConfig(min_tracked_fraction=0.8))
    p.step(a, _dets([[100, 100, 200, 200]]))
    assert len(p.step(b, Detections.empty(CLASSES))) == 0
    q = Propagator()
    q.step(flat, _dets([[100, 100, 200, 200]]))  # no corners at all
    assert len(q.step(flat, Detections.empty(CLASSES))) == 0
    assert q.stats["dropped"] == 1


def test_merge_keeps_fresh_boxes_and_recovers_missed_ones() -> None:
    fresh = _dets([[10, 10, 50, 50]], [0], [0.6])
    carried = Detections(
        np.array([[11, 11, 51, 51], [100, 100, 150, 150], [12, 12, 52, 52]], np.float32),
        np.array([0, 1, 2]),
        np.array([0.6, 0.8, 0.7], np.float32),
        np.ones(3, bool),
        CLASSES,
    )
    m = merge(fresh, carried, 0.5)
    assert len(m) == 3  # the sofa duplicate goes; the chair (missed this frame) and the tv stay
    sofa = m.labels == 0
    assert not m.propagated[sofa].any()  # the fresh box wins the tie
    assert m.propagated[m.labels == 1].all()
    assert np.allclose(m.scores[m.labels == 1], 0.8)
    assert nms(
        np.array([[0, 0, 10, 10], [1, 1, 11, 11], [20, 20, 30, 30]], np.float32), np.array([0.5, 0.9, 0.1], np.float32), 0.5
    ).tolist() == [1, 2]


def test_fast_propagation_agrees_with_the_literal_algorithm_on_real_frames(realdata: Path) -> None:
    d = realdata / "depth" / "slambook_ch7_tum"
    a = cv2.cvtColor(cv2.imread(str(d / "1.png")), cv2.COLOR_BGR2RGB)
    b = cv2.cvtColor(cv2.imread(str(d / "2.png")), cv2.COLOR_BGR2RGB)
    boxes = [[80, 60, 260, 220], [300, 100, 460, 300], [420, 200, 600, 400], [150, 250, 330, 450]]
    dets = _dets(boxes, [0, 1, 2, 0])
    # The literal algorithm moves boxes by the mean flow only, so the fast one is compared without scaling.
    p = Propagator(MgpConfig(max_corners_per_box=50, track_scale=1.0, lk_window_px=15, pyramid_levels=3, max_scale_step=1.0))
    p.step(a, dets)
    fast = p.step(b, Detections.empty(CLASSES))
    slow = propagate_per_box(a, b, dets, MgpConfig(max_corners_per_box=50, lk_window_px=15, pyramid_levels=3))
    assert len(fast) == len(slow) >= 3
    shift_fast = fast.boxes_xyxy - np.array(boxes)[: len(fast)]
    shift_slow = slow.boxes_xyxy - np.array(boxes)[: len(slow)]
    assert np.abs(shift_fast - shift_slow).max() < 2.5  # different corner sets see different parallax
    assert np.abs(shift_fast).max() > 1.0  # the camera did move
    # The default (half-resolution corner search, fewer corners): on a real image shifted by a known
    # amount it is exact; on the real pair it agrees with the literal algorithm up to parallax.
    big = cv2.resize(a, None, fx=1.1, fy=1.1)
    x, y = big[10:490, 12:652], big[14:494, 5:645]  # content moves by (+7, -4)
    q = Propagator()
    q.step(np.ascontiguousarray(x), dets)
    moved = q.step(np.ascontiguousarray(y), Detections.empty(CLASSES))
    assert len(moved) == len(boxes)
    assert np.abs(moved.boxes_xyxy - np.array(boxes) - np.array([7, -4, 7, -4])).max() < 0.5
    r = Propagator(MgpConfig(max_scale_step=1.0))
    r.step(a, dets)
    default = r.step(b, Detections.empty(CLASSES))
    assert len(default) >= 3
    # Each kept box lies where the literal algorithm put a box of its class (within parallax).
    gaps = [
        np.abs(slow.boxes_xyxy[slow.labels == lab] - b).max(1).min()
        for b, lab in zip(default.boxes_xyxy, default.labels, strict=True)
    ]
    assert np.median(gaps) < 2.0
    assert max(gaps) < 8.0


@pytest.mark.parametrize("frames", [3])
def test_a_missed_detection_is_recovered_over_a_sequence(frames: int) -> None:
    base = _textured(3)
    seq = [np.ascontiguousarray(base[20 + 2 * k : 500 + 2 * k, 30 + 3 * k : 670 + 3 * k]) for k in range(frames)]
    p = Propagator()
    out0 = p.step(seq[0], _dets([[100, 100, 220, 200]], [1]))
    out1 = p.step(seq[1], Detections.empty(CLASSES))  # the detector missed the chair here
    out2 = p.step(seq[2], _dets([[94, 96, 214, 196]], [1]))
    assert len(out0) == len(out1) == len(out2) == 1
    assert out1.propagated[0] and not out2.propagated[0]


def test_bench_mgp_writes_json(realdata: Path, tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    import json

    from click.testing import CliRunner

    from toolkit.cli.main import cli

    monkeypatch.setenv("SEMMAP_REALDATA", str(realdata))
    out = tmp_path / "m.json"
    r = CliRunner().invoke(cli, ["bench", "mgp", "--min-seconds", "0.01", "--out", str(out)])
    assert r.exit_code == 0, r.output
    data = json.loads(out.read_text())
    assert data["boxes"] == 10 and data["size"] == "640x480"
    assert data["literal_per_box_ms_per_frame"] > data["propagator_ms_per_frame"] > 0


def test_a_box_scales_with_its_content_and_keeps_a_side_at_the_border() -> None:
    base = _textured(5)
    h, w = 480, 640
    a = np.ascontiguousarray(base[:h, :w])
    # The content grows by 6 % about (320, 240): the robot drives towards it.
    M = np.array([[1.06, 0, -0.06 * 320], [0, 1.06, -0.06 * 240]])
    b = cv2.warpAffine(a, M, (w, h), flags=cv2.INTER_LINEAR)
    box = [220.0, 160.0, 380.0, 300.0]
    p = Propagator()
    p.step(a, _dets([box]))
    out = p.step(b, Detections.empty(CLASSES))
    want = M @ np.array([[box[0], box[2]], [box[1], box[3]], [1, 1]])  # corners moved by the zoom
    assert np.abs(out.boxes_xyxy[0] - [want[0, 0], want[1, 0], want[0, 1], want[1, 1]]).max() < 1.5
    still = Propagator(MgpConfig(max_scale_step=1.0)).carry_between(a, b, _dets([box]))
    width = still.boxes_xyxy[0, 2] - still.boxes_xyxy[0, 0]
    assert abs(width - 160) < 0.5  # move-only keeps the size
    # A box cut by the left border while the content moves right keeps its left side at 0.
    shifted = np.ascontiguousarray(base[:h, 52 : 52 + w])  # content moves by +8 px
    p0 = np.ascontiguousarray(base[:h, 60 : 60 + w])
    cut = Propagator().carry_between(p0, shifted, _dets([[0.0, 100.0, 120.0, 260.0]]))
    assert cut.boxes_xyxy[0, 0] == 0.0 and abs(cut.boxes_xyxy[0, 2] - 128) < 1.0
    loose = Propagator(MgpConfig(keep_border=False)).carry_between(p0, shifted, _dets([[0.0, 100.0, 120.0, 260.0]]))
    assert abs(loose.boxes_xyxy[0, 0] - 8) < 1.0


def test_decayed_boxes_below_the_floor_are_dropped() -> None:
    base = _textured(6)
    seq = [np.ascontiguousarray(base[20 + k : 500 + k, 30 + k : 670 + k]) for k in range(5)]
    p = Propagator(MgpConfig(score_decay=0.9, min_score=0.6))
    p.step(seq[0], _dets([[100, 100, 220, 200], [300, 100, 420, 200]], scores=[0.9, 0.7]))
    alive = [len(p.step(s, Detections.empty(CLASSES))) for s in seq[1:]]
    # 0.9 -> .81 .73 .66 .59 (dropped at the fourth step); 0.7 -> .63 (dropped at the second).
    assert alive == [2, 1, 1, 0]


def test_a_box_no_detection_confirms_lives_max_age_frames() -> None:
    img = np.ascontiguousarray(_textured(7)[:480, :640])
    p = Propagator(MgpConfig(max_age_frames=3))
    p.step(img, _dets([[100, 100, 220, 200], [300, 100, 420, 200]]))
    alive = []
    for k in range(6):
        # The second box is detected again on every other frame, which restarts its age.
        fresh = _dets([[301, 100, 421, 200]]) if k % 2 == 1 else Detections.empty(CLASSES)
        out = p.step(img, fresh)
        alive.append(len(out))
    # box 1: carried 3 frames, then gone; box 2: always there (carried or detected)
    assert alive == [2, 2, 2, 1, 1, 1]
    assert p.ages.tolist() == [0]  # confirmed on the last frame


def test_a_fresh_box_replaces_the_stale_propagated_box_it_overlaps() -> None:
    # A box carried from a confident detection (0.99) and the detector's box of the same object now
    # (0.75, a smaller extent as the robot drives past): the fresh one is kept, not the stale one.
    carried = Detections(
        np.array([[0, 0, 532, 540], [600, 100, 700, 200]], np.float32),
        np.array([2, 1]),
        np.array([0.99, 0.9], np.float32),
        np.ones(2, bool),
        CLASSES,
    )
    fresh = _dets([[0, 56, 319, 540]], [2], [0.75])
    plain, _ = merge_indexed(fresh, carried, 0.5)
    assert plain.propagated[plain.labels == 2].all()  # NMS by score keeps the stale box
    m, idx = merge_indexed(fresh, carried, 0.5, fresh_wins=True)
    cab = m.labels == 2
    assert cab.sum() == 1 and not m.propagated[cab].any()
    assert np.allclose(m.boxes_xyxy[cab][0], [0, 56, 319, 540])
    assert m.propagated[m.labels == 1].all()  # the chair, missed this frame, is still recovered
    assert sorted(idx.tolist()) == [0, 2]  # indices into fresh + carried
    # Through the propagator: the stale box is not re-confirmed by the fresh one any more.
    img = np.ascontiguousarray(_textured(8)[:540, :960])
    p = Propagator(MgpConfig(max_scale_step=1.0))
    p.step(img, Detections(carried.boxes_xyxy[:1], carried.labels[:1], carried.scores[:1], np.zeros(1, bool), CLASSES))
    out = p.step(img, fresh)
    assert len(out) == 1 and np.allclose(out.boxes_xyxy[0], [0, 56, 319, 540]) and out.scores[0] == np.float32(0.75)
    old = Propagator(MgpConfig(max_scale_step=1.0, fresh_wins=False))
    old.step(img, Detections(carried.boxes_xyxy[:1], carried.labels[:1], carried.scores[:1], np.zeros(1, bool), CLASSES))
    assert old.step(img, fresh).propagated.all()
