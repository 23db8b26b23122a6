"""Detection: speed and size (Table 3 analogue), per-class AP, PR curves, training curves."""

from __future__ import annotations

import re
from pathlib import Path
from typing import Any

from reports import figures as figs
from reports.collect import Source, TrainRun, pointer
from reports.document import NA, Cell, Figure, Para, Section, Table, derived, num, text
from reports.sections.context import BuildContext, copy_png, safe_name

_RUNTIMES = {
    "semmap_torch": "semmap torch",
    "semmap_onnxruntime": "semmap ONNX Runtime",
    "torchvision_ssd": "torchvision SSD module",
}
_NETS = {"light_l": "Light_L", "vgg16": "VGG16"}


def _same_file(a: Any, b: Any) -> bool:
    if not a or not b or a == "random" or b == "random":
        return False
    try:
        return Path(str(a)).resolve() == Path(str(b)).resolve()
    except OSError:
        return a == b


def _detect_speed(ctx: BuildContext, b: Source) -> Table:
    models = b.get("/models")
    ev = next((e for e in ctx.inputs.eval_detect if _same_file(e.data.get("weights"), b.data.get("weights"))), None)
    batches = sorted(
        {int(m.group(3)) for v in models.values() for k in v if (m := re.match(r"^(\w+?)_(cpu|cuda)_batch(\d+)_fps$", k))} - {1}
    )
    bn = batches[-1] if batches else None
    mach = b.data.get("machine") or {}
    weights = b.data.get("weights")
    t = ctx.table(
        f"Table 3 analogue: detector base nets, whole-model frames/s ({b.data.get('input', 'input not recorded')}; "
        f"{mach.get('platform', 'machine not recorded')}, {mach.get('cpus', '?')} CPUs; weights {weights})",
        ["base net · runtime · device", "parameters", "GFLOPs", "batch 1 frames/s", f"batch {bn or 'N'} frames/s", "× VGG16 (batch 1)",
         "VOC mAP@0.5", "COCO mAP@[.5:.95]"],
        note=("mAP: " + (f"{ev.path.name} (same weights)" if ev else "no evaluation of these weights among the inputs")
              + ". VGG16 is the torchvision SSD300 baseline with untrained weights: its speed only."),
    )  # fmt: skip
    for net, m in models.items():
        groups: dict[tuple[str, str], dict[int, str]] = {}
        for k in m:
            if mm := re.match(r"^(\w+?)_(cpu|cuda)_batch(\d+)_fps$", k):
                groups.setdefault((mm.group(1), mm.group(2)), {})[int(mm.group(3))] = k
        for (rt, dev), keys in groups.items():
            base = pointer("models", net)
            vgg_key = f"torchvision_ssd_{dev}_batch1_fps"
            ratio: Cell = Cell(NA)
            if net != "vgg16" and 1 in keys and "vgg16" in models and vgg_key in models["vgg16"]:
                ratio = derived("div", [(b, base + "/" + keys[1]), (b, pointer("models", "vgg16", vgg_key))], ".1f")
            use_map = (
                ev is not None and net == "light_l" and rt == "semmap_" + str(ev.data.get("runtime", "torch")) and dev == "cpu"
            )
            t.add(
                f"{_NETS.get(net, net)} · {_RUNTIMES.get(rt, rt)} · {dev.upper()}",
                [num(b, base + "/params_total", ",d"), num(b, base + "/gflops", ".2f"),
                 num(b, base + "/" + keys[1], ".2f") if 1 in keys else Cell(NA),
                 num(b, base + "/" + keys[bn], ".2f") if bn in keys else Cell(NA), ratio,
                 num(ev, "/voc_map", ".3f") if use_map else Cell(NA), num(ev, "/coco_map", ".3f") if use_map else Cell(NA)],
            )  # fmt: skip
    return t


def _paper_table3(ctx: BuildContext) -> Table:
    p = ctx.paper_src
    t = ctx.table("The paper's Table 3: frames/s and mAP per base net and platform", ["platform · base net", "frames/s", "mAP"])
    for plat, nets in p.data["table3"].items():
        for net in nets:
            t.add(
                f"{plat} · {net}",
                [num(p, pointer("table3", plat, net, "fps"), "g"), num(p, pointer("table3", plat, net, "map"), ".3f")],
            )
    return t


