"""The pipelined replay: reading, detection and mapping overlap, with the sequential loop's results.

A frame's work splits into three parts (see :class:`toolkit.pipeline.ReplayPipeline`):

* **reading**: the session reader decodes the messages, pairs color and depth, repairs the sensor's
  depth and registers it (the iterator's work; the repair and registration kernels release the GIL);
* **preparation**: :meth:`~toolkit.pipeline.ReplayPipeline.prepare`: repair of depth that came
  registered, detection (torch and ONNX Runtime release the GIL) and MGP's tracking image;
* **mapping**: :meth:`~toolkit.pipeline.ReplayPipeline.advance`: forward MGP, backward MGP over the
  look-ahead window, localisation and fusion, in stream order.

``compute.workers`` sets how many threads run beside the main one: 0 runs the three parts one after
another, 1 moves reading to a thread, 2 gives preparation a thread too, and 3 splits reading in two:
one thread parses, pairs and decodes the messages, another repairs and registers the depth
(:class:`~toolkit.session.sync.FrameIterator` ``register_ahead``), so the heaviest part of reading
no longer holds up the next frame's decoding. The queues between them are
first-in first-out with one producer and one consumer each, so every frame reaches the map in stream
order and the map is the one the sequential loop builds. With ``compute.detect_batch`` > 1 the
preparation thread detects the frames waiting in its queue in one call.

The thread budget (:func:`thread_budget`) is set before the run and recorded with it: every library
sizes its pool for the whole machine by default, and four pools on two cores slowed detection inside
replay to a seventh of its stand-alone speed.
"""

from __future__ import annotations

import ctypes
import queue
import threading
from collections.abc import Callable, Iterable, Iterator
from dataclasses import dataclass
from typing import Any

from toolkit.config import ComputeConfig
from toolkit.pipeline import FrameResult, Prepared, ReplayPipeline
from toolkit.provenance import usable_cpus
from toolkit.records import Frame

__all__ = ["ThreadBudget", "apply_thread_budget", "keep_freed_memory", "run_frames", "set_numba_threads", "thread_budget"]


@dataclass(frozen=True)
class ThreadBudget:
    """Threads per library for one replay, and the pipelining it was sized for."""

    workers: int
    detector: int
    repair: int
    opencv: int
    cpus: int

    def as_dict(self) -> dict[str, int]:
        return {
            "workers": self.workers,
            "detector": self.detector,
            "repair": self.repair,
            "opencv": self.opencv,
            "cpus": self.cpus,
        }


def thread_budget(compute: ComputeConfig, cpus: int | None = None) -> ThreadBudget:
    """The budget ``compute`` asks for, its zeros (auto) filled in for ``cpus`` usable CPUs.

    Auto: the detector's runtime gets every CPU (detection is the largest stage, and its pool sleeps
    while the other stages run); the repair kernel and OpenCV get one thread when stages overlap
    (``workers`` > 0: the other threads are using the rest) and every CPU when they run alone.
    """
    n = cpus or usable_cpus()
    alone = compute.workers == 0
    return ThreadBudget(
        workers=compute.workers,
        detector=compute.detector_threads or n,
        repair=compute.repair_threads or (n if alone else 1),
        opencv=compute.opencv_threads or (n if alone else 1),
        cpus=n,
    )


def apply_thread_budget(budget: ThreadBudget, torch_detector: bool) -> None:
    """Set torch's (when the detector runs in torch) and OpenCV's pools for the whole process, and
    numba's for the calling thread (numba's count is per thread: :func:`run_frames` sets it again in
    the reading thread). ONNX Runtime's count is fixed when its session is made
    (:class:`toolkit.detector.Detector` ``threads``)."""
    import cv2

    if torch_detector:
        import torch

        torch.set_num_threads(budget.detector)
    cv2.setNumThreads(budget.opencv)
    set_numba_threads(budget.repair)


_M_TRIM_THRESHOLD, _M_MMAP_THRESHOLD = -1, -3  # glibc's mallopt parameters (malloc.h)
_MMAP_THRESHOLD_MAX_MB = 32  # glibc's largest M_MMAP_THRESHOLD on 64-bit


