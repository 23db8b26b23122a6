"""Push a frames folder to a Label Studio project as tasks, optionally with the detector's boxes as predictions.

- The project is found by its exact title or created with a RectangleLabels config from the class
  list. An existing project keeps its labels; classes it lacks are added to its config.
- Images reach the server in one of two ways. ``local``: the server serves them from its
  ``LOCAL_FILES_DOCUMENT_ROOT`` (the folder must lie under it; a local-files storage covering it is
  added to the project), and tasks point at ``/data/local-files/?d=<path under the root>``.
  ``upload``: the files are uploaded to the server, then tasks point at ``/data/upload/...``.
  ``auto`` picks ``local`` when the folder lies under ``LOCAL_FILES_DOCUMENT_ROOT``, else ``upload``.
- Each task's data holds the image URL and ``frame`` (the frame key), ``session``, ``stamp_ns`` and
  ``topic``. Tasks whose frame key is already in the project are not imported again, so pushing
  the same folder twice creates no duplicates, and a push that failed half-way is finished by
  running it again.
- With a detector checkpoint, every new task gets the detector's boxes as a prediction (the
  ``model_version`` names the checkpoint and its hash; each region has its score; coordinates are
  percent of the image, top-left origin). Tasks already in the project get one too unless they
  are labelled or already carry a prediction of that model version.
"""

from __future__ import annotations

import hashlib
import os
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import cv2
import numpy as np

from annotate.client import LabelStudioClient
from annotate.lsformat import LabelConfig, local_files_path, local_files_url, parse_label_config, prediction_result
from annotate.manifest import FrameRecord, read_manifest
from toolkit.errors import SemmapError, UsageError
from toolkit.plain import plain_fields

__all__ = [
    "PushResult",
    "PushSpec",
    "choose_storage",
    "ensure_local_storage",
    "ensure_project",
    "existing_frames",
    "image_url",
    "make_task",
    "push_frames",
    "task_frame_key",
]

STORAGES = ("auto", "local", "upload")


@dataclass(frozen=True)
class PushSpec:
    """What to push where."""

    project: str
    labels: tuple[str, ...] | None = None  # None: the project's, the checkpoint's, or the simulator's six classes
    weights: str | None = None  # detector checkpoint for pre-annotations
    storage: str = "auto"
    document_root: str | None = None  # the server's LOCAL_FILES_DOCUMENT_ROOT as seen from here
    score_threshold: float = 0.5
    batch: int = 50
    device: str = "auto"


@dataclass
class PushResult:
    """What a push did."""

    url: str
    project_id: int
    project_title: str
    created_project: bool = False
    labels: tuple[str, ...] = ()
    labels_added: list[str] = field(default_factory=list)
    storage: str = ""
    frames: int = 0
    tasks_new: int = 0
    tasks_existing: int = 0
    model_version: str | None = None
    predictions_new: int = 0
    predictions_kept: int = 0
    boxes: int = 0
    boxes_left_out: int = 0

    def as_dict(self) -> dict[str, Any]:
        """Plain dict for JSON."""
        return plain_fields(self)


def task_frame_key(task: dict[str, Any], data_key: str = "image") -> str | None:
    """The semmap frame key of a task: its ``frame`` field, else the image file's name without extension
    (uploads lose the 8-hex prefix Label Studio gives them)."""
    data = task.get("data") or {}
    if data.get("frame"):
        return str(data["frame"])
    url = str(data.get(data_key) or "")
    if not url:
        return None
    name = (local_files_path(url) or url.split("?", 1)[0]).rsplit("/", 1)[-1]
    stem = name.rsplit(".", 1)[0]
    head, _, rest = stem.partition("-")
    if rest and len(head) == 8 and all(c in "0123456789abcdef" for c in head):
        stem = rest
    return stem or None


