"""The JSON envelope of every benchmark: which benchmark, on what machine and libraries, under which
thread budget, with its goals and whether each was met, around the benchmark's own figures."""

from __future__ import annotations

import os
import sys
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from typing import Any

from toolkit.plain import plain_fields
from toolkit.provenance import environment, usable_cpus
from toolkit.version import __version__

__all__ = ["BENCH_SCHEMA", "ENVELOPE_KEYS", "Goal", "envelope", "set_thread_budget", "thread_budget"]

BENCH_SCHEMA = 1
"""Version of the envelope's layout (bumped when a key changes meaning)."""

ENVELOPE_KEYS = ("benchmark", "schema", "semmap", "environment", "load_average", "threads", "goals", "goals_met")
"""The keys :func:`envelope` owns; a benchmark's own figures never use them."""


@dataclass(frozen=True)
class Goal:
    """One speed or memory goal: ``value`` against ``target`` (met when at least, or with
    ``higher_is_better`` false at most, the target; unknown when the value is)."""

    name: str
    value: float | None
    target: float
    unit: str
    higher_is_better: bool = True

    @property
    def met(self) -> bool | None:
        if self.value is None:
            return None
        return self.value >= self.target if self.higher_is_better else self.value <= self.target

    def as_dict(self) -> dict[str, Any]:
        return plain_fields(self, drop=("name",), met=self.met)


def thread_budget(load_torch: bool = True) -> dict[str, Any]:
    """How many threads each library may use in this process now, and the CPUs it may run on.

    ``load_torch`` false: torch's entries are ``None`` when the process has not imported it (a
    replay with the ground-truth oracle, which does not need its seconds of import time)."""
    import cv2
    import numba

    if load_torch or "torch" in sys.modules:
        import torch

        torch_threads: int | None = torch.get_num_threads()
        torch_interop: int | None = torch.get_num_interop_threads()
    else:
        torch_threads = torch_interop = None
    return {
        "usable_cpus": usable_cpus(),
        "OMP_NUM_THREADS": os.environ.get("OMP_NUM_THREADS"),
        "torch": torch_threads,
        "torch_interop": torch_interop,
        "opencv": cv2.getNumThreads(),
        "numba": numba.get_num_threads(),
    }


def set_thread_budget(threads: int) -> dict[str, Any]:
    """Let torch, OpenCV and numba use at most ``threads`` threads each; returns :func:`thread_budget`."""
    import cv2
    import numba
    import torch

    torch.set_num_threads(threads)
    cv2.setNumThreads(threads)
    numba.set_num_threads(min(threads, numba.config.NUMBA_NUM_THREADS))
    return thread_budget()


def envelope(name: str, results: Mapping[str, Any], goals: Sequence[Goal] = ()) -> dict[str, Any]:
    """The benchmark's figures ``results`` inside the one envelope (see the module doc); ``threads``
    is the thread budget when it is called, which is the one the benchmark ran under (torch's
    entries ``None`` when the benchmark ran without loading torch: it does not load it to say so)."""
    clash = sorted(set(results) & set(ENVELOPE_KEYS))
    if clash:
        raise ValueError(f"benchmark {name}: its results use the envelope's keys {clash}")
    load = os.getloadavg() if hasattr(os, "getloadavg") else None
    met = [g.met for g in goals]
    return {
        "benchmark": name,
        "schema": BENCH_SCHEMA,
        "semmap": __version__,
        "environment": environment(),
        "load_average": [round(v, 2) for v in load] if load else None,
        "threads": thread_budget(load_torch=False),
        "goals": {g.name: g.as_dict() for g in goals},
        "goals_met": None if not goals or None in met else all(bool(m) for m in met),
        **results,
    }
