"""Timing: frames/s, x real time, ms per stage, peak memory, speed goals."""

from __future__ import annotations

from pathlib import Path

from reports import figures as figs
from reports.collect import pointer
from reports.document import Section, derived, num
from reports.sections.context import BuildContext, measures_table


def timing_section(ctx: BuildContext) -> Section | None:
    runs = ctx.inputs.replays
    others = {k: ctx.inputs.benches.get(k, []) for k in ("replay", "replay_scaling", "fusion", "read", "simulate")}
    every = [b for bs in ctx.inputs.benches.values() for b in bs]
    if not (runs or every):
        return None
    s = Section("timing", "Timing")
    if runs:
        stages = list(figs.STAGES)
        t = ctx.table(
            "Replay speed per run (run.json): frames, wall time, × real time, milliseconds per frame and stage, peak memory",
            ["run", "frames used", "seconds", "frames/s", "session seconds", "× real time", *[f"{st} ms" for st in stages], "all stages ms", "peak RSS MB"],
            note="× real time: the session's duration over the replay's wall time (above 1 = faster than the robot recorded it). "
            "Peak RSS: the replaying process's peak so far when the run ended (runs replayed in one process share it).",
        )  # fmt: skip
        for r in runs:
            ms = r.run.data["timings_ms_per_frame"]
            t.add(r.name, [num(r.run, "/frames_used", "d"), num(r.run, "/seconds", ".1f"),
                           derived("div", [(r.run, "/frames_used"), (r.run, "/seconds")], ".2f"),
                           num(r.run, "/session_seconds", ".2f", optional=True), num(r.run, "/x_real_time", ".3f", optional=True),
                           *[num(r.run, f"/timings_ms_per_frame/{st}", ".2f", optional=True) for st in stages],
                           derived("sum", [(r.run, f"/timings_ms_per_frame/{st}") for st in stages if st in ms], ".2f"),
                           num(r.run, "/peak_rss_mb", ".0f", optional=True)])  # fmt: skip
        s.blocks.append(t)
        s.blocks.append(ctx.fig(figs.stage_bars([r.name for r in runs], [r.run.data["timings_ms_per_frame"] for r in runs], ctx.fig_dir / "timing_stages.png")))  # fmt: skip
    for b in others["replay"]:
        t = ctx.table(
            f"semmap bench replay: {Path(str(b.data.get('session', '?'))).name}, detector {b.data.get('detector', '?')}",
            [
                "case",
                "frames",
                "frames/s",
                "× real time",
                "× sequential",
                "detect ms",
                "mgp ms",
                "peak RSS MB",
                "objects",
                "frame recall",
            ],
        )
        for k, c in enumerate(b.get("/cases")):
            base = pointer("cases", k)
            workers = f", workers {c['workers']}" if c.get("workers") is not None else ""
            t.add(f"detect every {c.get('detect_every')}, MGP {c.get('mgp')}{workers}",
                  [num(b, base + "/frames", "d"), num(b, base + "/frames_per_s", ".2f"), num(b, base + "/x_real_time", ".3f", optional=True),
                   num(b, base + "/x_sequential", ".2f", optional=True),
                   num(b, base + "/ms_per_frame/detect", ".2f", optional=True), num(b, base + "/ms_per_frame/mgp", ".2f", optional=True),
                   num(b, base + "/peak_rss_mb", ".0f", optional=True), num(b, base + "/objects", "d", optional=True),
                   num(b, base + "/frame_recall", ".3f", optional=True)])  # fmt: skip
        s.blocks.append(t)
    for b in others["replay_scaling"]:
        t = ctx.table(
            f"semmap bench replay --scaling: {b.data.get('frames', '?')} simulated frames per case, detector {b.data.get('detector', '?')}",
            ["color", "grid canvas, cells a side", "map width, cells", "map height, cells", "ms per frame", "× real time", "read ms", "repair ms", "detect ms", "localise ms", "peak RSS MB"],
            note="The map is built on the grid's known cells (mapping.grid_margin_m), so its layers stay the size of the explored part "
            "however large the canvas a SLAM node publishes. Peak RSS: the process's so far (the cases run in one process).",
        )  # fmt: skip
        for k, c in enumerate(b.get("/cases")):
            base = pointer("cases", k)
            w, h = c.get("color_size", ["?", "?"])
            t.add(f"{w}x{h}", [num(b, base + "/grid_cells", "d"), num(b, base + "/map_cells/0", "d"), num(b, base + "/map_cells/1", "d"),
                               num(b, base + "/ms_per_frame", ".1f"),
                               num(b, base + "/x_real_time", ".3f"),
                               *[num(b, base + f"/stage_ms_per_frame/{st}", ".1f") for st in ("read", "repair", "detect", "localise")],
                               num(b, base + "/peak_rss_mb", ".0f")])  # fmt: skip
        s.blocks.append(t)
    for b in others["fusion"]:
        title = f"Bayes fusion speed (semmap bench fusion): {b.data.get('grid', '?')}, {b.data.get('classes', '?')} classes"
        s.blocks.append(measures_table(ctx, title, b, "fusion"))
    for b in others["read"]:
        title = f"Session reading speed (semmap bench read): {Path(str(b.data.get('session', '?'))).name}"
        s.blocks.append(measures_table(ctx, title, b, "read"))
    for b in others["simulate"]:
        t = ctx.table(f"Simulator speed (semmap bench simulate): {b.data.get('frames', '?')} frames, {b.data.get('color', '?')}",
                      ["format", "seconds", "frames/s", "vs ray casting alone", "bytes"])  # fmt: skip
        for fmt in b.get("/formats"):
            base = pointer("formats", fmt)
            t.add(fmt, [num(b, base + "/seconds", ".1f"), num(b, base + "/frames_per_s", ".2f"), num(b, base + "/ratio_to_cast_only", ".3f", optional=True),
                        num(b, base + "/bytes", ",d", optional=True)])  # fmt: skip
        s.blocks.append(t)
    with_goals = [b for b in every if b.data.get("goals")]
    if with_goals:
        t = ctx.table(
            "Speed goals of every benchmark (its JSON envelope's goals): measured value, target, met",
            ["goal", "benchmark", "value", "target", "unit", "met"],
        )
        for b in with_goals:
            for g in b.get("/goals"):
                base = pointer("goals", g)
                t.add(g, [num(b, "/benchmark"), num(b, base + "/value", ".3g", optional=True), num(b, base + "/target", "g"),
                                    num(b, base + "/unit"), num(b, base + "/met", optional=True)])  # fmt: skip
        s.blocks.append(t)
    return s
