"""Seed several frames from one labelled frame: carry a labeller's boxes to neighbouring session frames with MGP.

For every task of the project that belongs to SESSION (``data.session``) and is labelled, the boxes
of its annotation are tracked frame by frame through the session with motion-guided propagation
(:class:`toolkit.mgp.Propagator`: corners in each box, pyramidal Lucas-Kanade with a
forward-backward check, a box is dropped when too few of its corners are tracked), up to ``span``
frames forward and backward. Every ``every``-th frame on the way is a proposal: its image is added
to the frames folder (manifest reason ``propose``, ``seed`` = the labelled frame) and it is pushed
with the carried boxes as a prediction (model version ``semmap-mgp``), so the labeller only
corrects them. Boxes proposed for one frame from two seeds are merged by class-wise NMS.

Frames that are labelled already, or carry an MGP prediction already, are left as they are, so
running propose again after more labelling adds only what is new.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from annotate.client import LabelStudioClient
from annotate.convert import choose_annotation
from annotate.extract import SessionColor, dhash64, encode_jpeg, session_poses, sharpness
from annotate.lsformat import LabelConfig, parse_label_config, prediction_result, rectangles_of
from annotate.manifest import IMAGES, FrameRecord, frame_key, read_manifest, write_manifest
from annotate.push import choose_storage, ensure_local_storage, image_url, make_task, task_frame_key
from toolkit.config import PipelineConfig
from toolkit.errors import DecodeError, SemmapError, UsageError
from toolkit.files import atomic_write_bytes
from toolkit.mgp import Propagator, merge
from toolkit.plain import plain_fields
from toolkit.records import Detections
from toolkit.session.reader import open_session

__all__ = ["MGP_MODEL_VERSION", "ProposeResult", "ProposeSpec", "propagate_seed", "propose_frames"]

MGP_MODEL_VERSION = "semmap-mgp"


@dataclass(frozen=True)
class ProposeSpec:
    """Where to propose and how far."""

    project: str
    span: int = 15  # session frames carried forward and backward from each labelled frame
    every: int = 5  # one proposal every this many session frames
    storage: str = "auto"
    document_root: str | None = None


@dataclass
class ProposeResult:
    """What a propose run did."""

    session: str
    project_id: int
    seeds: int = 0
    proposals: int = 0
    boxes: int = 0
    frames_added: int = 0
    tasks_new: int = 0
    predictions_new: int = 0
    skipped_labelled: int = 0
    skipped_proposed: int = 0
    lost: int = 0
    seeds_not_in_session: int = 0
    keys: list[str] = field(default_factory=list)

    def as_dict(self) -> dict[str, Any]:
        """Plain dict for JSON."""
        return plain_fields(self)


def propagate_seed(
    frames: list[np.ndarray], seed_at: int, seed: Detections, propagator: Propagator, span: int
) -> dict[int, Detections]:
    """Carry ``seed`` (the boxes of ``frames[seed_at]``) to the frames up to ``span`` away on each side.

    Args:
        frames: consecutive RGB frames ``(H, W, 3) uint8``.
        seed_at: index of the labelled frame in ``frames``.
        seed: its boxes.
        propagator: MGP with the run's config (its state is reset here).
        span: how many frames each way.

    Returns:
        ``{frame index: boxes}`` for every frame reached with at least one box (the seed excluded);
        the boxes are flagged propagated.
    """
    out: dict[int, Detections] = {}
    small = {seed_at: propagator.tracking_image(frames[seed_at])}
    h, w = frames[seed_at].shape[:2]
    for step in (1, -1):
        boxes = seed
        for j in range(seed_at + step, seed_at + step * (span + 1), step):
            if not 0 <= j < len(frames) or len(boxes) == 0:
                break
            if j not in small:
                small[j] = propagator.tracking_image(frames[j])
            boxes = propagator.move(small[j - step], small[j], boxes, (w, h))
            if len(boxes):
                out[j] = boxes
    return out


def _seed_boxes(ann: dict[str, Any], labels: tuple[str, ...], w: int, h: int) -> Detections:
    rects = [(n, b) for n, b in rectangles_of(ann.get("result") or [], w, h) if n in labels]
    boxes = np.array([b for _, b in rects], np.float32).reshape(-1, 4)
    lab = np.array([labels.index(n) for n, _ in rects], np.int64)
    return Detections(boxes, lab, np.ones(len(rects), np.float32), np.zeros(len(rects), bool), labels)


def propose_frames(
    session_path: str | Path,
    folder: str | Path,
    client: LabelStudioClient,
    spec: ProposeSpec,
    config: PipelineConfig | None = None,
    progress: Callable[[int, int], None] | None = None,
) -> ProposeResult:
    """Propagate the project's labels of SESSION to neighbouring frames and push them as predictions.

    Raises:
        UsageError: bad span/every, or the project has no labelled frame of this session.
        LabelStudioError: the server failed; what was pushed before stays, and a re-run goes on.
    """
    if spec.span < 1 or spec.every < 1:
        raise UsageError("--span and --every must be at least 1")
    cfg = config or PipelineConfig()
    folder = Path(folder)
    session_path = Path(session_path)
    name = session_path.name or str(session_path)
    storage, root = choose_storage(spec.storage, spec.document_root, folder)
    project = client.project(spec.project)
    pid = int(project["id"])
    lcfg = parse_label_config(str(project.get("label_config", "")), f"{client.url} project {spec.project!r}")
    res = ProposeResult(name, pid)
    records = read_manifest(folder)
    by_key = {r.key: r for r in records}
    tasks = {k: t for t in client.tasks(pid) if (k := task_frame_key(t, lcfg.data_key)) is not None}
    seeds: dict[int, tuple[str, dict[str, Any], dict[str, Any]]] = {}
    for key, t in tasks.items():
        state, ann = choose_annotation(t)
        d = t.get("data") or {}
        if state != "labelled" or ann is None:
            continue
        if d.get("session") != name or d.get("stamp_ns") is None:
            res.seeds_not_in_session += 1
            continue
        seeds[int(d["stamp_ns"])] = (key, t, ann)
    if not seeds:
        raise UsageError(
            f"{client.url} project {spec.project!r}: no labelled frame of session {name} "
            f"({res.seeds_not_in_session} labelled frames of other sessions); label some of its frames first"
        )
    with open_session(session_path) as session:
        color = SessionColor(session, cfg)
        stamps = [stamp for _, _, stamp, _ in color.messages()]
        seed_idx = {i: s for i, s in enumerate(stamps) if s in seeds}
        res.seeds = len(seed_idx)
        need: set[int] = set()
        for i in seed_idx:
            need.update(range(max(0, i - spec.span), min(len(stamps), i + spec.span + 1)))
        frames: dict[int, np.ndarray] = {}
        frame_ids: dict[int, str] = {}
        for i, (msg, obj, _, fid) in enumerate(color.messages()):
            if i in need:
                try:
                    frames[i] = color.rgb(msg, obj)
                    frame_ids[i] = fid
                except DecodeError:
                    continue
        poses = session_poses(session, cfg)
        proposals: dict[int, tuple[Detections, str]] = {}
        done = 0
        for i, stamp in sorted(seed_idx.items()):
            key, task, ann = seeds[stamp]
            lo, hi = max(0, i - spec.span), min(len(stamps), i + spec.span + 1)
            if any(j not in frames for j in range(lo, hi)):
                res.lost += 1  # a frame of its window does not decode
                continue
            window = [frames[j] for j in range(lo, hi)]
            h, w = frames[i].shape[:2]
            seed = _seed_boxes(ann, lcfg.labels, w, h)
            carried = propagate_seed(window, i - lo, seed, Propagator(cfg.mgp), spec.span)
            for j_local, dets in carried.items():
                j = lo + j_local
                if abs(j - i) % spec.every or j in seed_idx:
                    continue
                if j in proposals:
                    prev, seed_key = proposals[j]
                    proposals[j] = (merge(prev, dets, cfg.mgp.nms_iou), seed_key)
                else:
                    proposals[j] = (dets, key)
            done += 1
            if progress:
                progress(done, len(seed_idx))
        new_records: list[FrameRecord] = []
        push_now: list[tuple[FrameRecord, Detections]] = []
        again: list[tuple[int, FrameRecord, Detections]] = []
        for j, (dets, seed_key) in sorted(proposals.items()):
            stamp = stamps[j]
            key = frame_key(name, stamp)
            res.proposals += 1
            res.boxes += len(dets)
            have = tasks.get(key)
            if have is not None:
                state, _ = choose_annotation(have)
                versions = {p.get("model_version") for p in have.get("predictions") or [] if isinstance(p, dict)}
                if state != "unlabelled":
                    res.skipped_labelled += 1
                    continue
                if MGP_MODEL_VERSION in versions:
                    res.skipped_proposed += 1
                    continue
            rec = by_key.get(key)
            if rec is None:
                rgb = frames[j]
                found = poses(frame_ids[j], stamp)
                rec = FrameRecord.of_frame(
                    key,
                    name,
                    color.topic,
                    stamp,
                    (rgb.shape[1], rgb.shape[0]),
                    found,
                    sharpness(rgb),
                    dhash64(rgb),
                    "propose",
                    seed_key,
                )
                atomic_write_bytes(folder / rec.image, encode_jpeg(rgb, 95))
                new_records.append(rec)
                by_key[key] = rec
            res.keys.append(key)
            if have is None:
                push_now.append((rec, dets))
            else:
                again.append((int(have["id"]), rec, dets))
    if new_records:
        write_manifest(folder, [*records, *new_records])
        res.frames_added = len(new_records)
    try:
        if storage == "local" and push_now:
            ensure_local_storage(client, pid, (folder / IMAGES).resolve())
        if push_now:
            urls = (
                client.upload_files(pid, [folder / r.image for r, _ in push_now])
                if storage == "upload"
                else [image_url(folder, r, root) for r, _ in push_now]
            )
            new_tasks = []
            for (rec, dets), url in zip(push_now, urls, strict=True):
                task = make_task(rec, url, lcfg.data_key)
                task["predictions"] = [_prediction(dets, lcfg, rec)]
                new_tasks.append(task)
            client.import_tasks(pid, new_tasks)
            res.tasks_new = len(new_tasks)
            res.predictions_new += len(new_tasks)
        if again:
            client.import_predictions(pid, [{"task": tid, **_prediction(d, lcfg, r)} for tid, r, d in again])
            res.predictions_new += len(again)
    except SemmapError as err:
        msg = f"{err} [{res.frames_added} proposal frames are in {folder}; rerun the same command to push them]"
        raise type(err)(msg) from err
    return res


def _prediction(dets: Detections, lcfg: LabelConfig, rec: FrameRecord) -> dict[str, Any]:
    return {
        "model_version": MGP_MODEL_VERSION,
        "score": round(float(dets.scores.mean()), 4) if len(dets) else 0.0,
        "result": prediction_result(dets, lcfg, rec.width, rec.height, prefix="mgp"),
    }
