"""The report's sections, each built from the inputs it needs and left out when they are absent.

Depth repair (Table 2, quality, Fig. 8), detection (Table 3, per-class AP, PR curves, training
curves), MGP (Table 4, Fig. 10), semantic map (Fig. 11, objects, evaluation), timing, environment
and the comparison of runs. Tables are built only from :class:`~reports.document.Cell` values that
point into the sources; figures are written under ``figures/``.
"""

from __future__ import annotations

import re
import shutil
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from reports import figures as figs
from reports.collect import Inputs, ReplayRun, Source, TrainRun, pointer
from reports.document import NA, Cell, Figure, FigureRow, Para, Section, Table, derived, num, text
from toolkit.files import atomic_output
from toolkit.realdata import realdata_root

__all__ = ["BuildContext", "build_sections"]


@dataclass
class BuildContext:
    """What the section builders share: the inputs, the figures folder and the notes they collect."""

    inputs: Inputs
    fig_dir: Path
    paper_src: Source
    env_src: Source
    realdata: Path | None = None
    progress: Callable[[str], None] | None = None
    figures: list[Figure] = field(default_factory=list)
    warnings: list[str] = field(default_factory=list)
    _tables: int = 0

    def table(self, caption: str, columns: list[str], note: str = "") -> Table:
        self._tables += 1
        return Table(f"t{self._tables}", caption, columns, note=note)

    def fig(self, f: Figure) -> Figure:
        self.figures.append(f)
        return f

    def say(self, msg: str) -> None:
        if self.progress is not None:
            self.progress(msg)


def _safe(name: str) -> str:
    return re.sub(r"[^A-Za-z0-9_.-]+", "_", name).strip("_") or "x"


def _copy_png(src: Path, dst: Path, caption: str) -> Figure:
    with atomic_output(dst) as tmp:
        shutil.copyfile(src, tmp)
    w, h = figs.png_size(dst)
    return Figure(dst, caption, w, h)


# ================================================================================================ setup
def setup_section(ctx: BuildContext) -> Section | None:
    p = ctx.inputs.paper
    if p is None:
        return None
    s = Section("setup", "Reproduction setup (semmap report paper)")
    det = p.get("/detector")
    mode = "quick (CI-sized)" if p.get("/quick") else "full"
    s.blocks.append(
        Para(
            f"This report was produced by 'semmap report paper' in {mode} mode: it simulated the sessions and the "
            "labelled dataset below, ran the repair and detector benchmarks and evaluations, replayed every session with "
            "and without MGP, and built this report from what those steps wrote."
        )
    )
    if det.get("note"):
        s.blocks.append(Para(str(det["note"]), note=True))
    if p.get("/quick"):
        s.blocks.append(
            Para(
                "Quick mode times each benchmark case for a fraction of a second and replays 2-second sessions: its speeds are "
                "rough and its recall figures rest on few frames. Run without --quick for the full-size figures.",
                note=True,
            )
        )
    t = ctx.table("Detector used by the replays", ["item", "value"])
    t.add("kind", [num(p, "/detector/kind")])
    t.add("weights", [num(p, "/detector/weights", optional=True)])
    t.add("weights checksum", [num(p, "/detector/weights_checksum", optional=True)])
    t.add("detect every N frames", [num(p, "/detect_every", "d")])
    s.blocks.append(t)
    t = ctx.table("Simulated sessions", ["session", "world", "seed", "frames", "color width px", "color height px", "format"])
    for k, ses in enumerate(p.get("/sessions")):
        base = pointer("sessions", k)
        t.add(ses["name"], [num(p, base + "/world"), num(p, base + "/seed", "d"), num(p, base + "/frames", "d"),
                            num(p, base + "/color_size/0", "d"), num(p, base + "/color_size/1", "d"), num(p, base + "/format")])  # fmt: skip
    s.blocks.append(t)
    if p.get("/dataset", None):
        t = ctx.table(
            "Simulated labelled dataset (detector evaluation)",
            ["dataset", "images", "width px", "height px", "per world", "seed"],
        )
        t.add("dataset", [num(p, "/dataset/images", "d"), num(p, "/dataset/size/0", "d"), num(p, "/dataset/size/1", "d"),
                          num(p, "/dataset/per_world", "d"), num(p, "/dataset/seed", "d")])  # fmt: skip
        s.blocks.append(t)
    t = ctx.table("Steps of the reproduction", ["step", "seconds", "reused from an earlier run"])
    for k, _ in enumerate(p.get("/steps")):
        t.add(
            str(p.get(pointer("steps", k, "name"))),
            [num(p, pointer("steps", k, "seconds"), ".1f"), num(p, pointer("steps", k, "reused"))],
        )
    t.add("total", [num(p, "/seconds", ".1f"), text("")])
    s.blocks.append(t)
    return s


