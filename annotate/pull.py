"""Pull a Label Studio project's annotations into a dataset folder that ``semmap train`` reads.

The export is made on the server (a snapshot with full predictions), kept as
``labelstudio_export.json`` beside the dataset, and converted by :func:`annotate.convert.convert_tasks`
with the project's class order. Images are read from this machine when they are there (local-files
tasks under ``images_root``, by default ``LOCAL_FILES_DOCUMENT_ROOT``), else downloaded from the server.
"""

from __future__ import annotations

import json
import os
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from annotate.client import LabelStudioClient
from annotate.convert import ConvertResult, ConvertSpec, ImageMissingError, ImageSource, convert_tasks, offline_images
from annotate.lsformat import image_url_kind, parse_label_config
from toolkit.errors import SemmapError

__all__ = ["PullSpec", "online_images", "pull_dataset"]


@dataclass(frozen=True)
class PullSpec:
    """Which project goes where."""

    project: str
    fmt: str = "coco"
    val_fraction: float = 0.1
    test_fraction: float = 0.1
    images_root: str | None = None  # None: LOCAL_FILES_DOCUMENT_ROOT when set


def online_images(client: LabelStudioClient, images_root: str | Path | None) -> ImageSource:
    """Images from this machine when found there, else from the server (the key goes only to the server)."""
    local = offline_images(images_root)

    def get(task: dict[str, Any], url: str) -> Path | bytes:
        if images_root is not None and image_url_kind(url) in ("local-files", "upload", "path"):
            try:
                return local(task, url)
            except ImageMissingError:
                pass
        try:
            return client.download(url)
        except SemmapError as err:
            raise ImageMissingError(f"task {task.get('id')}: image {url} could not be fetched: {err}") from err

    return get


def pull_dataset(client: LabelStudioClient, out: str | Path, spec: PullSpec) -> tuple[ConvertResult, dict[str, Any]]:
    """Export the project and write the dataset; returns the conversion summary and the project.

    Raises:
        ProjectNotFoundError: no project with that title.
        LabelStudioError: the export failed.
        ImageMissingError: a labelled task's image is neither here nor on the server.
    """
    project = client.project(spec.project)
    pid = int(project["id"])
    cfg = parse_label_config(str(project.get("label_config", "")), f"{client.url} project {spec.project!r}")
    raw = client.export(pid)
    tasks = json.loads(raw)
    root = spec.images_root if spec.images_root is not None else os.environ.get("LOCAL_FILES_DOCUMENT_ROOT")
    source = {
        "command": "pull",
        "url": client.url,
        "project": str(project.get("title")),
        "project_id": pid,
        "label_config": cfg.xml() if not project.get("label_config") else str(project["label_config"]),
    }
    res = convert_tasks(
        tasks,
        out,
        ConvertSpec(spec.fmt, spec.val_fraction, spec.test_fraction, cfg.labels),
        online_images(client, root),
        raw_export=raw,
        source=source,
        data_key=cfg.data_key,
    )
    return res, project
