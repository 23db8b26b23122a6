"""Damaged copies of a session: every message read back and written again, one field changed.

``rewrite(src, dst, edit)`` copies a session message by message with the project's own reader and
writer (same storage format), passing each decoded message to ``edit(topic, index_on_topic, msg)``,
which returns the message to write (changed in place or not) or ``None`` to leave it out. The
mutations the fuzz suite draws from are named functions here, so a failure names the case and a
regression test can build the same file.
"""

from __future__ import annotations

import dataclasses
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


def _width(width: int) -> Callable[[Any], None]:
    def change(msg: Any) -> None:
        msg.width = width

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


def ONE(i: int) -> bool:
    """One message in the middle of a short session."""
    return i == 5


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
    "one color width 1": (on(COLOR, _width(1), ONE), "damaged"),
    "one depth width 1": (on(DEPTH, _width(1), ONE), "damaged"),
    "one color garbage encoding": (on(COLOR, _encoding("yuv422"), ONE), "damaged"),
    "one color short data": (on(COLOR, _data_len(100), ONE), "damaged"),
    "one color step 1": (on(COLOR, _step(1), ONE), "damaged"),
    "one depth bytes flipped": (on(DEPTH, _flip_bytes(3), ONE), "legal"),
    "depth info K NaN": (on(DEPTH_INFO, _set_k(math.nan)), "impossible"),
    "color info K NaN": (on(COLOR_INFO, _set_k(math.nan)), "impossible"),
    "color info K negative, P kept": (on(COLOR_INFO, _set_k(-300.0)), "legal"),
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


# ------------------------------------------------------------------------------------------ random mutants
_FLOATS = (math.nan, math.inf, -math.inf, -1.0, 0.0, 1e30, -1e30)
_INTS = (0, 1, 3, 65535, 2**31 - 1)
_TEXTS = ("", "/", "ünï/../x", "x" * 300)


def _leaves(obj: Any, path: tuple[Any, ...] = ()) -> list[tuple[Any, ...]]:
    """Paths to every changeable value of a message (small arrays element-wise, big ones whole)."""
    if dataclasses.is_dataclass(obj) and not isinstance(obj, type):
        return [p for f in dataclasses.fields(obj) for p in _leaves(getattr(obj, f.name), (*path, f.name))]
    if isinstance(obj, list):
        return [p for i, x in enumerate(obj[:3]) for p in _leaves(x, (*path, i))]
    if isinstance(obj, np.ndarray):
        return [(*path, ("big",))] if obj.size > 64 else [(*path, (i,)) for i in range(obj.size)]
    if isinstance(obj, bool | int | float | str):
        return [path]
    return []


def _walk(obj: Any, path: list[Any]) -> Any:
    for k in path:
        obj = obj[k] if isinstance(k, int) else getattr(obj, k)
    return obj


def _put(obj: Any, key: Any, value: Any) -> None:
    if isinstance(key, int):
        obj[key] = value
    else:
        setattr(obj, key, value)


def _set_path(msg: Any, path: tuple[Any, ...], rng: np.random.Generator) -> None:
    """Change the value at ``path`` of ``msg`` (an array is replaced by a changed copy)."""
    *head, last = path
    if isinstance(last, tuple):  # an element of an array, or a whole big array
        *parent, name = head
        holder = _walk(msg, parent)
        arr = np.array(_walk(holder, [name]), copy=True)
        if last == ("big",) and rng.random() < 0.5:
            arr = arr[: int(rng.integers(0, max(1, arr.size)))]
        elif last == ("big",):
            idx = rng.integers(0, max(1, arr.size), max(1, arr.size // 100))
            arr.reshape(-1)[idx] = rng.integers(0, 255, idx.size).astype(arr.dtype) if arr.dtype.kind in "iu" else np.nan
        else:
            arr.reshape(-1)[last[0]] = rng.choice(_FLOATS) if arr.dtype.kind == "f" else rng.choice(_INTS[:3])
        _put(holder, name, arr)
        return
    holder = _walk(msg, head)
    cur = _walk(holder, [last])
    if isinstance(cur, bool):
        new: Any = not cur
    elif isinstance(cur, int):
        new = int(rng.choice(_INTS))
    elif isinstance(cur, float):
        new = float(rng.choice(_FLOATS))
    else:
        new = str(rng.choice(_TEXTS))
    _put(holder, last, new)


def random_edit(seed: int, topics: list[str]) -> tuple[str, Edit]:
    """A seeded random damage: one value of one message (or of every message) of a random topic set
    to an impossible or odd value, or the bytes of a big array changed or cut. Returns its description."""
    rng = np.random.default_rng(seed)
    topic = str(rng.choice(topics))
    every = bool(rng.random() < 0.4)
    which = int(rng.integers(0, 6))
    chosen: dict[str, Any] = {}

    def edit(t: str, i: int, msg: Any) -> Any:
        if t != topic or not (every or i == which):
            return msg
        if "path" not in chosen:
            paths = [p for p in _leaves(msg) if p and p[-1] not in ("__msgtype__",)]
            chosen["path"] = paths[int(rng.integers(0, len(paths)))] if paths else None
        if chosen["path"] is not None:
            _set_path(msg, chosen["path"], np.random.default_rng(seed * 7919 + i))
        return msg

    return f"seed {seed}: {'every' if every else f'message {which}'} of {topic}", edit
