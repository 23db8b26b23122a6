"""``semmap mine``: hard examples for the detector, mined from simulated sessions.

A detector trained on single views still fails in the views a robot takes: furniture seen edge-on
or from very close, walls and doors that look like cabinets, a desk taken for a table-height sofa.
Mining replays simulated sessions (any format, with their ``<session>.truth.json``) through a
detector and keeps the frames where it is wrong, labelled with the simulator's truth:

- a **false positive** is a box at or above ``score`` that matches no counted true object of its
  class (IoU >= 0.5) and does not lie on a less visible one (the frame-level rule of
  :func:`toolkit.sim.oracle.match_frame`); it is a *confusion* when it covers a true object of
  another class, else *background* (counted with the duplicates: a second box on a found object);
- a **miss** is a counted true object (30 % and 150 pixels in view) that no box matched.

Consecutive frames of a session are nearly the same image, so a kept frame is at least ``min_gap``
frames after the previous one kept from its session, and a session gives at most
``max_per_session``. The output is a dataset in the layout ``semmap simulate dataset`` writes (VOC
and COCO, one ``train`` split) with every true object of the kept frames annotated (the same
``difficult`` rule), and ``dataset.json`` listing the sessions and per image why it was kept. Train
on it together with the original images (``semmap train --data ORIGINAL --data MINED
--init-weights MODEL``): alone it holds only the failures.

A session whose records are in ``OUT/.records`` from a run with the same parameters is not mined
again, so an interrupted run resumes.
"""

from __future__ import annotations

import hashlib
import json
from collections.abc import Callable
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import cv2
import numpy as np

from toolkit.config import PipelineConfig
from toolkit.errors import UsageError
from toolkit.files import atomic_write_bytes, atomic_write_text
from toolkit.pipeline import FrameDetector
from toolkit.session.reader import open_session
from toolkit.session.sync import FrameIterator
from toolkit.sim.dataset import box_flags, open_dataset_folder, voc_xml, write_index
from toolkit.sim.oracle import match_frame
from toolkit.sim.session import truth_path
from toolkit.version import __version__

__all__ = ["MineResult", "MineSpec", "mine_sessions"]


@dataclass(frozen=True)
class MineSpec:
    """What to mine.

    Attributes:
        score: boxes at or above this confidence count (the detector's own threshold applies first).
        kinds: which errors make a frame hard: ``"fp"`` (false positives), ``"miss"`` or ``"both"``.
        min_gap: frames between two kept frames of one session.
        max_per_session: most frames kept from one session.
        every: look at every N-th frame.
        min_pixels: true objects with fewer visible pixels are not annotated.
        difficult_fraction: annotated objects less visible than this are ``difficult``.
        jpeg_quality: JPEG quality of the images.
    """

    score: float = 0.5
    kinds: str = "both"
    min_gap: int = 5
    max_per_session: int = 100
    every: int = 1
    min_pixels: int = 40
    difficult_fraction: float = 0.3
    jpeg_quality: int = 92

    def __post_init__(self) -> None:
        if self.kinds not in ("fp", "miss", "both"):
            raise UsageError(f"kinds must be fp, miss or both, got {self.kinds!r}")
        for name in ("min_gap", "max_per_session", "every"):
            if getattr(self, name) < 1:
                raise UsageError(f"{name} must be at least 1, got {getattr(self, name)}")
        if not 0.0 <= self.score <= 1.0:
            raise UsageError(f"score must be within [0, 1], got {self.score}")


@dataclass
class MineResult:
    """What :func:`mine_sessions` found and wrote."""

    root: Path
    sessions: list[dict[str, Any]] = field(default_factory=list)
    images: int = 0
    objects: int = 0
    resumed: int = 0

    def as_dict(self) -> dict[str, Any]:
        totals = {
            k: sum(s[k] for s in self.sessions) for k in ("frames", "hard_frames", "kept", "fp_background", "fp_class", "missed")
        }
        return {
            "root": str(self.root),
            "images": self.images,
            "objects": self.objects,
            "resumed_sessions": self.resumed,
            "totals": totals,
            "sessions": self.sessions,
        }


