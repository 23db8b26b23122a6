"""The timing loop every ``semmap bench`` command uses."""

from __future__ import annotations

import time
from collections.abc import Callable
from typing import Any

__all__ = ["seconds_per_call"]


def seconds_per_call(
    fn: Callable[[], Any], min_s: float = 1.0, sync: Callable[[], None] | None = None, min_calls: int = 1
) -> float:
    """Mean seconds per call of ``fn`` after one warm-up call, over at least ``min_calls`` calls and
    ``min_s`` seconds; ``sync`` (e.g. ``torch.cuda.synchronize``) runs after every call."""
    fn()
    if sync:
        sync()
    n, t0 = 0, time.perf_counter()
    while n < min_calls or time.perf_counter() - t0 < min_s:
        fn()
        if sync:
            sync()
        n += 1
    return (time.perf_counter() - t0) / n
