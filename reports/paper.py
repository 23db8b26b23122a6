"""``semmap report paper``: the paper's experiments on embedded data, then their report.

Steps, each writing under ``OUT/work/`` and recorded in ``OUT/work/steps.json`` with its parameters;
a step whose outputs exist and whose parameters match is reused on the next run (``force`` redoes
everything), and an interrupted replay resumes from its saved state:

1. simulate the sessions (ROS1 bags with ground truth) and a labelled dataset (random worlds, unseen
   by the bundled model's training);
2. ``bench repair`` and ``eval repair`` (real frames in ``$SEMMAP_REALDATA``);
3. ``bench detect`` (Light_L and the VGG16 baseline) and ``eval detect`` on the dataset's test split,
   with the per-class precision-recall curves;
4. ``bench mgp`` and ``bench fusion``;
5. every session replayed with MGP and without it (full mode: also ``bench replay``);
6. ``OUT/paper.json`` (the setup, the steps and their times, the machine), then the report; when the
   weights lie in a training run folder (``metrics.csv`` beside them), that run is reported too.

The detector is ``--weights``, else the bundled model. Without either, ``detector="auto"`` replays
with the simulator's ground-truth boxes as an oracle (every third frame, so MGP has gaps to fill),
benchmarks randomly initialised weights and measures no mAP; the report says so at the top.
"""

from __future__ import annotations

import dataclasses
import json
import shutil
import time
from collections.abc import Callable
from dataclasses import dataclass
from datetime import UTC, datetime
from functools import partial
from pathlib import Path
from typing import Any

from reports.build import ReportResult, build_report
from toolkit.errors import UsageError
from toolkit.files import atomic_write_text, claim_output_dir
from toolkit.pipeline import detector_kind, make_detector
from toolkit.pipelined import thread_budget
from toolkit.realdata import realdata_root

__all__ = ["FULL", "QUICK", "PaperPlan", "PaperResult", "SessionPlan", "run_paper"]


@dataclass(frozen=True)
class SessionPlan:
    """A simulated session of the reproduction."""

    name: str
    world: str
    seed: int
    frames: int
    color_size: tuple[int, int]


@dataclass(frozen=True)
class PaperPlan:
    """How big each step is."""

    sessions: tuple[SessionPlan, ...]
    dataset_images: int
    dataset_size: tuple[int, int]
    dataset_per_world: int
    dataset_seed: int
    repair_batch: int
    repair_min_s: float
    detect_batch: int
    detect_min_s: float
    mgp_min_s: float
    fusion_size: int
    fusion_frames: int
    bench_replay_limit: int | None  # None: no bench replay


_FULL_SESSIONS = (
    SessionPlan("apartment", "apartment", 1, 600, (960, 540)),
    SessionPlan("lab", "lab", 2, 600, (960, 540)),
    SessionPlan("random7", "random", 7, 600, (960, 540)),
    SessionPlan("random11", "random", 11, 600, (960, 540)),
)
_QUICK_SESSIONS = (SessionPlan("apartment", "apartment", 1, 60, (320, 180)), SessionPlan("lab", "lab", 2, 60, (320, 180)))
_SIZES: dict[str, tuple[Any, Any]] = {  # each knob: (quick, full)
    "dataset_images": (60, 600),
    "dataset_size": ((320, 180), (640, 360)),
    "dataset_per_world": (10, 40),
    "dataset_seed": (1000, 1000),
    "repair_batch": (4, 16),
    "repair_min_s": (0.2, 1.0),
    "detect_batch": (2, 8),
    "detect_min_s": (0.2, 3.0),
    "mgp_min_s": (0.3, 2.0),
    "fusion_size": (500, 2000),
    "fusion_frames": (30, 300),
    "bench_replay_limit": (None, 300),
}
QUICK = PaperPlan(sessions=_QUICK_SESSIONS, **{k: v[0] for k, v in _SIZES.items()})
FULL = PaperPlan(sessions=_FULL_SESSIONS, **{k: v[1] for k, v in _SIZES.items()})

ORACLE_DETECT_EVERY = 3


@dataclass(frozen=True)
class PaperResult:
    """What the reproduction did."""

    out: Path
    report: ReportResult
    detector: str
    steps: int
    reused: int
    seconds: float


