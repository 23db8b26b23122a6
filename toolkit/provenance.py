"""Where a result came from: semmap's commit, input checksums, the machine and library versions, and
the process's peak memory. Written into ``run.json`` and benchmark JSON, read back by the reports."""

from __future__ import annotations

import hashlib
import os
import platform
import resource
import shutil
import subprocess
import sys
import threading
from functools import lru_cache
from importlib import metadata
from pathlib import Path
from typing import Any

from toolkit.version import __version__

__all__ = ["BackgroundChecksum", "environment", "git_commit", "path_checksum", "peak_rss_mb", "rss_mb"]

LIBRARIES = ("numpy", "opencv-python-headless", "torch", "torchvision", "onnxruntime", "numba", "open3d", "rosbags", "mcap")


@lru_cache(maxsize=1)
def git_commit() -> str | None:
    """The commit of the semmap checkout this code runs from (``+dirty`` with uncommitted changes), or
    ``None`` for an installed copy outside git."""
    root = Path(__file__).resolve().parent.parent
    git = shutil.which("git")
    if git is None or not (root / ".git").exists():
        return None
    try:  # fixed arguments only: nothing from the user reaches these commands
        head = subprocess.run([git, "-C", str(root), "rev-parse", "HEAD"], capture_output=True, text=True, timeout=10)  # noqa: S603
        if head.returncode != 0:
            return None
        dirty = subprocess.run(  # noqa: S603
            [git, "-C", str(root), "status", "--porcelain", "--untracked-files=no"], capture_output=True, text=True, timeout=10
        )
    except (OSError, subprocess.SubprocessError):
        return None
    return head.stdout.strip() + ("+dirty" if dirty.stdout.strip() else "")


_CHECKSUMS: dict[tuple[object, ...], str] = {}
_CHECKSUMS_LOCK = threading.Lock()


def path_checksum(path: str | os.PathLike[str], stop: threading.Event | None = None) -> str:
    """``sha256:<hex>`` of a file, or of a folder's files (relative names and contents, in name order),
    as a ROS 2 bag is a folder. ``stop``: when set, the sweep ends early and returns ``""``.

    A finished sweep is remembered for the rest of the process, keyed on the files' names, sizes,
    modification times and inodes: a second replay of the same unchanged session (``bench replay``
    runs one per case) does not read it again."""
    p = Path(path)
    files = sorted(q for q in p.rglob("*") if q.is_file()) if p.is_dir() else [p]
    key = (str(p.resolve()), *((str(f), *_identity(f)) for f in files))
    with _CHECKSUMS_LOCK:
        known = _CHECKSUMS.get(key)
    if known is not None:
        return known
    h = hashlib.sha256()
    for f in files:
        if p.is_dir():
            h.update(str(f.relative_to(p)).encode() + b"\0")
        with f.open("rb") as fh:
            while chunk := fh.read(1 << 20):
                if stop is not None and stop.is_set():
                    return ""
                h.update(chunk)
    value = "sha256:" + h.hexdigest()
    with _CHECKSUMS_LOCK:
        if len(_CHECKSUMS) >= 64:
            _CHECKSUMS.clear()
        _CHECKSUMS[key] = value
    return value


def _identity(f: Path) -> tuple[int, int, int, int]:
    st = f.stat()
    return st.st_size, st.st_mtime_ns, st.st_ino, st.st_dev


class BackgroundChecksum:
    """:func:`path_checksum` of a path computed in a daemon thread while the caller works on: hashing
    releases the GIL, so a replay need not wait for a sweep over a session of several GB at its end.
    :meth:`result` waits for it and raises what it raised (``OSError``); :meth:`cancel` stops it (a
    replay that failed needs no checksum). Usable as a context manager that cancels on leaving."""

    def __init__(self, path: str | os.PathLike[str]) -> None:
        self._value: str | None = None
        self._error: BaseException | None = None
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, args=(path,), name="semmap-checksum", daemon=True)
        self._thread.start()

    def _run(self, path: str | os.PathLike[str]) -> None:
        try:
            self._value = path_checksum(path, self._stop)
        except BaseException as err:  # handed to result()
            self._error = err

    def cancel(self) -> None:
        """Stop the sweep at its next chunk (a no-op once it is done)."""
        self._stop.set()

    def __enter__(self) -> BackgroundChecksum:
        return self

    def __exit__(self, *exc: object) -> None:
        self.cancel()

    def result(self) -> str:
        """The checksum (waits for the thread).

        Raises:
            OSError: the path could not be read.
            RuntimeError: the sweep was cancelled before it finished.
        """
        self._thread.join()
        if self._error is not None:
            raise self._error
        if not self._value:
            raise RuntimeError("the checksum was cancelled")
        return self._value


def peak_rss_mb() -> float:
    """Peak resident memory of this process so far, MiB (Linux reports kB, macOS bytes). Linux updates
    the peak lazily, so the resident memory now may be above it: the larger of the two."""
    r = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
    peak = round(r / (1024 * 1024 if sys.platform == "darwin" else 1024), 1)
    return max(peak, _current_rss_mb() or 0.0)


def _current_rss_mb() -> float | None:
    try:
        pages = int(Path("/proc/self/statm").read_text().split()[1])
    except (OSError, ValueError, IndexError):
        return None
    return round(pages * os.sysconf("SC_PAGE_SIZE") / (1024 * 1024), 1)


def rss_mb() -> float:
    """Resident memory of this process now, MiB (``/proc/self/statm``; the peak so far where there is none)."""
    now = _current_rss_mb()
    return peak_rss_mb() if now is None else now


def usable_cpus() -> int:
    """The CPUs this process may run on (its affinity), or all of them where there is no affinity."""
    return len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else os.cpu_count() or 1


def _cpu_model() -> str:
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or platform.machine()


def _gpu_name() -> str | None:
    """The first CUDA GPU's name: torch's when the process has loaded torch, else the NVIDIA
    driver's (``/proc/driver/nvidia/gpus``), so that recording it costs no torch import (5 s and
    600 MB); ``None`` without one."""
    if "torch" in sys.modules:
        import torch

        try:
            return str(torch.cuda.get_device_name(0)) if torch.cuda.is_available() else None
        except RuntimeError:
            return None
    for info in sorted(Path("/proc/driver/nvidia/gpus").glob("*/information")):
        try:
            for line in info.read_text(errors="replace").splitlines():
                key, _, value = line.partition(":")
                if key.strip() == "Model" and value.strip():
                    return value.strip()
        except OSError:
            continue
    return None


def environment() -> dict[str, Any]:
    """The machine and software a result was measured with."""
    libs: dict[str, str | None] = {}
    for name in LIBRARIES:
        try:
            libs[name] = metadata.version(name)
        except metadata.PackageNotFoundError:
            libs[name] = None
    return {
        "semmap": __version__,
        "commit": git_commit(),
        "python": platform.python_version(),
        "platform": platform.platform(),
        "cpu": _cpu_model(),
        "cpu_count": os.cpu_count(),
        "usable_cpus": usable_cpus(),
        "gpu": _gpu_name(),
        "libraries": libs,
    }
