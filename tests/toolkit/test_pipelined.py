"""The replay's process-wide runtime settings (the thread budget is tested in test_bench.py and the
replay tests): malloc keeping freed memory for reuse."""

from __future__ import annotations

import json
import subprocess
import sys
import textwrap

import pytest

from toolkit.pipelined import keep_freed_memory

_ROUNDS = textwrap.dedent(
    """
    import json, resource, sys
    import numpy as np
    from toolkit.pipelined import keep_freed_memory
    rec = keep_freed_memory(int(sys.argv[1]))
    def rounds(n):  # four 2 MB frames made and freed, as a replay does every frame
        for _ in range(n):
            frames = [np.ones((540, 960), np.float32) for _ in range(4)]
            del frames
    rounds(3)
    before = resource.getrusage(resource.RUSAGE_SELF).ru_minflt
    rounds(20)
    print(json.dumps({"rec": rec, "faults": (resource.getrusage(resource.RUSAGE_SELF).ru_minflt - before) / 20}))
    """
)


def _faults(mb: int) -> dict:
    out = subprocess.run([sys.executable, "-c", _ROUNDS, str(mb)], capture_output=True, text=True, check=True)
    return json.loads(out.stdout)


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="page-fault counts and glibc's mallopt are Linux's")
def test_keeping_freed_memory_stops_the_page_faults_of_each_frames_buffers() -> None:
    """With malloc's defaults each round of 2 MB buffers faults in fresh pages (glibc maps them anew
    and unmaps them when freed); kept, the second and later rounds reuse the same pages."""
    default, kept = _faults(0), _faults(256)
    assert default["rec"] == {"keep_freed_mb": 0, "applied": False}
    assert kept["rec"]["applied"] is True and kept["rec"]["mmap_threshold_mb"] == 32
    assert default["faults"] > 1000  # about 4 x 512 pages a round
    assert kept["faults"] < default["faults"] / 20


def test_keep_freed_memory_off_sets_nothing() -> None:
    assert keep_freed_memory(0) == {"keep_freed_mb": 0, "applied": False}
