"""Recognising what each topic of a session is for: color, depth, camera info, scan, map, odometry, TF.

Topic names differ between recorders (``/camera/color/image_raw``, ``/kinect2/qhd/image_color_rect``,
``/kinect2/sd/image_depth_rect``, ``/camera/aligned_depth_to_color/image_raw`` ...). Roles come from the
message type first and the name second; a config value always wins over detection.
"""

from __future__ import annotations

import re
from dataclasses import dataclass, field

from toolkit.config import SessionConfig
from toolkit.errors import SyncError
from toolkit.plain import plain_fields
from toolkit.session.reader import Session, TopicInfo

__all__ = ["IMAGE_TYPES", "Roles", "detect_roles"]

IMAGE_TYPES = ("sensor_msgs/msg/Image", "sensor_msgs/msg/CompressedImage")
INFO_TYPE = "sensor_msgs/msg/CameraInfo"
TF_TYPES = ("tf2_msgs/msg/TFMessage", "tf/msg/tfMessage")

_DEPTH_RE = re.compile(r"depth|disparity", re.I)
_NOT_COLOR_RE = re.compile(r"depth|disparity|\bir\b|/ir/|infra|mono|thermal|mask|label|seg", re.I)


@dataclass(frozen=True)
class Roles:
    """Topics chosen for each role (``None`` where the session has none)."""

    color: str | None = None
    depth: str | None = None
    color_info: str | None = None
    depth_info: str | None = None
    scan: str | None = None
    map: str | None = None
    odom: str | None = None
    tf: tuple[str, ...] = ()
    tf_static: tuple[str, ...] = ()
    candidates: dict[str, list[str]] = field(default_factory=dict)

    def as_dict(self) -> dict[str, object]:
        """Plain dict for JSON."""
        return plain_fields(self, drop=("candidates",))


def _score_color(name: str) -> int:
    n = name.lower()
    score = 0
    for word, pts in (("color", 4), ("rgb", 4), ("image_rect_color", 3), ("qhd", 2), ("hd", 1), ("image_raw", 1)):
        if word in n:
            score += pts
    return score


def _score_depth(name: str) -> int:
    n = name.lower()
    score = 0
    for word, pts in (("registered", 4), ("aligned", 4), ("rect", 2), ("image_raw", 1), ("depth", 1)):
        if word in n:
            score += pts
    return score


def _info_for(image_topic: str | None, infos: list[str]) -> str | None:
    """The CameraInfo topic sharing the longest namespace with ``image_topic``."""
    if image_topic is None or not infos:
        return None
    ns = [p for p in image_topic.split("/")[:-1] if p]
    if ns and ns[-1] in ("compressed", "compressedDepth"):
        ns = ns[:-1]

    def shared(info: str) -> int:
        n = 0
        for a, b in zip([p for p in info.split("/")[:-1] if p], ns, strict=False):
            if a != b:
                break
            n += 1
        return n

    best = max(infos, key=lambda t: (shared(t), -len(t)))
    return best if shared(best) > 0 else None


def detect_roles(topics: dict[str, TopicInfo], cfg: SessionConfig | None = None) -> Roles:
    """Pick a topic for each role.

    Args:
        topics: the session's topics (:attr:`Session.topics`).
        cfg: configured topic names; a configured name must exist.

    Raises:
        SyncError: a configured topic is not in the session.
    """
    cfg = cfg or SessionConfig()
    by_type: dict[str, list[str]] = {}
    for name, info in topics.items():
        by_type.setdefault(info.msgtype, []).append(name)
    images = sorted(n for t in IMAGE_TYPES for n in by_type.get(t, []))
    depth_c = sorted((n for n in images if _DEPTH_RE.search(n)), key=lambda n: (-_score_depth(n), n))
    color_c = sorted((n for n in images if not _NOT_COLOR_RE.search(n)), key=lambda n: (-_score_color(n), n))
    infos = sorted(by_type.get(INFO_TYPE, []))

    def pick(key: str, configured: str | None, cands: list[str]) -> str | None:
        if configured is not None:
            if configured not in topics:
                raise SyncError(
                    f"session config {key} = {configured!r} is not a topic of this session; topics: {', '.join(sorted(topics))}"
                )
            return configured
        return cands[0] if cands else None

    color = pick("color_topic", cfg.color_topic, color_c)
    depth = pick("depth_topic", cfg.depth_topic, depth_c)
    color_info = pick("color_info_topic", cfg.color_info_topic, [x for x in [_info_for(color, infos)] if x])
    depth_info = pick("depth_info_topic", cfg.depth_info_topic, [x for x in [_info_for(depth, infos)] if x])
    scans = sorted(by_type.get("sensor_msgs/msg/LaserScan", []), key=lambda n: (n != "/scan", n))
    maps = sorted(by_type.get("nav_msgs/msg/OccupancyGrid", []), key=lambda n: (n != "/map", n))
    odoms = sorted(by_type.get("nav_msgs/msg/Odometry", []), key=lambda n: ("odom" not in n, n))
    tf_all = sorted(n for t in TF_TYPES for n in by_type.get(t, []))
    return Roles(
        color=color,
        depth=depth,
        color_info=color_info,
        depth_info=depth_info,
        scan=pick("scan_topic", cfg.scan_topic, scans),
        map=pick("map_topic", cfg.map_topic, maps),
        odom=pick("odom_topic", cfg.odom_topic, odoms),
        tf=tuple(n for n in tf_all if "static" not in n),
        tf_static=tuple(n for n in tf_all if "static" in n),
        candidates={"color": color_c, "depth": depth_c, "camera_info": infos, "scan": scans, "map": maps, "odom": odoms},
    )


def roles_of(session: Session, cfg: SessionConfig | None = None) -> Roles:
    """:func:`detect_roles` on an open session."""
    return detect_roles(session.topics, cfg)
