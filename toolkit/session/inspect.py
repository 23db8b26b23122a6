"""The session doctor behind ``semmap inspect``: what a session holds, and what stops it from being used.

:func:`inspect_session` reads a session once and returns an :class:`InspectReport` whose
:meth:`~InspectReport.as_dict` is the stable JSON of ``semmap inspect --json`` (schema version
:data:`SCHEMA_VERSION`, documented in the README):

``schema``, ``path``, ``format``, ``size_bytes``, ``start_ns``, ``end_ns``, ``duration_s``,
``message_count``, ``topics`` (list of ``name``, ``type``, ``count``, ``rate_hz``, ``first_ns``,
``last_ns``, ``serialization``, ``decodable``, ``problem``, ``header_offset_ms``), ``roles``,
``images`` (``color``/``depth``: ``encoding``, ``width``, ``height``, ``frame_id``, ``depth_unit_m``),
``sync`` (``color``, ``depth``, ``pairs``, ``pairs_with_pose``, ``tolerance_ms``, ``stamp_source``),
``tf`` (``edges``: ``parent``, ``child``, ``static``, ``samples``, ``max_gap_ms``;
``camera_chain``: the frames from the map to the color camera, ``connected``), ``notes`` and
``problems`` (``severity`` error/warning/info, ``message``, ``fix``).
"""

from __future__ import annotations

import bisect
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from toolkit.config import PipelineConfig
from toolkit.errors import DecodeError, TFError
from toolkit.session import decode as dec
from toolkit.session.reader import Session, open_session
from toolkit.session.roles import Roles, detect_roles
from toolkit.session.tf import TFBuffer

__all__ = ["SCHEMA_VERSION", "InspectReport", "inspect_session", "pair_stamps"]

SCHEMA_VERSION = 1


@dataclass
class InspectReport:
    """Everything ``semmap inspect`` says about a session."""

    data: dict[str, Any]
    problems: list[dict[str, str]] = field(default_factory=list)

    def as_dict(self) -> dict[str, Any]:
        """The stable JSON form (see the module docstring)."""
        return {**self.data, "problems": list(self.problems)}

    @property
    def errors(self) -> list[dict[str, str]]:
        """Problems of severity ``error``."""
        return [p for p in self.problems if p["severity"] == "error"]


def pair_stamps(color_ns: list[int], depth_ns: list[int], tolerance_ns: int) -> list[tuple[int, int]]:
    """Pair each color stamp with the nearest unused depth stamp within ``tolerance_ns``.

    Both lists are sorted in place order of time. Returns ``(color_index, depth_index)`` pairs; the
    rule is the one :class:`~toolkit.session.sync.FrameIterator` applies while streaming.
    """
    pairs = []
    used = set()
    ds = sorted(range(len(depth_ns)), key=lambda i: depth_ns[i])
    d_sorted = [depth_ns[i] for i in ds]
    for ci, c in sorted(enumerate(color_ns), key=lambda x: x[1]):
        lo = bisect.bisect_left(d_sorted, c - tolerance_ns)
        hi = bisect.bisect_right(d_sorted, c + tolerance_ns)
        best = None
        for j in range(lo, hi):
            if j in used:
                continue
            if best is None or abs(d_sorted[j] - c) < abs(d_sorted[best] - c):
                best = j
        if best is not None:
            used.add(best)
            pairs.append((ci, ds[best]))
    return pairs


def _problem(severity: str, message: str, fix: str = "") -> dict[str, str]:
    return {"severity": severity, "message": message, "fix": fix}


def inspect_session(path: str | Path, config: PipelineConfig | None = None) -> InspectReport:
    """Read a session and diagnose it.

    Raises:
        SessionError: the session cannot be opened at all (the report covers everything short of that).
    """
    cfg = config or PipelineConfig()
    p = Path(path)
    with open_session(p) as session:
        return _inspect(session, cfg)


def _size(p: Path) -> int:
    if p.is_dir():
        return sum(f.stat().st_size for f in p.rglob("*") if f.is_file())
    return p.stat().st_size


