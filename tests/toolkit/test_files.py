"""Atomic outputs: temporary folders of killed runs are swept by the next run, live ones never; output
folders are claimed with a marker."""

from __future__ import annotations

import os
import subprocess
import sys
import time
from pathlib import Path

import pytest

from toolkit.errors import UsageError
from toolkit.files import _HOST, MARKER, atomic_write_bytes, claim_output_dir, read_marker


def test_the_next_write_removes_what_killed_runs_left_and_nothing_else(tmp_path: Path) -> None:
    """Issue 16: killed runs left ``.state.npz.<rand>.tmp/`` folders (18 MB for a bag) that later
    successful runs never removed."""
    done = subprocess.run([sys.executable, "-c", "import os; print(os.getpid())"], capture_output=True, text=True, check=True)
    dead = int(done.stdout)  # a process that has ended
    stale = tmp_path / f".state.npz.{_HOST}-{dead}-abc.tmp"
    live = tmp_path / f".state.npz.{_HOST}-{os.getppid()}-def.tmp"  # a running process (this test's parent)
    other_host = tmp_path / f".state.npz.otherhost-{dead}-ghi.tmp"  # may be alive on its own machine
    old_legacy, new_legacy = tmp_path / ".state.npz.k3j2h1.tmp", tmp_path / ".state.npz.q9w8e7.tmp"
    unrelated = tmp_path / ".other.npz.zzz.tmp"
    for d in (stale, live, other_host, old_legacy, new_legacy, unrelated):
        d.mkdir()
        (d / "state.npz").write_bytes(b"x" * 1000)
    day_ago = time.time() - 2 * 24 * 3600
    os.utime(old_legacy, (day_ago, day_ago))
    os.utime(other_host, (day_ago, day_ago))
    atomic_write_bytes(tmp_path / "state.npz", b"new")
    assert (tmp_path / "state.npz").read_bytes() == b"new"
    left = sorted(p.name for p in tmp_path.iterdir() if p.name != "state.npz")
    assert left == sorted(p.name for p in (live, new_legacy, unrelated))


def test_claiming_an_output_folder(tmp_path: Path) -> None:
    out = claim_output_dir(tmp_path / "run", "replay", "a.bag")
    assert read_marker(out) == {"kind": "replay", "owner": "a.bag", "semmap": read_marker(out)["semmap"]}  # type: ignore[index]
    (out / "map.pgm").write_bytes(b"P5")
    assert claim_output_dir(out, "replay", "a.bag") == out  # the same owner again
    with pytest.raises(UsageError, match=r"holds the replay of a\.bag; choose another --out \(or pass --force\)"):
        claim_output_dir(out, "replay", "b.bag")
    with pytest.raises(UsageError, match="holds semmap replay outputs, not report"):
        claim_output_dir(out, "report")
    mine = tmp_path / "mine"
    mine.mkdir()
    (mine / "notes.txt").write_text("keep")
    with pytest.raises(UsageError, match="exists and holds files semmap did not write"):
        claim_output_dir(mine, "replay", "a.bag")
    assert not (mine / MARKER).exists()
    claim_output_dir(mine, "replay", "a.bag", force=True)
    assert (mine / "notes.txt").read_text() == "keep" and read_marker(mine) is not None
    (tmp_path / "file").write_text("x")
    with pytest.raises(UsageError, match="exists and is not a folder"):
        claim_output_dir(tmp_path / "file", "replay")


def test_a_background_checksum_equals_the_plain_one_and_hands_on_its_error(tmp_path: Path) -> None:
    from toolkit.provenance import BackgroundChecksum, path_checksum

    f = tmp_path / "s.bag"
    f.write_bytes(bytes(range(256)) * 20000)
    assert BackgroundChecksum(f).result() == path_checksum(f)
    d = tmp_path / "ros2"
    d.mkdir()
    (d / "a.db3").write_bytes(b"x" * 3000)
    (d / "metadata.yaml").write_text("v: 1\n")
    assert BackgroundChecksum(d).result() == path_checksum(d) != path_checksum(f)
    with pytest.raises(OSError):
        BackgroundChecksum(tmp_path / "missing.bag").result()
    # A replay that failed stops the sweep at its next megabyte: a pipe holds the reader until the
    # cancel has happened, so the test does not race the thread.
    pipe = tmp_path / "slow.bag"
    os.mkfifo(pipe)
    with BackgroundChecksum(pipe) as ck:
        pass  # leaving the block cancels
    stopped_early = False
    try:
        with pipe.open("wb") as w:
            w.write(b"\0" * (3 << 20))
    except BrokenPipeError:
        stopped_early = True  # the reader stopped after its first megabyte and closed the pipe
    with pytest.raises(RuntimeError, match="cancelled"):
        ck.result()
    assert stopped_early


def test_a_checksum_is_remembered_until_the_file_changes(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    """``bench replay`` replays one session once per case: the second sweep comes from memory, and a
    changed file (size or modification time) is read again."""
    import hashlib

    from toolkit import provenance

    f = tmp_path / "s.bag"
    f.write_bytes(b"a" * 5000)
    first = provenance.path_checksum(f)
    assert first == "sha256:" + hashlib.sha256(b"a" * 5000).hexdigest()
    f.write_bytes(b"b" * 6000)
    second = provenance.path_checksum(f)
    assert second == "sha256:" + hashlib.sha256(b"b" * 6000).hexdigest()
    with monkeypatch.context() as m:
        m.setattr(provenance.hashlib, "sha256", lambda: (_ for _ in ()).throw(AssertionError("read again")))
        assert provenance.path_checksum(f) == second  # unchanged: not read
    f.write_bytes(b"c" * 6000)  # same size; the modification time moves on
    st = f.stat()
    os.utime(f, ns=(st.st_atime_ns, st.st_mtime_ns + 10**9))
    assert provenance.path_checksum(f) == "sha256:" + hashlib.sha256(b"c" * 6000).hexdigest()