# ================================================================================================ repair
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
    import dataclasses

    from toolkit.config import RepairConfig
    from toolkit.repair import repair_depth
    from toolkit.repair_eval import masked_real_samples

    root = realdata_root(ctx.realdata)
    names = (e.data.get("sources", {}).get("masked_real") or {}).get("samples") or []
    if root is None or not names:
        why = "no real frames in this evaluation" if not names else "$SEMMAP_REALDATA is not set or absent"
        return Para(f"Before/after depth pictures (Fig. 8) not drawn: {why}.", note=True)
    known = {f.name for f in dataclasses.fields(RepairConfig)}
    cfg = RepairConfig(**{k: v for k, v in (e.data.get("config") or {}).items() if k in known})
    samples = [s for s in masked_real_samples(root) if s[0] in names]
    if not samples:
        return Para(
            f"Before/after depth pictures (Fig. 8) not drawn: the frames of the evaluation are not under {root}.", note=True
        )
    pick = sorted({round(i * (len(samples) - 1) / 3) for i in range(4)}) if len(samples) > 4 else list(range(len(samples)))
    rows = []
    for i in pick:
        name, _, raw, _, guide = samples[i]
        g = guide if cfg.range_ref == "guide" and guide is not None else None
        c = cfg if cfg.range_ref != "guide" or g is not None else dataclasses.replace(cfg, range_ref="median")
        rows.append((name, raw, repair_depth(raw, c, g).depth))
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


# ================================================================================================ detection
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
            ctx.fig_dir / f"pr_{_safe(e.path.stem)}.png",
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
    out.append(ctx.fig(figs.training_curves(rows, ctx.fig_dir / f"training_{_safe(r.name)}.png", f"training run {r.name}")))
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
            s.blocks.append(ctx.fig(_copy_png(r.plots["pr_val"], ctx.fig_dir / f"pr_val_{_safe(r.name)}.png",
                                              f"Validation precision-recall curves of the best checkpoint of {r.name}, as semmap train drew them.")))  # fmt: skip
    return s


# ================================================================================================ MGP
def _session_name(r: ReplayRun) -> str:
    return Path(str(r.run.data.get("session", "?"))).name


