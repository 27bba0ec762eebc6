"""``sensor_msgs/PointCloud2`` topics of a bag as depth frames (the rosbag converter's ``--projection``).

* Which topics: every PointCloud2 topic, or those named with ``--topic``; ``--list-topics`` shows them with
  their point counts, fields and frames.
* ``--projection range``: each cloud becomes a range image (:mod:`..lidar.rangeimage`); nothing else is needed.
* ``--projection camera``: each cloud is projected into the camera of a ``camera_info`` topic (``--lidar-camera``,
  or the bag's only one), matched by header stamp within ``--camera-tolerance`` seconds (the nearest; a camera
  whose calibration never changes matches any time). The image is the rectified one: ``P`` (3×4, its
  ``Tx``/``Ty`` column included) after ROI and binning, so ``M = P · T`` with ``T`` the cloud frame → camera
  frame transform, found in ``/tf_static`` (chained through the tree) or given as a YAML file
  (``--extrinsics``, :func:`..lidar.extrinsics.read_calibration`).
* What is skipped, counted by reason: ``no_transform`` (the frames are not connected in ``/tf_static``),
  ``no_camera_info_in_tolerance``, ``bad_transform`` (a NaN or non-unit quaternion in ``/tf_static``), and a
  malformed cloud by its decoder's reason (``truncated_cloud``, ``too_many_points``, ``bad_fields``, ...).
"""
from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any, Callable, Iterator

import numpy as np

from ...converter import ConversionError
from ..lidar.camera import CameraProjection
from ..lidar.cloud import CloudError
from ..lidar.extrinsics import ExtrinsicsError, TransformTree, from_quaternion, read_calibration
from ..lidar.frames import LidarOptions, cloud_sample
from ..lidar.pointcloud2 import decode_message
from .bagreader import CAMERA_INFO, POINTCLOUD2, TF_STATIC_TOPIC, Bag, BagMessage, ReadProblem, TopicSummary
from .camera_info import CameraInfoTrack, calibration_from_msg, info_field
from ....format.sample import DepthSample, Intrinsics

Skip = Callable[[str, str], None]


def cloud_topics(topics: dict[str, TopicSummary]) -> list[TopicSummary]:
    return [t for t in topics.values() if t.msgtype == POINTCLOUD2]


def describe_cloud_topic(bag: Bag, t: TopicSummary) -> str:
    """``128x2048 points, x y z intensity ring, frame os_sensor`` from the topic's first message."""
    first = bag.first_message(t.topic)
    try:
        msg = first.decode() if first is not None else None
    except Exception:  # a first message that does not deserialise: the listing says so
        msg = None
    if msg is None:
        return "first message unreadable"
    names = " ".join(str(f.name) for f in msg.fields)
    return f"{int(msg.height)}x{int(msg.width)} points, {names}, frame {msg.header.frame_id or '?'}"


@dataclass(frozen=True)
class CloudCamera:
    """A camera_info as the projection needs it: the rectified P (after ROI and binning) and its frame."""

    fx: float
    fy: float
    cx: float
    cy: float
    tx: float
    ty: float
    width: int
    height: int
    frame_id: str

    def projection(self, lidar_to_camera: np.ndarray) -> CameraProjection:
        p = np.array([[self.fx, 0.0, self.cx, self.tx], [0.0, self.fy, self.cy, self.ty], [0.0, 0.0, 1.0, 0.0]])
        return CameraProjection(self.width, self.height, p @ lidar_to_camera, Intrinsics(self.fx, self.fy, self.cx,
                                                                                          self.cy))


def camera_from_info(msg: Any, matrix: str = "P") -> CloudCamera | None:
    """The camera of one CameraInfo (``P``, or ``K`` with no translation column); None when uncalibrated."""
    calib = calibration_from_msg(msg, matrix)
    if calib is None or not (calib.width and calib.height):
        return None
    tx = ty = 0.0
    if matrix == "P":
        p = np.asarray(info_field(msg, "p"), np.float64).reshape(-1)
        bx, by = max(int(msg.binning_x), 1), max(int(msg.binning_y), 1)
        tx, ty = float(p[3]) / bx, float(p[7]) / by
        if not (math.isfinite(tx) and math.isfinite(ty)):
            return None
    return CloudCamera(calib.fx, calib.fy, calib.cx, calib.cy, tx, ty, calib.width, calib.height,
                       str(msg.header.frame_id).lstrip("/"))


def decoded_messages(bag: Bag, topic: str, skip: Skip, reason: str) -> Iterator[tuple[BagMessage, Any]]:
    """``(message, decoded)`` of every readable message of a small side topic (the whole bag: latched and static
    messages are recorded at its start); damage and undecodable messages are counted (``reason``) and passed over."""
    for m in bag.messages([topic]):
        if isinstance(m, ReadProblem):
            skip(m.reason, m.detail)
            continue
        try:
            yield m, m.decode()
        except Exception as e:  # damaged bytes: that message only
            skip(reason, f"{topic} @ {m.log_ns}: {type(e).__name__}: {e}")