def ensure_project(
    client: LabelStudioClient, title: str, labels: tuple[str, ...] | None, extra_labels: tuple[str, ...] = ()
) -> tuple[dict[str, Any], LabelConfig, bool, list[str]]:
    """Find or create the project; returns ``(project, config, created, labels added)``.

    ``labels`` (when given) and ``extra_labels`` that the project lacks are added to its config.
    """
    from toolkit.sim.world import CLASSES

    project = client.find_project(title)
    if project is None:
        wanted = tuple(dict.fromkeys([*(labels or extra_labels or CLASSES), *extra_labels]))
        cfg = LabelConfig(wanted)
        project = client.create_project(title, cfg.xml(), description="Robot-view frames pushed by semmap annotate")
        return project, cfg, True, []
    cfg = parse_label_config(project.get("label_config", ""), f"{client.url} project {title!r}")
    missing = [n for n in dict.fromkeys([*(labels or ()), *extra_labels]) if n not in cfg.labels]
    if missing:
        cfg = cfg.with_labels((*cfg.labels, *missing))
        project = client.update_project(int(project["id"]), label_config=cfg.xml())
    return project, cfg, False, missing


def existing_frames(client: LabelStudioClient, project_id: int, data_key: str) -> dict[str, dict[str, Any]]:
    """The project's tasks by frame key."""
    out: dict[str, dict[str, Any]] = {}
    for t in client.tasks(project_id):
        k = task_frame_key(t, data_key)
        if k is not None and k not in out:
            out[k] = t
    return out


def _model_version(weights: str) -> str:
    h = hashlib.sha256(Path(weights).read_bytes()).hexdigest()[:8]
    return f"{Path(weights).stem}@{h}"


def _inside(path: Path, root: Path) -> bool:
    try:
        path.resolve().relative_to(root.resolve())
    except ValueError:
        return False
    return True


def choose_storage(storage: str, document_root: str | None, folder: Path) -> tuple[str, Path | None]:
    """``(local | upload, document root)`` for ``--storage auto|local|upload``.

    Raises:
        UsageError: ``local`` without a document root, or with the folder outside it.
    """
    root = document_root or os.environ.get("LOCAL_FILES_DOCUMENT_ROOT")
    if storage not in STORAGES:
        raise UsageError(f"--storage {storage!r}: choose one of {', '.join(STORAGES)}")
    if storage == "upload":
        return "upload", None
    if root and _inside(folder, Path(root)):
        return "local", Path(root).resolve()
    if storage == "local":
        if not root:
            raise UsageError(
                "--storage local needs the server's LOCAL_FILES_DOCUMENT_ROOT: set it in the environment or pass --document-root"
            )
        raise UsageError(f"{folder}: --storage local needs the folder under LOCAL_FILES_DOCUMENT_ROOT {root}")
    return "upload", None


def ensure_local_storage(client: LabelStudioClient, project_id: int, images: Path) -> None:
    """Give the project a local-files storage covering ``images`` (Label Studio serves local files only then)."""
    for s in client.local_storages(project_id):
        if s.get("path") and _inside(images, Path(s["path"])):
            return
    client.create_local_storage(project_id, str(images.resolve()), title="semmap frames")


class _Predictor:
    """The detector's boxes for frames, as Label Studio predictions."""

    def __init__(self, weights: str, device: str, score: float) -> None:
        from toolkit.detector import Detector

        self.detector = Detector(weights, device=device, score_threshold=score)
        self.model_version = _model_version(weights)
        self.classes = tuple(self.detector.classes)
        self.cfg = LabelConfig(self.classes)  # the project's, once it is known
        self.keep = self.classes
        self.boxes = 0
        self.left_out = 0

    def __call__(self, folder: Path, records: list[FrameRecord]) -> list[dict[str, Any]]:
        images = []
        for r in records:
            bgr = cv2.imread(str(folder / r.image), cv2.IMREAD_COLOR)
            if bgr is None:
                raise UsageError(f"{folder / r.image}: cannot read the frame's image")
            images.append(np.ascontiguousarray(bgr[..., ::-1]))
        out = []
        for img, d in zip(images, self.detector(images), strict=True):
            ok = np.array([n in self.keep for n in d.names], bool)
            self.left_out += int((~ok).sum())
            d = d.select(ok)
            self.boxes += len(d)
            h, w = img.shape[:2]
            out.append(
                {
                    "model_version": self.model_version,
                    "score": round(float(d.scores.mean()), 4) if len(d) else 0.0,
                    "result": prediction_result(d, self.cfg, w, h),
                }
            )
        return out


