"""Writing files so that nothing is ever left half-written: temp file in the same folder, then rename."""

from __future__ import annotations

import contextlib
import json
import os
import shutil
import socket
import tempfile
import time
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

from toolkit.errors import UsageError

__all__ = ["MARKER", "atomic_output", "atomic_write_bytes", "atomic_write_text", "claim_output_dir", "read_marker"]

MARKER = ".semmap.json"
"""The file semmap leaves in every output folder it writes: what it wrote there and for what."""


_HOST = "".join(c if c.isalnum() else "_" for c in socket.gethostname())[:32] or "host"
_LEGACY_STALE_S = 24 * 3600  # temporary folders without a process id in their name: stale after a day


def _alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except OSError:  # it exists, owned by someone else
        return True
    return True


def _sweep_stale(final: Path) -> None:
    """Remove the temporary folders of ``final`` that killed runs left behind: those of a process of
    this host that no longer runs (and, from versions that did not name the process, those older
    than a day). A run that is killed cannot clean up after itself; the next one does."""
    prefix = f".{final.name}."
    try:
        entries = [p for p in final.parent.iterdir() if p.name.startswith(prefix) and p.name.endswith(".tmp") and p.is_dir()]
    except OSError:
        return
    for p in entries:
        tag = p.name[len(prefix) : -len(".tmp")]
        host, _, rest = tag.partition("-")
        pid_text = rest.split("-", 1)[0]
        if host == _HOST and pid_text.isdigit():
            stale = int(pid_text) != os.getpid() and not _alive(int(pid_text))
        else:
            try:
                stale = time.time() - p.stat().st_mtime > _LEGACY_STALE_S
            except OSError:
                stale = False
        if stale:
            shutil.rmtree(p, ignore_errors=True)


@contextlib.contextmanager
def atomic_output(path: str | os.PathLike[str], *, directory: bool = False) -> Iterator[Path]:
    """Yield a temporary path beside ``path``; on success it is renamed onto ``path``.

    On an exception the temporary file or folder is removed and ``path`` is untouched.

    Args:
        path: final file (or folder, with ``directory=True``) name.
        directory: the output is a folder (a ROS2 bag), not a file.
    """
    final = Path(path)
    final.parent.mkdir(parents=True, exist_ok=True)
    _sweep_stale(final)
    tmp_dir = Path(tempfile.mkdtemp(prefix=f".{final.name}.{_HOST}-{os.getpid()}-", suffix=".tmp", dir=final.parent))
    tmp = tmp_dir / final.name
    try:
        yield tmp
        if directory and final.exists():
            shutil.rmtree(final)
        os.replace(tmp, final)
    finally:
        shutil.rmtree(tmp_dir, ignore_errors=True)


def atomic_write_bytes(path: str | os.PathLike[str], data: bytes) -> None:
    """Write ``data`` to ``path`` atomically."""
    with atomic_output(path) as tmp:
        tmp.write_bytes(data)


def atomic_write_text(path: str | os.PathLike[str], text: str) -> None:
    """Write UTF-8 ``text`` to ``path`` atomically."""
    atomic_write_bytes(path, text.encode("utf-8"))


def read_marker(folder: str | os.PathLike[str]) -> dict[str, Any] | None:
    """The marker of an output folder semmap wrote (``{"kind", "owner", "semmap"}``), or None."""
    try:
        info = json.loads((Path(folder) / MARKER).read_text())
    except (OSError, ValueError, UnicodeDecodeError):
        return None
    return info if isinstance(info, dict) and isinstance(info.get("kind"), str) else None


def claim_output_dir(
    path: str | os.PathLike[str],
    kind: str,
    owner: str | None = None,
    *,
    force: bool = False,
    recognise: Callable[[Path], dict[str, Any] | None] | None = None,
) -> Path:
    """Make ``path`` an output folder for semmap's ``kind`` outputs of ``owner`` (a session, say), or
    refuse: a folder that holds files semmap did not write, another kind's outputs or another
    owner's is never written into without ``force`` (and even then nothing semmap did not write is
    removed). ``recognise`` tells outputs of older semmap versions, written before the marker, from
    a user's files. The folder is created and marked (:data:`MARKER`).

    Raises:
        UsageError: naming the folder and what it holds.
    """
    p = Path(path)
    if p.exists() and not p.is_dir():
        raise UsageError(f"{p}: exists and is not a folder")
    if p.is_dir() and any(q.name != MARKER for q in p.iterdir()) and not force:
        info = read_marker(p) or (recognise(p) if recognise is not None else None)
        if info is None:
            raise UsageError(f"{p}: exists and holds files semmap did not write; choose another --out (or pass --force)")
        if info.get("kind") != kind:
            raise UsageError(f"{p}: holds semmap {info.get('kind')} outputs, not {kind}; choose another --out (or pass --force)")
        if owner is not None and info.get("owner") not in (None, owner):
            raise UsageError(f"{p}: holds the {kind} of {info.get('owner')}; choose another --out (or pass --force)")
    p.mkdir(parents=True, exist_ok=True)
    from toolkit.version import __version__

    text = json.dumps({"kind": kind, "owner": owner, "semmap": __version__}) + "\n"
    marker = p / MARKER
    if not marker.is_file() or marker.read_text(encoding="utf-8", errors="replace") != text:  # written once per change
        atomic_write_text(marker, text)
    return p
