"""A small client for Label Studio's REST API: projects, tasks, predictions, storages, exports.

The HTTP side (the two kinds of API key, retries with back-off, one-line errors) is
:class:`annotate.transport.Transport`; this class adds the API calls semmap makes.
"""

from __future__ import annotations

import json
import logging
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any
from urllib.parse import urljoin, urlsplit

from annotate.errors import LabelStudioError, ProjectNotFoundError
from annotate.transport import Transport, key_kind

__all__ = ["LabelStudioClient", "key_kind"]

log = logging.getLogger(__name__)


class LabelStudioClient(Transport):
    """Talks to one Label Studio server (see :class:`~annotate.transport.Transport` for the arguments)."""

    # ------------------------------------------------------------------------------------------ API
    def whoami(self) -> dict[str, Any]:
        """The key's user (checks the URL and the key)."""
        return dict(self.request("GET", "/api/current-user/whoami"))

    def version(self) -> str:
        """The server's Label Studio release, e.g. ``1.23.2`` (``?`` when it does not say)."""
        body = self.request("GET", "/api/version/")
        return str((body or {}).get("release", "?")) if isinstance(body, dict) else "?"

    def find_project(self, title: str) -> dict[str, Any] | None:
        """The project titled exactly ``title``, or ``None``.

        Raises:
            ProjectNotFoundError: several projects have that title.
        """
        found: list[dict[str, Any]] = []
        page = 1
        while True:
            body = self.request("GET", "/api/projects/", params={"title": title, "page": page, "page_size": 100})
            results = body.get("results", []) if isinstance(body, dict) else list(body or [])
            found.extend(p for p in results if p.get("title") == title)
            if not isinstance(body, dict) or not body.get("next") or not results:
                break
            page += 1
        if len(found) > 1:
            ids = ", ".join(str(p["id"]) for p in found)
            raise ProjectNotFoundError(f"{self.url}: {len(found)} projects are titled {title!r} (ids {ids}); rename all but one")
        return found[0] if found else None

    def project(self, title: str) -> dict[str, Any]:
        """The project titled ``title``.

        Raises:
            ProjectNotFoundError: no project has that title (the message lists the ones there are).
        """
        p = self.find_project(title)
        if p is None:
            body = self.request("GET", "/api/projects/", params={"page_size": 20})
            titles = [q.get("title", "") for q in (body.get("results", []) if isinstance(body, dict) else [])]
            there = ", ".join(repr(t) for t in titles) or "none"
            raise ProjectNotFoundError(f"{self.url}: no project titled {title!r} (projects: {there})")
        return p

    def create_project(self, title: str, label_config: str, description: str = "") -> dict[str, Any]:
        """Create a project with a labelling config."""
        body = {"title": title, "label_config": label_config, "description": description}
        return dict(self.request("POST", "/api/projects/", json=body))

    def update_project(self, project_id: int, **fields: Any) -> dict[str, Any]:
        """PATCH project fields (``label_config``, ``model_version``, ...)."""
        return dict(self.request("PATCH", f"/api/projects/{project_id}/", json=fields))

    def tasks(self, project_id: int, page_size: int = 100) -> Iterator[dict[str, Any]]:
        """Every task of a project with its annotations and predictions (``fields=all``), page by page."""
        page, seen = 1, 0
        while True:
            resp = self._send(
                "GET", "/api/tasks/", params={"project": project_id, "fields": "all", "page": page, "page_size": page_size}
            )
            if resp.status_code == 404 and page > 1:  # Label Studio answers 404 "Invalid page." past the end
                resp.close()
                return
            self._check(resp, "GET", "/api/tasks/")
            body = self._json(resp, "GET", "/api/tasks/")
            resp.close()
            batch = body.get("tasks", []) if isinstance(body, dict) else []
            yield from batch
            seen += len(batch)
            total = int(body.get("total", seen)) if isinstance(body, dict) else seen
            if not batch or seen >= total:
                return
            page += 1

    def import_tasks(self, project_id: int, tasks: list[dict[str, Any]]) -> list[int]:
        """Create tasks (with their predictions); returns the new task ids in order."""
        body = self.request("POST", f"/api/projects/{project_id}/import", params={"return_task_ids": "true"}, json=tasks)
        ids = body.get("task_ids") if isinstance(body, dict) else None
        if ids is None or len(ids) != len(tasks):
            raise LabelStudioError(f"{self.url}: importing {len(tasks)} tasks into project {project_id} returned {ids!r}")
        return [int(i) for i in ids]

    def upload_files(self, project_id: int, paths: list[Path]) -> list[str]:
        """Upload image files to the server (without creating tasks); returns their ``/data/upload/...`` URLs."""
        handles = [p.open("rb") for p in paths]
        try:
            # one form field per file: Label Studio keeps only the last file of a repeated field name
            files = [
                (f"file{k}", (p.name, fh, "application/octet-stream"))
                for k, (p, fh) in enumerate(zip(paths, handles, strict=True))
            ]
            body = self.request("POST", f"/api/projects/{project_id}/import", params={"commit_to_project": "false"}, files=files)
        finally:
            for fh in handles:
                fh.close()
        ids = body.get("file_upload_ids") if isinstance(body, dict) else None
        if not ids or len(ids) != len(paths):
            raise LabelStudioError(f"{self.url}: uploading {len(paths)} files to project {project_id} returned {ids!r}")
        listed = self.request("GET", f"/api/projects/{project_id}/file-uploads", params={"ids": json.dumps(ids)})
        by_id = {int(f["id"]): str(f["file"]) for f in listed or []}
        missing = [i for i in ids if int(i) not in by_id]
        if missing:
            raise LabelStudioError(f"{self.url}: uploaded files {missing} are not listed by project {project_id}")
        return ["/data/" + by_id[int(i)].lstrip("/") for i in ids]

    def import_predictions(self, project_id: int, predictions: list[dict[str, Any]]) -> int:
        """Attach predictions (``{task, model_version, score, result}``) to existing tasks; returns how many."""
        body = self.request("POST", f"/api/projects/{project_id}/import/predictions", json=predictions)
        return int((body or {}).get("created", len(predictions))) if isinstance(body, dict) else len(predictions)

    def local_storages(self, project_id: int) -> list[dict[str, Any]]:
        """The project's local-files import storages."""
        return list(self.request("GET", "/api/storages/localfiles/", params={"project": project_id}) or [])

    def create_local_storage(self, project_id: int, path: str, title: str) -> dict[str, Any]:
        """Add a local-files import storage (the server checks ``path`` lies under its document root)."""
        body = {"project": project_id, "path": path, "title": title, "use_blob_urls": False, "regex_filter": None}
        return dict(self.request("POST", "/api/storages/localfiles/", json=body))

    def create_annotation(self, task_id: int, result: list[dict[str, Any]], **fields: Any) -> dict[str, Any]:
        """Submit an annotation (what a labeller's *Submit* does)."""
        return dict(self.request("POST", f"/api/tasks/{task_id}/annotations/", json={"result": result, **fields}))

    def export(self, project_id: int, poll_s: float = 0.5, wait_s: float = 600.0) -> bytes:
        """Every task of the project in Label Studio's JSON export format, with full predictions (raw bytes).

        Makes an export snapshot (the plain ``/export`` endpoint gives predictions as ids only),
        waits for it, downloads it and deletes the snapshot from the server.

        Raises:
            LabelStudioError: the export failed, timed out or is not a JSON task list.
        """
        body = {
            "title": "semmap annotate pull",
            "serialization_options": {
                "predictions": {"only_id": False},
                "drafts": {"only_id": True},
                "annotations__completed_by": {"only_id": True},
            },
            "task_filter_options": {"only_with_annotations": False},
            "annotation_filter_options": {"usual": True, "ground_truth": True, "skipped": True},
        }
        snap = self.request("POST", f"/api/projects/{project_id}/exports/", json=body)
        eid = int(snap["id"])
        deadline = time.monotonic() + wait_s
        path = f"/api/projects/{project_id}/exports/{eid}/download"
        try:
            while snap.get("status") not in ("completed", "failed"):
                if time.monotonic() > deadline:
                    raise LabelStudioError(f"{self.url}: export {eid} of project {project_id} not ready after {wait_s:.0f} s")
                self._sleep(poll_s)
                snap = self.request("GET", f"/api/projects/{project_id}/exports/{eid}")
            if snap["status"] == "failed":
                raise LabelStudioError(f"{self.url}: export {eid} of project {project_id} failed on the server")
            resp = self._send("GET", path, params={"exportType": "JSON"})
            try:
                self._check(resp, "GET", path)
                raw = resp.content
            finally:
                resp.close()
        finally:
            try:
                self.request("DELETE", f"/api/projects/{project_id}/exports/{eid}")
            except LabelStudioError as err:  # a leftover snapshot costs disk only
                log.info("could not delete export snapshot %s: %s", eid, err)
        try:
            data = json.loads(raw)
        except ValueError:
            data = None
        if not isinstance(data, list):
            raise LabelStudioError(f"{self.url}: the export of project {project_id} is not a JSON task list")
        return raw

    def download(self, url: str) -> bytes:
        """Bytes of a task's media URL; the key is sent only to this server, never to another host."""
        full = urljoin(self.url + "/", url)
        same = urlsplit(full).netloc == urlsplit(self.url).netloc
        resp = self._send("GET", full, auth=same)
        try:
            self._check(resp, "GET", url)
            return resp.content
        finally:
            resp.close()