def _per_class_ap(ctx: BuildContext, e: Source) -> list[Table | Figure | Para]:
    d = e.data
    t = ctx.table(
        f"Per-class average precision: {d.get('weights', '?')} on {d.get('data', '?')} [{d.get('split', '?')}, {d.get('images', '?')} images, "
        f"{d.get('runtime', '?')}]",
        ["class", "positives", "AP@0.5 (all points)", "AP@0.5 (VOC07 11-point)"],
    )
    for c in e.get("/per_class"):
        base = pointer("per_class", c)
        t.add(c, [num(e, base + "/positives", "d"), num(e, base + "/ap", ".3f"), num(e, base + "/ap_07", ".3f")])
    t.add("mean over classes with positives", [Cell(NA), num(e, "/voc_map", ".3f"), num(e, "/voc07_map", ".3f")])
    t2 = ctx.table("COCO-style mAP of the same evaluation", ["metric", "value"])
    t2.add("mAP@[.5:.95]", [num(e, "/coco_map", ".3f")])
    t2.add("AP50", [num(e, "/coco_ap50", ".3f", optional=True)])
    t2.add("AP75", [num(e, "/coco_ap75", ".3f", optional=True)])
    out: list[Table | Figure | Para] = [t, t2]
    curves = d.get("pr_curves")
    if isinstance(curves, dict) and curves:
        f = figs.pr_curves(
            curves,
            ctx.fig_dir / f"pr_{safe_name(e.path.stem)}.png",
            f"{Path(str(d.get('weights', '?'))).name} on {d.get('split', '?')}",
        )
        out.append(ctx.fig(f))
    else:
        out.append(
            Para(f"{e.path.name} holds no precision-recall curves ('pr_curves'); 'semmap report paper' writes them.", note=True)
        )
    return out


def _train_blocks(ctx: BuildContext, r: TrainRun) -> list[Table | Figure | Para]:
    rows = r.metrics.data
    out: list[Table | Figure | Para] = []
    if r.checkpoint is not None:
        c = r.checkpoint
        t = ctx.table(f"Checkpoint of training run {r.name} ({c.path.name})", ["field", "value"])
        t.add("base net", [num(c, "/base_net")])
        t.add("classes", [text(", ".join(map(str, c.data.get("classes", []))))])
        t.add("input size px", [num(c, "/input_size", "d", optional=True)])
        t.add("epoch of this checkpoint", [num(c, "/epoch", "d", optional=True)])
        t.add("command", [num(c, "/command", optional=True)])
        t.add("dataset", [num(c, "/dataset/path", optional=True)])
        out.append(t)
    keep = list(range(len(rows)))
    if len(rows) > 12:
        best = max(range(len(rows)), key=lambda i: rows[i].get("val_voc_map", 0))
        keep = sorted({round(i * (len(rows) - 1) / 9) for i in range(10)} | {best, len(rows) - 1})
    cols = [("iterations", "d"), ("lr", ".3g"), ("loss", ".4f"), ("loss_cls", ".4f"), ("loss_box", ".4f"),
            ("val_voc_map", ".4f"), ("val_coco_map", ".4f"), ("seconds", ".1f")]  # fmt: skip
    cols = [(k, f) for k, f in cols if k in rows[0]]
    t = ctx.table(
        f"Training run {r.name}: metrics.csv" + (f" ({len(keep)} of {len(rows)} epochs)" if len(keep) < len(rows) else ""),
        ["epoch", *[k for k, _ in cols]],
        note="Best validation VOC mAP in bold.",
    )
    for i in keep:
        t.add(str(rows[i].get("epoch", i + 1)), [num(r.metrics, pointer(i, k), f) for k, f in cols])
    if "val_voc_map" in rows[0]:
        t.mark_best([k for k, _ in cols].index("val_voc_map"))
    out.append(t)
    out.append(ctx.fig(figs.training_curves(rows, ctx.fig_dir / f"training_{safe_name(r.name)}.png", f"training run {r.name}")))
    return out


def detection_section(ctx: BuildContext) -> Section | None:
    benches, evals, trains = ctx.inputs.benches.get("detect", []), ctx.inputs.eval_detect, ctx.inputs.trains
    if not (benches or evals or trains):
        return None
    s = Section("detection", "Detection")
    for b in benches:
        s.blocks.append(_detect_speed(ctx, b))
        if b.data.get("weights") == "random":
            s.blocks.append(
                Para("These speeds were measured with randomly initialised weights (no trained checkpoint was given).", note=True)
            )
    if benches:
        s.blocks.append(_paper_table3(ctx))
    for e in evals:
        s.blocks.extend(_per_class_ap(ctx, e))
    for r in trains:
        s.blocks.extend(_train_blocks(ctx, r))
        if "pr_val" in r.plots and not any(isinstance(e.data.get("pr_curves"), dict) for e in evals):
            s.blocks.append(ctx.fig(copy_png(r.plots["pr_val"], ctx.fig_dir / f"pr_val_{safe_name(r.name)}.png",
                                              f"Validation precision-recall curves of the best checkpoint of {r.name}, as semmap train drew them.")))  # fmt: skip
    return s
