"""Runs side by side: configuration differences and results."""

from __future__ import annotations

from typing import Any

from reports import figures as figs
from reports.collect import ReplayRun, Source, pointer
from reports.document import NA, Cell, Para, Section, Table, derived, num, text
from reports.sections.context import BuildContext, detector_name, session_name


def _flatten(d: Any, prefix: str = "") -> dict[str, Any]:
    out: dict[str, Any] = {}
    if isinstance(d, dict):
        for k, v in d.items():
            out.update(_flatten(v, prefix + pointer(k)))
    else:
        out[prefix] = d
    return out


def _compare(ctx: BuildContext, runs: list[ReplayRun], title: str) -> list[Table | Para]:
    base = runs[0]
    cols = ["measure", *[r.name for r in runs], *[f"Δ {r.name} − {base.name}" for r in runs[1:]]]
    t = ctx.table(title, cols, note=f"Δ: difference from the first run, {base.name}.")
    measures: list[tuple[str, str, str, str]] = [
        ("objects in the map", "run", "/objects", "d"),
        ("mean F1 of the map", "ev", "/mean_f1", ".3f"),
        ("mean F1 of the map, strict rule", "ev", "/strict/mean_f1", ".3f"),
        ("mean footprint IoU", "ev", "/mean_footprint_iou", ".3f"),
        ("mean position error m", "ev", "/mean_position_error_m", ".3f"),
        ("frame recall of the fused boxes", "ev", "/frames/with_mgp/recall", ".3f"),
        ("frame precision of the fused boxes", "ev", "/frames/with_mgp/precision", ".3f"),
        ("frame recall, detector alone", "ev", "/frames/without_mgp/recall", ".3f"),
        ("frames used", "run", "/frames_used", "d"),
        ("× real time", "run", "/x_real_time", ".3f"),
        ("peak RSS MB", "run", "/peak_rss_mb", ".0f"),
    ]

    def src(r: ReplayRun, which: str) -> Source | None:
        return r.run if which == "run" else r.evaluation

    for label, which, ptr, fmt in measures:
        vals = [src(r, which) for r in runs]
        if all(v is None or v.get(ptr, None) is None for v in vals):
            continue
        dfmt = "+" + fmt if fmt != "d" else "+d"
        cells = [num(v, ptr, fmt, optional=True) for v in vals]
        b0 = vals[0]
        deltas = [derived("sub", [(v, ptr), (b0, ptr)], dfmt) if v is not None and b0 is not None else Cell(NA) for v in vals[1:]]
        t.add(label, cells + deltas)
    stages = list(figs.STAGES)
    cells = [
        derived(
            "sum", [(r.run, f"/timings_ms_per_frame/{st}") for st in stages if st in r.run.data["timings_ms_per_frame"]], ".2f"
        )
        for r in runs
    ]
    t.add("ms per frame, all stages", cells + [Cell(NA)] * (len(runs) - 1))
    fps = [derived("div", [(r.run, "/frames_used"), (r.run, "/seconds")], ".2f") for r in runs]
    t.add("frames/s", fps + [Cell(NA)] * (len(runs) - 1))
    out: list[Table | Para] = [t]
    flat = [_flatten(r.run.data.get("config") or {}, "/config") for r in runs]
    keys = sorted(set().union(*flat))
    diff = [k for k in keys if len({repr(f.get(k)) for f in flat}) > 1]
    t2 = ctx.table("What differs between these runs", ["setting", *[r.name for r in runs]])
    t2.add("MGP (replay option)", [text(r.mgp) for r in runs])
    t2.add("detector", [text(detector_name(r)) for r in runs])
    for k in diff:
        t2.add(k.removeprefix("/config/").replace("/", "."), [num(r.run, k, optional=True) for r in runs])
    if len({r.session_key for r in runs}) > 1:
        t2.add("session", [num(r.run, "/session") for r in runs])
    out.append(t2)
    if not diff:
        out.append(Para("Their configs are identical (the same config hash); only the options above differ." if len({r.mgp for r in runs}) > 1
                        else "Their configs are identical (the same config hash)."))  # fmt: skip
    return out


def comparison_section(ctx: BuildContext) -> Section | None:
    runs = ctx.inputs.replays
    if len(runs) < 2:
        return None
    s = Section("comparison", "Comparison of runs")
    groups: dict[str, list[ReplayRun]] = {}
    for r in runs:
        groups.setdefault(r.session_key, []).append(r)
    multi = [g for g in groups.values() if len(g) > 1]
    if multi:
        for g in multi:
            s.blocks.extend(_compare(ctx, g, f"Runs of the same session {session_name(g[0])} side by side"))
    if len(groups) > 1:
        s.blocks.extend(_compare(ctx, runs, "All runs side by side (different sessions: compare with care)"))
    return s
