"""The Label Studio client against a scripted HTTP server on loopback: retries and back-off, auth, one-line errors."""

from __future__ import annotations

import base64
import json
import logging
import socket
from collections.abc import Iterator
from typing import Any

import pytest
from click.testing import CliRunner
from loopback_http import Answer, LoopbackServer, Request

from annotate.client import LabelStudioClient
from annotate.errors import LabelStudioAuthError, LabelStudioError, LabelStudioUnreachableError
from toolkit.cli.main import cli

LEGACY = "0123456789abcdef0123456789abcdef01234567"


def _pat() -> str:
    def enc(d: dict[str, object]) -> str:
        return base64.urlsafe_b64encode(json.dumps(d).encode()).decode().rstrip("=")

    return f"{enc({'alg': 'HS256'})}.{enc({'token_type': 'refresh', 'user_id': '1'})}.sig"


PAT = _pat()


class Scripted:
    """Answers each ``(method, path)`` from a queue of ``(status, body, headers)``; the last answer repeats."""

    def __init__(self) -> None:
        self.script: dict[tuple[str, str], list[tuple[int, Any, dict[str, str]]]] = {}
        self.seen: list[dict[str, Any]] = []
        self.server = LoopbackServer(self._answer)
        self.url = self.server.url

    def _answer(self, req: Request) -> Answer:
        path = req.path.split("?", 1)[0]
        self.seen.append({"method": req.method, "path": path, "headers": req.headers, "body": req.body})
        queue = self.script.get((req.method, path)) or [(404, {"detail": "Not found."}, {})]
        status, payload, headers = queue.pop(0) if len(queue) > 1 else queue[0]
        raw = payload.encode() if isinstance(payload, str) else json.dumps(payload).encode()
        headers = dict(headers)
        content_type = headers.pop("Content-Type", "application/json")
        return Answer(status, raw, [("Content-Type", content_type), *headers.items()])

    def on(self, method: str, path: str, *answers: tuple[int, Any] | tuple[int, Any, dict[str, str]]) -> None:
        self.script[(method, path)] = [(a[0], a[1], dict(a[2]) if len(a) > 2 else {}) for a in answers]  # type: ignore[misc]

    def calls(self, method: str, path: str) -> int:
        return sum(1 for s in self.seen if (s["method"], s["path"]) == (method, path))


@pytest.fixture
def stub() -> Iterator[Scripted]:
    s = Scripted()
    with s.server:
        yield s


def client(stub: Scripted, key: str = LEGACY, retries: int = 2) -> tuple[LabelStudioClient, list[float]]:
    waits: list[float] = []
    return LabelStudioClient(stub.url, key, retries=retries, backoff_s=0.5, sleep=waits.append), waits


def test_transient_errors_are_retried_with_exponential_backoff(stub: Scripted) -> None:
    stub.on("GET", "/api/current-user/whoami", (503, {"detail": "busy"}), (502, "bad gateway"), (200, {"id": 1}))
    c, waits = client(stub)
    assert c.whoami() == {"id": 1}
    assert waits == [0.5, 1.0] and stub.calls("GET", "/api/current-user/whoami") == 3
    assert stub.seen[0]["headers"]["Authorization"] == f"Token {LEGACY}"


def test_retry_after_is_honoured_and_exhausted_retries_give_one_line(stub: Scripted) -> None:
    stub.on("GET", "/api/projects/", (429, {"detail": "slow down"}, {"Retry-After": "3"}), (500, {"detail": "boom"}))
    c, waits = client(stub, retries=2)
    with pytest.raises(LabelStudioError, match=r"GET /api/projects/ failed with HTTP 500 after 3 tries \(boom\)$"):
        c.find_project("lab")
    assert waits == [3.0, 1.0]


def test_a_create_is_not_repeated_unless_the_server_refused_it(stub: Scripted) -> None:
    stub.on("POST", "/api/projects/", (500, {"detail": "half done?"}))
    c, waits = client(stub)
    with pytest.raises(LabelStudioError, match="POST /api/projects/ failed with HTTP 500"):
        c.create_project("lab", "<View/>")
    assert stub.calls("POST", "/api/projects/") == 1 and waits == []
    stub.on("POST", "/api/projects/", (503, {"detail": "maintenance"}), (201, {"id": 4, "title": "lab"}))
    assert c.create_project("lab", "<View/>")["id"] == 4
    assert stub.calls("POST", "/api/projects/") == 3 and waits == [0.5]


def test_personal_access_token_is_exchanged_and_refreshed_once(stub: Scripted) -> None:
    stub.on("POST", "/api/token/refresh/", (200, {"access": "acc-1"}), (200, {"access": "acc-2"}))
    stub.on("GET", "/api/current-user/whoami", (401, {"detail": "Given token not valid for any token type"}), (200, {"id": 7}))
    c, _ = client(stub, key=PAT)
    assert c.whoami() == {"id": 7}
    auths = [s["headers"].get("Authorization") for s in stub.seen if s["path"] == "/api/current-user/whoami"]
    assert auths == ["Bearer acc-1", "Bearer acc-2"]
    refresh = [json.loads(s["body"]) for s in stub.seen if s["path"] == "/api/token/refresh/"]
    assert refresh == [{"refresh": PAT}, {"refresh": PAT}]
    assert all(PAT not in str(s["headers"]) for s in stub.seen)


