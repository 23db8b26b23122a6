"""Why a map is wrong where it is wrong: for every true object the map missed and every map object
that matches nothing, the likeliest cause, read from the run's own records.

A **missed** object is traced through the pipeline over the frames it was in view (the frame-level
rule: at least 30 % and 150 pixels, within the depth range), taking the first cause that applies
(``glimpsed`` before them all: the ``glimpsed`` seen rule counts an object never 30 % in view):

1. ``outside depth``: it was never 30 % in view inside the depth camera's field of view (the color
   camera sees wider, and a box is placed from its depth), when the truth describes both cameras;
2. ``not detected``: no fresh box of its class covered it (IoU >= 0.5 with its visible box), with the
   classes the detector called it instead, if any (``confused_as``);
3. ``not placed``: boxes found it, but none of them could be placed (the reasons the replay recorded);
4. ``merged``: a map object of its class lies on it, but is matched to another true object (two
   objects side by side made one region);
5. ``placed elsewhere``: its boxes were placed, but none within ``radius_m`` of its footprint;
6. ``too little evidence``: boxes on it were placed, but the map did not make an object of them (the
   Bayes update, the emission rules or the clean-ups of :mod:`toolkit.map_rules` decided against it).

A **false** map object is described by what lies under it: a true object of another class (the
detector's ``confusion``), a second object on a true object of its class already matched
(``duplicate``), an object the truth leaves unlabelled (``unlabelled``), or nothing (``background``).
"""

from __future__ import annotations

import math
from collections import Counter
from typing import Any

import numpy as np

from toolkit.geometry import iou_matrix
from toolkit.semantic_map import MapObject, SemanticMap
from toolkit.sim.oracle import in_frame_truth

__all__ = ["camera_pair", "depth_view_share", "diagnose", "in_depth_view", "rect_distance"]

_IOU = 0.5  # a box covers an object: IoU with its visible box, as in the frame-level evaluation


def _covering(boxes: list[dict[str, Any]], obj: dict[str, Any]) -> list[dict[str, Any]]:
    """The boxes (records of ``detections.jsonl``) that cover a frame's true object: IoU >= _IOU with
    its visible box."""
    if not boxes:
        return []
    iou = iou_matrix(np.array([b["box"] for b in boxes], np.float64), np.array([obj["box"]], np.float64))[:, 0]
    return [b for b, v in zip(boxes, iou, strict=True) if v >= _IOU]


def camera_pair(truth: dict[str, Any]) -> tuple[Any, ...] | None:
    """``(K_color, K_depth, T_color_depth, depth width, depth height)`` from the truth, or ``None``."""
    cams = truth.get("cameras")
    try:
        c, d = cams["color"], cams["depth"]  # type: ignore[index]
        kc, kd = np.array(c["K"], float), np.array(d["K"], float)
        t = np.linalg.inv(np.array(c["T_base_cam"], float)) @ np.array(d["T_base_cam"], float)
        w, h = float(d["width"]), float(d["height"])
    except (KeyError, TypeError, ValueError, np.linalg.LinAlgError):
        return None
    if kc.shape != (3, 3) or kd.shape != (3, 3) or t.shape != (4, 4):
        return None
    return kc, kd, t, w, h


def depth_view_share(obj: dict[str, Any], cams: tuple[Any, ...]) -> float:
    """The share of a frame's true object in view inside the depth camera's field of view: its
    visible fraction times the share of its visible box inside the depth image's outline, projected
    into the color image at the object's distance (the visible pixels taken as spread evenly over
    the box)."""
    kc, kd, t, w, h = cams
    dist = max(float(obj.get("distance_m", 1.0)), 0.3)
    us, vs = [], []
    for u, v in ((0.0, 0.0), (w, 0.0), (0.0, h), (w, h)):
        p = t @ np.array([(u - kd[0, 2]) / kd[0, 0] * dist, (v - kd[1, 2]) / kd[1, 1] * dist, dist, 1.0])
        if p[2] <= 0:
            return 0.0
        us.append(kc[0, 0] * p[0] / p[2] + kc[0, 2])
        vs.append(kc[1, 1] * p[1] / p[2] + kc[1, 2])
    x0, y0, x1, y1 = (float(x) for x in obj["box"])
    area = (x1 - x0) * (y1 - y0)
    if area <= 0:
        return 0.0
    inside = max(0.0, min(x1, max(us)) - max(x0, min(us))) * max(0.0, min(y1, max(vs)) - max(y0, min(vs)))
    return float(obj["visible_fraction"]) * inside / area


