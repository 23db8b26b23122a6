"""A small client for Label Studio's REST API (plain ``requests``), with auth, retries and one-line errors.

Keys: Label Studio 1.23 has two kinds of API key, and :func:`key_kind` tells them apart.
- A **personal access token** is a JWT refresh token (``token_type: refresh``). It is exchanged at
  ``POST /api/token/refresh/`` for a short-lived access token (5 minutes on 1.23), sent as
  ``Authorization: Bearer <access>``. When the access token expires, the client refreshes it once
  and repeats the request.
- A **legacy token** (40 hex characters) is sent as ``Authorization: Token <key>``. Organisations
  can switch legacy tokens off; the server then answers 401 and says so.

The key is held in memory only: it never goes into a URL, a log record or an error message, and
``repr`` does not show it.

Retries: connection failures, timeouts and HTTP 429/500/502/503/504 are retried with exponential
back-off (``backoff_s`` x 2^n, at most 30 s, or the server's ``Retry-After``). Requests that create
something (POST) are repeated only when the server surely did not act on them: the connection was
never made, or it answered 429/503. Everything else ends in one clear :mod:`annotate.errors` line.
"""

from __future__ import annotations

import base64
import contextlib
import json
import logging
import time
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any
from urllib.parse import urljoin, urlsplit

import requests
import requests.auth

from annotate.errors import LabelStudioAuthError, LabelStudioError, LabelStudioUnreachableError, ProjectNotFoundError
from toolkit.errors import UsageError

__all__ = ["LabelStudioClient", "key_kind"]

log = logging.getLogger(__name__)

_RETRY_STATUS = {429, 500, 502, 503, 504}
_RETRY_STATUS_UNSAFE = {429, 503}  # the server says it did not process the request
_MAX_BACKOFF_S = 30.0


def key_kind(key: str) -> str:
    """``personal`` for a personal access token (a JWT refresh token), else ``legacy``."""
    parts = key.split(".")
    if len(parts) == 3:
        try:
            payload = json.loads(base64.urlsafe_b64decode(parts[1] + "=" * (-len(parts[1]) % 4)))
        except (ValueError, UnicodeDecodeError):
            return "legacy"
        if isinstance(payload, dict) and payload.get("token_type") == "refresh":
            return "personal"
    return "legacy"


class _HeaderAuth(requests.auth.AuthBase):
    """Sets the Authorization header (or none); being explicit auth, it keeps requests from using .netrc."""

    def __init__(self, headers: dict[str, str]) -> None:
        self._headers = headers

    def __call__(self, r: requests.PreparedRequest) -> requests.PreparedRequest:
        r.headers.update(self._headers)
        return r

    def __repr__(self) -> str:
        return "_HeaderAuth(<hidden>)"


def _detail(resp: requests.Response) -> str:
    """The server's reason in one line: its ``detail`` plus any validation errors, else the body's start."""
    try:
        body = resp.json()
    except ValueError:
        text = " ".join(resp.text.split())
        return text[:200] or resp.reason or ""
    if isinstance(body, dict):
        parts = [str(body.get("detail") or "")]
        errs = body.get("validation_errors")
        if errs:
            parts.append(json.dumps(errs, separators=(",", ":"))[:400])
        return ": ".join(p for p in parts if p) or json.dumps(body)[:200]
    return json.dumps(body)[:200]