def _inspect(session: Session, cfg: PipelineConfig) -> InspectReport:
    s = cfg.session
    problems: list[dict[str, str]] = []
    try:
        roles = detect_roles(session.topics, s)
    except Exception as err:  # a configured topic that is missing
        problems.append(_problem("error", str(err), "fix the topic name in the config"))
        roles = detect_roles(session.topics, None)
    first: dict[str, int] = {}
    last: dict[str, int] = {}
    header_offsets: dict[str, list[int]] = {}
    stamps: dict[str, list[int]] = {}
    images: dict[str, dict[str, Any]] = {}
    tf = TFBuffer(int(s.tf_extrapolation_ms * 1e6))
    decode_failures: dict[str, str] = {}
    unusable: dict[str, list[Any]] = {}  # topic -> [messages that cannot be used, the first one's error]
    index: dict[str, int] = {}
    sizes: dict[str, tuple[int, int]] = {}
    stamped_roles = {roles.color: "color", roles.depth: "depth"}
    header_topics = {
        t for t in (roles.color, roles.depth, roles.scan, roles.map, roles.odom, roles.color_info, roles.depth_info) if t
    }
    for msg in session.messages():
        t = msg.topic
        first.setdefault(t, msg.log_time_ns)
        last[t] = msg.log_time_ns
        i = index[t] = index.get(t, -1) + 1
        info = session.topics[t]
        wants = t in header_topics or t in roles.tf or t in roles.tf_static
        if not wants or not info.decodable or t in decode_failures:
            continue
        try:
            obj = session.decode(msg)
        except DecodeError as err:
            decode_failures[t] = str(err)
            continue
        try:
            _check_message(t, i, msg.msgtype, obj, roles, tf, sizes)
        except DecodeError as err:
            bad = unusable.setdefault(t, [0, err])
            bad[0] += 1
            if t in roles.tf or t in roles.tf_static or t not in stamped_roles:
                continue
        if t in roles.tf or t in roles.tf_static:
            continue
        try:
            h = dec.header_stamp_ns(obj)
            offs = header_offsets.setdefault(t, [])
            if len(offs) < 1000:
                offs.append(msg.log_time_ns - h)
            if t in stamped_roles:
                stamps.setdefault(t, []).append(msg.log_time_ns if s.stamp_source == "receive" else h)
                if t not in images and t not in unusable:
                    images[t] = _describe_image(stamped_roles[t], msg.msgtype, obj, s.depth_unit_m)
        except DecodeError as err:
            decode_failures[t] = str(err)
    topics = []
    for name, info in sorted(session.topics.items()):
        f, last_t = first.get(name), last.get(name)
        rate = (
            (info.count - 1) / ((last_t - f) / 1e9)
            if f is not None and last_t is not None and last_t > f and info.count > 1
            else None
        )
        topic_offsets = header_offsets.get(name)
        topics.append(
            {
                "name": name,
                "type": info.msgtype,
                "count": info.count,
                "rate_hz": round(rate, 3) if rate else None,
                "first_ns": f,
                "last_ns": last_t,
                "serialization": info.serialization,
                "decodable": info.decodable and name not in decode_failures,
                "problem": info.problem or decode_failures.get(name),
                "header_offset_ms": round(float(np.median(topic_offsets)) / 1e6, 3) if topic_offsets else None,
            }
        )
    starts = list(first.values())
    ends = list(last.values())
    data: dict[str, Any] = {
        "schema": SCHEMA_VERSION,
        "path": str(session.path),
        "format": session.format,
        "size_bytes": _size(session.path),
        "start_ns": min(starts) if starts else None,
        "end_ns": max(ends) if ends else None,
        "duration_s": round((max(ends) - min(starts)) / 1e9, 3) if starts else 0.0,
        "message_count": sum(t["count"] for t in topics),
        "topics": topics,
        "roles": roles.as_dict(),
        "images": {images[t]["role"]: images[t] for t in images},
        "notes": list(session.notes),
    }
    data["tf"] = _tf_section(tf, roles, images, cfg)
    data["sync"] = _sync_section(stamps, roles, tf, images, cfg)
    problems.extend(_diagnose(session, data, roles, decode_failures, cfg))
    problems.extend(_unusable(unusable, index, roles))
    return InspectReport(data, problems)


def _check_message(
    topic: str, i: int, msgtype: str, obj: Any, roles: Roles, tf: TFBuffer, sizes: dict[str, tuple[int, int]]
) -> None:
    """Make from one message the record replay would make (TF edges go into ``tf``), so that the values
    replay would refuse are named here; raw images are checked by their declared size only."""
    where = f"{topic} message {i}"
    if topic in roles.tf or topic in roles.tf_static:
        bad: list[DecodeError] = []
        tf.add_many(dec.decode_tf(obj, where, bad), static=topic in roles.tf_static)
        if bad:
            raise bad[0]
    elif topic in (roles.color_info, roles.depth_info):
        dec.decode_camera_info(obj, where)
    elif topic == roles.map:
        dec.decode_occupancy_grid(obj, where)
    elif topic == roles.odom:
        dec.decode_odometry(obj, where)
    elif topic in (roles.color, roles.depth) and not msgtype.endswith("CompressedImage"):
        w, h = int(obj.width), int(obj.height)
        dec.check_image_layout(obj, where)
        size = sizes.setdefault(topic, (w, h))
        if size != (w, h):
            raise DecodeError(
                f"{where}: an image of {w}x{h} in a stream of {size[0]}x{size[1]}", "size differs from the stream's"
            )