def _session_key(session: Path) -> str:
    digest = hashlib.sha256(str(session.resolve()).encode()).hexdigest()[:8]
    stem = "".join(ch if ch.isalnum() else "_" for ch in session.name)
    return f"{stem}_{digest}"


def _load_truth(session: Path, classes: tuple[str, ...]) -> dict[str, Any]:
    tp = truth_path(session)
    if not tp.exists():
        raise UsageError(f"{session}: no ground truth ({tp.name} missing); mining needs a simulated session")
    try:
        truth = json.loads(tp.read_text())
        frames = {int(f["stamp_ns"]): f for f in truth["frames"]}
        truth_classes = tuple(truth["classes"])
    except (OSError, ValueError, KeyError, TypeError) as e:
        raise UsageError(f"{tp}: not a semmap truth file ({type(e).__name__}: {e})") from None
    if truth_classes != classes:
        raise UsageError(f"{tp}: classes {list(truth_classes)} differ from the detector's {list(classes)}")
    truth["_by_stamp"] = frames
    return truth


def _mine_one(
    session: Path,
    key: str,
    detector: FrameDetector,
    spec: MineSpec,
    config: PipelineConfig,
    root: Path,
    tick: Callable[[], None] | None,
) -> dict[str, Any]:
    classes = tuple(detector.classes)
    truth = _load_truth(session, classes)
    by_stamp: dict[int, dict[str, Any]] = truth.pop("_by_stamp")
    world = str(truth.get("world", {}).get("name", session.name))
    stats = {"session": str(session), "world": world, "frames": 0, "hard_frames": 0, "kept": 0}
    stats.update({"fp_background": 0, "fp_class": 0, "missed": 0})
    records: list[dict[str, Any]] = []
    last_kept = -(10**9)
    with open_session(session) as s:
        for frame in FrameIterator(s, config, require_pose=False):
            if tick is not None:
                tick()
            if frame.index % spec.every:
                continue
            tf = by_stamp.get(frame.stamp_ns)
            if tf is None:
                continue
            stats["frames"] += 1
            dets = detector.detect(frame)
            keep_box = dets.scores >= spec.score
            if not keep_box.all():
                dets = type(dets)(
                    dets.boxes_xyxy[keep_box],
                    dets.labels[keep_box],
                    dets.scores[keep_box],
                    dets.propagated[keep_box],
                    dets.classes,
                )
            m = match_frame(tf, dets, classes)
            n_bg = sum(k != "class" for k in m.fp_kind)
            n_cls = len(m.fp) - n_bg
            errors = (len(m.fp) if spec.kinds != "miss" else 0) + (len(m.missed) if spec.kinds != "fp" else 0)
            if errors == 0:
                continue
            stats["hard_frames"] += 1
            if frame.index - last_kept < spec.min_gap or stats["kept"] >= spec.max_per_session:
                continue
            h, w = frame.color.shape[:2]
            anns = []
            for o in tf["objects"]:
                if o["pixels"] < spec.min_pixels:
                    continue
                ok, truncated, difficult = box_flags(
                    o["box"], o["amodal_box"], o["visible_fraction"], (w, h), spec.difficult_fraction
                )
                if ok:
                    anns.append({**o, "truncated": truncated, "difficult": difficult})
            name = f"{key}_{frame.index:06d}"
            ok, buf = cv2.imencode(
                ".jpg", np.ascontiguousarray(frame.color[..., ::-1]), [cv2.IMWRITE_JPEG_QUALITY, spec.jpeg_quality]
            )
            if not ok:
                raise UsageError(f"{session}: cannot encode frame {frame.index} as JPEG")
            atomic_write_bytes(root / "JPEGImages" / f"{name}.jpg", buf.tobytes())
            atomic_write_text(root / "Annotations" / f"{name}.xml", voc_xml(name, (w, h), anns, "semmap mine"))
            wrong = [
                {"label": classes[int(dets.labels[k])], "score": round(float(dets.scores[k]), 3), "box": [round(float(v), 1) for v in dets.boxes_xyxy[k]], "kind": kind}
                for k, kind in zip(m.fp, m.fp_kind, strict=True)
            ]  # fmt: skip
            records.append(
                {
                    "name": name,
                    "split": "train",
                    "world": world,
                    "size": [w, h],
                    "session": str(session),
                    "frame": frame.index,
                    "stamp_ns": frame.stamp_ns,
                    "false_positives": wrong,
                    "missed": [tf["objects"][k]["id"] for k in m.missed],
                    "objects": anns,
                }
            )
            stats["fp_background"] += n_bg
            stats["fp_class"] += n_cls
            stats["missed"] += len(m.missed)
            stats["kept"] += 1
            last_kept = frame.index
    return {"stats": stats, "records": records}


