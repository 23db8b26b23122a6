"""The work behind ``semmap replay`` (building the detector, the progress bar, the summary)."""

from __future__ import annotations

import dataclasses
from collections import Counter
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import click

from replay.run import counts, default_run_dir, replay
from toolkit.config import PipelineConfig
from toolkit.errors import UsageError
from toolkit.pipeline import make_detector
from toolkit.pipelined import thread_budget
from toolkit.sim.session import load_truth, truth_path

__all__ = ["ReplayRequest", "run_replay"]


@dataclass(frozen=True)
class ReplayRequest:
    """What ``semmap replay`` was asked for, beside the session and the config (see its ``--help``)."""

    out_dir: str | None = None
    weights: str | None = None
    detector_kind: str = "auto"
    truth_file: str | None = None
    detections: str | None = None
    device: str | None = None
    detect_every: int | None = None
    no_mgp: bool = False
    limit: int | None = None
    resume: bool = False
    force: bool = False


def run_replay(session: str, cfg: PipelineConfig, req: ReplayRequest) -> None:
    """Build the detector, replay ``session`` with a progress bar and print the summary."""
    from tqdm import tqdm

    over: dict[str, Any] = {k: v for k, v in {"device": req.device, "detect_every": req.detect_every}.items() if v is not None}
    if over:
        cfg = dataclasses.replace(cfg, detector=dataclasses.replace(cfg.detector, **over))
    src = Path(session)
    tf = Path(req.truth_file) if req.truth_file else truth_path(src)
    truth = load_truth(tf) if tf.exists() else None
    det, _ = make_detector(
        req.detector_kind, cfg.detector, req.weights, truth, tf, thread_budget(cfg.compute).detector, recorded=req.detections
    )
    classes = tuple(det.classes)
    if truth is not None and list(truth["classes"]) != list(classes):
        raise UsageError(f"{tf}: classes {truth['classes']} differ from the detector's {list(classes)}")
    out = Path(req.out_dir) if req.out_dir else default_run_dir(src)
    bar = tqdm(desc="replay", unit="frame", total=req.limit, dynamic_ncols=True, leave=False)

    def progress(done: int, _total: int) -> None:
        bar.update(done - bar.n)

    try:
        res = replay(
            src,
            out,
            cfg,
            det,
            classes,
            truth=truth,
            mgp=not req.no_mgp,
            limit=req.limit,
            progress=progress,
            resume=req.resume,
            truth_file=tf if truth is not None else None,
            force=req.force,
        )
    finally:
        bar.close()
    fps = res.used / res.seconds if res.seconds else 0.0
    click.echo(
        f"replayed {res.used} of {res.frames} frames in {res.seconds:.1f} s ({fps:.1f} frames/s); {len(res.semantic_map.objects)} objects"
    )
    if res.dropped:
        click.echo(f"dropped frames: {counts(res.dropped)}")
    if res.skipped:
        click.echo(f"left out (messages or transforms): {counts(res.skipped)}")
    for o in res.semantic_map.objects:
        cx, cy = o.centre_m
        click.echo(
            f"  {o.id:3d} {o.label:8s} cells x {o.x} y {o.y} w {o.w} h {o.h}  centre ({cx:.2f}, {cy:.2f}) m  P {o.probability:.2f}"
        )
    if res.evaluation is not None:
        ev = res.evaluation
        err = ev["mean_position_error_m"]
        click.echo(f"evaluation: mean F1 {ev['mean_f1']:.3f}, mean position error {'-' if err is None else f'{err:.2f} m'}")
        fr = ev.get("frames")
        if fr:
            a, b = fr["without_mgp"], fr["with_mgp"]
            click.echo(
                f"  frame recall {a['recall']:.3f} -> {b['recall']:.3f} with MGP, precision {a['precision']:.3f} -> {b['precision']:.3f}"
            )
        errors = ev.get("errors") or {}
        parts = []
        for kind in ("missed", "false"):
            causes = Counter(e["cause"] for e in errors.get(kind) or [])
            if causes:
                parts.append(f"{sum(causes.values())} {kind} ({', '.join(f'{n} {c}' for c, n in causes.most_common())})")
        if parts:
            click.echo(f"  errors: {'; '.join(parts)} (semmap eval map {out} says which)")
    click.echo(f"wrote {out}/ ({', '.join(res.files)})")
