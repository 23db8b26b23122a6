"""Motion-guided propagation: frame recall and precision with and without it (Table 4 analogue), its counters, Fig. 10."""

from __future__ import annotations

from pathlib import Path

from reports import figures as figs
from reports.collect import ReplayRun, pointer
from reports.document import Figure, Para, Section, Table, derived, num, text
from reports.sections.context import BuildContext, detector_name, measures_table, safe_name, session_name


def _table4(ctx: BuildContext, runs: list[ReplayRun]) -> Table:
    t = ctx.table(
        "Table 4 analogue: frame-level detection recall and precision without and with MGP, per session",
        ["run", "session", "detector", "detect every", "MGP", "recall, detector alone", "recall with MGP", "Δ recall",
         "precision, detector alone", "precision with MGP", "true objects over the frames"],
        note="Recall = TP/(TP+FN) over the frames, IoU >= 0.5 with a detectable true object of the same class (evaluation.json 'frames'). "
             "'detector alone' counts the fresh detections of each frame, 'with MGP' the boxes after propagation and merging.",
    )  # fmt: skip
    for r in runs:
        ev = r.evaluation
        assert ev is not None
        f = "/frames"
        t.add(r.name, [text(session_name(r)), text(detector_name(r)), num(r.run, "/config/detector/detect_every", "d"), text(r.mgp),
                       num(ev, f + "/without_mgp/recall", ".3f"), num(ev, f + "/with_mgp/recall", ".3f"),
                       derived("sub", [(ev, f + "/with_mgp/recall"), (ev, f + "/without_mgp/recall")], "+.3f"),
                       num(ev, f + "/without_mgp/precision", ".3f"), num(ev, f + "/with_mgp/precision", ".3f"),
                       derived("sum", [(ev, f + "/without_mgp/tp"), (ev, f + "/without_mgp/fn")], "d")])  # fmt: skip
    return t


def _paper_table4(ctx: BuildContext) -> Table:
    p = ctx.paper_src
    t = ctx.table(
        "The paper's Table 4: detection recall without and with MGP on four robot videos",
        ["video", "recall without MGP", "recall with MGP"],
    )
    for v in p.data["table4"]:
        t.add(v, [num(p, pointer("table4", v, "without_mgp"), ".2f"), num(p, pointer("table4", v, "with_mgp"), ".2f")])
    return t


def _locate_session(r: ReplayRun) -> Path | None:
    raw = str(r.run.data.get("session", ""))
    if not raw:
        return None
    p = Path(raw)
    for c in [p] if p.is_absolute() else [p, r.dir / p, r.dir.parent / p, r.dir.parent.parent / p]:
        if c.exists():
            return c
    return None


def _strip(ctx: BuildContext, r: ReplayRun) -> Figure | Para | None:
    import json

    from reports.strip import find_recovery, read_detections, strip_frames
    from toolkit.config import config_from_dict
    from toolkit.provenance import path_checksum
    from toolkit.sim.session import truth_path

    if r.detections is None:
        return None
    session = _locate_session(r)
    if session is None:
        return Para(f"MGP strip of {r.name} not drawn: its session {r.run.data.get('session')} was not found.", note=True)
    want = r.run.data.get("session_checksum")
    if want and path_checksum(session) != want:
        return Para(
            f"MGP strip of {r.name} not drawn: {session} is not the session the run replayed (checksum differs).", note=True
        )
    tp = truth_path(session)
    truth = json.loads(tp.read_text()) if tp.exists() else None
    records = read_detections(r.detections)
    rec = find_recovery(records, truth)
    if rec is None:
        return Para(f"{r.name}: MGP recovered no missed object in this run, so there is no strip to draw.", note=True)
    cfg = config_from_dict(r.run.data.get("config"), str(r.run.path))
    ctx.say(f"reading {len(rec.window)} frames of {session.name} for the MGP strip")
    frames = strip_frames(session, cfg, records, rec)
    if not frames:
        return Para(f"MGP strip of {r.name} not drawn: the frames were not found in {session}.", note=True)
    classes = list(truth["classes"]) if truth else []
    f = figs.mgp_strip(frames, ctx.fig_dir / f"mgp_strip_{safe_name(r.name)}.png", classes)
    what = (f"the {rec.label} (true object {rec.object_id}) the detector missed on {rec.run_length} consecutive frame(s), found with the truth"
            if rec.confirmed else f"a {rec.label} box MGP added on {rec.run_length} frame(s) where the detector gave none (no truth to confirm it)")  # fmt: skip
    f.caption = (
        f"Fig. 10 analogue, {r.name} ({session.name}): frames {frames[0].index}-{frames[-1].index}. Top: the detector's own boxes; "
        f"bottom: after MGP (dashed = propagated). MGP recovers {what}."
    )
    return ctx.fig(f)


def mgp_section(ctx: BuildContext) -> Section | None:
    runs = [r for r in ctx.inputs.replays if r.evaluation is not None and r.evaluation.data.get("frames")]
    benches = ctx.inputs.benches.get("mgp", [])
    mgp_runs = [r for r in ctx.inputs.replays if r.mgp != "off"]
    if not (runs or benches or mgp_runs):
        return None
    s = Section("mgp", "Motion-guided propagation (MGP)")
    on = [r for r in runs if r.mgp != "off"]
    if on:
        s.blocks.append(_table4(ctx, on))
        if len(on) < len(runs):
            s.blocks.append(Para("Runs replayed without MGP are left out of this table (their two columns are the same); the Comparison section sets them beside their MGP runs."))  # fmt: skip
    elif runs:
        s.blocks.append(_table4(ctx, runs))
    if runs:
        s.blocks.append(_paper_table4(ctx))
    stats = [r for r in mgp_runs if isinstance(r.run.data.get("mgp_stats"), dict)]
    if stats:
        t = ctx.table(
            "MGP counters per run (run.json mgp_stats)",
            ["run", "direction", "boxes carried", "boxes dropped (too few corners tracked)", "kept after NMS"],
        )
        for r in stats:
            for d in ("forward", "backward"):
                if isinstance(r.run.data["mgp_stats"].get(d), dict):
                    ms = pointer("mgp_stats", d)
                    t.add(r.name, [text(d), num(r.run, ms + "/propagated", "d"), num(r.run, ms + "/dropped", "d"), num(r.run, ms + "/kept_after_nms", "d", optional=True)])  # fmt: skip
        s.blocks.append(t)
    for b in benches:
        title = f"MGP speed (semmap bench mgp): {b.data.get('frames', '?')}, {b.data.get('size', '?')}"
        s.blocks.append(measures_table(ctx, title, b, "mgp"))
    done: set[str] = set()
    for r in mgp_runs:
        if r.session_key in done or len(done) >= 4:
            continue
        ctx.say(f"looking for an MGP recovery in {r.name}")
        blk = _strip(ctx, r)
        if blk is not None:
            s.blocks.append(blk)
            if isinstance(blk, Figure):
                done.add(r.session_key)
    return s
