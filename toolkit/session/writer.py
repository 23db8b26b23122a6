"""Writing sessions in every format semmap reads: ROS1 bag, ROS2 bag (sqlite3 or mcap storage), bare MCAP.

Messages are built with :meth:`SessionWriter.build`, which takes field names case-insensitively and
fills every field not given with its zero value, so the same call builds a ROS1 ``CameraInfo`` (``K``,
``Header.seq``) and a ROS2 one (``k``). Helpers build the common sensor messages from numpy arrays.
The output appears atomically: it is written under a temporary name and renamed on :meth:`close`; on
an exception inside a ``with`` block nothing is left behind.

Example:
    >>> with SessionWriter("out.bag", "ros1") as w:                            # doctest: +SKIP
    ...     w.write("/camera/depth", t_ns, w.image(t_ns, "cam", depth_mm, "16UC1"))
"""

from __future__ import annotations

import contextlib
from pathlib import Path
from types import TracebackType
from typing import Any

import cv2
import numpy as np
from numpy.typing import NDArray
from rosbags.typesys.store import Typestore

from toolkit.errors import UsageError
from toolkit.files import atomic_output
from toolkit.geometry import quat_from_yaw
from toolkit.records import CameraIntrinsics, OccupancyGrid, StampedTransform
from toolkit.session.typestore import ros1_store, ros2_store

__all__ = ["SESSION_FORMATS", "SessionWriter"]

SESSION_FORMATS = ("ros1", "ros2-sqlite3", "ros2-mcap", "mcap")
_BASE_ZERO: dict[str, Any] = {"string": "", "bool": False, "float32": 0.0, "float64": 0.0}
_NP_DTYPES = {
    "uint8": np.uint8,
    "int8": np.int8,
    "uint16": np.uint16,
    "int16": np.int16,
    "uint32": np.uint32,
    "int32": np.int32,
    "uint64": np.uint64,
    "int64": np.int64,
    "float32": np.float32,
    "float64": np.float64,
    "byte": np.uint8,
    "char": np.uint8,
    "octet": np.uint8,
    "bool": np.bool_,
}