def _write_json(path: Path, data: dict[str, Any]) -> None:
    atomic_write_text(path, json.dumps(data, indent=1, default=str) + "\n")


class _Steps:
    """Runs steps, skipping those finished with the same parameters (``work/steps.json``)."""

    def __init__(self, work: Path, force: bool, progress: Callable[[str], None] | None, total: int) -> None:
        self.file = work / "steps.json"
        self.done: dict[str, Any] = {}
        if self.file.exists() and not force:
            try:
                self.done = json.loads(self.file.read_text())
            except json.JSONDecodeError:
                self.done = {}
        self.progress, self.total, self.k = progress, total, 0
        self.log: list[dict[str, Any]] = []

    def json_step(self, name: str, params: dict[str, Any], path: Path, make: Callable[[], dict[str, Any]]) -> None:
        """A step whose output is one JSON file, the dict ``make`` returns."""

        def write() -> None:
            _write_json(path, make())

        self.run(name, params, [path], write)

    def run(self, name: str, params: dict[str, Any], outputs: list[Path], fn: Callable[[], object]) -> None:
        self.k += 1
        params = json.loads(json.dumps(params, default=str))
        rec = self.done.get(name)
        if rec is not None and rec.get("params") == params and all(o.exists() for o in outputs):
            self.log.append({"name": name, "seconds": rec["seconds"], "reused": True})
            if self.progress:
                self.progress(f"[{self.k}/{self.total}] {name}: reused ({rec['seconds']:.1f} s when it ran)")
            return
        if self.progress:
            self.progress(f"[{self.k}/{self.total}] {name} ...")
        t0 = time.perf_counter()
        fn()
        dt = round(time.perf_counter() - t0, 2)
        self.done[name] = {"params": params, "seconds": dt}
        _write_json(self.file, self.done)
        self.log.append({"name": name, "seconds": dt, "reused": False})
        if self.progress:
            self.progress(f"[{self.k}/{self.total}] {name}: {dt:.1f} s")


def _resolve_detector(weights: str | None, detector: str) -> tuple[str, Path | None, str]:
    """The kind the replays run with, the weights file to check and record (if any), and a note for
    the report when that is the oracle."""
    from toolkit.detector import BUNDLED_WEIGHTS

    w = Path(weights) if weights else BUNDLED_WEIGHTS
    if weights and not w.is_file():
        raise UsageError(f"{w}: no such weights file")
    if detector == "model" and not w.exists():
        raise UsageError(
            f"no detector weights: the bundled model ({BUNDLED_WEIGHTS}) is not in this checkout; pass --weights or --detector truth"
        )
    kind = detector_kind(detector, w, have_truth=True)  # every paper session is simulated
    wpath = w if w.exists() else None
    if detector == "truth":
        return (
            kind,
            wpath,
            "The replays use the simulator's ground-truth boxes as the detector (an oracle), as asked with --detector truth.",
        )
    if kind == "truth":
        return (
            kind,
            None,
            (
                f"The bundled detector weights ({BUNDLED_WEIGHTS.name}) are not in this checkout and no --weights was given: the replays "
                "use the simulator's ground-truth boxes as the detector (an oracle that never misses, run on every third frame so MGP "
                "has gaps to fill), the detector benchmark times randomly initialised weights, and no mAP is measured."
            ),
        )
    return kind, wpath, ""