def _detector_name(r: ReplayRun) -> str:
    if r.detector == "truth":
        return "ground-truth oracle"
    dev = r.run.data.get("device") or {}
    return f"Light_L ({dev.get('runtime', '?')}, {dev.get('detector', '?')})"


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
        t.add(r.name, [text(_session_name(r)), text(_detector_name(r)), num(r.run, "/config/detector/detect_every", "d"), text(r.mgp),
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
    f = figs.mgp_strip(frames, ctx.fig_dir / f"mgp_strip_{_safe(r.name)}.png", classes)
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
        t = ctx.table(f"MGP speed (semmap bench mgp): {b.data.get('frames', '?')}, {b.data.get('size', '?')}", ["case", "value"])
        t.add("boxes per frame", [num(b, "/boxes", "d")])
        t.add("ms per frame, semmap Propagator", [num(b, "/propagator_ms_per_frame", ".3f")])
        t.add("ms per frame, literal per-box algorithm", [num(b, "/literal_per_box_ms_per_frame", ".3f")])
        t.add("speed-up over the literal algorithm", [num(b, "/speedup_vs_literal", ".1f", optional=True)])
        t.add("goal ms per frame", [num(b, "/goal_ms", ".1f", optional=True)])
        s.blocks.append(t)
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


# ================================================================================================ map
def map_section(ctx: BuildContext) -> Section | None:
    runs = [r for r in ctx.inputs.replays if r.semantic_map is not None or r.map_png is not None]
    if not runs:
        return None
    s = Section("map", "Semantic map")
    for r in runs:
        s.blocks.append(Para(f"Run {r.name}: session {_session_name(r)}, detector {_detector_name(r)}, MGP {r.mgp}."))
        figs = []
        if r.raw_png is not None:
            figs.append(ctx.fig(_copy_png(r.raw_png, ctx.fig_dir / f"map_raw_{_safe(r.name)}.png", f"{r.name}: labelled cells before post-processing (Fig. 11 a/c)")))  # fmt: skip
        if r.map_png is not None:
            figs.append(ctx.fig(_copy_png(r.map_png, ctx.fig_dir / f"map_{_safe(r.name)}.png", f"{r.name}: post-processed semantic map (Fig. 11 b/d)")))  # fmt: skip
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
                ["class", "true objects seen", "map objects", "matched", "precision", "recall", "F1", "matched, strict",
                 "F1, strict", "footprint IoU"],
                note=f"Rule: {ev.data.get('rule', 'see evaluation.json')}. Strict rule: "
                f"{ev.data.get('strict', {}).get('rule', 'not in this evaluation.json')}. Footprint IoU: the map rectangle "
                "against the true footprint, over the pairs the first rule matched. Classes with neither true nor map "
                "objects are left out.",
            )  # fmt: skip
            for c, v in ev.get("/per_class").items():
                if v.get("true_objects") or v.get("map_objects"):
                    b, sb = pointer("per_class", c), pointer("strict", "per_class", c)
                    t.add(c, [num(ev, b + "/true_objects", "d"), num(ev, b + "/map_objects", "d"), num(ev, b + "/matched", "d"),
                              num(ev, b + "/precision", ".3f"), num(ev, b + "/recall", ".3f"), num(ev, b + "/f1", ".3f"),
                              num(ev, sb + "/matched", "d", optional=True), num(ev, sb + "/f1", ".3f", optional=True),
                              num(ev, pointer("footprint_iou_per_class", c), ".3f", optional=True)])  # fmt: skip
            t.add("mean F1 (classes present)", [Cell(NA)] * 5 + [num(ev, "/mean_f1", ".3f"), Cell(NA),
                                                                  num(ev, "/strict/mean_f1", ".3f", optional=True),
                                                                  num(ev, "/mean_footprint_iou", ".3f", optional=True)])  # fmt: skip
            t.add(
                "mean position error m",
                [Cell(NA)] * 5 + [num(ev, "/mean_position_error_m", ".3f", optional=True)] + [Cell(NA)] * 3,
            )
            s.blocks.append(t)
        else:
            s.blocks.append(Para(f"{r.name}: no evaluation.json (the session had no ground truth).", note=True))
    return s


# ================================================================================================ timing
def timing_section(ctx: BuildContext) -> Section | None:
    runs = ctx.inputs.replays
    others = {k: ctx.inputs.benches.get(k, []) for k in ("replay", "fusion", "read", "simulate")}
    if not (runs or any(others.values())):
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
            ["case", "frames", "frames/s", "× real time", "detect ms", "mgp ms", "peak RSS MB", "objects", "frame recall"],
        )
        for k, c in enumerate(b.get("/cases")):
            base = pointer("cases", k)
            t.add(f"detect every {c.get('detect_every')}, MGP {c.get('mgp')}",
                  [num(b, base + "/frames", "d"), num(b, base + "/frames_per_s", ".2f"), num(b, base + "/x_real_time", ".3f", optional=True),
                   num(b, base + "/ms_per_frame/detect", ".2f", optional=True), num(b, base + "/ms_per_frame/mgp", ".2f", optional=True),
                   num(b, base + "/peak_rss_mb", ".0f", optional=True), num(b, base + "/objects", "d", optional=True),
                   num(b, base + "/frame_recall", ".3f", optional=True)])  # fmt: skip
        s.blocks.append(t)
        goals = b.data.get("goals") or {}
        if goals:
            t = ctx.table("Replay speed goals (semmap bench replay)", ["goal", "× real time", "goal × real time", "met"])
            for g in goals:
                base = pointer("goals", g)
                t.add(
                    g, [num(b, base + "/value", ".3f", optional=True), num(b, base + "/target", ".1f"), num(b, base + "/met")]
                )
            s.blocks.append(t)
    for b in others["fusion"]:
        t = ctx.table(
            f"Bayes fusion speed (semmap bench fusion): {b.data.get('grid', '?')}, {b.data.get('classes', '?')} classes",
            ["measure", "value"],
        )
        t.add("frame updates/s with the visibility cast", [num(b, "/updates_per_s_with_visibility", ".1f")])
        t.add("frame updates/s, update alone", [num(b, "/updates_per_s", ".1f")])
        t.add("visibility cast ms", [num(b, "/visibility_ms", ".3f")])
        t.add("update ms", [num(b, "/update_ms", ".3f")])
        t.add("visible cells per frame", [num(b, "/visible_cells_per_frame", ".1f", optional=True)])
        t.add("goal updates/s", [num(b, "/goal_updates_per_s", "d", optional=True)])
        s.blocks.append(t)
    for b in others["read"]:
        t = ctx.table(
            f"Session reading speed (semmap bench read): {Path(str(b.data.get('session', '?'))).name}", ["measure", "value"]
        )
        t.add("image payload MB/s, semmap decoding", [num(b, "/images/mb_per_s", ".1f", optional=True)])
        t.add("MB/s, rosbags AnyReader loop (baseline)", [num(b, "/baseline_anyreader/mb_per_s", ".1f", optional=True)])
        t.add("images vs baseline", [num(b, "/images_vs_baseline", ".3f", optional=True)])
        t.add("synchronised frames/s", [num(b, "/frames/frames_per_s", ".1f", optional=True)])
        s.blocks.append(t)
    for b in others["simulate"]:
        t = ctx.table(f"Simulator speed (semmap bench simulate): {b.data.get('frames', '?')} frames, {b.data.get('color', '?')}",
                      ["format", "seconds", "frames/s", "vs ray casting alone", "bytes"])  # fmt: skip
        for fmt in b.get("/formats"):
            base = pointer("formats", fmt)
            t.add(fmt, [num(b, base + "/seconds", ".1f"), num(b, base + "/frames_per_s", ".2f"), num(b, base + "/ratio_to_cast_only", ".3f", optional=True),
                        num(b, base + "/bytes", ",d", optional=True)])  # fmt: skip
        s.blocks.append(t)
    return s