#: what to do about unusable messages, by the role of their topic
_UNUSABLE_FIX = {
    "color": "those frames are dropped; re-record or repair the color topic",
    "depth": "those frames are dropped; re-record or repair the depth topic",
    "color_info": "pass --intrinsics FILE (camera_calibration YAML) if no message is usable",
    "depth_info": "pass --depth-intrinsics FILE (camera_calibration YAML) if no message is usable",
    "map": "those maps are left out; frames before the first usable map are dropped",
    "odom": "odometry is used only to fill TF gaps; those messages are left out",
    "tf": "those transforms are left out; frames whose pose needs them are dropped",
}


def _unusable(unusable: dict[str, list[Any]], counts: dict[str, int], roles: Roles) -> list[dict[str, str]]:
    out = []
    role_of = {t: r for r, t in roles.as_dict().items() if isinstance(t, str)}
    for t in [*roles.tf, *roles.tf_static]:
        role_of[t] = "tf"
    for t, (n, err) in unusable.items():
        total = counts.get(t, -1) + 1
        role = role_of.get(t, "")
        severity = "error" if n == total and role in ("color", "depth", "color_info", "map", "tf") else "warning"
        what = f"none of the {total} messages can be used" if n == total else f"{n} of {total} messages cannot be used"
        if role == "tf":
            what = f"{n} of {total} messages hold a transform that cannot be used"
        out.append(_problem(severity, f"{t}: {what} ({err.reason}); first: {err}", _UNUSABLE_FIX.get(role, "")))
    return out


def _describe_image(role: str, msgtype: str, obj: Any, unit: float) -> dict[str, Any]:
    out: dict[str, Any] = {"role": role, "frame_id": str(obj.header.frame_id).lstrip("/")}
    if msgtype.endswith("CompressedImage"):
        out["encoding"] = str(obj.format)
        try:
            arr = dec.decode_compressed_depth(obj, unit) if role == "depth" else dec.decode_compressed_color(obj)
            out["height"], out["width"] = int(arr.shape[0]), int(arr.shape[1])
        except DecodeError as err:
            out["error"] = str(err)
    else:
        out["encoding"] = str(obj.encoding)
        out["height"], out["width"] = int(obj.height), int(obj.width)
    if role == "depth":
        enc = out["encoding"]
        out["depth_unit_m"] = 1.0 if "32FC1" in enc else unit
    return out


def _tf_section(tf: TFBuffer, roles: Roles, images: dict[str, Any], cfg: PipelineConfig) -> dict[str, Any]:
    s = cfg.session
    edges = [
        {"parent": p, "child": c, "static": st, "samples": n, "max_gap_ms": round(tf.max_gap_ns(c) / 1e6, 3)}
        for p, c, st, n in tf.edges()
    ]
    cam_frame = cfg.camera.frame_id or (images.get(roles.color or "", {}) or {}).get("frame_id")
    chain: list[str] = []
    connected = False
    if cam_frame:
        walk = [cam_frame]
        while walk[-1] in {e["child"] for e in edges} and len(walk) < 64:
            walk.append(next(e["parent"] for e in edges if e["child"] == walk[-1]))
        chain = list(reversed(walk))
        connected = tf.can_transform(s.map_frame, cam_frame)
    return {
        "edges": edges,
        "frames": sorted(tf.frames),
        "camera_frame": cam_frame,
        "camera_chain": chain,
        "connected": connected,
        "robot_connected": tf.can_transform(s.map_frame, s.robot_frame) if s.robot_frame in tf.frames else False,
        "reparented": list(tf.reparented),
    }


def _sync_section(
    stamps: dict[str, list[int]], roles: Roles, tf: TFBuffer, images: dict[str, Any], cfg: PipelineConfig
) -> dict[str, Any]:
    s = cfg.session
    cs = stamps.get(roles.color or "", [])
    ds = stamps.get(roles.depth or "", [])
    pairs = pair_stamps(cs, ds, int(s.time_tolerance_ms * 1e6))
    with_pose = 0
    cam = cfg.camera.frame_id or (images.get(roles.color or "", {}) or {}).get("frame_id")
    if cam:
        lookup_frame = cam if tf.can_transform(s.map_frame, cam) else s.robot_frame
        for ci, _ in pairs:
            try:
                tf.lookup(s.map_frame, lookup_frame, cs[ci])
                with_pose += 1
            except TFError:
                pass
    return {
        "color": len(cs),
        "depth": len(ds),
        "pairs": len(pairs),
        "pairs_with_pose": with_pose,
        "tolerance_ms": s.time_tolerance_ms,
        "stamp_source": s.stamp_source,
    }


