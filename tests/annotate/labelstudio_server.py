"""A real Label Studio server for the tests, and an HTTP proxy in front of it that can inject faults.

The server runs from its own virtualenv (``make labelstudio`` installs it into ``.venv-labelstudio``;
``SEMMAP_LABEL_STUDIO`` names its ``label-studio`` executable), never from semmap's. It listens on
loopback on a free port, keeps everything in a temporary folder, and is stopped by its process id.
Facts it relies on (Label Studio 1.23.2):
- ``SENTRY_DSN`` must be set empty, or sentry-sdk 3.x stops the start ("Unknown option 'send_default_pii'");
- ``--internal-host 127.0.0.1`` binds loopback (``--host`` only sets the URL it writes into tasks);
- legacy tokens are off by default: ``--enable-legacy-api-token`` turns them on, and ``--user-token``
  sets the admin's (40 hex characters);
- local files are served only with ``LOCAL_FILES_SERVING_ENABLED=true`` and ``LOCAL_FILES_DOCUMENT_ROOT``;
- ``LABEL_STUDIO_BASE_DATA_DIR`` keeps it out of ``~/.local/share/label-studio``;
  ``LATEST_VERSION_CHECK=false`` and ``COLLECT_ANALYTICS=false`` keep it off the network;
- ``CI`` is taken out of its environment: Label Studio reads ``CI=true`` as its own test setting.
"""

from __future__ import annotations

import os
import secrets
import socket
import subprocess
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import pytest
import requests
from loopback_http import Answer, LoopbackServer, Request

ROOT = Path(__file__).resolve().parents[2]
DEFAULT_EXE = ROOT / ".venv-labelstudio" / "bin" / "label-studio"
START_TIMEOUT_S = 300.0


def label_studio_exe() -> Path:
    """The ``label-studio`` executable; skips the test outside CI when it is missing, fails it in CI."""
    exe = Path(os.environ.get("SEMMAP_LABEL_STUDIO") or DEFAULT_EXE)
    if not exe.is_file():
        msg = f"Label Studio server not installed at {exe} (run 'make labelstudio' or set SEMMAP_LABEL_STUDIO)"
        if os.environ.get("CI"):
            pytest.fail(msg + " - CI needs it")
        pytest.skip(msg)
    return exe


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


@dataclass
class LabelStudioServer:
    """A running server: its URL, the admin's legacy token, a personal access token and the document root."""

    url: str
    legacy_token: str
    personal_token: str
    document_root: Path
    data_dir: Path
    log: Path
    process: subprocess.Popen[bytes]
    start_seconds: float

    def headers(self) -> dict[str, str]:
        return {"Authorization": f"Token {self.legacy_token}"}

    def stop(self) -> None:
        """Stop the server by its process id (SIGTERM, then SIGKILL after 20 s)."""
        if self.process.poll() is None:
            self.process.terminate()
            try:
                self.process.wait(timeout=20)
            except subprocess.TimeoutExpired:
                self.process.kill()
                self.process.wait(timeout=20)


def start_server(exe: Path, workdir: Path) -> LabelStudioServer:
    """Start Label Studio on a free loopback port with its data in ``workdir``; wait until it answers."""
    data, root = workdir / "data", workdir / "files"
    data.mkdir(parents=True)
    root.mkdir(parents=True)
    port = free_port()
    token = secrets.token_hex(20)
    env = {
        **os.environ,
        "SENTRY_DSN": "",
        "FRONTEND_SENTRY_DSN": "",
        "LOCAL_FILES_SERVING_ENABLED": "true",
        "LOCAL_FILES_DOCUMENT_ROOT": str(root),
        "LABEL_STUDIO_BASE_DATA_DIR": str(data),
        "LATEST_VERSION_CHECK": "false",
        "COLLECT_ANALYTICS": "false",
    }
    env.pop("CI", None)  # Label Studio reads CI=true as its own CI and adds its migration linter app
    log = workdir / "server.log"
    cmd = [
        str(exe),
        "start",
        "--no-browser",
        "--internal-host",
        "127.0.0.1",
        "--port",
        str(port),
        "--data-dir",
        str(data),
        "--username",
        "labeller@example.com",
        "--password",
        # hex, not token_urlsafe: a password that starts with "-" is read by argparse as an option
        secrets.token_hex(12),
        "--user-token",
        token,
        "--enable-legacy-api-token",
        "--log-level",
        "WARNING",
    ]
    t0 = time.monotonic()
    with log.open("wb") as out:
        proc = subprocess.Popen(cmd, cwd=workdir, env=env, stdout=out, stderr=subprocess.STDOUT)
    url = f"http://127.0.0.1:{port}"
    while True:
        if proc.poll() is not None:
            tail = log.read_text(errors="replace")[-3000:]
            pytest.fail(f"Label Studio exited with {proc.returncode} while starting; log tail:\n{tail}")
        try:
            if requests.get(url + "/health", timeout=2).status_code == 200:
                break
        except requests.RequestException:
            pass
        if time.monotonic() - t0 > START_TIMEOUT_S:
            proc.terminate()
            pytest.fail(f"Label Studio did not answer within {START_TIMEOUT_S:.0f} s; see {log}")
        time.sleep(0.5)
    started = time.monotonic() - t0
    r = requests.post(url + "/api/token/", headers={"Authorization": f"Token {token}"}, timeout=30)
    if r.status_code != 201:
        proc.terminate()
        pytest.fail(f"could not create a personal access token: HTTP {r.status_code} {r.text[:300]}")
    return LabelStudioServer(url, token, r.json()["token"], root, data, log, proc, started)


class FaultProxy:
    """An HTTP proxy on loopback that forwards to ``target`` unless ``fault(method, path)`` returns a status.

    ``calls`` lists every ``(method, path)`` it saw.
    """

    def __init__(self, target: str, fault: Callable[[str, str], int | None]) -> None:
        self.target = target.rstrip("/")
        self.fault = fault
        self.calls: list[tuple[str, str]] = []
        self._server = LoopbackServer(self._answer)
        self.url = self._server.url

    def _answer(self, req: Request) -> Answer:
        self.calls.append((req.method, req.path))
        status = self.fault(req.method, req.path)
        if status is not None:
            return Answer(status, b'{"detail": "injected by the test proxy"}', [("Content-Type", "application/json")])
        headers = {k: v for k, v in req.headers.items() if k.lower() not in ("host", "content-length", "connection")}
        r = requests.request(
            req.method, self.target + req.path, headers=headers, data=req.body, timeout=120, allow_redirects=False
        )
        drop = ("transfer-encoding", "connection", "content-encoding", "content-length")
        return Answer(r.status_code, r.content, [(k, v) for k, v in r.headers.items() if k.lower() not in drop])

    def __enter__(self) -> FaultProxy:
        self._server.start()
        return self

    def __exit__(self, *exc: object) -> None:
        self._server.stop()
