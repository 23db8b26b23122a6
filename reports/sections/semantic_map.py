"""The semantic map: pictures (Fig. 11), objects and their evaluation."""

from __future__ import annotations

from reports.collect import pointer
from reports.document import NA, Cell, FigureRow, Para, Section, num
from reports.sections.context import BuildContext, copy_png, detector_name, safe_name, session_name


def map_section(ctx: BuildContext) -> Section | None:
    runs = [r for r in ctx.inputs.replays if r.semantic_map is not None or r.map_png is not None]
    if not runs:
        return None
    s = Section("map", "Semantic map")
    for r in runs:
        s.blocks.append(Para(f"Run {r.name}: session {session_name(r)}, detector {detector_name(r)}, MGP {r.mgp}."))
        figs = []
        if r.raw_png is not None:
            figs.append(ctx.fig(copy_png(r.raw_png, ctx.fig_dir / f"map_raw_{safe_name(r.name)}.png", f"{r.name}: labelled cells before post-processing (Fig. 11 a/c)")))  # fmt: skip
        if r.map_png is not None:
            figs.append(ctx.fig(copy_png(r.map_png, ctx.fig_dir / f"map_{safe_name(r.name)}.png", f"{r.name}: post-processed semantic map (Fig. 11 b/d)")))  # fmt: skip
        if figs:
            s.blocks.append(FigureRow(figs))
        sm = r.semantic_map
        if sm is not None:
            t = ctx.table(
                f"Objects of {r.name} (semantic_map.json; metres in the map frame)",
                ["id", "label", "centre x m", "centre y m", "x min m", "y min m", "x max m", "y max m", "probability", "cells",
                 "evidence detected", "evidence propagated"],
            )  # fmt: skip
            for k, o in enumerate(sm.get("/objects")):
                b = pointer("objects", k)
                t.add(str(o.get("id", k + 1)), [num(sm, b + "/label"), num(sm, b + "/centre_m/0", ".2f"), num(sm, b + "/centre_m/1", ".2f"),
                                                *[num(sm, b + f"/world_rect_m/{i}", ".2f") for i in range(4)],
                                                num(sm, b + "/probability", ".3f"), num(sm, b + "/cells", "d", optional=True),
                                                num(sm, b + "/evidence_detected", "d", optional=True), num(sm, b + "/evidence_propagated", "d", optional=True)])  # fmt: skip
            if not t.rows:
                s.blocks.append(Para(f"{r.name}: the map holds no objects.", note=True))
            else:
                s.blocks.append(t)
        ev = r.evaluation
        if ev is not None:
            t = ctx.table(
                f"Map evaluation of {r.name} against the truth",
                ["class", "true objects seen", "map objects", "ignored", "matched", "precision", "recall", "F1", "matched, strict",
                 "F1, strict", "footprint IoU"],
                note=f"True objects seen: {ev.data.get('seen', 'by the rule of the evaluation (written before the rules were named)')}. "
                f"Rule: {ev.data.get('rule', 'see evaluation.json')}. Strict rule: "
                f"{ev.data.get('strict', {}).get('rule', 'not in this evaluation.json')}. Footprint IoU: the map rectangle "
                "against the true footprint, over the pairs the first rule matched. Ignored: map objects on a true object "
                "of their class the camera did not see well enough to count (neither a match nor an error). Classes with "
                "neither true nor map objects are left out.",
            )  # fmt: skip
            for c, v in ev.get("/per_class").items():
                if v.get("true_objects") or v.get("map_objects"):
                    b, sb = pointer("per_class", c), pointer("strict", "per_class", c)
                    t.add(c, [num(ev, b + "/true_objects", "d"), num(ev, b + "/map_objects", "d"), num(ev, b + "/ignored", "d", optional=True), num(ev, b + "/matched", "d"),
                              num(ev, b + "/precision", ".3f"), num(ev, b + "/recall", ".3f"), num(ev, b + "/f1", ".3f"),
                              num(ev, sb + "/matched", "d", optional=True), num(ev, sb + "/f1", ".3f", optional=True),
                              num(ev, pointer("footprint_iou_per_class", c), ".3f", optional=True)])  # fmt: skip
            t.add("mean F1 (classes present)", [Cell(NA)] * 6 + [num(ev, "/mean_f1", ".3f"), Cell(NA),
                                                                  num(ev, "/strict/mean_f1", ".3f", optional=True),
                                                                  num(ev, "/mean_footprint_iou", ".3f", optional=True)])  # fmt: skip
            t.add(
                "mean position error m",
                [Cell(NA)] * 6 + [num(ev, "/mean_position_error_m", ".3f", optional=True)] + [Cell(NA)] * 3,
            )
            s.blocks.append(t)
            errors = ev.get("/errors", None) or {}
            if errors.get("missed") or errors.get("false"):
                t = ctx.table(
                    f"What the map of {r.name} gets wrong",
                    ["error", "id", "label", "x m", "y m", "cause", "why"],
                    note="Missed: a true object seen that no map object matches; false: a map object that matches no "
                    "true object. The cause is the first that applies, traced through the run's detections.jsonl "
                    "(semmap eval map lists the same).",
                )
                for kind in ("missed", "false"):
                    for k, _ in enumerate(errors.get(kind) or []):
                        b = pointer("errors", kind, k)
                        t.add(kind, [num(ev, b + "/id", "d"), num(ev, b + "/label"), num(ev, b + "/centre/0", ".2f"),
                                     num(ev, b + "/centre/1", ".2f"), num(ev, b + "/cause"), num(ev, b + "/why")])  # fmt: skip
                s.blocks.append(t)
        else:
            s.blocks.append(Para(f"{r.name}: no evaluation.json (the session had no ground truth).", note=True))
    return s