class LabelStudioClient:
    """Talks to one Label Studio server.

    Args:
        url: server root, e.g. ``http://127.0.0.1:8080`` (a trailing slash is fine).
        api_key: personal access token or legacy token.
        timeout_s: read timeout of one request (the connect timeout is 10 s).
        retries: how many times a transient failure is retried.
        backoff_s: first back-off; it doubles per retry.
        sleep: waits between retries (tests pass a recorder).

    Raises:
        UsageError: the URL is not http(s) or the key is empty.
    """

    def __init__(
        self,
        url: str,
        api_key: str | None,
        *,
        timeout_s: float = 120.0,
        retries: int = 4,
        backoff_s: float = 0.5,
        sleep: Callable[[float], None] = time.sleep,
    ) -> None:
        parts = urlsplit(url)
        if parts.scheme not in ("http", "https") or not parts.netloc:
            raise UsageError(f"Label Studio address {url!r}: not an http:// or https:// server address")
        if not api_key or not api_key.strip():
            raise LabelStudioAuthError(
                f"{url}: no API key: give a personal access token or legacy token (Label Studio: Account & Settings)"
            )
        self.url = url.rstrip("/")
        self._key = api_key.strip()
        self.key_kind = key_kind(self._key)
        self._access: str | None = None
        self.timeout = (10.0, float(timeout_s))
        self.retries = int(retries)
        self.backoff_s = float(backoff_s)
        self._sleep = sleep
        self._http = requests.Session()
        # Proxies from the environment are honoured, except for a server on this machine; .netrc
        # never replaces the key because every request carries its own auth (_HeaderAuth).
        self._http.trust_env = parts.hostname not in ("127.0.0.1", "localhost", "::1")
        self.requests_made = 0

    def __repr__(self) -> str:
        return f"LabelStudioClient({self.url!r}, key={self.key_kind} token)"

    def close(self) -> None:
        """Close the HTTP connections."""
        self._http.close()

    def __enter__(self) -> LabelStudioClient:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    # ------------------------------------------------------------------------------------------ auth
    def _refresh_access(self) -> None:
        resp = self._send("POST", "/api/token/refresh/", json={"refresh": self._key}, auth=False)
        if resp.status_code in (400, 401, 403):
            raise LabelStudioAuthError(
                f"{self.url}: the personal access token was refused ({_detail(resp)}); create a new one in "
                "Account & Settings and set LABEL_STUDIO_API_KEY"
            )
        if resp.status_code == 404:
            raise LabelStudioAuthError(
                f"{self.url}: the key looks like a personal access token but this server has no /api/token/refresh/ "
                "(Label Studio older than 1.17?); use a legacy token"
            )
        body = self._json(resp, "POST", "/api/token/refresh/")
        access = body.get("access") if isinstance(body, dict) else None
        if not access:
            raise LabelStudioError(f"{self.url}: /api/token/refresh/ answered without an access token")
        self._access = str(access)

    def _auth_headers(self) -> dict[str, str]:
        if self.key_kind == "legacy":
            return {"Authorization": f"Token {self._key}"}
        if self._access is None:
            self._refresh_access()
        return {"Authorization": f"Bearer {self._access}"}

    # ------------------------------------------------------------------------------------------ transport
    def _full(self, path: str) -> str:
        return path if path.startswith(("http://", "https://")) else self.url + "/" + path.lstrip("/")

    def _once(self, method: str, path: str, auth: bool, files: Any, **kw: Any) -> requests.Response:
        headers = self._auth_headers() if auth else {}
        if files is not None:  # a retried upload starts its files again
            for _, (_, fh, _) in files:
                fh.seek(0)
        self.requests_made += 1
        return self._http.request(
            method,
            self._full(path),
            files=files,
            headers={"Accept": "application/json"},
            auth=_HeaderAuth(headers),
            timeout=self.timeout,
            allow_redirects=False,
            **kw,
        )

    def _send(
        self,
        method: str,
        path: str,
        *,
        params: dict[str, Any] | None = None,
        json: Any = None,
        files: Any = None,
        auth: bool = True,
    ) -> requests.Response:
        """One request with retries of transient failures; returns the final response (any status)."""
        safe = method in ("GET", "HEAD", "DELETE", "PATCH", "PUT")
        attempt, refreshed = 0, False
        while True:
            try:
                resp = self._once(method, path, auth, files, params=params, json=json)
            except (requests.ConnectionError, requests.Timeout) as err:
                text = repr(err)
                never_sent = isinstance(err, requests.ConnectTimeout) or "NewConnectionError" in text
                if attempt < self.retries and (safe or never_sent):
                    self._wait(attempt, None, f"{method} {path}: {type(err).__name__}")
                    attempt += 1
                    continue
                if isinstance(err, requests.Timeout):
                    reason = "timed out"
                elif "refused" in text.lower():
                    reason = "connection refused"
                elif "NameResolution" in text or "getaddrinfo" in text:
                    reason = "unknown host"
                else:
                    reason = "connection failed"
                tries = f" after {attempt + 1} tries" if attempt else ""
                raise LabelStudioUnreachableError(
                    f"{self.url}: cannot reach Label Studio ({reason}{tries}); is the server running at that address?"
                ) from None
            retry_set = _RETRY_STATUS if safe else _RETRY_STATUS_UNSAFE
            if resp.status_code in retry_set and attempt < self.retries:
                self._wait(attempt, resp.headers.get("Retry-After"), f"{method} {path}: HTTP {resp.status_code}")
                resp.close()
                attempt += 1
                continue
            if resp.status_code == 401 and auth and self.key_kind == "personal" and not refreshed:
                # the access token expired: exchange the personal token again, once
                resp.close()
                self._access, refreshed = None, True
                continue
            return resp

    def _wait(self, attempt: int, retry_after: str | None, what: str) -> None:
        delay = min(_MAX_BACKOFF_S, self.backoff_s * (2**attempt))
        if retry_after:
            with contextlib.suppress(ValueError):  # an HTTP date instead of seconds: keep the back-off
                delay = min(_MAX_BACKOFF_S, max(0.0, float(retry_after)))
        log.info("%s: retrying in %.1f s", what, delay)
        self._sleep(delay)

    def _json(self, resp: requests.Response, method: str, path: str) -> Any:
        if not resp.content:
            return None
        try:
            return resp.json()
        except ValueError:
            kind = resp.headers.get("Content-Type", "?").split(";")[0]
            raise LabelStudioError(
                f"{self.url}: {method} {path} answered {kind}, not JSON: is that address a Label Studio server?"
            ) from None

    def _check(self, resp: requests.Response, method: str, path: str) -> None:
        code = resp.status_code
        if code < 300:
            return
        detail = _detail(resp)
        if code == 401:
            how = "a personal access token" if self.key_kind == "personal" else "a legacy token (40 hex characters)"
            raise LabelStudioAuthError(f"{self.url}: the API key was refused ({detail}); it was read as {how}: check the key")
        if code == 403:
            raise LabelStudioAuthError(f"{self.url}: {method} {path} is not allowed for this key's user ({detail})")
        if 300 <= code < 400:
            raise LabelStudioError(
                f"{self.url}: {method} {path} was redirected to {resp.headers.get('Location', '?')}: is that address the server root?"
            )
        if code == 404:
            raise LabelStudioError(f"{self.url}: {method} {path}: not found ({detail})")
        if code >= 500 or code == 429:
            tries = f" after {self.retries + 1} tries" if self.retries else ""
            raise LabelStudioError(f"{self.url}: {method} {path} failed with HTTP {code}{tries} ({detail})")
        raise LabelStudioError(f"{self.url}: {method} {path} was rejected (HTTP {code}: {detail})")

    def request(self, method: str, path: str, **kw: Any) -> Any:
        """Send a request; return its JSON body (``None`` when empty).

        Raises:
            LabelStudioUnreachableError: no connection after the retries.
            LabelStudioAuthError: the key was refused.
            LabelStudioError: any other failure status, or an answer that is not JSON.
        """
        resp = self._send(method, path, **kw)
        try:
            self._check(resp, method, path)
            return self._json(resp, method, path)
        finally:
            resp.close()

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
