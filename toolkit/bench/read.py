"""``semmap bench read``: how fast a session is read, beside a plain rosbags loop on the same file.

Three timed passes over the same session, in one process, one after the other:

1. ``baseline``: a plain loop over rosbags' ``AnyReader.messages()`` touching every raw message (no
   decoding) -- what any rosbags user gets. ``null`` where AnyReader cannot open the file.
2. ``images``: semmap's reader on the color and depth topics, each message deserialized and turned
   into a numpy image (RGB uint8, depth float32 metres). Payload = bytes of the image messages.
3. ``frames``: the synchronised :class:`~toolkit.session.sync.FrameIterator` (pairing, TF, registration).

The figure that travels is the ratio ``images.mb_per_s / baseline.mb_per_s`` of the same file.
"""

from __future__ import annotations

import time
from pathlib import Path
from typing import Any

from toolkit.bench.envelope import envelope
from toolkit.config import PipelineConfig
from toolkit.session import decode as dec
from toolkit.session.reader import open_session
from toolkit.session.roles import detect_roles
from toolkit.session.sync import FrameIterator

__all__ = ["bench_read"]


def _baseline(path: Path) -> dict[str, Any] | None:
    from rosbags.highlevel import AnyReader

    from toolkit.session.typestore import ros2_store

    try:
        t0 = time.perf_counter()
        n = nbytes = 0
        with AnyReader([path], default_typestore=ros2_store()) as reader:
            for _conn, _t, raw in reader.messages():
                n += 1
                nbytes += len(raw)
        dt = time.perf_counter() - t0
    except Exception as err:  # AnyReader refuses some files semmap reads
        return {"error": f"{type(err).__name__}: {err}"}
    return {"messages": n, "bytes": nbytes, "seconds": dt, "mb_per_s": nbytes / dt / 1e6 if dt else None}


def bench_read(path: str | Path, config: PipelineConfig | None = None, repeats: int = 3) -> dict[str, Any]:
    """Measure read speed of ``path``; returns the JSON-ready result (best of ``repeats`` per pass)."""
    cfg = config or PipelineConfig()
    p = Path(path)
    best_base: dict[str, Any] | None = None
    best_img: dict[str, Any] | None = None
    best_frames: dict[str, Any] | None = None
    for _ in range(repeats):
        b = _baseline(p)
        if (b is not None and "error" not in b and (best_base is None or b["seconds"] < best_base["seconds"])) or (
            b is not None and "error" in b
        ):
            best_base = b
        with open_session(p) as s:
            roles = detect_roles(s.topics, cfg.session)
            topics = [t for t in (roles.color, roles.depth) if t]
            t0 = time.perf_counter()
            n = nbytes = 0
            for msg in s.messages(topics):
                obj = s.decode(msg)
                nbytes += len(msg.data)
                n += 1
                if msg.topic == roles.depth:
                    if msg.msgtype.endswith("CompressedImage"):
                        dec.decode_compressed_depth(obj, cfg.session.depth_unit_m)
                    else:
                        dec.decode_depth(obj, cfg.session.depth_unit_m)
                elif msg.msgtype.endswith("CompressedImage"):
                    dec.decode_compressed_color(obj)
                else:
                    dec.decode_color(obj)
            dt = time.perf_counter() - t0
            img = {"messages": n, "bytes": nbytes, "seconds": dt, "mb_per_s": nbytes / dt / 1e6 if dt else None}
            if best_img is None or dt < best_img["seconds"]:
                best_img = img
        with open_session(p) as s:
            it = FrameIterator(s, cfg)
            t0 = time.perf_counter()
            count = sum(1 for _ in it)
            dt = time.perf_counter() - t0
            fr = {"frames": count, "seconds": dt, "frames_per_s": count / dt if dt else None, "dropped": dict(it.stats.dropped)}
            if best_frames is None or dt < best_frames["seconds"]:
                best_frames = fr
    ratio = None
    if best_base and best_img and best_base.get("mb_per_s") and best_img.get("mb_per_s"):
        ratio = best_img["mb_per_s"] / best_base["mb_per_s"]
    results = {
        "session": str(p),
        "repeats": repeats,
        "baseline_anyreader": best_base,
        "images": best_img,
        "frames": best_frames,
        "images_vs_baseline": ratio,
    }
    return envelope("read", results)
