"""The map evaluation's account of its errors: why each missed true object and each false map object
is wrong, traced through the run's records."""

from __future__ import annotations

from typing import Any

import pytest

from replay.diagnose import camera_pair, depth_view_share, diagnose
from replay.evaluate import evaluate_map
from toolkit.semantic_map import MapObject, ObjectSupport, SemanticMap

# The simulated Kinect v2: 960x540 color (84 degrees wide), 512x424 depth (71 degrees), 5 cm apart.
_T_COLOR = [[0.0, 0.0, 1.0, 0.1], [-1.0, 0.0, 0.0, 0.0], [0.0, -1.0, 0.0, 0.45], [0.0, 0.0, 0.0, 1.0]]
_T_DEPTH = [[0.0, 0.0, 1.0, 0.1], [-1.0, 0.0, 0.0, 0.052], [0.0, -1.0, 0.0, 0.45], [0.0, 0.0, 0.0, 1.0]]
CAMERAS = {
    "color": {"width": 960, "height": 540, "K": [[530.0, 0, 479.5], [0, 530.0, 269.5], [0, 0, 1]], "T_base_cam": _T_COLOR},
    "depth": {"width": 512, "height": 424, "K": [[365.5, 0, 254.9], [0, 365.5, 205.4], [0, 0, 1]], "T_base_cam": _T_DEPTH},
}
INSIDE = [400.0, 200.0, 560.0, 340.0]  # the image's centre: inside the depth camera's view
EDGE = [880.0, 200.0, 960.0, 340.0]  # the right strip only the color camera sees


def _truth_object(i: int, label: str | None, x: float, y: float) -> dict[str, Any]:
    return {"id": i, "label": label, "centre": [x, y, 0.4], "size": [0.5, 0.5, 0.8], "yaw": 0.0}


def _seen(i: int, box: list[float]) -> dict[str, Any]:
    return {"id": i, "box": box, "visible_fraction": 0.9, "pixels": 5000, "distance_m": 2.0}


def _box(
    label: str, box: list[float], placed_at: tuple[float, float] | None = None, skipped: str | None = None
) -> dict[str, Any]:
    b: dict[str, Any] = {"box": box, "label": label, "score": 0.8, "propagated": False}
    if skipped:
        b["skipped"] = skipped
    elif placed_at:
        b["point_map"] = [placed_at[0], placed_at[1], 0.4]
    return b


def _map_object(i: int, label: str, x: float, y: float, frames: int = 10) -> MapObject:
    return MapObject(
        i,
        label,
        0,
        0,
        1,
        1,
        (x - 0.2, y - 0.2, x + 0.2, y + 0.2),
        0.9,
        4,
        1,
        0,
        None,
        ObjectSupport(frames, frames, 0.2, (i,), score_sum=0.7 * frames),
    )


def test_the_depthcamera_pair_view_is_the_middle_of_the_color_image() -> None:
    cams = camera_pair({"cameras": CAMERAS})
    assert cams is not None
    assert depth_view_share(_seen(1, INSIDE), cams) == pytest.approx(0.9)
    assert depth_view_share(_seen(1, EDGE), cams) == 0.0
    half = depth_view_share(_seen(1, [800.0, 200.0, 900.0, 340.0]), cams)
    assert 0.2 < half < 0.7  # the depth image ends about 850 px from the color image's left edge at 2 m
    assert camera_pair({"cameras": {"color": CAMERAS["color"]}}) is None  # no depth camera described: no verdict