def read_tf_static(bag: Bag, skip: Skip) -> TransformTree:
    """Every transform on ``/tf_static``."""
    tree = TransformTree()
    if TF_STATIC_TOPIC not in bag.topics():
        return tree
    for _, msg in decoded_messages(bag, TF_STATIC_TOPIC, skip, "undecodable_message"):
        for ts in msg.transforms:
            tr, rot = ts.transform.translation, ts.transform.rotation
            where = f"{TF_STATIC_TOPIC} {ts.header.frame_id} -> {ts.child_frame_id}"
            try:
                t = from_quaternion((rot.x, rot.y, rot.z, rot.w), (tr.x, tr.y, tr.z), where)
            except ExtrinsicsError as e:
                skip("bad_transform", str(e))
                continue
            tree.add(str(ts.header.frame_id), str(ts.child_frame_id), t)
    return tree


class CloudFrames:
    """The PointCloud2 half of one bag's conversion: set up once per bag, then :meth:`sample` per message."""

    def __init__(self, o: LidarOptions, projection: str, *, camera_topic: str | None, extrinsics: str | None,
                 tolerance_s: float, matrix: str = "P"):
        self.o, self.projection = o, projection
        self.camera_topic, self.tolerance_ns = camera_topic, tolerance_s * 1e9
        self.matrix = matrix
        self.fixed: np.ndarray | None = None
        self.yaml_camera: CloudCamera | None = None
        if extrinsics:
            try:
                calib = read_calibration(extrinsics)
            except ExtrinsicsError as e:
                raise ConversionError(str(e)) from None
            self.fixed = calib.lidar_to_camera
            if calib.intrinsics is not None and calib.width and calib.height:
                i = calib.intrinsics
                self.yaml_camera = CloudCamera(i.fx, i.fy, i.cx, i.cy, 0.0, 0.0, calib.width, calib.height, "")
        self.tree = TransformTree()
        self.track: CameraInfoTrack | None = None

    def prepare(self, bag: Bag, topics: dict[str, TopicSummary], skip: Skip) -> tuple[str, str] | None:
        """Read what the projection needs from the bag; returns ``(reason, detail)`` of why none of its clouds can
        be projected, or None."""
        if self.projection != "camera":
            return None
        if self.fixed is None:
            self.tree = read_tf_static(bag, skip)
        infos = sorted(t.topic for t in topics.values() if t.msgtype == CAMERA_INFO)
        topic = self.camera_topic or (infos[0] if len(infos) == 1 else None)
        if topic is None:
            if self.yaml_camera is not None:
                return None
            return ("no_camera", f"--projection camera needs --lidar-camera CAMERA_INFO_TOPIC (camera_info topics "
                                 f"in the bag: {', '.join(infos) or 'none'})")
        if topic not in topics:
            return ("no_camera", f"--lidar-camera {topic} is not in this bag (camera_info topics: "
                                 f"{', '.join(infos) or 'none'})")
        self.track = CameraInfoTrack(topic)
        for m, msg in decoded_messages(bag, topic, skip, "undecodable_camera_info"):
            try:
                self.track.add(int(msg.header.stamp.sec) * 1_000_000_000 + int(msg.header.stamp.nanosec), m.log_ns,
                               camera_from_info(msg, self.matrix))
            except Exception as e:  # a camera_info whose fields are not what they claim: that message only
                skip("undecodable_camera_info", f"{topic} @ {m.log_ns}: {type(e).__name__}: {e}")
        return None

    def _camera(self, stamp: int, log_ns: int, where: str) -> tuple[CloudCamera, str]:
        if self.track is None or not len(self.track):
            if self.yaml_camera is not None:
                return self.yaml_camera, "yaml"
            raise CloudError("no_camera_info_in_tolerance", f"{where}: no camera_info on "
                                                             f"{self.camera_topic or 'the camera topic'}")
        cam, how = self.track.match(stamp, log_ns, 2 * self.tolerance_ns)  # nearest within ± tolerance
        if how in ("latest", "first"):
            if self.track.distinct != 1:
                raise CloudError("no_camera_info_in_tolerance",
                                 f"{where}: no camera_info within {self.tolerance_ns / 1e9:g} s of the cloud's stamp "
                                 "(and the calibration changes over the bag)")
            how = "static"
        if cam is None:
            raise CloudError("uncalibrated_camera", f"{where}: the matched camera_info is uncalibrated or has no size")
        return cam, how

    def sample(self, m: BagMessage, msg: Any, *, item: str, stamp: int, extra: dict[str, Any], sensor: str | None,
               split: str) -> DepthSample:
        """The depth frame of one cloud message; raises CloudError (the skip's reason) when there is none."""
        where = f"{m.topic} @ {m.log_ns}"
        cloud = decode_message(msg, where=where)
        frame = str(msg.header.frame_id).lstrip("/")
        origin = {"bag": item, "topic": m.topic, "stamp": stamp, "frame_id": str(msg.header.frame_id)}
        camera = None
        if self.projection == "camera":
            cam, how = self._camera(stamp, m.log_ns, where)
            if self.fixed is not None:
                t = self.fixed
            else:
                t = self.tree.lookup(cam.frame_id, frame) if cam.frame_id else None
                if t is None:
                    raise CloudError("no_transform", f"{where}: no /tf_static path from {frame or '(no frame)'} to "
                                                     f"{cam.frame_id or '(no frame)'} and no --extrinsics")
            camera = cam.projection(t)
            extra = {**extra, "camera_info": {"topic": self.track.topic if self.track else None, "match": how}}
        return cloud_sample(cloud, self.o, self.projection, origin=origin, sensor=sensor, split=split,
                            camera=camera, where=where, extra=extra)
