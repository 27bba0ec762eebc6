"""PointCloud2 topics of bags written by the bag libraries' own serializers (rosbags: ROS 1 .bag, ROS 2 sqlite3,
ROS 2 MCAP; mcap_ros2: bare MCAP), in odd layouts (float64, big-endian, padded points and rows, organised clouds,
NaN / inf / zero points), projected into a camera found through /tf_static and matched camera_info, and as range
images; hostile clouds are counted skips."""
from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

import defm_data
from defm_data.convert.converter import ConversionError, get_converter
from defm_data.convert.engine import ConvertSpec, convert
from defm_data.convert.sources.lidar.extrinsics import from_quaternion, invert
from defm_data.convert.sources.lidar.pointcloud2 import encode_pointcloud2
from defm_data.convert.sources.synth import render

from _bags import WRITERS, Msg

T0 = 1_700_000_000 * 10**9 + 7
PERIOD = 100_000_000
H, W = 48, 64
# the tree in /tf_static: base_link -> os_sensor (turned 30° about z, up 0.4 m), base_link -> cam_link (forward
# 0.2 m), cam_link -> cam_optical (REP 103's link -> optical rotation)
Q_Z30 = (0.0, 0.0, np.sin(np.pi / 12), np.cos(np.pi / 12))
Q_OPTICAL = (-0.5, 0.5, -0.5, 0.5)
TF = [{"parent": "base_link", "child": "os_sensor", "stamp_ns": T0, "t": (0.0, 0.05, 0.4), "q": Q_Z30},
      {"parent": "base_link", "child": "cam_link", "stamp_ns": T0, "t": (0.2, 0.0, 0.3), "q": (0, 0, 0, 1.0)},
      {"parent": "cam_link", "child": "cam_optical", "stamp_ns": T0, "t": (0.0, 0.0, 0.0), "q": Q_OPTICAL}]


def _lidar_to_optical() -> np.ndarray:
    t = {x["child"]: from_quaternion(x["q"], x["t"], x["child"]) for x in TF}
    return invert(t["cam_link"] @ t["cam_optical"]) @ t["os_sensor"]


def _frame(k: int):
    return render(11, ("tabletop", "rooms", "outdoor")[k % 3], k, width=W, height=H, artifacts=False)


def _cloud_of(k: int) -> np.ndarray:
    """The rendered frame's points (every hit pixel) in the LiDAR frame os_sensor."""
    f = _frame(k)
    ys, xs = np.nonzero(f.depth > 0)
    z = f.depth[ys, xs].astype(np.float64)
    cam = np.c_[(xs - f.cx) / f.fx * z, (ys - f.cy) / f.fy * z, z, np.ones(len(z))]
    return (invert(_lidar_to_optical()) @ cam.T).T[:, :3]


def _info(stamp: int, f) -> Msg:
    k = [f.fx, 0.0, f.cx, 0.0, f.fy, f.cy, 0.0, 0.0, 1.0]
    p = [f.fx, 0.0, f.cx, 0.0, 0.0, f.fy, f.cy, 0.0, 0.0, 0.0, 1.0, 0.0]
    return Msg("/cam/camera_info", "sensor_msgs/msg/CameraInfo", stamp + 1000, stamp, "cam_optical",
               dict(height=H, width=W, distortion_model="plumb_bob", d=[0.0] * 5, k=k, r=[1.0, 0, 0, 0, 1.0, 0, 0, 0, 1.0],
                    p=p, binning_x=0, binning_y=0))


def _cloud(topic: str, stamp: int, frame: str, fields: dict) -> Msg:
    return Msg(topic, "sensor_msgs/msg/PointCloud2", stamp + 2_000_000, stamp, frame, fields)


