"""What the report tests read a built report with: its tables checked against their sources, its
Markdown against its HTML, its figures as PNGs, and the page loaded in headless Chromium."""

from __future__ import annotations

import base64
import html.parser
import io
import json
import math
import os
import re
import shutil
import subprocess
import time
from pathlib import Path
from typing import Any

import pytest

from reports.collect import read_csv_rows

PNG_MAGIC = b"\x89PNG\r\n\x1a\n"


# ------------------------------------------------------------------------------------------------ readers
class _ReportParser(html.parser.HTMLParser):
    """The data tables (header and cells with their attributes), the sources table and the images."""

    def __init__(self) -> None:
        super().__init__(convert_charrefs=True)
        self.tables: list[dict[str, Any]] = []
        self.sources: dict[str, dict[str, str]] = {}
        self.images: list[dict[str, str]] = []
        self._table: dict[str, Any] | None = None
        self._cell: dict[str, Any] | None = None
        self._row: list[dict[str, Any]] | None = None
        self._in_sources = False
        self.refs_seen = 0

    def handle_starttag(self, tag: str, attrs: list[tuple[str, str | None]]) -> None:
        a = {k: v or "" for k, v in attrs}
        if tag == "table":
            cls = a.get("class", "")
            self._in_sources = cls == "sources"
            self._table = {"id": a.get("id"), "rows": []} if cls == "data" else None
        elif tag == "tr":
            self._row = []
            if self._in_sources and "data-id" in a:
                self.sources[a["data-id"]] = {"path": a["data-path"], "kind": a["data-kind"]}
        elif tag in ("td", "th") and self._table is not None and self._row is not None:
            self._cell = {"tag": tag, "attrs": a, "text": ""}
        elif tag == "img":
            self.images.append(a)

    def handle_data(self, data: str) -> None:
        if self._cell is not None:
            self._cell["text"] += data

    def handle_endtag(self, tag: str) -> None:
        if tag in ("td", "th") and self._cell is not None and self._row is not None:
            self._row.append(self._cell)
            self._cell = None
        elif tag == "tr" and self._table is not None and self._row is not None:
            self._table["rows"].append(self._row)
            self._row = None
        elif tag == "table":
            if self._table is not None:
                self.tables.append(self._table)
            self._table = None
            self._in_sources = False


def parse_report(path: Path) -> _ReportParser:
    p = _ReportParser()
    p.feed(path.read_text(encoding="utf-8"))
    return p


def load_source(src: dict[str, str]) -> Any:
    path = Path(src["path"])
    if src["kind"] == "json":
        return json.loads(path.read_text())
    if src["kind"] == "csv":
        return read_csv_rows(path)
    if src["kind"] == "checkpoint":
        import torch

        return json.loads(json.dumps(torch.load(path, map_location="cpu", weights_only=True)["meta"], default=str))
    if src["kind"] == "paper":
        from reports.paper_values import PAPER

        return PAPER
    raise AssertionError(f"unknown source kind {src['kind']}")


def lookup(data: Any, ptr: str) -> Any:
    """The value at a JSON pointer (the report's own resolver, RFC 6901)."""
    from reports.collect import resolve_pointer

    return resolve_pointer(data, ptr)


def shown(value: Any, fmt: str) -> str:
    if value is None:
        return "—"
    if isinstance(value, bool):
        return "yes" if value else "no"
    if fmt and isinstance(value, (int, float)):
        return format(value, fmt)
    return str(value)


def check_tables_against_sources(report_dir: Path) -> int:
    """Every data cell: its referenced values, combined by its operation, equal its data-value and
    print as its text; every cell holding a digit has references. Returns the number of cells checked."""
    rep = parse_report(report_dir / "report.html")
    assert rep.tables, "no data tables"
    cache: dict[str, Any] = {}
    checked = 0
    for t in rep.tables:
        for row in t["rows"]:
            for cell in row:
                if cell["tag"] != "td":
                    continue
                a, txt = cell["attrs"], cell["text"]
                if "data-refs" not in a:
                    assert not re.search(r"\d", txt), f"table {t['id']}: cell {txt!r} shows a number without a source"
                    continue
                vals = []
                for sid, ptr in json.loads(a["data-refs"]):
                    if sid not in cache:
                        cache[sid] = load_source(rep.sources[sid])
                    vals.append(lookup(cache[sid], ptr))
                op = a["data-op"]
                if op == "value":
                    v = vals[0]
                elif op == "sub":
                    v = vals[0] - vals[1]
                elif op == "div":
                    v = vals[0] / vals[1]
                else:
                    assert op == "sum", op
                    v = sum(vals)
                recorded = json.loads(a["data-value"])
                if op == "value":
                    assert recorded == v, f"table {t['id']}: {a['data-refs']} is {v!r} in the source, {recorded!r} in the report"
                else:
                    assert math.isclose(recorded, v, rel_tol=1e-12, abs_tol=1e-12), (t["id"], a["data-refs"], v, recorded)
                assert txt == shown(v, a["data-fmt"]), f"table {t['id']}: {txt!r} printed for {v!r} (format {a['data-fmt']!r})"
                checked += 1
    return checked


