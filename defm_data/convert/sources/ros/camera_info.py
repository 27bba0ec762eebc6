"""Intrinsics for depth frames from ``sensor_msgs/CameraInfo``.

* Which topic: the ``camera_info`` beside the depth image (``/cam/depth/image_raw`` and
  ``/cam/depth/image_raw/compressedDepth`` → ``/cam/depth/camera_info``), unless the user names one.
* Which matrix: ``K`` for unrectified images, ``P[:3, :3]`` for rectified ones (``image_rect*``); ROS 1 spells the
  fields ``K``/``P``, ROS 2 ``k``/``p``. ``K[0] == 0`` means uncalibrated (CameraInfo.msg): no intrinsics.
* Binning and ROI: CameraInfo describes the full-resolution sensor; an image taken with ``roi`` and ``binning_x/y``
  gets ``c - roi_offset`` and then the pixel-centre scaling by ``1 / binning`` (:meth:`Intrinsics.scaled`).
* Which message: the one with exactly the frame's header stamp; else the nearest stamp within half a frame period;
  else the latest one received (log time) at or before the frame, else the first one in the bag (a latched or
  static camera_info recorded after the first frame).

A :class:`CameraInfoTrack` keeps 16 bytes per camera_info message (stamp, log time) plus one entry per *distinct*
calibration, so even hours of 30 Hz camera_info stay small.
"""
from __future__ import annotations

import math
from array import array
from dataclasses import dataclass
from typing import Any, Iterable

import numpy as np

from defm_data.format.sample import Intrinsics

TRANSPORT_SUFFIXES = ("compressedDepth", "compressed", "theora", "zstd")


@dataclass(frozen=True)
class Calibration:
    """What a depth frame needs from one CameraInfo: the matrix in use and the image size it is for."""

    fx: float
    fy: float
    cx: float
    cy: float
    width: int  # of the image the intrinsics apply to (after ROI and binning); 0 = not stated
    height: int
    distortion_model: str = ""
    distortion: tuple[float, ...] = ()

    @property
    def intrinsics(self) -> Intrinsics:
        return Intrinsics(self.fx, self.fy, self.cx, self.cy)


def info_field(msg: Any, name: str) -> Any:
    """ROS 2 lower-case field, else the ROS 1 upper-case one (``k`` / ``K``)."""
    v = getattr(msg, name, None)
    return v if v is not None else getattr(msg, name.upper())


def calibration_from_msg(msg: Any, matrix: str = "K") -> Calibration | None:
    """The calibration in a CameraInfo message (``matrix`` = ``"K"`` or ``"P"``); None if uncalibrated."""
    if matrix == "P":
        p = np.asarray(info_field(msg, "p"), np.float64).reshape(-1)
        if p.size != 12:
            return None
        fx, cx, fy, cy = p[0], p[2], p[5], p[6]
    else:
        k = np.asarray(info_field(msg, "k"), np.float64).reshape(-1)
        if k.size != 9:
            return None
        fx, cx, fy, cy = k[0], k[2], k[4], k[5]
    if not (fx > 0 and fy > 0 and all(math.isfinite(v) for v in (fx, fy, cx, cy))):
        return None
    width, height = int(msg.width), int(msg.height)
    bx, by = max(int(msg.binning_x), 1), max(int(msg.binning_y), 1)
    roi = msg.roi
    if int(roi.width) > 0 and int(roi.height) > 0:
        cx, cy = cx - int(roi.x_offset), cy - int(roi.y_offset)
        width, height = int(roi.width), int(roi.height)
    intr = Intrinsics(float(fx), float(fy), float(cx), float(cy))
    if bx > 1 or by > 1:
        intr = intr.scaled(1.0 / bx, 1.0 / by)
        width, height = width // bx, height // by
    d = tuple(float(x) for x in np.asarray(info_field(msg, "d"), np.float64).reshape(-1))
    return Calibration(intr.fx, intr.fy, intr.cx, intr.cy, width, height, str(msg.distortion_model),
                       d if any(d) else ())