def scene() -> tuple[list[Msg], dict[int, np.ndarray]]:
    broken = {"parent": "base_link", "child": "imu", "stamp_ns": T0, "t": (0.0, 0.0, 0.0), "q": (0, 0, float("nan"), 1)}
    msgs = [Msg("/tf_static", "tf2_msgs/msg/TFMessage", T0, 0, f=dict(transforms=TF + [broken]))]
    want = {}
    for k in range(3):
        st = T0 + k * PERIOD
        pts = _cloud_of(k)
        n = len(pts) - len(pts) % 8
        pts = pts[:n]
        # organised (8 rows), float32, big-endian for odd k, padded points and rows, a ring field
        ring = (np.arange(n) % 16).astype(np.uint16)
        msgs.append(_cloud("/os/points", st, "os_sensor",
                           encode_pointcloud2(pts.astype(np.float32), ring=ring, bigendian=bool(k % 2), pad=6,
                                              height=8, row_pad=12, leading=4)))
        # float64, with NaN, inf and zero points, in a frame /tf_static does not know
        odd = np.vstack([pts, [[np.nan, 0, 0], [np.inf, 1, 1], [0, 0, 0]]])
        msgs.append(_cloud("/velo/points", st, "velodyne", encode_pointcloud2(odd, dtype="f8", pad=3)))
        msgs.append(_info(st + 10_000_000, _frame(k)))  # 10 ms after the cloud: within the 50 ms tolerance
        f = _frame(k)
        want[st] = np.rint(f.depth.astype(np.float64) * 256).astype(np.uint16).astype(np.float32) / np.float32(256)
    # a later calibration (another focal length) far from any cloud, and a cloud with no camera_info near it
    f0 = _frame(0)
    f0.fx *= 2
    msgs.append(_info(T0 + 9 * PERIOD, f0))
    msgs.append(_cloud("/os/points", T0 + 5 * PERIOD, "os_sensor", encode_pointcloud2(_cloud_of(0).astype(np.float32))))
    # hostile clouds: cut short, an absurd width x height, a point_step smaller than its fields
    good = encode_pointcloud2(_cloud_of(1)[:100].astype(np.float32))
    for j, bad in enumerate(({**good, "data": good["data"][:-7]},
                             {**good, "width": 2**31, "height": 2**31 - 1, "row_step": 0},
                             {**good, "point_step": 10, "row_step": 1000})):
        msgs.append(_cloud("/os/points", T0 + (6 + j) * PERIOD, "os_sensor", bad))
    msgs.sort(key=lambda m: m.log_ns)
    return msgs, want


def _run(bag: Path, out: Path, **options) -> object:
    return convert(ConvertSpec(source="rosbag", root=str(bag), out=str(out), options=options,
                               curation={"min_valid_fraction": 0.0}), progress=False)


@pytest.mark.parametrize("container", ["ros1", "ros2_sqlite3", "ros2_mcap", "mcap"])
def test_clouds_into_the_camera_through_tf_static(tmp_path, container):
    msgs, want = scene()
    bag = WRITERS[container](tmp_path, msgs)
    summary = _run(bag, tmp_path / "cam", projection="camera", lidar_camera="/cam/camera_info")
    got = {}
    for s in defm_data.iter_samples(tmp_path / "cam"):
        got.setdefault(s["meta"]["origin"]["topic"], {})[s["meta"]["origin"]["stamp"]] = s
    assert sorted(got) == ["/os/points"]  # /velo/points: its frame is not in /tf_static
    assert sorted(got["/os/points"]) == sorted(want)
    for stamp, s in got["/os/points"].items():
        meta = s["meta"]
        assert meta["depth_type"] == "planar" and (meta["width"], meta["height"]) == (W, H)
        assert meta["extra"]["camera_info"] == {"topic": "/cam/camera_info", "match": "nearest"}
        assert meta["origin"]["frame_id"] == "os_sensor"
        # float32 points from float64 geometry: at most one 1/256 m code off the rendered depth, same pixels
        np.testing.assert_array_equal(s["depth"] > 0, want[stamp] > 0)
        assert np.abs(s["depth"] - want[stamp]).max() <= 1 / 256 + 1e-6
    sk = summary.skipped
    assert sk["no_transform"]["count"] == 3 and "velodyne" in sk["no_transform"]["examples"][0]
    assert sk["no_camera_info_in_tolerance"]["count"] == 1
    assert sk["truncated_cloud"]["count"] == 1 and sk["too_many_points"]["count"] == 1
    assert sk["bad_fields"]["count"] == 1
    assert sk["bad_transform"]["count"] == 1 and "NaN" in sk["bad_transform"]["examples"][0]  # base_link -> imu


