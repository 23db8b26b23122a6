"""Scoring a replay against the ground truth of a simulated session: the map's objects (two matching
rules, position error, footprint IoU) and the frame-level detections with and without MGP.

The true objects that count are those the camera saw within the depth range (``max_range_m``). The
``seen`` rule says what "saw" means:

- ``in_view`` (the default): in some frame at least 30 % of the object and 150 pixels in view, the
  rule of the frame-level evaluation (:func:`toolkit.sim.oracle.in_frame_truth`) and of the training
  sets, which mark less visible objects ``difficult``;
- ``glimpsed`` (the rule before 2026-12-18, kept for comparison): also an object of which only
  3,000 pixels were ever in view, however small a share of it (:func:`toolkit.sim.oracle.detectable`):
  a sliver of a sofa at the image's edge counts;
- ``in_depth_view`` (for analysis): ``in_view`` inside the depth camera's field of view
  (:func:`replay.diagnose.depth_view_share`), the objects a map built from depth can place at all.
  The Kinect v2's color camera sees 84 degrees across and its depth camera 71; an object only ever
  seen in the color image's outer strips is left out. A truth that does not describe both cameras
  gives the ``in_view`` set.

Two rules match map objects to them, one to one, greedily:

- ``centre`` (the first-wave rule, kept for comparison): same class, the true footprint centre
  within ``radius_m`` (0.5 m) of the map rectangle, closest pairs first;
- ``footprint`` (strict): same class and footprint IoU (map rectangle vs the true, possibly rotated,
  footprint rectangle) of at least ``min_iou`` (0.25), largest IoU first.

A map object that either rule would match to a true object the camera did not see (too little of it
in view, or beyond the range) is ignored: neither a match nor an error, as VOC treats "difficult"
objects. Position error is the distance from a map object's position to the true centre; footprint IoU is
reported for the pairs the centre rule matched. :func:`evaluate_run` scores a run folder from its
files alone (``semantic_map.json``, ``detections.jsonl``, ``run.json``).
"""

from __future__ import annotations

import math
from pathlib import Path
from typing import Any

import numpy as np

from replay.diagnose import camera_pair, diagnose, in_depth_view, rect_distance
from toolkit.errors import InputError, UsageError
from toolkit.records import Detections
from toolkit.runfiles import number, read_detections_jsonl, read_json_object, read_semantic_map
from toolkit.semantic_map import MapObject, SemanticMap
from toolkit.sim.oracle import detectable, in_frame_truth, match_frame

__all__ = ["SEEN_RULES", "evaluate_map", "evaluate_run", "footprint_polygon", "frame_eval_from", "polygon_iou", "seen_objects"]

#: The rules for which true objects the camera saw (see the module doc).
SEEN_RULES: dict[str, str] = {
    "in_view": "in some frame within the depth range, at least 30 % of the object and 150 pixels in view",
    "glimpsed": "in some frame within the depth range, 150 pixels and either 30 % of the object or 3,000 pixels in view",
    "in_depth_view": "in some frame within the depth range, at least 30 % of the object and 150 pixels in view inside "
    "the depth camera's field of view",
}


def _check_seen(seen: str) -> None:
    if seen not in SEEN_RULES:
        raise UsageError(f"seen rule {seen!r} is not one of {', '.join(SEEN_RULES)}")


def _seen_by_rule(truth: dict[str, Any], max_range_m: float) -> dict[str, set[int]]:
    """Per rule of :data:`SEEN_RULES`, the ids it counts, in one pass over the frames (an object
    ``in_view`` in a frame is also ``detectable`` there)."""
    out: dict[str, set[int]] = {name: set() for name in SEEN_RULES}
    cams = camera_pair(truth)
    for f in truth["frames"]:
        for o in f["objects"]:
            if o.get("distance_m", 0.0) <= max_range_m and detectable(o):
                out["glimpsed"].add(o["id"])
                if in_frame_truth(o):
                    out["in_view"].add(o["id"])
                    if o["id"] not in out["in_depth_view"] and (cams is None or in_depth_view(o, cams)):
                        out["in_depth_view"].add(o["id"])
    return out


def seen_objects(truth: dict[str, Any], max_range_m: float = 4.5, seen: str = "in_view") -> set[int]:
    """Ids of the true objects the camera saw under the rule ``seen`` (one of :data:`SEEN_RULES`).

    Raises:
        UsageError: an unknown rule.
    """
    _check_seen(seen)
    return _seen_by_rule(truth, max_range_m)[seen]


def footprint_polygon(obj: dict[str, Any]) -> np.ndarray:
    """``(4, 2)`` corners of a true object's footprint (truth record: ``centre``, ``size``, ``yaw``)."""
    w, d = obj["size"][0] / 2, obj["size"][1] / 2
    c, s = math.cos(obj["yaw"]), math.sin(obj["yaw"])
    local = np.array([[-w, -d], [w, -d], [w, d], [-w, d]])
    return local @ np.array([[c, s], [-s, c]]) + np.array(obj["centre"][:2])