# ================================================================================================ environment
def _env_table(ctx: BuildContext, src: Source, base: str, caption: str) -> Table:
    t = ctx.table(caption, ["item", "value"])
    for k, label in (("semmap", "semmap version"), ("commit", "semmap commit"), ("python", "Python"), ("platform", "platform"),
                     ("cpu", "CPU"), ("cpu_count", "CPUs"), ("usable_cpus", "usable CPUs"), ("gpu", "GPU")):  # fmt: skip
        t.add(label, [num(src, base + "/" + k, "d" if k.endswith("cpus") or k == "cpu_count" else "", optional=True)])
    for lib in src.get(base + "/libraries", {}) or {}:
        t.add(lib, [num(src, base + pointer("libraries", lib), optional=True)])
    return t


def environment_section(ctx: BuildContext) -> Section:
    s = Section("environment", "Environment and provenance")
    runs = ctx.inputs.replays
    if runs:
        t = ctx.table(
            "Replay runs: what produced them", ["run", "semmap", "commit", "config hash", "session", "session checksum"]
        )
        for r in runs:
            t.add(r.name, [num(r.run, "/semmap", optional=True), num(r.run, "/commit", optional=True), num(r.run, "/config_hash", optional=True),
                           num(r.run, "/session"), num(r.run, "/session_checksum", optional=True)])  # fmt: skip
        s.blocks.append(t)
        t = ctx.table("Replay runs: devices", ["run", "detector device", "detector runtime", "repair"])
        for r in runs:
            t.add(r.name, [num(r.run, "/device/detector", optional=True), num(r.run, "/device/runtime", optional=True), num(r.run, "/device/repair", optional=True)])  # fmt: skip
        s.blocks.append(t)
    bench = [b for bs in ctx.inputs.benches.values() for b in bs]
    if bench:
        t = ctx.table("Benchmarks: the machine each one recorded", ["file", "benchmark", "platform", "CPUs", "torch"])
        for b in bench:
            cpus = "/machine/cpus" if "cpus" in (b.data.get("machine") or {}) else "/machine/cpu_count"
            t.add(b.path.name, [text(str(b.data.get("benchmark", b.data.get("bench")))), num(b, "/machine/platform", optional=True),
                                num(b, cpus, "d", optional=True), num(b, "/torch", optional=True)])  # fmt: skip
        s.blocks.append(t)
        for b in ctx.inputs.benches.get("replay", []):
            if isinstance(b.data.get("environment"), dict):
                s.blocks.append(_env_table(ctx, b, "/environment", f"Machine and libraries of {b.path.name}"))
    p = ctx.inputs.paper
    if p is not None and isinstance(p.data.get("environment"), dict):
        s.blocks.append(_env_table(ctx, p, "/environment", "Machine and libraries the reproduction ran on (paper.json)"))
    s.blocks.append(
        _env_table(ctx, ctx.env_src, "/environment", "Machine and libraries this report was built on (environment.json)")
    )
    return s


# ================================================================================================ comparison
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
    t2.add("detector", [text(_detector_name(r)) for r in runs])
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
            s.blocks.extend(_compare(ctx, g, f"Runs of the same session {_session_name(g[0])} side by side"))
    if len(groups) > 1:
        s.blocks.extend(_compare(ctx, runs, "All runs side by side (different sessions: compare with care)"))
    return s


def build_sections(ctx: BuildContext) -> list[Section]:
    """Every section the inputs allow, in the report's order."""
    out = []
    for fn in (
        setup_section,
        repair_section,
        detection_section,
        mgp_section,
        map_section,
        timing_section,
        comparison_section,
        environment_section,
    ):
        sec = fn(ctx)  # type: ignore[operator]
        if sec is not None:
            out.append(sec)
    return out