def run_paper(
    out: str | Path,
    quick: bool = False,
    weights: str | None = None,
    detector: str = "auto",
    detect_every: int | None = None,
    force: bool = False,
    progress: Callable[[str], None] | None = None,
    plan: PaperPlan | None = None,
) -> PaperResult:
    """Run the reproduction into ``out`` and build its report there (see the module doc).

    Raises:
        UsageError: ``detector="model"`` without weights, or weights whose classes are not the simulator's.
    """
    from replay.run import replay
    from toolkit.config import PipelineConfig, RepairConfig
    from toolkit.provenance import environment, path_checksum
    from toolkit.sim.dataset import DatasetSpec, simulate_dataset
    from toolkit.sim.session import KinectRig, SimSpec, simulate_session, truth_path
    from toolkit.sim.world import CLASSES

    t_start = time.perf_counter()
    plan = plan or (QUICK if quick else FULL)
    from reports.build import recognise_report_dir

    out = claim_output_dir(out, "report", None, force=force, recognise=recognise_report_dir)
    work = out / "work"
    work.mkdir(parents=True, exist_ok=True)
    kind, wpath, note = _resolve_detector(weights, detector)
    every = detect_every or (1 if kind == "model" else ORACLE_DETECT_EVERY)
    if wpath is not None:
        from toolkit.detector import load_checkpoint

        _, meta, _ = load_checkpoint(wpath)
        if list(meta["classes"]) != list(CLASSES):
            raise UsageError(f"{wpath}: classes {meta['classes']} are not the simulator's {list(CLASSES)}")
    wsum = path_checksum(wpath) if wpath is not None else None
    realdata = realdata_root()
    n_steps = len(plan.sessions) * 3 + 7 + (1 if plan.bench_replay_limit else 0)
    steps = _Steps(work, force, progress, n_steps)
    inputs: list[str] = []

    # 1. sessions and dataset
    sessions = []
    for sp in plan.sessions:
        path = work / "sessions" / f"{sp.name}.bag"
        spec = SimSpec(
            world=sp.world, seed=sp.seed, frames=sp.frames, color_encoding="jpeg", rig=KinectRig(color_size=sp.color_size)
        )

        def sim(path: Path = path, spec: SimSpec = spec) -> None:
            with _Bar(f"simulate {path.stem}", "frame") as bar:
                simulate_session(path, "ros1", spec, overwrite=True, progress=bar)

        steps.run(f"simulate session {sp.name}", dataclasses.asdict(sp), [path, truth_path(path)], sim)
        sessions.append((sp, path))
    ds_dir = work / "dataset"
    ds_spec = DatasetSpec(
        images=plan.dataset_images, seed=plan.dataset_seed, size=plan.dataset_size, per_world=plan.dataset_per_world
    )

    def dataset() -> None:
        with _Bar("simulate dataset", "image") as bar:
            simulate_dataset(ds_dir, ds_spec, overwrite=True, progress=bar, command="semmap report paper")

    steps.run("simulate dataset", dataclasses.asdict(ds_spec), [ds_dir / "dataset.json"], dataset)

    # 2. repair
    from toolkit.bench.repair import bench_repair
    from toolkit.repair_eval import evaluate_repair

    rcfg = RepairConfig()
    steps.json_step("bench repair", {"batch": plan.repair_batch, "min_s": plan.repair_min_s}, work / "bench_repair.json",
               partial(bench_repair, rcfg, plan.repair_batch, plan.repair_min_s, reference=False))  # fmt: skip
    steps.json_step(
        "eval repair", {"realdata": str(realdata)}, work / "eval_repair.json", partial(evaluate_repair, realdata, rcfg)
    )
    inputs += ["work/bench_repair.json", "work/eval_repair.json"]

    # 3. detector
    from training.bench import bench_detect
    from training.evaluate_cli import evaluate_detector

    wp = {"weights": str(wpath), "checksum": wsum}
    steps.json_step("bench detect", {**wp, "batch": plan.detect_batch, "min_s": plan.detect_min_s}, work / "bench_detect.json",
               partial(bench_detect, wpath, plan.detect_batch, plan.detect_min_s, vgg=True))  # fmt: skip
    inputs.append("work/bench_detect.json")
    if wpath is not None:
        steps.json_step("eval detect", {**wp, "data": dataclasses.asdict(ds_spec)}, work / "eval_detect.json",
                   partial(evaluate_detector, wpath, ds_dir, "test"))  # fmt: skip
        inputs.append("work/eval_detect.json")
    else:
        steps.k += 1

    # 4. MGP and fusion speed
    from toolkit.bench.fusion import bench_fusion
    from toolkit.bench.mgp import bench_mgp

    steps.json_step("bench mgp", {"min_s": plan.mgp_min_s, "realdata": str(realdata)}, work / "bench_mgp.json",
               partial(bench_mgp, realdata, 10, plan.mgp_min_s))  # fmt: skip
    steps.json_step("bench fusion", {"size": plan.fusion_size, "frames": plan.fusion_frames}, work / "bench_fusion.json",
               partial(bench_fusion, plan.fusion_size, 10, plan.fusion_frames))  # fmt: skip
    inputs += ["work/bench_mgp.json", "work/bench_fusion.json"]

    # 5. replays
    base_cfg = PipelineConfig()
    cfg = dataclasses.replace(base_cfg, detector=dataclasses.replace(base_cfg.detector, detect_every=every))
    model: Any = None
    for sp, path in sessions:
        truth = json.loads(truth_path(path).read_text())
        for mgp in (False, True):  # the run without MGP first: the comparison's differences are MGP's effect
            rdir = work / "replay" / f"{sp.name}_{'mgp' if mgp else 'no_mgp'}"

            def do(rdir: Path = rdir, mgp: bool = mgp, path: Path = path, truth: dict[str, Any] = truth) -> None:
                nonlocal model
                if kind == "truth":
                    det, _ = make_detector("truth", cfg.detector, None, truth)
                else:
                    if model is None:
                        model, _ = make_detector("model", cfg.detector, wpath, threads=thread_budget(cfg.compute).detector)
                    det = model
                classes = tuple(det.classes)
                resume = (rdir / "state.npz").exists()
                if rdir.exists() and not resume:
                    shutil.rmtree(rdir)
                _replay_with_bar(replay, path, rdir, cfg, det, classes, truth, mgp, resume)

            params = {"session": dataclasses.asdict(sp), "mgp": mgp, "detector": kind, "weights": wsum, "detect_every": every}
            steps.run(f"replay {sp.name} {'with' if mgp else 'without'} MGP", params, [rdir / "run.json"], do)
            inputs.append(f"work/replay/{rdir.name}")
    if plan.bench_replay_limit:
        from replay.bench import bench_replay

        sp, path = sessions[0]
        steps.json_step("bench replay", {"session": dataclasses.asdict(sp), "detector": kind, "weights": wsum, "limit": plan.bench_replay_limit},
                   work / "bench_replay.json",
                   partial(bench_replay, path, base_cfg, str(wpath) if wpath else None, kind, limit=plan.bench_replay_limit))  # fmt: skip
        inputs.append("work/bench_replay.json")

    if wpath is not None and (wpath.parent / "metrics.csv").exists():
        inputs.append(str(wpath.parent.resolve()))  # the weights' own training run: its curves and checkpoint

    # 6. the record and the report
    paper = {
        "schema": 1,
        "generator": "semmap report paper",
        "finished": datetime.now(UTC).strftime("%Y-%m-%d %H:%M UTC"),
        "quick": plan == QUICK,
        "detector": {"kind": kind, "weights": str(wpath) if wpath else None, "weights_checksum": wsum, "note": note},
        "detect_every": every,
        "sessions": [{**dataclasses.asdict(sp), "format": "ros1", "path": str(p.relative_to(out))} for sp, p in sessions],
        "dataset": {
            "images": ds_spec.images,
            "size": list(ds_spec.size),
            "per_world": ds_spec.per_world,
            "seed": ds_spec.seed,
            "path": "work/dataset",
        },
        "realdata": str(realdata) if realdata else None,
        "steps": steps.log,
        "seconds": round(time.perf_counter() - t_start, 2),
        "environment": environment(),
        "inputs": inputs,
    }
    _write_json(out / "paper.json", paper)
    if progress:
        progress("building the report")
    rep = build_report([out], out, realdata=realdata, progress=progress)
    reused = sum(1 for s in steps.log if s["reused"])
    return PaperResult(
        out,
        rep,
        "Light_L model" if kind == "model" else "ground-truth oracle",
        len(steps.log),
        reused,
        time.perf_counter() - t_start,
    )


class _Bar:
    """A tqdm bar as a ``(done, total)`` progress callback, closed on exit."""

    def __init__(self, desc: str, unit: str) -> None:
        from tqdm import tqdm

        self.bar = tqdm(desc=desc, unit=unit, leave=False, dynamic_ncols=True)

    def __call__(self, done: int, total: int) -> None:
        if total and self.bar.total != total:
            self.bar.total = total
        self.bar.update(done - self.bar.n)

    def __enter__(self) -> _Bar:
        return self

    def __exit__(self, *exc: object) -> None:
        self.bar.close()


def _replay_with_bar(
    replay: Any, path: Path, rdir: Path, cfg: Any, det: Any, classes: Any, truth: Any, mgp: bool, resume: bool
) -> None:
    with _Bar(f"replay {path.stem}{'' if mgp else ' (no MGP)'}", "frame") as bar:
        replay(path, rdir, cfg, det, classes, truth=truth, mgp=mgp, progress=bar, resume=resume)