def _diagnose(
    session: Session, data: dict[str, Any], roles: Roles, failures: dict[str, str], cfg: PipelineConfig
) -> list[dict[str, str]]:
    s = cfg.session
    out = []
    for note in session.notes:
        out.append(_problem("warning", note, "the session was read despite this; re-record or re-index it to be safe"))
    if roles.color is None:
        out.append(_problem("error", "no color image topic found", "set session.color_topic in the config"))
    if roles.depth is None:
        out.append(_problem("error", "no depth image topic found", "set session.depth_topic in the config"))
    if roles.color and roles.color_info is None and not s.intrinsics_file:
        out.append(_problem("error", f"no CameraInfo for {roles.color}", "pass --intrinsics FILE (camera_calibration YAML)"))
    img = data["images"]
    if roles.depth and roles.depth_info is None and not s.depth_intrinsics_file:
        c, d = img.get("color", {}), img.get("depth", {})
        if c and d and (c.get("width"), c.get("height")) != (d.get("width"), d.get("height")):
            out.append(
                _problem(
                    "error", f"no CameraInfo for {roles.depth} and its size differs from color", "pass --depth-intrinsics FILE"
                )
            )
        else:
            out.append(_problem("info", f"no CameraInfo for {roles.depth}: depth is taken as registered to color", ""))
    tfd = data["tf"]
    if s.map_frame not in tfd["frames"]:
        out.append(
            _problem(
                "error",
                f"no '{s.map_frame}' frame in TF: the session has no SLAM pose",
                "record the SLAM node's /tf, or set session.map_frame",
            )
        )
    elif tfd["camera_frame"] and not tfd["connected"]:
        if tfd["robot_connected"]:
            out.append(
                _problem(
                    "warning",
                    f"no TF from {s.robot_frame} to {tfd['camera_frame']}",
                    "the configured camera extrinsic (camera.translation_m, camera.rotation_xyzw) is used; check it",
                )
            )
        else:
            out.append(
                _problem(
                    "error",
                    f"{tfd['camera_frame']} is not connected to {s.map_frame} in TF",
                    "record /tf and /tf_static, or set session.robot_frame",
                )
            )
    for e in tfd["edges"]:
        if not e["static"] and e["max_gap_ms"] > 500:
            out.append(
                _problem(
                    "warning",
                    f"TF {e['parent']} -> {e['child']} has a gap of {e['max_gap_ms']:.0f} ms",
                    "frames inside the gap get no pose and are skipped",
                )
            )
    for r in tfd["reparented"]:
        out.append(_problem("warning", f"TF frame changes parent: {r}", "only the latest parent is kept"))
    if roles.map is None:
        out.append(_problem("warning", "no OccupancyGrid topic", "fusion needs the SLAM map; record /map"))
    if roles.scan is None:
        out.append(_problem("info", "no LaserScan topic", ""))
    sync = data["sync"]
    if roles.color and roles.depth and sync["pairs"] == 0:
        out.append(
            _problem(
                "error",
                f"no color-depth pair within {sync['tolerance_ms']} ms",
                "raise session.time_tolerance_ms or try session.stamp_source: receive",
            )
        )
    elif sync["pairs"] and sync["pairs_with_pose"] == 0 and s.map_frame in tfd["frames"]:
        out.append(_problem("error", "no color-depth pair has a pose in TF", "check that TF covers the image times"))
    for t in data["topics"]:
        if t["header_offset_ms"] is not None and abs(t["header_offset_ms"]) > 1000:
            out.append(
                _problem(
                    "warning",
                    f"{t['name']}: header stamps differ from receive times by {t['header_offset_ms']:.0f} ms",
                    "set session.stamp_source: receive if the header clock is wrong",
                )
            )
    for name, err in failures.items():
        out.append(_problem("error" if name in (roles.color, roles.depth) else "warning", err, ""))
    undecodable = [t["name"] for t in data["topics"] if not session.topics[t["name"]].decodable]
    if undecodable:
        out.append(
            _problem(
                "info",
                f"{len(undecodable)} topics cannot be decoded (counted only): {', '.join(undecodable[:5])}{' ...' if len(undecodable) > 5 else ''}",
                "",
            )
        )
    return out