def _area(poly: np.ndarray) -> float:
    if len(poly) < 3:
        return 0.0
    x, y = poly[:, 0], poly[:, 1]
    return 0.5 * abs(float(np.dot(x, np.roll(y, -1)) - np.dot(y, np.roll(x, -1))))


def _clip(subject: np.ndarray, clipper: np.ndarray) -> np.ndarray:
    """Sutherland-Hodgman: ``subject`` clipped to the convex ``clipper`` (both counter-clockwise)."""
    out = list(subject)
    for i in range(len(clipper)):
        a, b = clipper[i], clipper[(i + 1) % len(clipper)]
        inp, out = out, []
        if not inp:
            break

        def inside(p: np.ndarray, a: np.ndarray = a, b: np.ndarray = b) -> bool:
            return float((b[0] - a[0]) * (p[1] - a[1]) - (b[1] - a[1]) * (p[0] - a[0])) >= 0.0

        def cut(p: np.ndarray, q: np.ndarray, a: np.ndarray = a, b: np.ndarray = b) -> np.ndarray:
            d1, d2 = q - p, b - a
            den = d1[0] * d2[1] - d1[1] * d2[0]
            t = ((a[0] - p[0]) * d2[1] - (a[1] - p[1]) * d2[0]) / den if den else 0.0
            return p + t * d1

        for j in range(len(inp)):
            p, q = inp[j], inp[(j + 1) % len(inp)]
            if inside(q):
                if not inside(p):
                    out.append(cut(p, q))
                out.append(q)
            elif inside(p):
                out.append(cut(p, q))
    return np.array(out).reshape(-1, 2)


def _ccw(poly: np.ndarray) -> np.ndarray:
    x, y = poly[:, 0], poly[:, 1]
    signed = float(np.dot(x, np.roll(y, -1)) - np.dot(y, np.roll(x, -1)))
    return poly if signed >= 0 else poly[::-1]


def polygon_iou(a: np.ndarray, b: np.ndarray) -> float:
    """Intersection over union of two convex polygons ``(N, 2)``."""
    a, b = _ccw(np.asarray(a, np.float64)), _ccw(np.asarray(b, np.float64))
    inter = _area(_clip(a, b))
    union = _area(a) + _area(b) - inter
    return inter / union if union > 0 else 0.0


def _rect_polygon(rect: tuple[float, float, float, float]) -> np.ndarray:
    x0, y0, x1, y1 = rect
    return np.array([[x0, y0], [x1, y0], [x1, y1], [x0, y1]], np.float64)


def _prf(tp: int, n_map: int, n_true: int) -> dict[str, float]:
    prec = tp / n_map if n_map else (1.0 if not n_true else 0.0)
    rec = tp / n_true if n_true else (1.0 if not n_map else 0.0)
    return {"precision": prec, "recall": rec, "f1": 2 * prec * rec / (prec + rec) if prec + rec else 0.0}


def _greedy(pairs: list[tuple[float, int, int]], accept: Any) -> list[tuple[int, int]]:
    used_m: set[int] = set()
    used_g: set[int] = set()
    out = []
    for key, i, j in sorted(pairs):
        if not accept(key) or i in used_m or j in used_g:
            continue
        used_m.add(i)
        used_g.add(j)
        out.append((i, j))
    return out


