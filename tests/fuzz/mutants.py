"""Damaged copies of a session: every message read back and written again, one field changed.

``rewrite(src, dst, edit)`` copies a session message by message with the project's own reader and
writer (same storage format), passing each decoded message to ``edit(topic, index_on_topic, msg)``,
which returns the message to write (changed in place or not) or ``None`` to leave it out. The
mutations the fuzz suite draws from are named functions here, so a failure names the case and a
regression test can build the same file.
"""

from __future__ import annotations

import math
from collections import Counter
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np

from toolkit.session.reader import detect_format, open_session
from toolkit.session.writer import SessionWriter

Edit = Callable[[str, int, Any], Any | None]

COLOR = "/kinect2/qhd/image_color_rect"
COLOR_INFO = "/kinect2/qhd/camera_info"
DEPTH = "/kinect2/sd/image_depth_rect"
DEPTH_INFO = "/kinect2/sd/camera_info"
MAP = "/map"
TF = "/tf"
TF_STATIC = "/tf_static"


def rewrite(src: Path, dst: Path, edit: Edit, fmt: str | None = None) -> Path:
    """Copy ``src`` to ``dst`` through ``edit``; the truth file beside ``src`` is copied beside ``dst``."""
    fmt = fmt or detect_format(Path(src))
    seen: Counter[str] = Counter()
    with open_session(src) as s, SessionWriter(dst, fmt, overwrite=True) as w:
        for raw in s.messages():
            msg = edit(raw.topic, seen[raw.topic], s.decode(raw))
            seen[raw.topic] += 1
            if msg is not None:
                w.write(raw.topic, raw.log_time_ns, msg)
    truth = Path(f"{src}.truth.json")
    if truth.exists():
        Path(f"{dst}.truth.json").write_bytes(truth.read_bytes())
    return dst


def on(topic: str, change: Callable[[Any], None], which: Callable[[int], bool] = lambda i: True) -> Edit:
    """An edit that applies ``change(msg)`` to the messages of ``topic`` whose index ``which`` picks."""

    def edit(t: str, i: int, msg: Any) -> Any:
        if t == topic and which(i):
            change(msg)
        return msg

    return edit


def _dynamic_tf(change: Callable[[Any], None]) -> Callable[[Any], None]:
    def apply(msg: Any) -> None:
        for tr in msg.transforms:
            change(tr.transform)

    return apply


def _set_translation(v: float) -> Callable[[Any], None]:
    def change(t: Any) -> None:
        t.translation.x = v

    return change


def _zero_rotation(t: Any) -> None:
    t.rotation.x = t.rotation.y = t.rotation.z = t.rotation.w = 0.0


def _set_k(value: float) -> Callable[[Any], None]:
    def change(msg: Any) -> None:
        name = "k" if hasattr(msg, "k") else "K"
        k = np.array(getattr(msg, name), dtype=np.float64)
        k[0] = k[4] = value
        setattr(msg, name, k)

    return change


def _declare_size(width: int, height: int) -> Callable[[Any], None]:
    def change(msg: Any) -> None:
        msg.width, msg.height = width, height

    return change


def _declare_map_size(width: int, height: int) -> Callable[[Any], None]:
    def change(msg: Any) -> None:
        msg.info.width, msg.info.height = width, height

    return change


def _resolution(v: float) -> Callable[[Any], None]:
    def change(msg: Any) -> None:
        msg.info.resolution = v

    return change


def _origin_x(v: float) -> Callable[[Any], None]:
    def change(msg: Any) -> None:
        msg.info.origin.position.x = v

    return change


def _data_len(n: int) -> Callable[[Any], None]:
    def change(msg: Any) -> None:
        msg.data = np.asarray(msg.data)[:n].copy()

    return change


def _encoding(e: str) -> Callable[[Any], None]:
    def change(msg: Any) -> None:
        msg.encoding = e

    return change


def _step(v: int) -> Callable[[Any], None]:
    def change(msg: Any) -> None:
        msg.step = v

    return change


def _frame_id(v: str) -> Callable[[Any], None]:
    def change(msg: Any) -> None:
        msg.header.frame_id = v

    return change


def _stamp_sec(v: int) -> Callable[[Any], None]:
    def change(msg: Any) -> None:
        msg.header.stamp.sec = v

    return change