def keep_freed_memory(mb: int) -> dict[str, Any]:
    """Make malloc keep freed memory for reuse, for the whole process (``compute.keep_freed_mb``).

    By default glibc serves a block of more than 128 KiB (a frame's images are 0.2-2 MB each) with a
    fresh ``mmap`` and returns it to the kernel when it is freed. The next frame's block then
    faults in new pages: 300-400 page faults a frame while reading 801, about 15 % of the
    reading. With ``mb`` > 0, blocks up to 32 MiB come from malloc's heaps (``M_MMAP_THRESHOLD``),
    and up to ``mb`` MiB of free memory at a heap's top stays mapped (``M_TRIM_THRESHOLD``). The
    process's resident memory then stays at its peak instead of shrinking after it.

    Returns what was set, for ``run.json``. Without glibc's ``mallopt`` (musl, macOS) nothing is
    set and ``applied`` is false."""
    rec: dict[str, Any] = {"keep_freed_mb": mb, "applied": False}
    if mb <= 0:
        return rec
    try:
        mallopt = ctypes.CDLL(None).mallopt
    except (OSError, AttributeError):
        return {**rec, "reason": "no mallopt in the C library"}
    mallopt.argtypes = [ctypes.c_int, ctypes.c_int]
    mallopt.restype = ctypes.c_int
    ok = mallopt(_M_MMAP_THRESHOLD, _MMAP_THRESHOLD_MAX_MB << 20) == 1
    ok = mallopt(_M_TRIM_THRESHOLD, mb << 20) == 1 and ok
    return {**rec, "mmap_threshold_mb": _MMAP_THRESHOLD_MAX_MB, "applied": ok}


def set_numba_threads(n: int) -> None:
    """numba's thread count for the calling thread (the kernels' module picks the threading layer first)."""
    import numba

    from toolkit import _repair_kernel  # noqa: F401  (sets numba's threading layer before numba starts it)

    numba.set_num_threads(min(n, numba.config.NUMBA_NUM_THREADS))


_END = object()


class _StoppedError(Exception):
    """The consumer went away: a producer thread stops."""


class _Stage:
    """A producer thread feeding a bounded queue; exceptions reach the consumer, which re-raises them."""

    def __init__(self, name: str, items: Iterator[Any], size: int, stop: threading.Event, setup: Callable[[], None]) -> None:
        self.q: queue.Queue[Any] = queue.Queue(maxsize=size)
        self.stop = stop
        self._items = items
        self._setup = setup
        self.thread = threading.Thread(target=self._run, name=f"semmap-{name}", daemon=True)
        self.thread.start()

    def _put(self, item: Any) -> None:
        while True:
            if self.stop.is_set():
                raise _StoppedError
            try:
                self.q.put(item, timeout=0.1)
                return
            except queue.Full:
                continue

    def _run(self) -> None:
        try:
            self._setup()
            for item in self._items:
                self._put(item)
            self._put(_END)
        except _StoppedError:
            return
        except BaseException as err:  # handed to the consumer, which raises it in the main thread
            try:
                self._put(err)
            except _StoppedError:
                return

    def get(self) -> Any:
        item = self.q.get()
        if isinstance(item, BaseException):
            raise item
        return item

    def __iter__(self) -> Iterator[Any]:
        while True:
            item = self.get()
            if item is _END:
                return
            yield item

    def take_waiting(self, most: int) -> tuple[list[Any], bool]:
        """Up to ``most`` items already in the queue without waiting; and whether the end came."""
        got: list[Any] = []
        while len(got) < most:
            try:
                item = self.q.get_nowait()
            except queue.Empty:
                break
            if isinstance(item, BaseException):
                raise item
            if item is _END:
                return got, True
            got.append(item)
        return got, False


def run_frames(
    pipe: ReplayPipeline, frames: Iterable[Frame], budget: ThreadBudget, compute: ComputeConfig
) -> Iterator[tuple[Frame, list[FrameResult]]]:
    """Step every frame of ``frames`` through ``pipe``; yields each frame (in stream order, in the
    main thread) with the frames that reached the map at it. Iterating ``frames`` (the session
    reader) happens in the reading thread when ``budget.workers`` >= 1.

    Closing the generator early stops the threads (they exit at their next queue operation)."""

    def reader_setup() -> None:
        set_numba_threads(budget.repair)

    if budget.workers == 0:
        for frame in frames:
            yield frame, pipe.step(frame)
        return
    stop = threading.Event()
    read = _Stage("read", iter(frames), compute.queue_frames, stop, reader_setup)
    try:
        if budget.workers == 1:  # 3 and 2 differ only in the reader (register_ahead)
            for frame in read:
                yield frame, pipe.step(frame)
            return

        def prepared() -> Iterator[Prepared]:
            batch = max(1, compute.detect_batch)
            while True:
                first = read.get()
                if first is _END:
                    return
                more, ended = read.take_waiting(batch - 1) if batch > 1 else ([], False)
                yield from pipe.prepare([first, *more])
                if ended:
                    return

        prep = _Stage("prepare", prepared(), compute.queue_frames, stop, reader_setup)
        for p in prep:
            yield p.frame, pipe.advance(p)
    finally:
        stop.set()
