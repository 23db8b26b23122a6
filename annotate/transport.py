"""Talking HTTP to a Label Studio server (plain ``requests``): auth, retries and one-line errors.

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
import re
import time
from collections.abc import Callable
from typing import Any, Self
from urllib.parse import urlsplit

import requests
import requests.auth

from annotate.errors import LabelStudioAuthError, LabelStudioError, LabelStudioUnreachableError
from toolkit.errors import UsageError

__all__ = ["Transport", "key_kind"]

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


# Key-shaped text in a server's answer: an Authorization value, a JWT, a long run of token characters.
_KEY_SHAPED = re.compile(r"(?i)\b(?:token|bearer|basic)\s+[\w.~+/=-]{16,}|\beyJ[\w-]+\.[\w-]+(?:\.[\w-]*)?|[A-Za-z0-9_+/=-]{24,}")


def _redacted(m: re.Match[str]) -> str:
    t = m.group(0)
    if len(t.split()) > 1 or t.startswith("eyJ"):  # "Token ...", "Bearer ...", a JWT
        return "<redacted>"
    # A long run is a key when it mixes letters and digits (a 40-hex legacy token, base64), not when
    # it is a name such as LOCAL_FILES_DOCUMENT_ROOT or a path.
    return "<redacted>" if any(c.isdigit() for c in t) and any(c.isalpha() for c in t) and "/" not in t.strip("/") else t


def redact(text: str, secrets: tuple[str, ...] = ()) -> str:
    """``text`` with every secret and anything key-shaped (``Token ...``, ``Bearer ...``, JWTs, runs
    of 24 or more letters and digits mixed) replaced by ``<redacted>``: a server may echo the
    request's Authorization header in its error body, and semmap prints that body."""
    for sec in secrets:
        if sec:
            text = text.replace(sec, "<redacted>")
    return _KEY_SHAPED.sub(_redacted, text)


def _detail(resp: requests.Response, secrets: tuple[str, ...] = ()) -> str:
    """The server's reason in one line: its ``detail`` plus any validation errors, else the body's
    start; secrets and key-shaped text redacted (:func:`redact`)."""
    try:
        body = resp.json()
    except ValueError:
        text = " ".join(resp.text.split())
        return redact(text[:200] or resp.reason or "", secrets)
    if isinstance(body, dict):
        parts = [str(body.get("detail") or "")]
        errs = body.get("validation_errors")
        if errs:
            parts.append(json.dumps(errs, separators=(",", ":"))[:400])
        return redact(": ".join(p for p in parts if p) or json.dumps(body)[:200], secrets)
    return redact(json.dumps(body)[:200], secrets)


class Transport:
    """The HTTP side of a :class:`~annotate.client.LabelStudioClient`: auth, retries, one-line errors.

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

    def __enter__(self) -> Self:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    # ------------------------------------------------------------------------------------------ auth
    def _refresh_access(self) -> None:
        resp = self._send("POST", "/api/token/refresh/", json={"refresh": self._key}, auth=False)
        if resp.status_code in (400, 401, 403):
            raise LabelStudioAuthError(
                f"{self.url}: the personal access token was refused ({_detail(resp, self._secrets())}); create a new one in "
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

    def _secrets(self) -> tuple[str, ...]:
        """What must never be printed: the key and the access token it was exchanged for."""
        return tuple(v for v in (self._key, getattr(self, "_access", None)) if isinstance(v, str) and v)

    def _check(self, resp: requests.Response, method: str, path: str) -> None:
        code = resp.status_code
        if code < 300:
            return
        detail = _detail(resp, self._secrets())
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