def in_depth_view(obj: dict[str, Any], cams: tuple[Any, ...]) -> bool:
    """Whether at least 30 % of a frame's true object and 150 of its pixels are in view inside the
    depth camera's field of view (the frame-level rule, applied to the depth camera)."""
    share = depth_view_share(obj, cams)
    return share >= 0.3 and float(obj["pixels"]) * share / max(float(obj["visible_fraction"]), 1e-9) >= 150


def rect_distance(rect: tuple[float, float, float, float], p: tuple[float, float]) -> float:
    """Distance from a point to an axis-aligned rectangle ``(x0, y0, x1, y1)`` (0 inside it)."""
    x0, y0, x1, y1 = rect
    return math.hypot(max(x0 - p[0], 0.0, p[0] - x1), max(y0 - p[1], 0.0, p[1] - y1))


def _distance_to_footprint(obj: dict[str, Any], x: float, y: float) -> float:
    """Distance from a point to a true object's (possibly rotated) footprint rectangle."""
    cx, cy = float(obj["centre"][0]), float(obj["centre"][1])
    c, s = math.cos(float(obj.get("yaw", 0.0))), math.sin(float(obj.get("yaw", 0.0)))
    lx, ly = c * (x - cx) + s * (y - cy), -s * (x - cx) + c * (y - cy)
    hx, hy = float(obj["size"][0]) / 2, float(obj["size"][1]) / 2
    return math.hypot(max(abs(lx) - hx, 0.0), max(abs(ly) - hy, 0.0))


def _trace(
    missed: dict[int, dict[str, Any]],
    truth: dict[str, Any],
    records: list[dict[str, Any]] | None,
    max_range_m: float,
    radius_m: float,
) -> dict[int, dict[str, Any]]:
    """Per missed object id, the counts its cause is read from."""
    cams = camera_pair(truth)
    by_stamp = {int(r["stamp_ns"]): r for r in records} if records is not None else {}
    out: dict[int, dict[str, Any]] = {
        i: {
            "in_view": 0,
            "depth_view": 0 if cams else None,
            "detected": 0,
            "confused": Counter(),
            "placed": 0,
            "near": 0,
            "skipped": Counter(),
        }
        for i in missed
    }
    for fr in truth["frames"]:
        rec = by_stamp.get(int(fr.get("stamp_ns", -1)))
        for o in fr["objects"]:
            t = out.get(o["id"])
            if t is None or o.get("distance_m", 0.0) > max_range_m or not in_frame_truth(o):
                continue
            t["in_view"] += 1
            if cams is not None and in_depth_view(o, cams):
                t["depth_view"] += 1
            if rec is None:
                continue
            label = missed[o["id"]]["label"]
            fresh = {b["label"] for b in _covering(rec.get("fresh", []), o)}
            if label in fresh:
                t["detected"] += 1
            for other in fresh - {label}:
                t["confused"][other] += 1
            for b in _covering([b for b in rec.get("boxes", []) if b["label"] == label], o):
                if b.get("skipped"):
                    t["skipped"][str(b["skipped"])] += 1
                elif b.get("point_map"):
                    t["placed"] += 1
                    if _distance_to_footprint(missed[o["id"]], float(b["point_map"][0]), float(b["point_map"][1])) <= radius_m:
                        t["near"] += 1
    return out