def test_every_missed_and_false_object_gets_its_cause() -> None:
    # chairs unless named: 1 outside depth, 2 not detected (called a desk), 3 not placed, 4 merged with
    # 5, 6 placed elsewhere, 7 too little evidence, 8 a desk matched, 9 unlabelled clutter
    world = [
        _truth_object(1, "chair", 1.0, 1.0),
        _truth_object(2, "chair", 3.0, 1.0),
        _truth_object(3, "chair", 5.0, 1.0),
        _truth_object(4, "chair", 7.0, 1.0),
        _truth_object(5, "chair", 7.6, 1.0),
        _truth_object(6, "chair", 9.0, 1.0),
        _truth_object(7, "chair", 11.0, 1.0),
        _truth_object(8, "desk", 13.0, 1.0),
        _truth_object(9, None, 15.0, 1.0),
    ]
    truth: dict[str, Any] = {
        "classes": ["chair", "desk"],
        "cameras": CAMERAS,
        "world": {"objects": world},
        "frames": [
            {
                "stamp_ns": k,
                "objects": [_seen(1, EDGE), *[_seen(i, [100.0 * i, 200.0, 100.0 * i + 80, 340.0]) for i in range(2, 10)]],
            }
            for k in range(3)
        ],
    }

    def box(i: int, dx: float = 10.0) -> list[float]:
        """A detector's box on object i, shifted ``dx`` px (IoU 0.78 at 10 px, 0.33 at 40)."""
        return [100.0 * i + dx, 200.0, 100.0 * i + 80 + dx, 340.0]

    records = [
        {
            "stamp_ns": k,
            "fresh": [
                _box("desk", box(2)),
                _box("chair", box(3)),
                _box("chair", box(4)),
                _box("chair", box(6)),
                _box("chair", box(7)),
                _box("desk", box(7, 40.0)),  # too far off chair 7 to count as a confusion
            ],
            "boxes": [
                _box("desk", box(2), (3.0, 1.0)),
                _box("chair", box(3), skipped="depth mostly invented by the repair"),
                _box("chair", box(4), (7.0, 1.0)),
                _box("chair", box(6), (10.5, 1.0)),  # 1.25 m from chair 6's footprint
                _box("chair", box(7), (11.0, 1.0)),
            ],
        }
        for k in range(3)
    ]
    smap = SemanticMap(
        (
            _map_object(1, "chair", 7.4, 1.0),  # matches chair 5; chair 4 lies within 0.5 m of it too
            _map_object(2, "desk", 3.0, 1.0),  # on chair 2: a confusion
            _map_object(3, "desk", 13.0, 1.0),  # matches desk 8
            _map_object(4, "desk", 13.1, 1.1),  # a second desk there
            _map_object(5, "chair", 15.0, 1.0),  # on the unlabelled object
            _map_object(6, "chair", 20.0, 5.0),  # on nothing
        ),
        0.05,
        (0, 0, 0),
        10,
        10,
    )
    ev = evaluate_map(smap, truth, records=records)
    missed = {e["id"]: e for e in ev["errors"]["missed"]}
    assert {i: e["cause"] for i, e in missed.items()} == {
        1: "outside depth",
        2: "not detected",
        3: "not placed",
        4: "merged",
        6: "placed elsewhere",
        7: "too little evidence",
    }
    assert missed[1]["frames_in_view"] == 3 and missed[1]["frames_in_depth_view"] == 0
    assert missed[2]["confused_as"] == {"desk": 3} and "boxed as desk in 3" in missed[2]["why"]
    assert missed[3]["boxes_not_placed"] == {"depth mostly invented by the repair": 3}
    assert missed[4]["merged_into"] == 1 and "chair #5" in missed[4]["why"]
    assert missed[6]["boxes_placed"] == 3 and missed[6]["boxes_placed_on_it"] == 0
    assert missed[7]["frames_detected"] == 3 and missed[7]["boxes_placed_on_it"] == 3 and missed[7]["confused_as"] == {}
    false = {e["id"]: (e["cause"], e["on"]) for e in ev["errors"]["false"]}
    assert false == {2: ("confusion", 2), 4: ("duplicate", 8), 5: ("unlabelled", 9), 6: ("background", None)}
    assert next(e for e in ev["errors"]["false"] if e["id"] == 2)["mean_score"] == pytest.approx(0.7)
    # Without the run's records only what the truth alone tells is said.
    bare = diagnose(smap, truth, {1, 2, 3}, {1: 5, 3: 8}, set())
    assert [(e["id"], e["cause"]) for e in bare["missed"]] == [(1, "outside depth"), (2, "unknown"), (3, "unknown")]


def test_the_depth_view_rule_leaves_out_what_only_the_color_camera_saw() -> None:
    world = [_truth_object(1, "chair", 1.0, 1.0), _truth_object(2, "chair", 3.0, 1.0)]
    truth: dict[str, Any] = {
        "classes": ["chair"],
        "cameras": CAMERAS,
        "world": {"objects": world},
        "frames": [{"stamp_ns": 0, "objects": [_seen(1, EDGE), _seen(2, INSIDE)]}],
    }
    smap = SemanticMap((_map_object(1, "chair", 3.0, 1.0),), 0.05, (0, 0, 0), 10, 10)
    color, depth = evaluate_map(smap, truth), evaluate_map(smap, truth, seen="in_depth_view")
    assert color["outside_depth_view"] == depth["outside_depth_view"] == [{"id": 1, "label": "chair"}]
    assert color["per_class"]["chair"]["true_objects"] == 2 and color["mean_f1"] == pytest.approx(2 / 3)
    assert depth["per_class"]["chair"]["true_objects"] == 1 and depth["mean_f1"] == 1.0
    assert depth["seen_rule"] == "in_depth_view" and "depth camera's field of view" in depth["seen"]
    assert [e["cause"] for e in color["errors"]["missed"]] == ["outside depth"] and depth["errors"]["missed"] == []
    # 150 pixels inside the depth view are needed too: a big share of a tiny object is not enough
    truth["frames"][0]["objects"][1]["pixels"] = 100
    assert evaluate_map(smap, truth, seen="in_depth_view")["per_class"]["chair"]["true_objects"] == 0
    # without a description of both cameras the rule cannot tell, and counts what in_view counts
    del truth["cameras"]
    truth["frames"][0]["objects"][1]["pixels"] = 5000
    assert evaluate_map(smap, truth, seen="in_depth_view")["per_class"]["chair"]["true_objects"] == 2