class SessionWriter:
    """Write one session file or folder.

    Args:
        path: output ``.bag`` (ros1), folder (ros2-*), or ``.mcap`` (mcap).
        fmt: one of :data:`SESSION_FORMATS`.
        overwrite: replace an existing output.

    Raises:
        UsageError: unknown format, or the output exists and ``overwrite`` is false.
    """

    def __init__(self, path: str | Path, fmt: str, *, overwrite: bool = False) -> None:
        if fmt not in SESSION_FORMATS:
            raise UsageError(f"unknown session format {fmt!r}; choose one of {', '.join(SESSION_FORMATS)}")
        self.path = Path(path)
        self.format = fmt
        if self.path.exists() and not overwrite:
            raise UsageError(f"{self.path}: already exists; pass --force (overwrite) to replace it")
        self.store: Typestore = ros1_store() if fmt == "ros1" else ros2_store()
        self._stack = contextlib.ExitStack()
        self._tmp = self._stack.enter_context(atomic_output(self.path, directory=fmt.startswith("ros2")))
        self._conns: dict[str, Any] = {}
        self._types: dict[str, str] = {}
        self._closed = False
        if fmt == "ros1":
            from rosbags.rosbag1 import Writer as Ros1Writer

            self._w: Any = Ros1Writer(self._tmp)
            self._w.open()
        elif fmt.startswith("ros2"):
            from rosbags.rosbag2 import StoragePlugin
            from rosbags.rosbag2 import Writer as Ros2Writer

            plugin = StoragePlugin.SQLITE3 if fmt == "ros2-sqlite3" else StoragePlugin.MCAP
            self._w = Ros2Writer(self._tmp, version=9, storage_plugin=plugin)
            self._w.open()
        else:
            from mcap.writer import Writer as McapWriter

            self._fh = self._tmp.open("wb")
            self._w = McapWriter(self._fh)
            self._w.start(profile="ros2", library="semmap")

    # ------------------------------------------------------------------------------------------ writing
    def _connection(self, topic: str, msgtype: str) -> Any:
        conn = self._conns.get(topic)
        if conn is not None:
            if self._types[topic] != msgtype:
                raise UsageError(f"topic {topic!r} already carries {self._types[topic]}, not {msgtype}")
            return conn
        if self.format == "mcap":
            _, msgdef = self.store.generate_msgdef(msgtype, ros_version=2)
            schema_id = self._w.register_schema(name=msgtype, encoding="ros2msg", data=msgdef.encode())
            conn = self._w.register_channel(topic=topic, message_encoding="cdr", schema_id=schema_id)
        else:
            conn = self._w.add_connection(topic, msgtype, typestore=self.store)
        self._conns[topic] = conn
        self._types[topic] = msgtype
        return conn

    def write(self, topic: str, log_time_ns: int, msg: Any) -> None:
        """Serialize ``msg`` and write it on ``topic`` at receive time ``log_time_ns``."""
        msgtype = msg.__msgtype__
        conn = self._connection(topic, msgtype)
        if self.format == "ros1":
            self._w.write(conn, log_time_ns, self.store.serialize_ros1(msg, msgtype))
        elif self.format.startswith("ros2"):
            self._w.write(conn, log_time_ns, self.store.serialize_cdr(msg, msgtype))
        else:
            data = self.store.serialize_cdr(msg, msgtype)
            self._w.add_message(channel_id=conn, log_time=log_time_ns, publish_time=log_time_ns, data=bytes(data))

    def close(self) -> None:
        """Finish the file and move it into place."""
        if self._closed:
            return
        self._closed = True
        if self.format == "mcap":
            self._w.finish()
            self._fh.close()
        else:
            self._w.close()
        self._stack.close()

    def abort(self) -> None:
        """Drop everything written; the output path is left as it was."""
        if self._closed:
            return
        self._closed = True
        with contextlib.suppress(Exception):
            if self.format == "mcap":
                self._fh.close()
            else:
                self._w.close()
        self._stack.__exit__(RuntimeError, RuntimeError("aborted"), None)

    def __enter__(self) -> SessionWriter:
        return self

    def __exit__(self, et: type[BaseException] | None, ev: BaseException | None, tb: TracebackType | None) -> None:
        if et is None:
            self.close()
        else:
            self.abort()

    # ------------------------------------------------------------------------------------------ building
    def build(self, msgtype: str, **fields: Any) -> Any:
        """A message of ``msgtype`` with the given fields (case-insensitive); the rest zero."""
        if msgtype not in self.store.fielddefs:
            raise UsageError(f"unknown message type {msgtype!r}")
        _, defs = self.store.fielddefs[msgtype]
        given = {k.lower(): v for k, v in fields.items()}
        kwargs = {}
        for name, desc in defs:
            kwargs[name] = given.pop(name.lower()) if name.lower() in given else self._zero(desc)
        if given:
            raise UsageError(f"{msgtype} has no field(s) {', '.join(given)}")
        return self.store.types[msgtype](**kwargs)

    def _zero(self, desc: Any) -> Any:
        kind, spec = desc
        kind = int(kind)
        if kind == 1:  # BASE
            typ = spec[0]
            return _BASE_ZERO.get(typ, 0)
        if kind == 2:  # NAME
            return self.build(spec)
        sub, length = spec
        if int(sub[0]) == 1 and sub[1][0] in _NP_DTYPES:
            return np.zeros(length if kind == 3 else 0, dtype=_NP_DTYPES[sub[1][0]])
        return [self._zero(sub) for _ in range(length if kind == 3 else 0)]

    def header(self, stamp_ns: int, frame_id: str) -> Any:
        """``std_msgs/Header`` at ``stamp_ns``."""
        stamp = self.build("builtin_interfaces/msg/Time", sec=stamp_ns // 1_000_000_000, nanosec=stamp_ns % 1_000_000_000)
        return self.build("std_msgs/msg/Header", stamp=stamp, frame_id=frame_id)

    def image(self, stamp_ns: int, frame_id: str, array: NDArray[Any], encoding: str) -> Any:
        """``sensor_msgs/Image`` from ``(H, W)`` or ``(H, W, C)`` pixels, little-endian, no padding."""
        arr = np.ascontiguousarray(array)
        if arr.dtype.byteorder == ">":
            arr = arr.astype(arr.dtype.newbyteorder("<"))
        h, w = arr.shape[:2]
        step = arr.strides[0]
        return self.build(
            "sensor_msgs/msg/Image",
            header=self.header(stamp_ns, frame_id),
            height=h,
            width=w,
            encoding=encoding,
            is_bigendian=0,
            step=step,
            data=arr.view(np.uint8).reshape(-1),
        )

    def compressed_image(self, stamp_ns: int, frame_id: str, rgb: NDArray[np.uint8], fmt: str = "jpeg", quality: int = 90) -> Any:
        """``sensor_msgs/CompressedImage`` (jpeg or png) of an RGB image."""
        bgr = cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR)
        ext, params = (".jpg", [cv2.IMWRITE_JPEG_QUALITY, quality]) if fmt == "jpeg" else (".png", [])
        ok, buf = cv2.imencode(ext, bgr, params)
        if not ok:
            raise UsageError(f"cannot encode image as {fmt}")
        return self.build(
            "sensor_msgs/msg/CompressedImage",
            header=self.header(stamp_ns, frame_id),
            format=f"bgr8; {fmt} compressed bgr8",
            data=buf.reshape(-1),
        )

    def compressed_depth(self, stamp_ns: int, frame_id: str, depth_mm: NDArray[np.uint16]) -> Any:
        """``compressedDepth`` CompressedImage (12-byte header + 16-bit PNG) of millimetre depth."""
        ok, buf = cv2.imencode(".png", np.ascontiguousarray(depth_mm, dtype=np.uint16))
        if not ok:
            raise UsageError("cannot encode depth as PNG")
        header = np.zeros(3, dtype="<u4").tobytes()  # format enum (INV_DEPTH) + two unused floats for 16UC1
        data = np.frombuffer(header + buf.tobytes(), dtype=np.uint8)
        return self.build(
            "sensor_msgs/msg/CompressedImage",
            header=self.header(stamp_ns, frame_id),
            format="16UC1; compressedDepth png",
            data=data,
        )

    def camera_info(self, stamp_ns: int, cam: CameraIntrinsics) -> Any:
        """``sensor_msgs/CameraInfo`` of ``cam``."""
        P = np.zeros((3, 4))
        P[:, :3] = cam.K
        D = cam.D if cam.D.size else np.zeros(5)
        return self.build(
            "sensor_msgs/msg/CameraInfo",
            header=self.header(stamp_ns, cam.frame_id),
            height=cam.height,
            width=cam.width,
            distortion_model=cam.distortion_model,
            d=np.asarray(D, np.float64),
            k=cam.K.astype(np.float64).ravel(),
            r=np.eye(3).ravel(),
            p=P.ravel(),
        )

    def _transform_stamped(self, tf: StampedTransform) -> Any:
        t, q = tf.translation, tf.rotation_xyzw
        return self.build(
            "geometry_msgs/msg/TransformStamped",
            header=self.header(tf.stamp_ns, tf.parent),
            child_frame_id=tf.child,
            transform=self.build(
                "geometry_msgs/msg/Transform",
                translation=self.build("geometry_msgs/msg/Vector3", x=float(t[0]), y=float(t[1]), z=float(t[2])),
                rotation=self.build("geometry_msgs/msg/Quaternion", x=float(q[0]), y=float(q[1]), z=float(q[2]), w=float(q[3])),
            ),
        )

    def tf(self, transforms: list[StampedTransform]) -> Any:
        """``tf2_msgs/TFMessage`` holding ``transforms``."""
        return self.build("tf2_msgs/msg/TFMessage", transforms=[self._transform_stamped(t) for t in transforms])

    def laser_scan(
        self,
        stamp_ns: int,
        frame_id: str,
        angle_min: float,
        angle_increment: float,
        range_min: float,
        range_max: float,
        ranges: NDArray[np.floating],
    ) -> Any:
        """``sensor_msgs/LaserScan``."""
        r = np.asarray(ranges, dtype=np.float32)
        return self.build(
            "sensor_msgs/msg/LaserScan",
            header=self.header(stamp_ns, frame_id),
            angle_min=angle_min,
            angle_max=angle_min + angle_increment * (len(r) - 1),
            angle_increment=angle_increment,
            range_min=range_min,
            range_max=range_max,
            ranges=r,
            intensities=np.zeros(0, np.float32),
        )

    def occupancy_grid(self, grid: OccupancyGrid) -> Any:
        """``nav_msgs/OccupancyGrid`` of ``grid`` (origin yaw as a quaternion)."""
        ox, oy, yaw = grid.origin_xy_yaw
        q = quat_from_yaw(yaw)
        origin = self.build(
            "geometry_msgs/msg/Pose",
            position=self.build("geometry_msgs/msg/Point", x=ox, y=oy, z=0.0),
            orientation=self.build("geometry_msgs/msg/Quaternion", x=q[0], y=q[1], z=q[2], w=q[3]),
        )
        info = self.build(
            "nav_msgs/msg/MapMetaData",
            map_load_time=self.header(grid.stamp_ns, "").stamp,
            resolution=grid.resolution_m,
            width=grid.width,
            height=grid.height,
            origin=origin,
        )
        return self.build(
            "nav_msgs/msg/OccupancyGrid",
            header=self.header(grid.stamp_ns, grid.frame_id),
            info=info,
            data=grid.data.astype(np.int8).ravel(),
        )

    def odometry(
        self,
        stamp_ns: int,
        frame_id: str,
        child_frame: str,
        translation: NDArray[np.floating],
        rotation_xyzw: NDArray[np.floating],
    ) -> Any:
        """``nav_msgs/Odometry`` pose (covariances and twist zero)."""
        t, q = translation, rotation_xyzw
        pose = self.build(
            "geometry_msgs/msg/Pose",
            position=self.build("geometry_msgs/msg/Point", x=float(t[0]), y=float(t[1]), z=float(t[2])),
            orientation=self.build("geometry_msgs/msg/Quaternion", x=float(q[0]), y=float(q[1]), z=float(q[2]), w=float(q[3])),
        )
        return self.build(
            "nav_msgs/msg/Odometry",
            header=self.header(stamp_ns, frame_id),
            child_frame_id=child_frame,
            pose=self.build("geometry_msgs/msg/PoseWithCovariance", pose=pose),
        )
