"""Depth repair: speed (Table 2 analogue), quality against the baselines, before/after pictures (Fig. 8)."""

from __future__ import annotations

import re

from reports import figures as figs
from reports.collect import Source, pointer
from reports.document import NA, Cell, Figure, Para, Section, Table, derived, num, text
from reports.sections.context import BuildContext
from toolkit.realdata import realdata_root

_METHOD_NAMES = {
    "bilateral_median": "bilateral, range ref median",
    "bilateral_guide": "bilateral, range ref guide",
    "bilateral_none": "bilateral, spatial only",
    "telea_r5": "cv2.inpaint Telea r5",
    "navier_stokes_r5": "cv2.inpaint Navier-Stokes r5",
    "nearest": "nearest valid pixel",
    "normalized_conv": "normalised convolution (OpenCV)",
}


def _repair_speed(ctx: BuildContext, b: Source) -> Table:
    d = b.data
    res = b.get("/results")
    batch_keys = {
        m.group(1) for v in res.values() if isinstance(v, dict) for k in v if (m := re.match(r"batch(\d+)_on_device_fps$", k))
    }
    nb = sorted((k for k in batch_keys if k != "1"), key=int)
    bn = nb[-1] if nb else "N"
    mach = d.get("machine") or {}
    t = ctx.table(
        f"Table 2 analogue: depth repair frames/s per backend and device ({d.get('frame', '?')} frames, window {d.get('window_px', '?')} px; "
        f"{mach.get('platform', 'machine not recorded')}, {mach.get('cpus', '?')} CPUs)",
        ["backend, range reference", "device", "batch 1 frames/s", f"batch {bn} frames/s (on device)", "batch 1 with copies frames/s", "vs Telea (batch 1)"],
        note="vs Telea: frames/s over cv2.inpaint Telea's in the same run (numba: as the benchmark recorded it; torch: batch 1 with copies over Telea).",
    )  # fmt: skip
    telea = "/results/cv2_inpaint_telea_r5/frames_per_s"
    for key, v in res.items():
        base = pointer("results", key)
        if key == "cv2_inpaint_telea_r5":
            t.add(
                "cv2.inpaint Telea r5 (baseline)",
                [text("CPU"), num(b, base + "/frames_per_s", ".2f"), Cell(NA), Cell(NA), text("baseline")],
            )
        elif m := re.match(r"numba_(\w+)_batch1$", key):
            t.add(
                f"numba, {m.group(1)}",
                [
                    text("CPU"),
                    num(b, base + "/frames_per_s", ".1f"),
                    Cell(NA),
                    Cell(NA),
                    num(b, base + "/vs_telea", ".1f", optional=True),
                ],
            )
        elif m := re.match(r"torch_(cpu|cuda)_(\w+)$", key):
            t.add(f"torch, {m.group(2)}", [text(m.group(1).upper()), num(b, base + "/batch1_on_device_fps", ".1f"),
                                           num(b, base + f"/batch{bn}_on_device_fps", ".1f", optional=True),
                                           num(b, base + "/batch1_with_copies_fps", ".1f", optional=True),
                                           derived("div", [(b, base + "/batch1_with_copies_fps"), (b, telea)], ".1f")])  # fmt: skip
        elif key == "reference_python" and isinstance(v, dict):
            t.add("plain-Python reference", [text("CPU"), num(b, base + "/frames_per_s", ".4f"), Cell(NA), Cell(NA), Cell(NA)])
    return t


def _paper_table2(ctx: BuildContext) -> Table:
    p = ctx.paper_src
    t = ctx.table("The paper's Table 2: depth repair frames/s (11-pixel window)", ["platform", "frames/s"])
    for k in p.data["table2"]:
        t.add(k, [num(p, pointer("table2", k), "g")])
    return t


def _repair_quality(ctx: BuildContext, e: Source) -> list[Table]:
    out = []
    configured = f"bilateral_{(e.data.get('config') or {}).get('range_ref', 'median')}"
    for src, d in e.get("/sources").items():
        base = pointer("sources", src)
        t = ctx.table(
            f"Repair quality, {src}: {len(d.get('samples', []))} frames, {d.get('scored_pixels', '?')} scored pixels, "
            f"{d.get('common_pixels', '?')} filled by every method",
            [
                "method",
                "RMSE m (common)",
                "MAE m (common)",
                "REL (common)",
                "δ<1.05 (common)",
                "δ<1.25 (common)",
                "own fill",
                "RMSE m (own)",
            ],
            note="common: the pixels every method filled; own: every scored pixel the method filled. Best of each column in bold.",
        )
        for m in d["methods"]:
            mb = base + pointer("methods", m)
            name = _METHOD_NAMES.get(m, m) + (" (configured)" if m == configured else "")
            t.add(name, [num(e, mb + "/common/rmse_m", ".3f"), num(e, mb + "/common/mae_m", ".3f"), num(e, mb + "/common/rel", ".3f"),
                         num(e, mb + "/common/delta_1.05", ".3f", optional=True), num(e, mb + "/common/delta_1.25", ".3f"),
                         num(e, mb + "/own/filled", ".3f"), num(e, mb + "/own/rmse_m", ".3f")])  # fmt: skip
        for col, low in ((0, True), (1, True), (2, True), (3, False), (4, False)):
            t.mark_best(col, lowest=low)
        out.append(t)
    return out


def _repair_figure(ctx: BuildContext, e: Source) -> Figure | Para:
    from reports.recompute import repaired_examples

    got = repaired_examples(e.data, realdata_root(ctx.realdata))
    if isinstance(got, str):
        return Para(f"Before/after depth pictures (Fig. 8) not drawn: {got}.", note=True)
    cfg, rows = got
    f = figs.repair_before_after(rows, ctx.fig_dir / "repair_before_after.png")
    f.caption = (
        f"Fig. 8 analogue: real depth frames from $SEMMAP_REALDATA as recorded (top, invalid pixels black) and after the "
        f"bilateral repair (bottom), range reference {cfg.range_ref}, window {cfg.window_px} px, the configuration recorded in "
        f"{e.path.name}; repaired when this report was built."
    )
    return ctx.fig(f)


def repair_section(ctx: BuildContext) -> Section | None:
    benches, evals = ctx.inputs.benches.get("repair", []), ctx.inputs.eval_repair
    if not (benches or evals):
        return None
    s = Section("repair", "Depth repair")
    for b in benches:
        s.blocks.append(_repair_speed(ctx, b))
    if benches:
        s.blocks.append(_paper_table2(ctx))
        if not any(b.data.get("cuda") for b in benches):
            s.blocks.append(Para("No CUDA device was available to these benchmarks, so the GPU columns of the paper's Table 2 have no counterpart here.", note=True))  # fmt: skip
    for e in evals:
        s.blocks.extend(_repair_quality(ctx, e))
    if evals:
        ctx.say("drawing the before/after depth pictures")
        s.blocks.append(_repair_figure(ctx, evals[0]))
    return s