def _flip_bytes(seed: int, share: float = 0.01) -> Callable[[Any], None]:
    def change(msg: Any) -> None:
        data = np.asarray(msg.data, dtype=np.uint8).copy()
        rng = np.random.default_rng(seed)
        idx = rng.integers(0, max(1, data.size), max(1, int(data.size * share)))
        data[idx] ^= rng.integers(1, 256, idx.size).astype(np.uint8)
        msg.data = data

    return change


def _drop(topic: str, which: Callable[[int], bool] = lambda i: True) -> Edit:
    def edit(t: str, i: int, msg: Any) -> Any:
        return None if t == topic and which(i) else msg

    return edit


ONE = lambda i: i == 5  # noqa: E731 - one message in the middle of a 30-frame session

#: name -> (edit, kind). ``impossible``: a value no sensor or SLAM system produces; the tools must
#: refuse it or drop it with a counted reason, never map it silently. ``damaged``: a broken message;
#: it is dropped with its reason or the command fails with one line. ``legal``: a session that is odd
#: but valid; replay must still succeed.
MUTATIONS: dict[str, tuple[Edit, str]] = {
    "tf translation NaN": (on(TF, _dynamic_tf(_set_translation(math.nan))), "impossible"),
    "tf translation inf": (on(TF, _dynamic_tf(_set_translation(math.inf))), "impossible"),
    "tf zero quaternion": (on(TF, _dynamic_tf(_zero_rotation)), "impossible"),
    "tf_static zero quaternion": (on(TF_STATIC, _dynamic_tf(_zero_rotation)), "impossible"),
    "tf one NaN translation": (on(TF, _dynamic_tf(_set_translation(math.nan)), ONE), "damaged"),
    "depth declared 0x0": (on(DEPTH, _declare_size(0, 0)), "impossible"),
    "color declared 0x0": (on(COLOR, _declare_size(0, 0)), "impossible"),
    "one color width 1": (on(COLOR, _declare_size(1, 180), ONE), "damaged"),
    "one depth width 1": (on(DEPTH, _declare_size(1, 424), ONE), "damaged"),
    "one color garbage encoding": (on(COLOR, _encoding("yuv422"), ONE), "damaged"),
    "one color short data": (on(COLOR, _data_len(100), ONE), "damaged"),
    "one color step 1": (on(COLOR, _step(1), ONE), "damaged"),
    "one depth bytes flipped": (on(DEPTH, _flip_bytes(3), ONE), "legal"),
    "depth info K NaN": (on(DEPTH_INFO, _set_k(math.nan)), "impossible"),
    "color info K NaN": (on(COLOR_INFO, _set_k(math.nan)), "impossible"),
    "color info K negative": (on(COLOR_INFO, _set_k(-300.0)), "impossible"),
    "color info K huge": (on(COLOR_INFO, _set_k(1e30)), "impossible"),
    "color info 1920x1080": (on(COLOR_INFO, _declare_size(1920, 1080)), "impossible"),
    "depth info 0x0": (on(DEPTH_INFO, _declare_size(0, 0)), "impossible"),
    "map resolution negative": (on(MAP, _resolution(-0.05)), "impossible"),
    "map resolution 0": (on(MAP, _resolution(0.0)), "impossible"),
    "map resolution NaN": (on(MAP, _resolution(math.nan)), "impossible"),
    "map origin NaN": (on(MAP, _origin_x(math.nan)), "impossible"),
    "map origin inf": (on(MAP, _origin_x(math.inf)), "impossible"),
    "map data short": (on(MAP, _data_len(10)), "impossible"),
    "map declared 0x0": (on(MAP, _declare_map_size(0, 0)), "impossible"),
    "map frame other": (on(MAP, _frame_id("elsewhere")), "legal"),
    "no map": (_drop(MAP), "legal"),
    "no tf": (_drop(TF), "legal"),
    "no depth info": (_drop(DEPTH_INFO), "legal"),
    "color stamps zero": (on(COLOR, _stamp_sec(0)), "legal"),
    "one color stamp far future": (on(COLOR, _stamp_sec(2_000_000_000), ONE), "legal"),
    "color frame_id empty": (on(COLOR, _frame_id("")), "legal"),
}