def evaluate_map(
    smap: SemanticMap,
    truth: dict[str, Any],
    frame_eval: list[dict[str, Any]] | None = None,
    radius_m: float = 0.5,
    max_range_m: float = 4.5,
    min_iou: float = 0.25,
    seen: str = "in_view",
    records: list[dict[str, Any]] | None = None,
) -> dict[str, Any]:
    """Object-level precision/recall/F1 per class under both rules, position error and footprint IoU;
    frame-level detection recall and precision with and without MGP (see the module doc). ``seen``:
    which true objects count (one of :data:`SEEN_RULES`). ``errors`` says why each missed and each
    false object is wrong (:func:`replay.diagnose.diagnose`); ``records``, the run's
    ``detections.jsonl`` lines, let it trace a missed object's boxes."""
    _check_seen(seen)
    by_rule = _seen_by_rule(truth, max_range_m)
    seen_ids = by_rule[seen]
    # Objects the camera only glimpsed: they count under "glimpsed" but not under "in_view" (where a
    # map object on one is ignored, like one on an object never seen).
    glimpsed = by_rule["glimpsed"] - by_rule["in_view"] if seen != "glimpsed" else set()
    outside_depth = by_rule["in_view"] - by_rule["in_depth_view"]
    gts = [o for o in truth["world"]["objects"] if o["label"] and o["id"] in seen_ids]
    unseen = [o for o in truth["world"]["objects"] if o["label"] and o["id"] not in seen_ids]
    classes = list(truth["classes"])
    per: dict[str, Any] = {}
    strict: dict[str, Any] = {}
    iou_per: dict[str, float | None] = {}
    errors: list[float] = []
    ious_matched: list[float] = []
    totals = {"map": 0, "true": 0, "centre": 0, "footprint": 0, "ignored": 0, "ignored_strict": 0}
    pairs: dict[int, int] = {}  # map id -> true id, the centre rule's matches
    ignored_ids: set[int] = set()
    for c in classes:
        g = [o for o in gts if o["label"] == c]
        m: list[MapObject] = [o for o in smap.objects if o.label == c]
        polys = [footprint_polygon(o) for o in g]
        iou = np.array([[polygon_iou(_rect_polygon(mo.world_rect), p) for p in polys] for mo in m]).reshape(len(m), len(g))
        near = [(rect_distance(mo.world_rect, tuple(go["centre"][:2])), i, j) for i, mo in enumerate(m) for j, go in enumerate(g)]
        matched = _greedy(near, lambda d: d <= radius_m)
        # A map object on a true object of its class that the camera never saw well enough to count
        # is not an error either: it is left out of both sides (VOC's "difficult" objects).
        u = [o for o in unseen if o["label"] == c]
        u_polys = [footprint_polygon(o) for o in u]
        free = [i for i in range(len(m)) if i not in {a for a, _ in matched}]
        ignored = _greedy(
            [(rect_distance(m[i].world_rect, tuple(uo["centre"][:2])), i, j) for i in free for j, uo in enumerate(u)],
            lambda d: d <= radius_m,
        )
        pairs.update((m[i].id, g[j]["id"]) for i, j in matched)
        ignored_ids.update(m[i].id for i, _ in ignored)
        for i, j in matched:
            cx, cy = m[i].centre_m
            errors.append(math.hypot(cx - g[j]["centre"][0], cy - g[j]["centre"][1]))
            ious_matched.append(float(iou[i, j]))
        by_iou = _greedy([(-float(iou[i, j]), i, j) for i in range(len(m)) for j in range(len(g))], lambda k: -k >= min_iou)
        free_s = [i for i in range(len(m)) if i not in {a for a, _ in by_iou}]
        ignored_s = _greedy(
            [(-polygon_iou(_rect_polygon(m[i].world_rect), up), i, j) for i in free_s for j, up in enumerate(u_polys)],
            lambda k: -k >= min_iou,
        )
        n_ign, n_ign_s = len(ignored), len(ignored_s)
        per[c] = {
            "true_objects": len(g),
            "map_objects": len(m),
            "ignored": n_ign,
            "matched": len(matched),
            **_prf(len(matched), len(m) - n_ign, len(g)),
        }
        iou_per[c] = float(np.mean([iou[i, j] for i, j in matched])) if matched else None
        strict[c] = {
            "true_objects": len(g),
            "map_objects": len(m),
            "ignored": n_ign_s,
            "matched": len(by_iou),
            **_prf(len(by_iou), len(m) - n_ign_s, len(g)),
        }
        totals["map"] += len(m)
        totals["true"] += len(g)
        totals["centre"] += len(matched)
        totals["footprint"] += len(by_iou)
        totals["ignored"] += n_ign
        totals["ignored_strict"] += n_ign_s
    present = [c for c in classes if per[c]["true_objects"] or per[c]["map_objects"] > per[c]["ignored"]]
    present_s = [c for c in classes if strict[c]["true_objects"] or strict[c]["map_objects"] > strict[c]["ignored"]]
    result: dict[str, Any] = {
        "seen_rule": seen,
        "seen": SEEN_RULES[seen],
        "glimpsed_only": [{"id": o["id"], "label": o["label"]} for o in truth["world"]["objects"] if o["id"] in glimpsed],
        "outside_depth_view": [
            {"id": o["id"], "label": o["label"]} for o in truth["world"]["objects"] if o["id"] in outside_depth and o["label"]
        ],
        "rule": (
            f"same class, true centre within {radius_m} m of the map rectangle, greedy one-to-one; true objects the camera saw "
            "(a map object on one it did not see is ignored)"
        ),
        "per_class": per,
        "mean_f1": float(np.mean([per[c]["f1"] for c in present])) if present else 0.0,
        "overall": {
            "true_objects": totals["true"],
            "map_objects": totals["map"],
            "ignored": totals["ignored"],
            "matched": totals["centre"],
            **_prf(totals["centre"], totals["map"] - totals["ignored"], totals["true"]),
        },
        "mean_position_error_m": float(np.mean(errors)) if errors else None,
        "mean_footprint_iou": float(np.mean(ious_matched)) if ious_matched else None,
        "footprint_iou_per_class": iou_per,
        "strict": {
            "rule": f"same class and footprint IoU >= {min_iou}, greedy one-to-one by IoU",
            "per_class": strict,
            "mean_f1": float(np.mean([strict[c]["f1"] for c in present_s])) if present_s else 0.0,
            "overall": {
                "matched": totals["footprint"],
                "ignored": totals["ignored_strict"],
                **_prf(totals["footprint"], totals["map"] - totals["ignored_strict"], totals["true"]),
            },
        },
    }
    result["errors"] = diagnose(smap, truth, seen_ids, pairs, ignored_ids, records, max_range_m, radius_m)
    if frame_eval:
        result["frames"] = _frame_scores(truth, frame_eval)
    return result