def image_topic_base(topic: str) -> str:
    """The image topic without its image_transport suffix (``.../image_raw/compressedDepth`` → ``.../image_raw``)."""
    parts = topic.rstrip("/").split("/")
    if len(parts) > 2 and parts[-1] in TRANSPORT_SUFFIXES:
        parts = parts[:-1]
    return "/".join(parts)


def camera_info_topic_for(depth_topic: str, info_topics: Iterable[str]) -> str | None:
    """The camera_info topic in the same namespace as ``depth_topic`` (walking up the namespaces), or None."""
    infos = set(info_topics)
    ns = image_topic_base(depth_topic).rsplit("/", 1)[0]
    while True:
        cand = f"{ns}/camera_info"
        if cand in infos:
            return cand
        if not ns:
            return None
        ns = ns.rsplit("/", 1)[0]


def uses_rectified_matrix(depth_topic: str) -> bool:
    """``image_rect``, ``image_rect_raw`` ...: the image is rectified, so P applies."""
    return "rect" in image_topic_base(depth_topic).rsplit("/", 1)[-1]


class CameraInfoTrack:
    """All camera_info messages of one topic, for matching depth frames by stamp."""

    def __init__(self, topic: str):
        self.topic = topic
        self._stamps = array("q")
        self._logs = array("q")
        self._which = array("i")
        self._calibs: list[Calibration | None] = []
        self._ids: dict[Calibration | None, int] = {}
        self._frozen: tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray] | None = None

    def __len__(self) -> int:
        return len(self._stamps)

    def add(self, stamp_ns: int, log_ns: int, calib: Calibration | None) -> None:
        i = self._ids.setdefault(calib, len(self._calibs))
        if i == len(self._calibs):
            self._calibs.append(calib)
        self._stamps.append(stamp_ns)
        self._logs.append(log_ns)
        self._which.append(i)
        self._frozen = None

    def _arrays(self) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        if self._frozen is None:
            stamps = np.frombuffer(self._stamps, np.int64) if len(self._stamps) else np.zeros(0, np.int64)
            logs = np.frombuffer(self._logs, np.int64) if len(self._logs) else np.zeros(0, np.int64)
            by_stamp = np.argsort(stamps, kind="stable")
            by_log = np.argsort(logs, kind="stable")
            self._frozen = (stamps[by_stamp], by_stamp, logs[by_log], by_log)
        return self._frozen

    @property
    def distinct(self) -> int:
        return len(self._calibs)

    def match(self, stamp_ns: int, log_ns: int, period_ns: float | None) -> tuple[Calibration | None, str]:
        """``(calibration, how)``; how is ``exact``, ``nearest``, ``latest``, ``first`` or ``none``."""
        if not len(self._stamps):
            return None, "none"
        stamps, s_order, logs, l_order = self._arrays()
        which = self._which
        i = int(np.searchsorted(stamps, stamp_ns))
        if i < stamps.size and stamps[i] == stamp_ns:
            return self._calibs[which[s_order[i]]], "exact"
        if period_ns and period_ns > 0:
            best = None
            for j in (i - 1, i):  # neighbours; on a tie the earlier stamp wins
                if 0 <= j < stamps.size:
                    dist = abs(int(stamps[j]) - stamp_ns)
                    if dist <= period_ns / 2 and (best is None or dist < best[0]):
                        best = (dist, j)
            if best is not None:
                j = int(np.searchsorted(stamps, stamps[best[1]]))  # the first received of equal stamps
                return self._calibs[which[s_order[j]]], "nearest"
        k = int(np.searchsorted(logs, log_ns, side="right")) - 1
        if k >= 0:
            return self._calibs[which[l_order[k]]], "latest"
        return self._calibs[which[l_order[0]]], "first"