def make_task(rec: FrameRecord, url: str, data_key: str) -> dict[str, Any]:
    """The task of a frame: its image URL and where it comes from."""
    return {"data": {data_key: url, "frame": rec.key, "session": rec.session, "stamp_ns": rec.stamp_ns, "topic": rec.topic}}


def image_url(folder: Path, rec: FrameRecord, root: Path | None) -> str:
    """The local-files URL of a frame's image under the document root ``root``."""
    assert root is not None
    return local_files_url(str((folder / rec.image).resolve().relative_to(root)))


def push_frames(
    folder: str | Path,
    client: LabelStudioClient,
    spec: PushSpec,
    progress: Callable[[int, int], None] | None = None,
) -> PushResult:
    """Push the frames folder ``folder`` (``extract``'s output) to the project ``spec.project``.

    Raises:
        UsageError: no manifest, bad options, or the folder is not where ``--storage local`` needs it.
        LabelStudioError: the server failed; the message says how many tasks were imported before,
            and running the push again finishes it.
    """
    folder = Path(folder)
    records = read_manifest(folder, must_exist=True)
    if not records:
        raise UsageError(f"{folder}: the manifest lists no frames")
    storage, root = choose_storage(spec.storage, spec.document_root, folder)
    predictor = _Predictor(spec.weights, spec.device, spec.score_threshold) if spec.weights else None
    extra = predictor.classes if predictor is not None and spec.labels is None else ()
    project, cfg, created, added = ensure_project(client, spec.project, spec.labels, extra)
    pid = int(project["id"])
    res = PushResult(client.url, pid, str(project["title"]), created, cfg.labels, added, storage, len(records))
    if predictor is not None:
        predictor.cfg = cfg
        predictor.keep = spec.labels if spec.labels is not None else cfg.labels
        res.model_version = predictor.model_version
    images = (folder / "images").resolve()
    if storage == "local":
        ensure_local_storage(client, pid, images)
    have = existing_frames(client, pid, cfg.data_key)
    todo = [r for r in records if r.key not in have]
    res.tasks_existing = len(records) - len(todo)
    missing = [r for r in todo if not (folder / r.image).is_file()]
    if missing:
        raise UsageError(
            f"{folder / missing[0].image}: listed in the manifest but missing ({len(missing)} images missing); "
            "re-run 'semmap annotate extract' on their session to write them again"
        )
    again: list[tuple[int, FrameRecord]] = []
    if predictor is not None:
        for r in records:
            t = have.get(r.key)
            if t is None:
                continue
            versions = {p.get("model_version") for p in t.get("predictions") or [] if isinstance(p, dict)}
            if predictor.model_version in versions or t.get("annotations"):
                res.predictions_kept += 1
            else:
                again.append((int(t["id"]), r))
    total = len(todo) + len(again)
    done = 0
    try:
        for start in range(0, len(todo), spec.batch):
            batch = todo[start : start + spec.batch]
            if storage == "upload":
                urls = client.upload_files(pid, [folder / r.image for r in batch])
            else:
                urls = [image_url(folder, r, root) for r in batch]
            tasks = [make_task(r, u, cfg.data_key) for r, u in zip(batch, urls, strict=True)]
            if predictor is not None:
                for t, p in zip(tasks, predictor(folder, batch), strict=True):
                    t["predictions"] = [p]
            client.import_tasks(pid, tasks)
            res.tasks_new += len(batch)
            res.predictions_new += len(batch) if predictor is not None else 0
            done += len(batch)
            if progress:
                progress(done, total)
        if predictor is not None:
            for start in range(0, len(again), spec.batch):
                part = again[start : start + spec.batch]
                preds = predictor(folder, [r for _, r in part])
                client.import_predictions(pid, [{"task": tid, **p} for (tid, _), p in zip(part, preds, strict=True)])
                res.predictions_new += len(part)
                done += len(part)
                if progress:
                    progress(done, total)
            client.update_project(pid, model_version=predictor.model_version)
    except SemmapError as err:
        what = f"{res.tasks_new} of {len(todo)} new tasks and {res.predictions_new} predictions were pushed before it"
        msg = f"{err} [{what}; they are kept: rerun the same command to push the rest]"
        raise type(err)(msg) from err
    if predictor is not None:
        res.boxes, res.boxes_left_out = predictor.boxes, predictor.left_out
    return res