def frame_eval_from(jsonl: Path | list[dict[str, Any]], classes: tuple[str, ...]) -> list[dict[str, Any]]:
    """Per frame, the fresh and the merged boxes, read back from ``detections.jsonl`` (or from its
    lines, already read)."""

    def dets(items: list[dict[str, Any]], propagated: bool) -> Detections:
        n = len(items)
        return Detections(
            np.array([i["box"] for i in items], np.float32).reshape(-1, 4),
            np.array([classes.index(i["label"]) for i in items], np.int64),
            np.array([i["score"] for i in items], np.float32),
            np.array([i.get("propagated", False) for i in items], bool) if propagated else np.zeros(n, bool),
            classes,
        )

    return [
        {"stamp_ns": r["stamp_ns"], "fresh": dets(r["fresh"], False), "merged": dets(r["boxes"], True)}
        for r in (jsonl if isinstance(jsonl, list) else read_detections_jsonl(jsonl, classes))
    ]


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
            m = match_frame(fr, fe[key], classes)
            tp, fp, fn = tp + len(m.tp), fp + len(m.fp), fn + len(m.missed)
        out["without_mgp" if key == "fresh" else "with_mgp"] = {
            "recall": tp / (tp + fn) if tp + fn else 0.0,
            "precision": tp / (tp + fp) if tp + fp else 0.0,
            "tp": tp,
            "fp": fp,
            "fn": fn,
        }
    return out


def evaluate_run(run_dir: str | Path, truth_file: str | Path | None = None, seen: str = "in_view") -> dict[str, Any]:
    """Score a replay run folder against a truth file (default: the one ``run.json`` names, else the
    ``<session>.truth.json`` beside the session it replayed). ``seen``: which true objects count
    (one of :data:`SEEN_RULES`).

    Raises:
        UsageError: not a run folder, no truth file found, a truth of other classes, or an unknown rule.
    """
    _check_seen(seen)
    run_dir = Path(run_dir)
    run_file, map_file, jsonl = run_dir / "run.json", run_dir / "semantic_map.json", run_dir / "detections.jsonl"
    for f in (run_file, map_file):
        if not f.exists():
            raise UsageError(f"{run_dir}: no {f.name} (not a finished replay run folder)")
    run = read_json_object(run_file, "replay record")
    data = read_semantic_map(map_file)
    if truth_file is None:
        from toolkit.sim.session import truth_path

        named, session = run.get("truth_file"), run.get("session")
        if not isinstance(named, str | None) or not isinstance(session, str | None):
            raise InputError(f"{run_file}: truth_file {named!r} or session {session!r} is not a path")
        cand = Path(named) if named else truth_path(session or "")
        if not cand.exists():
            raise UsageError(f"{run_dir}: no truth file given and {cand} does not exist; pass TRUTH.json")
        truth_file = cand
    tf = Path(truth_file)
    from toolkit.sim.session import load_truth

    truth = load_truth(tf)
    classes = tuple(truth["classes"])
    labels = {o["label"] for o in data.get("objects", [])}
    if not labels <= set(classes):
        raise UsageError(f"{tf}: classes {list(classes)} do not include the map's {sorted(labels - set(classes))}")
    smap = SemanticMap.from_json(data)
    fusion = run.get("config", {}).get("fusion", {}) if isinstance(run.get("config", {}), dict) else None
    if not isinstance(fusion, dict):
        raise InputError(f"{run_file}: config.fusion is not an object")
    max_range = number(fusion.get("max_range_m", 4.5), f"{run_file}: config.fusion.max_range_m")
    records = read_detections_jsonl(jsonl, classes) if jsonl.exists() else None
    frame_eval = frame_eval_from(records, classes) if records is not None else None
    ev = evaluate_map(smap, truth, frame_eval, max_range_m=max_range, seen=seen, records=records)
    ev["truth_file"] = str(tf.resolve())
    ev["run"] = str(run_dir.resolve())
    return ev