def markdown_tables(md: str) -> list[list[list[str]]]:
    out: list[list[list[str]]] = []
    cur: list[list[str]] = []
    for line in [*md.splitlines(), ""]:
        if line.startswith("|"):
            cells = [c.strip() for c in re.split(r"(?<!\\)\|", line.strip())[1:-1]]
            if all(re.fullmatch(r"-+", c) for c in cells):
                continue
            cur.append([c.replace("\\|", "|").removeprefix("**").removesuffix("**") for c in cells])
        elif cur:
            out.append(cur)
            cur = []
    return out


def check_markdown_matches_html(report_dir: Path) -> None:
    rep = parse_report(report_dir / "report.html")
    md = markdown_tables((report_dir / "report.md").read_text())
    assert md[-1][0] == ["id", "what", "file", "kind"]  # the sources table closes both
    html_tables = [[[c["text"] for c in row] for row in t["rows"]] for t in rep.tables]
    assert md[:-1] == html_tables


def png_size(data: bytes) -> tuple[int, int]:
    assert data[:8] == PNG_MAGIC and data[12:16] == b"IHDR"
    return int.from_bytes(data[16:20], "big"), int.from_bytes(data[20:24], "big")


def check_figures(report_dir: Path) -> dict[str, tuple[int, int]]:
    """Every <img> is a data: URI of a decodable PNG whose size matches its width/height and the
    figures/ file of the same name (byte for byte); no figure file is left unreferenced."""
    from PIL import Image

    rep = parse_report(report_dir / "report.html")
    sizes = {}
    for img in rep.images:
        src = img["src"]
        assert src.startswith("data:image/png;base64,"), src[:40]
        data = base64.b64decode(src.split(",", 1)[1])
        w, h = png_size(data)
        assert (w, h) == (int(img["width"]), int(img["height"]))
        with Image.open(io.BytesIO(data)) as im:
            im.load()
            assert im.size == (w, h)
        f = report_dir / img["data-file"]
        assert f.read_bytes() == data
        sizes[f.name] = (w, h)
    files = {p.name for p in (report_dir / "figures").glob("*.png")}
    assert files == set(sizes), files ^ set(sizes)
    return sizes


# ------------------------------------------------------------------------------------------------ chromium
def _chromium() -> str | None:
    for name in ("chromium", "chromium-browser", "google-chrome"):
        found = shutil.which(name)
        if found:
            return found
    return None


class _Cdp:
    """A DevTools client over Chromium's --remote-debugging-pipe (file descriptors 3 and 4, NUL-separated JSON)."""

    def __init__(self, exe: str, profile: Path) -> None:
        # The child's ends go above 9 first, so the shell's "3<&N 4>&M" cannot clobber one with the other.
        r_in, w_in = os.pipe()
        r_out, w_out = os.pipe()
        r_in, w_out = (self._high(fd) for fd in (r_in, w_out))
        self.stderr_path = profile.parent / "chromium-stderr.txt"
        args = [exe, "--headless", "--no-sandbox", "--disable-gpu", "--disable-dev-shm-usage", "--no-first-run",
                "--remote-debugging-pipe", f"--user-data-dir={profile}", "about:blank"]  # fmt: skip
        self.proc = subprocess.Popen(
            ["bash", "-c", f'exec "$0" "$@" 3<&{r_in} 4>&{w_out}', *args],  # bash: dash takes one-digit fds only
            pass_fds=(r_in, w_out),
            stdout=subprocess.DEVNULL,
            stderr=self.stderr_path.open("wb"),
        )
        os.close(r_in)
        os.close(w_out)
        self.w = os.fdopen(w_in, "wb", buffering=0)
        self.r = os.fdopen(r_out, "rb", buffering=0)
        self.buf = b""
        self.n = 0
        self.events: list[dict[str, Any]] = []

    @staticmethod
    def _high(fd: int) -> int:
        import fcntl

        out = fcntl.fcntl(fd, fcntl.F_DUPFD_CLOEXEC, 10)
        os.close(fd)
        return out

    def send(self, method: str, params: dict[str, Any] | None = None, session: str | None = None, timeout: float = 30) -> Any:
        self.n += 1
        msg: dict[str, Any] = {"id": self.n, "method": method, "params": params or {}}
        if session:
            msg["sessionId"] = session
        self.w.write(json.dumps(msg).encode() + b"\0")
        reply = self.wait(lambda m, i=self.n: m.get("id") == i, timeout)
        assert "error" not in reply, reply
        return reply.get("result", {})

    def wait(self, pred: Any, timeout: float = 30) -> dict[str, Any]:
        end = time.monotonic() + timeout
        while time.monotonic() < end:
            while b"\0" in self.buf:
                raw, self.buf = self.buf.split(b"\0", 1)
                m = json.loads(raw)
                if pred(m):
                    return m
                self.events.append(m)
            chunk = self.r.read(1 << 16)
            if not chunk:
                self.proc.wait(timeout=10)
                tail = self.stderr_path.read_text(errors="replace")[-800:]
                raise AssertionError(f"chromium closed the DevTools pipe (exit {self.proc.returncode}): {tail}")
            self.buf += chunk
        raise AssertionError("chromium did not answer in time")

    def close(self) -> None:
        try:
            self.n += 1
            self.w.write(json.dumps({"id": self.n, "method": "Browser.close"}).encode() + b"\0")
            self.proc.wait(timeout=10)
        except (OSError, subprocess.TimeoutExpired):
            self.proc.kill()
            self.proc.wait(timeout=10)
        finally:
            self.w.close()
            self.r.close()