def test_clouds_as_range_images_and_with_an_extrinsics_yaml(tmp_path):
    msgs, want = scene()
    bag = WRITERS["ros2_mcap"](tmp_path, msgs)
    summary = _run(bag, tmp_path / "rng", projection="range", lidar_model="velodyne-vlp16", rows=16)
    by = {}
    for s in defm_data.iter_samples(tmp_path / "rng"):
        by.setdefault(s["meta"]["origin"]["topic"], []).append(s["meta"])
    assert len(by["/os/points"]) == 4 and len(by["/velo/points"]) == 3
    ring_meta = [m for m in by["/os/points"] if m["extra"]["lidar"]["rows_from"] == "ring"]
    assert len(ring_meta) == 3 and all(m["projection"]["row_elevation_deg"] is not None for m in ring_meta)
    velo = by["/velo/points"][0]
    assert velo["extra"]["lidar"]["rows_from"] == "field_of_view"
    assert velo["extra"]["lidar"]["points"]["nonfinite"] == 2 and velo["extra"]["lidar"]["points"]["zero"] == 1
    assert (velo["height"], velo["width"]) == (16, 1800) and velo["intrinsics"] is None
    assert "no_transform" not in summary.skipped  # range images need no camera
    # the same clouds into the camera with the transform from a YAML instead of /tf_static: /velo/points too
    yaml = tmp_path / "extrinsics.yaml"
    yaml.write_text("lidar_to_camera:\n  matrix: " + json.dumps(_lidar_to_optical().reshape(-1).tolist()) + "\n")
    _run(bag, tmp_path / "yaml", projection="camera", extrinsics=str(yaml), topic=["/velo/points"])
    got = sorted(defm_data.iter_samples(tmp_path / "yaml"), key=lambda s: s["meta"]["origin"]["stamp"])
    assert len(got) == 3
    for s in got:
        w = want[s["meta"]["origin"]["stamp"]]
        np.testing.assert_array_equal(s["depth"], w)  # float64 clouds: the rendered depth's own codes


def test_list_topics_shows_point_clouds_and_bad_options(tmp_path):
    msgs, _ = scene()
    bag = WRITERS["ros1"](tmp_path, msgs)
    conv = get_converter("rosbag")(bag, get_converter("rosbag").Options(list_topics=True))
    text = "\n".join(conv.info())
    assert "point cloud topics (2" in text and "/os/points" in text and "x y z ring" in text
    assert "frame os_sensor" in text and "/tf_static" in text
    for bad in ({"projection": "range"}, {"projection": "range", "lidar_model": "nope"},
                {"projection": "camera", "extrinsics": str(tmp_path / "missing.yaml")}):
        with pytest.raises(ConversionError):
            _run(bag, tmp_path / "x", **bad)
    # no camera to project into: one counted skip per cloud topic, naming the camera_info topics there are
    summary = _run(bag, tmp_path / "nocam", projection="camera", lidar_camera="/nope/camera_info")
    assert summary.num_samples == 0 and summary.skipped["no_camera"]["count"] == 2
    assert "/cam/camera_info" in summary.skipped["no_camera"]["examples"][0]
    # without --projection, a PointCloud2 topic asked for by name says how to convert it
    summary = _run(bag, tmp_path / "none", topic=["/os/points"])
    assert "--projection" in summary.skipped["topic_not_depth"]["examples"][0]