def mine_sessions(
    sessions: list[str | Path],
    out: str | Path,
    detector: FrameDetector,
    spec: MineSpec | None = None,
    *,
    config: PipelineConfig | None = None,
    weights_id: str = "",
    overwrite: bool = False,
    progress: Callable[[str], None] | None = None,
    tick: Callable[[], None] | None = None,
    command: str | None = None,
) -> MineResult:
    """Mine ``sessions`` with ``detector`` into the dataset folder ``out``.

    ``weights_id`` names the detector in the resume key (a checksum of its weights): records of
    another detector are not reused. ``tick`` is called once per frame read (a progress bar).

    Raises:
        UsageError: a session without truth, truth of other classes, ``out`` holding something else.
    """
    spec = spec or MineSpec()
    config = config or PipelineConfig()
    root = Path(out)
    if not sessions:
        raise UsageError("no sessions to mine")
    paths = [Path(p) for p in sessions]
    for p in paths:
        if not p.exists():
            raise UsageError(f"{p}: no such session")
    classes = tuple(detector.classes)
    params = {"spec": asdict(spec), "weights": weights_id, "classes": list(classes), "semmap": __version__}
    rec_dir = open_dataset_folder(root, params, overwrite=overwrite, what="mined with these parameters")
    result = MineResult(root)
    records: list[dict[str, Any]] = []
    seen: set[str] = set()
    for p in paths:
        key = _session_key(p)
        if key in seen:
            continue
        seen.add(key)
        rec_file = rec_dir / f"{key}.json"
        if rec_file.exists():
            done = json.loads(rec_file.read_text())
            result.resumed += 1
        else:
            done = _mine_one(p, key, detector, spec, config, root, tick)
            atomic_write_text(rec_file, json.dumps(done) + "\n")
        records.extend(done["records"])
        result.sessions.append(done["stats"])
        st = done["stats"]
        if progress is not None:
            progress(
                f"{p}: {st['hard_frames']} of {st['frames']} frames wrong, kept {st['kept']} "
                f"({st['fp_background']} background and {st['fp_class']} confusion false positives, {st['missed']} misses)"
            )
    meta = {
        "generator": "semmap mine",
        "command": command,
        "semmap": __version__,
        "classes": list(classes),
        "spec": asdict(spec),
        "detector": weights_id,
        "sessions": result.sessions,
        "hard": {r["name"]: {"false_positives": r["false_positives"], "missed": r["missed"]} for r in records},
    }
    sizes = {tuple(r["size"]) for r in records}
    default_size = next(iter(sizes)) if len(sizes) == 1 else (0, 0)
    images, objects = write_index(root, records, classes, default_size, meta, "semmap hard examples", splits=("train",))
    result.images, result.objects = images["train"], objects["train"]
    return result