def diagnose(
    smap: SemanticMap,
    truth: dict[str, Any],
    seen: set[int],
    matches: dict[int, int],
    ignored: set[int],
    records: list[dict[str, Any]] | None = None,
    max_range_m: float = 4.5,
    radius_m: float = 0.5,
) -> dict[str, list[dict[str, Any]]]:
    """``{"missed": [...], "false": [...]}`` for a map scored against ``truth``: ``seen`` the true
    ids that count, ``matches`` map id -> true id (the centre rule's pairs), ``ignored`` the map ids
    lying on objects that do not count, ``records`` the run's ``detections.jsonl`` lines (without
    them a missed object's detections are not traced). See the module doc."""
    objs = {o["id"]: o for o in truth["world"]["objects"]}
    matched_true = set(matches.values())
    missed = {i: objs[i] for i in sorted(seen) if i not in matched_true and objs[i].get("label")}
    traces = _trace(missed, truth, records, max_range_m, radius_m)
    by_id = {m.id: m for m in smap.objects}
    out_missed = []
    for i, o in missed.items():
        t = traces[i]
        merged = next(
            (
                m
                for m in smap.objects
                if m.label == o["label"]
                and m.id in matches
                and rect_distance(m.world_rect, (o["centre"][0], o["centre"][1])) <= radius_m
            ),
            None,
        )
        confused = dict(t["confused"].most_common())
        if t["in_view"] == 0:
            cause, why = "glimpsed", "never 30 % in view: only glimpsed (the seen rule counts it)"
        elif t["depth_view"] == 0:
            cause = "outside depth"
            why = f"never 30 % in view inside the depth camera's field of view ({t['in_view']} frames in the color image)"
        elif records is None:
            cause, why = "unknown", "the run's detections.jsonl is not there to trace it"
        elif t["detected"] == 0:
            cause = "not detected"
            why = f"no box of its class in its {t['in_view']} frames in view" + (
                "; boxed as " + ", ".join(f"{k} in {v}" for k, v in confused.items()) if confused else ""
            )
        elif t["placed"] == 0:
            reasons = ", ".join(f"{k} ({v})" for k, v in t["skipped"].most_common())
            cause, why = (
                "not placed",
                f"detected in {t['detected']} of {t['in_view']} frames, no box placed: {reasons or 'no depth'}",
            )
        elif merged is not None:
            other = objs.get(matches[merged.id], {})
            cause = "merged"
            why = f"one region with {other.get('label')} #{matches[merged.id]}: map object #{merged.id}"
        elif t["near"] == 0:
            cause, why = "placed elsewhere", f"{t['placed']} boxes placed, none within {radius_m} m of it"
        else:
            cause = "too little evidence"
            why = f"detected in {t['detected']} of {t['in_view']} frames, {t['near']} boxes placed on it, no map object made"
        out_missed.append(
            {
                "id": i,
                "label": o["label"],
                "centre": [round(float(o["centre"][0]), 3), round(float(o["centre"][1]), 3)],
                "cause": cause,
                "why": why,
                "frames_in_view": t["in_view"],
                "frames_in_depth_view": t["depth_view"],
                "frames_detected": t["detected"],
                "confused_as": confused,
                "boxes_placed": t["placed"],
                "boxes_placed_on_it": t["near"],
                "boxes_not_placed": dict(t["skipped"].most_common()),
                "merged_into": merged.id if merged is not None and cause == "merged" else None,
            }
        )
    out_false = []
    for m in smap.objects:
        if m.id in matches or m.id in ignored:
            continue
        out_false.append(_false_object(m, objs, seen, matches, by_id, radius_m))
    return {"missed": out_missed, "false": out_false}


def _false_object(
    m: MapObject,
    objs: dict[int, dict[str, Any]],
    seen: set[int],
    matches: dict[int, int],
    by_id: dict[int, MapObject],
    radius_m: float,
) -> dict[str, Any]:
    near = sorted(
        (d, i) for i, o in objs.items() if (d := rect_distance(m.world_rect, (o["centre"][0], o["centre"][1]))) <= radius_m
    )
    owner = {t: k for k, t in matches.items()}
    cause, why, on = "background", "nothing the truth holds lies under it", None
    for _, i in near:
        o = objs[i]
        if not o.get("label"):
            cause, why, on = "unlabelled", f"on #{i}, an object the truth leaves unlabelled", i
        elif o["label"] != m.label:
            cause, why, on = "confusion", f"on {o['label']} #{i}" + ("" if i in seen else " (not seen well enough to count)"), i
        elif i in owner:
            cause, why, on = "duplicate", f"a second object on {o['label']} #{i}, matched to map object #{owner[i]}", i
        else:
            continue
        break
    s = m.support
    return {
        "id": m.id,
        "label": m.label,
        "centre": [round(m.centre_m[0], 3), round(m.centre_m[1], 3)],
        "cause": cause,
        "why": why,
        "on": on,
        "frames": s.frames if s is not None else None,
        "detections": s.detected if s is not None else None,
        "mean_score": round(s.mean_score, 3) if s is not None and s.detected else None,
    }