def load_in_chromium(page: Path, tmp: Path, width: int = 1280, height: int = 1600) -> dict[str, Any]:
    """Open ``page`` in headless Chromium: the requests it made, those that failed, console errors, the
    images' loaded sizes, the page height and a PNG screenshot of the first ``width`` x ``height``."""
    exe = _chromium()
    if exe is None:
        if os.environ.get("CI"):
            pytest.fail("chromium is not installed (make test installs it with apt-get install -y chromium)")
        pytest.skip("chromium is not installed (apt-get install -y chromium; make test does it)")
    cdp = _Cdp(exe, tmp / "chromium-profile")
    try:
        target = cdp.send("Target.createTarget", {"url": "about:blank"})["targetId"]
        sid = cdp.send("Target.attachToTarget", {"targetId": target, "flatten": True})["sessionId"]
        for m in ("Network.enable", "Page.enable", "Runtime.enable", "Log.enable"):
            cdp.send(m, session=sid)
        cdp.send(
            "Emulation.setDeviceMetricsOverride", {"width": width, "height": height, "deviceScaleFactor": 1, "mobile": False}, sid
        )
        cdp.send("Page.navigate", {"url": page.resolve().as_uri()}, sid)
        cdp.wait(lambda m: m.get("method") == "Page.loadEventFired", 60)
        expr = "JSON.stringify({imgs: Array.from(document.images).map(i => [i.complete, i.naturalWidth, i.naturalHeight]), h: document.documentElement.scrollHeight})"
        info = json.loads(cdp.send("Runtime.evaluate", {"expression": expr, "returnByValue": True}, sid)["result"]["value"])
        shot = base64.b64decode(cdp.send("Page.captureScreenshot", {"format": "png"}, sid)["data"])
    finally:
        cdp.close()
    ev = cdp.events
    return {
        "requests": [e["params"]["request"]["url"] for e in ev if e.get("method") == "Network.requestWillBeSent"],
        "failed": [e["params"] for e in ev if e.get("method") == "Network.loadingFailed"],
        "bad_status": [e["params"]["response"]["url"] for e in ev if e.get("method") == "Network.responseReceived" and e["params"]["response"].get("status", 200) >= 400],
        "errors": [e["params"] for e in ev if e.get("method") in ("Runtime.exceptionThrown",) or (e.get("method") == "Log.entryAdded" and e["params"]["entry"]["level"] == "error")],
        "images": info["imgs"],
        "height": info["h"],
        "screenshot": shot,
    }  # fmt: skip


def check_in_chromium(report_dir: Path, tmp: Path) -> dict[str, Any]:
    from PIL import Image

    page = report_dir / "report.html"
    res = load_in_chromium(page, tmp)
    (tmp / "screenshot.png").write_bytes(res["screenshot"])  # kept in pytest's tmp folder for a look
    assert res["failed"] == [] and res["bad_status"] == [] and res["errors"] == [], (
        res["failed"],
        res["bad_status"],
        res["errors"],
    )
    assert res["requests"][0] == page.resolve().as_uri()
    assert all(u.startswith("data:image/png;base64,") for u in res["requests"][1:]), "the page requested something besides itself"
    n_img = len(parse_report(page).images)
    assert len(res["images"]) == n_img > 0
    assert all(ok and w > 0 and h > 0 for ok, w, h in res["images"]), res["images"]
    with Image.open(io.BytesIO(res["screenshot"])) as im:
        rgb = im.convert("RGB")
        assert rgb.size == (1280, 1600)
        colours = rgb.getcolors(maxcolors=1 << 20) or []
        assert len(colours) > 50, "the screenshot is (nearly) one colour"
        background = max(colours)[0]
        assert background < 0.97 * rgb.size[0] * rgb.size[1], "the screenshot is blank"
    return res
