"""Bags written by the bag libraries' own writers, for the tests: rosbags (ROS 1, ROS 2 sqlite3, ROS 2 MCAP) and
mcap (bare MCAP with ROS 2 or ROS 1 messages), from :class:`Msg` descriptions independent of the container."""
from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

#: tf2_msgs/TFMessage, which rosbags' ROS 1 type store does not ship
_TF_MSGDEF = "geometry_msgs/TransformStamped[] transforms"


@dataclass
class Msg:
    topic: str
    msgtype: str  # ROS 2 style
    log_ns: int
    stamp_ns: int
    frame_id: str = ""
    f: dict[str, Any] = field(default_factory=dict)


def _ros_obj(ts: Any, ros1: bool, m: Msg) -> Any:
    T = ts.types["builtin_interfaces/msg/Time"]
    Hd = ts.types["std_msgs/msg/Header"]
    hdr = dict(stamp=T(sec=m.stamp_ns // 10**9, nanosec=m.stamp_ns % 10**9), frame_id=m.frame_id)
    if ros1:
        hdr["seq"] = 0
    header = Hd(**hdr)
    f = m.f
    cls = ts.types[m.msgtype]
    if m.msgtype == "sensor_msgs/msg/Image":
        return cls(header=header, height=f["height"], width=f["width"], encoding=f["encoding"],
                   is_bigendian=f["is_bigendian"], step=f["step"], data=np.frombuffer(f["data"], np.uint8))
    if m.msgtype == "sensor_msgs/msg/CompressedImage":
        return cls(header=header, format=f["format"], data=np.frombuffer(f["data"], np.uint8))
    if m.msgtype == "sensor_msgs/msg/CameraInfo":
        roi = ts.types["sensor_msgs/msg/RegionOfInterest"](x_offset=0, y_offset=0, height=0, width=0, do_rectify=False)
        arrays = {n: np.asarray(f[n], np.float64) for n in ("d", "k", "r", "p")}
        if ros1:
            arrays = {n.upper(): v for n, v in arrays.items()}
        return cls(header=header, height=f["height"], width=f["width"], distortion_model=f["distortion_model"],
                   binning_x=f["binning_x"], binning_y=f["binning_y"], roi=roi, **arrays)
    if m.msgtype == "sensor_msgs/msg/PointCloud2":
        pf = ts.types["sensor_msgs/msg/PointField"]
        return cls(header=header, height=f["height"], width=f["width"], fields=[pf(**x) for x in f["fields"]],
                   is_bigendian=bool(f["is_bigendian"]), point_step=f["point_step"], row_step=f["row_step"],
                   data=np.frombuffer(f["data"], np.uint8), is_dense=bool(f["is_dense"]))
    if m.msgtype == "tf2_msgs/msg/TFMessage":
        return cls(transforms=[_transform(ts, ros1, t) for t in f["transforms"]])
    return cls(data=f["text"])


def _transform(ts: Any, ros1: bool, t: dict) -> Any:
    """A geometry_msgs/TransformStamped from ``{"parent", "child", "stamp_ns", "t": (x, y, z), "q": (x, y, z, w)}``."""
    T = ts.types["builtin_interfaces/msg/Time"]
    hdr = dict(stamp=T(sec=t["stamp_ns"] // 10**9, nanosec=t["stamp_ns"] % 10**9), frame_id=t["parent"])
    if ros1:
        hdr["seq"] = 0
    v3, q4 = ts.types["geometry_msgs/msg/Vector3"], ts.types["geometry_msgs/msg/Quaternion"]
    tr = ts.types["geometry_msgs/msg/Transform"](translation=v3(*map(float, t["t"])), rotation=q4(*map(float, t["q"])))
    return ts.types["geometry_msgs/msg/TransformStamped"](header=ts.types["std_msgs/msg/Header"](**hdr),
                                                          child_frame_id=t["child"], transform=tr)


def _ros1_store() -> Any:
    from rosbags.typesys import Stores, get_types_from_msg, get_typestore

    ts = get_typestore(Stores.ROS1_NOETIC)
    ts.register(get_types_from_msg(_TF_MSGDEF, "tf2_msgs/msg/TFMessage"))
    return ts


def write_ros1(path: Path, msgs: list[Msg], *, compression: str = "", chunk: int | None = None) -> Path:
    from rosbags.rosbag1 import Writer

    ts = _ros1_store()
    w = Writer(path)
    if compression:
        w.set_compression(Writer.CompressionFormat[compression.upper()])
    if chunk:
        w.chunk_threshold = chunk
    with w:
        _write_all(w, ts, msgs, lambda m: ts.serialize_ros1(_ros_obj(ts, True, m), m.msgtype))
    return path


def _write_all(w: Any, ts: Any, msgs: list[Msg], serialize: Any) -> None:
    """Every message into a rosbags writer, one connection per topic."""
    conns: dict[str, Any] = {}
    for m in msgs:
        if m.topic not in conns:
            conns[m.topic] = w.add_connection(m.topic, m.msgtype, typestore=ts)
        w.write(conns[m.topic], m.log_ns, serialize(m))


def write_ros2(path: Path, msgs: list[Msg], storage: str) -> Path:
    from rosbags.rosbag2 import StoragePlugin, Writer
    from rosbags.typesys import Stores, get_typestore

    ts = get_typestore(Stores.ROS2_HUMBLE)
    plugin = StoragePlugin.MCAP if storage == "mcap" else StoragePlugin.SQLITE3
    with Writer(path, version=9, storage_plugin=plugin) as w:
        _write_all(w, ts, msgs, lambda m: ts.serialize_cdr(_ros_obj(ts, False, m), m.msgtype))
    return path


def _as_dict(m: Msg) -> dict[str, Any]:
    if m.msgtype == "std_msgs/msg/String":
        return {"data": m.f["text"]}
    if m.msgtype == "tf2_msgs/msg/TFMessage":
        return {"transforms": [{"header": {"stamp": {"sec": t["stamp_ns"] // 10**9, "nanosec": t["stamp_ns"] % 10**9},
                                           "frame_id": t["parent"]}, "child_frame_id": t["child"],
                                "transform": {"translation": dict(zip("xyz", map(float, t["t"]))),
                                              "rotation": dict(zip("xyzw", map(float, t["q"])))}}
                               for t in m.f["transforms"]]}
    d = {"header": {"stamp": {"sec": m.stamp_ns // 10**9, "nanosec": m.stamp_ns % 10**9}, "frame_id": m.frame_id}}
    d.update(m.f)
    if m.msgtype == "sensor_msgs/msg/CameraInfo":
        d["roi"] = {"x_offset": 0, "y_offset": 0, "height": 0, "width": 0, "do_rectify": False}
    return d


def write_mcap(path: Path, msgs: list[Msg], *, chunk_size: int = 1 << 20) -> Path:
    """A bare MCAP written by mcap_ros2 (its own CDR encoder, not rosbags')."""
    from mcap_ros2.writer import Writer
    from rosbags.typesys import Stores, get_typestore

    ts = get_typestore(Stores.ROS2_HUMBLE)
    with path.open("wb") as f:
        w = Writer(f, chunk_size=chunk_size)
        schemas: dict[str, Any] = {}
        for m in msgs:
            if m.msgtype not in schemas:
                schemas[m.msgtype] = w.register_msgdef(m.msgtype, ts.generate_msgdef(m.msgtype, ros_version=2)[0])
            w.write_message(m.topic, schemas[m.msgtype], _as_dict(m), log_time=m.log_ns, publish_time=m.log_ns)
        w.finish()
    return path


def write_mcap_ros1(path: Path, msgs: list[Msg]) -> Path:
    """A bare MCAP holding ROS 1 messages (schema encoding ros1msg), written by the plain mcap writer."""
    from mcap.writer import Writer
    from rosbags.typesys import Stores, get_typestore

    ts = get_typestore(Stores.ROS1_NOETIC)
    with path.open("wb") as f:
        w = Writer(f)
        w.start(profile="ros1", library="test")
        chans: dict[str, int] = {}
        schemas: dict[str, int] = {}
        for m in msgs:
            if m.msgtype not in schemas:
                ros1_name = m.msgtype.replace("/msg/", "/")
                text = ts.generate_msgdef(m.msgtype, ros_version=1)[0]
                schemas[m.msgtype] = w.register_schema(ros1_name, "ros1msg", text.encode())
            if m.topic not in chans:
                chans[m.topic] = w.register_channel(m.topic, "ros1", schemas[m.msgtype])
            w.add_message(chans[m.topic], log_time=m.log_ns, publish_time=m.log_ns,
                          data=bytes(ts.serialize_ros1(_ros_obj(ts, True, m), m.msgtype)))
        w.finish()
    return path


WRITERS = {
    "ros1": lambda d, msgs: write_ros1(d / "run.bag", msgs),
    "ros2_sqlite3": lambda d, msgs: write_ros2(d / "run", msgs, "sqlite3"),
    "ros2_mcap": lambda d, msgs: write_ros2(d / "run", msgs, "mcap"),
    "mcap": lambda d, msgs: write_mcap(d / "run.mcap", msgs),
    "mcap_ros1": lambda d, msgs: write_mcap_ros1(d / "run.mcap", msgs),
}