def test_refused_keys_give_one_line_without_the_key(stub: Scripted, caplog: pytest.LogCaptureFixture) -> None:
    stub.on("POST", "/api/token/refresh/", (401, {"detail": "Token is invalid", "code": "token_not_valid"}))
    stub.on("GET", "/api/projects/", (401, {"detail": "Invalid token."}))
    caplog.set_level(logging.DEBUG)
    c, _ = client(stub, key=PAT)
    with pytest.raises(LabelStudioAuthError, match=r"personal access token was refused \(Token is invalid\)"):
        c.project("lab")
    c2, _ = client(stub)
    with pytest.raises(LabelStudioAuthError, match=r"the API key was refused \(Invalid token.\); it was read as a legacy token"):
        c2.project("lab")
    for key in (PAT, LEGACY):
        r = CliRunner().invoke(
            cli,
            ["-vv", "annotate", "pull", "--url", stub.url, "--project", "lab", "--out", "x"],
            env={"LABEL_STUDIO_API_KEY": key},
        )
        assert r.exit_code == 2
        lines = r.output.strip().splitlines()
        assert lines[-1].startswith(f"Error: {stub.url}: the ") and "refused" in lines[-1]
        assert key not in r.output
    assert PAT not in caplog.text and LEGACY not in caplog.text


def test_a_server_echoing_the_key_in_its_error_body_does_not_get_it_printed(stub: Scripted) -> None:
    """Issue 16: a 401 body that repeats the Authorization header printed the key."""
    stub.on("GET", "/api/projects/", (401, {"detail": f"bad credentials: Token {LEGACY}"}))
    stub.on(
        "GET",
        "/api/version/",
        (500, f"<html>upstream said: Authorization=Token {LEGACY}; retry</html>", {"Content-Type": "text/html"}),
    )
    c, _ = client(stub, retries=0)
    with pytest.raises(LabelStudioAuthError) as e:
        c.project("lab")
    assert LEGACY not in str(e.value) and "(bad credentials: Token <redacted>)" in str(e.value)
    with pytest.raises(LabelStudioError) as e2:
        c.version()
    assert LEGACY not in str(e2.value) and "<redacted>" in str(e2.value)
    # The key is hidden even where it is not key-shaped text on its own (a short legacy-looking key).
    stub.on("GET", "/api/projects/", (401, {"detail": "you sent abcdef0123"}))
    c3 = LabelStudioClient(stub.url, "abcdef0123", retries=0)
    with pytest.raises(LabelStudioAuthError) as e3:
        c3.project("lab")
    assert "abcdef0123" not in str(e3.value)


def test_unreachable_server_and_a_server_that_is_not_label_studio(stub: Scripted) -> None:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]  # closed again at once: nothing listens there
    waits: list[float] = []
    c = LabelStudioClient(f"http://127.0.0.1:{port}", LEGACY, retries=2, backoff_s=0.5, sleep=waits.append)
    with pytest.raises(LabelStudioUnreachableError, match=r"cannot reach Label Studio \(connection refused after 3 tries\)"):
        c.whoami()
    assert waits == [0.5, 1.0]
    stub.on("GET", "/api/projects/", (200, "<html>a web page</html>", {"Content-Type": "text/html"}))
    c2, _ = client(stub)
    with pytest.raises(LabelStudioError, match="answered text/html, not JSON: is that address a Label Studio server"):
        c2.find_project("lab")


def test_unreachable_pull_is_one_line_with_exit_1(tmp_path: Any) -> None:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    r = CliRunner().invoke(
        cli,
        [
            "annotate",
            "pull",
            "--url",
            f"http://127.0.0.1:{port}",
            "--project",
            "lab",
            "--out",
            str(tmp_path / "d"),
            "--retries",
            "0",
        ],
        env={"LABEL_STUDIO_API_KEY": LEGACY},
    )
    assert r.exit_code == 1
    assert r.output.strip().splitlines() == [
        f"Error: http://127.0.0.1:{port}: cannot reach Label Studio (connection refused); is the server running at that address?"
    ]


def test_missing_key_is_a_usage_error(tmp_path: Any) -> None:
    r = CliRunner().invoke(
        cli,
        ["annotate", "pull", "--url", "http://127.0.0.1:9", "--project", "lab", "--out", str(tmp_path)],
        env={"LABEL_STUDIO_API_KEY": ""},
    )
    assert r.exit_code == 2 and "no API key: set LABEL_STUDIO_API_KEY" in r.output
