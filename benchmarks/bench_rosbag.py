"""Bag extraction speed beside the decode floor, and peak memory against bag size.

    .venv/bin/python benchmarks/bench_rosbag.py [--frames 120] [--big 4] [--repeat 3]

* frames/s: the rosbag converter's ``read()`` over a bag (container reading, deserialisation, depth decoding,
  camera_info matching; no shard writing) and the full engine conversion (plus zstd + tar), beside the decode floor:
  cv2 PNG decode (and our RVL decode) of the very same frames held in memory.
* memory: peak RSS of a fresh process that extracts every frame of a bag, for a bag and one ``--big`` times
  larger (same frames repeated). Flat streaming means the two peaks are about equal.

Frames are real: the three Redwood 640x480 frames and 640x480 windows of the GraspNet frame (mm, uint16).
"""
from __future__ import annotations

import argparse
import resource
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import cv2
import numpy as np

ROOT = Path(__file__).resolve().parents[1]
REALDATA = ROOT.parent / "shared" / "realdata"
T0 = 1_700_000_000 * 10**9
PERIOD = 33_333_333


def real_frames() -> list[np.ndarray]:
    rw = [cv2.imread(str(REALDATA / "open3d_rgbd" / "depth" / f"0000{k}.png"), cv2.IMREAD_UNCHANGED) for k in range(3)]
    g = cv2.imread(str(REALDATA / "graspnet" / "depth.png"), cv2.IMREAD_UNCHANGED)
    gn = [g[y:y + 480, x:x + 640] for y, x in ((0, 0), (120, 320), (240, 640))]
    frames = [np.ascontiguousarray(f) for f in rw + gn if f is not None]
    if len(frames) < 6:
        sys.exit(f"real frames missing under {REALDATA}")
    return frames


def write_bag(path: Path, kind: str, payload: str, frames: list[np.ndarray], n: int) -> Path:
    """``n`` frames (cycling) plus a static camera_info, as ROS 1 bag / rosbag2 MCAP / bare MCAP."""
    from rosbags.typesys import Stores, get_typestore

    from defm_data.convert.sources.ros.compressed_depth import depth_format, encode_compressed_depth

    ros1 = kind == "ros1"
    ts = get_typestore(Stores.ROS1_NOETIC if ros1 else Stores.ROS2_HUMBLE)
    T, Hd = ts.types["builtin_interfaces/msg/Time"], ts.types["std_msgs/msg/Header"]

    def header(stamp: int):
        kw = dict(stamp=T(sec=stamp // 10**9, nanosec=stamp % 10**9), frame_id="cam")
        return Hd(seq=0, **kw) if ros1 else Hd(**kw)

    codec = payload.split()[-1]
    encoded = [encode_compressed_depth(f, codec=codec) for f in frames] if payload != "raw" else None
    info_type, topic = "sensor_msgs/msg/CameraInfo", "/cam/depth/image_raw"
    if payload == "raw":
        msgtype = "sensor_msgs/msg/Image"
    else:
        msgtype, topic = "sensor_msgs/msg/CompressedImage", topic + "/compressedDepth"
    ser = ts.serialize_ros1 if ros1 else ts.serialize_cdr

    def depth_msg(k: int) -> bytes:
        stamp = T0 + k * PERIOD
        f = frames[k % len(frames)]
        if payload == "raw":
            m = ts.types[msgtype](header=header(stamp), height=480, width=640, encoding="16UC1", is_bigendian=0,
                                  step=1280, data=f.view(np.uint8).reshape(-1))
        else:
            m = ts.types[msgtype](header=header(stamp), format=depth_format("16UC1", codec=codec),
                                  data=np.frombuffer(encoded[k % len(frames)], np.uint8))
        return bytes(ser(m, msgtype))

    arrays = dict(d=np.zeros(5), k=np.array([525.0, 0, 319.5, 0, 525.0, 239.5, 0, 0, 1]), r=np.eye(3).ravel(),
                  p=np.array([525.0, 0, 319.5, 0, 0, 525.0, 239.5, 0, 0, 0, 1, 0]))
    if ros1:
        arrays = {k.upper(): v for k, v in arrays.items()}
    roi = ts.types["sensor_msgs/msg/RegionOfInterest"](x_offset=0, y_offset=0, height=0, width=0, do_rectify=False)
    info = bytes(ser(ts.types[info_type](header=header(T0), height=480, width=640, distortion_model="plumb_bob",
                                         binning_x=0, binning_y=0, roi=roi, **arrays), info_type))
    if kind == "mcap":
        from mcap.writer import Writer

        with path.open("wb") as fh:
            w = Writer(fh)
            w.start(profile="ros2", library="bench")
            ch = {}
            for name, mt in ((topic, msgtype), ("/cam/depth/camera_info", info_type)):
                sid = w.register_schema(mt, "ros2msg", ts.generate_msgdef(mt, ros_version=2)[0].encode())
                ch[name] = w.register_channel(name, "cdr", sid)
            w.add_message(ch["/cam/depth/camera_info"], log_time=T0, publish_time=T0, data=info)
            for k in range(n):
                t = T0 + k * PERIOD + 1000
                w.add_message(ch[topic], log_time=t, publish_time=t, data=depth_msg(k))
            w.finish()
        return path
    if ros1:
        from rosbags.rosbag1 import Writer as W1

        w1 = W1(path)
    else:
        from rosbags.rosbag2 import StoragePlugin, Writer as W2

        w1 = W2(path, version=9, storage_plugin=StoragePlugin.MCAP)
    with w1 as w:
        ci = w.add_connection("/cam/depth/camera_info", info_type, typestore=ts)
        cd = w.add_connection(topic, msgtype, typestore=ts)
        w.write(ci, T0, info)
        for k in range(n):
            w.write(cd, T0 + k * PERIOD + 1000, depth_msg(k))
    return path


def bag_bytes(p: Path) -> int:
    return p.stat().st_size if p.is_file() else sum(x.stat().st_size for x in p.rglob("*") if x.is_file())


def extract(path: Path) -> tuple[int, float]:
    from defm_data.convert.converter import get_converter

    cls = get_converter("rosbag")
    conv = cls(path, cls.Options())
    t = time.perf_counter()
    n = sum(1 for _ in conv.read(conv.items()[0]))
    return n, time.perf_counter() - t


def child(path: str) -> None:
    n, _ = extract(Path(path))
    print(n, resource.getrusage(resource.RUSAGE_SELF).ru_maxrss)  # KiB on Linux


def peak_rss_mb(path: Path) -> tuple[int, float]:
    out = subprocess.run([sys.executable, __file__, "--child", str(path)], check=True, capture_output=True,
                         text=True).stdout.split()
    return int(out[0]), int(out[1]) / 1024


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--frames", type=int, default=120)
    ap.add_argument("--big", type=int, default=4, help="the larger bag holds this many times more frames")
    ap.add_argument("--repeat", type=int, default=3, help="runs per figure (the best is shown)")
    ap.add_argument("--child")
    a = ap.parse_args()
    if a.child:
        return child(a.child)
    cv2.setNumThreads(1)
    from defm_data.convert.engine import ConvertSpec, convert
    from defm_data.convert.sources.ros.rvl import decode_rvl, encode_rvl

    frames = real_frames()
    pngs = [cv2.imencode(".png", f)[1].tobytes() for f in frames]
    rvls = [encode_rvl(f) for f in frames]
    reps = max(1, a.frames // len(frames))

    def rate(fn, items) -> float:
        t = time.perf_counter()
        for _ in range(reps):
            for x in items:
                fn(x)
        return reps * len(items) / (time.perf_counter() - t)

    def png_floor() -> float:
        return rate(lambda b: cv2.imdecode(np.frombuffer(b, np.uint8), cv2.IMREAD_UNCHANGED), pngs)

    def rvl_floor() -> float:
        return rate(decode_rvl, rvls)

    print(f"decode floor, 640x480 real frames: cv2 PNG {png_floor():.0f} frames/s, RVL (numpy) {rvl_floor():.0f} "
          f"frames/s; PNG {np.mean([len(p) for p in pngs]) / 1e3:.0f} KB, "
          f"RVL {np.mean([len(r) for r in rvls]) / 1e3:.0f} KB per frame")
    print(f"(each figure below: best of {a.repeat} runs; the floor is re-measured beside each case, as the machine's "
          "load varies)")
    cases = [("ros1", "raw"), ("ros2", "compressedDepth png"), ("mcap", "compressedDepth rvl"),
             ("ros1", "compressedDepth png")]
    with tempfile.TemporaryDirectory() as tmp:
        d = Path(tmp)
        print(f"\n{'container':10s} {'payload':22s} {'bag MB':>7s} {'read() f/s':>11s} {'convert f/s':>12s} "
              f"{'floor f/s':>10s}")
        for i, (kind, payload) in enumerate(cases):
            suffix = {"ros1": ".bag", "ros2": "", "mcap": ".mcap"}[kind]
            bag = write_bag(d / f"b{i}{suffix}", kind, payload, frames, a.frames)
            reads, floors = [], []
            for _ in range(a.repeat):
                n, sec = extract(bag)
                assert n == a.frames, (n, a.frames)
                reads.append(n / sec)
                floors.append(rvl_floor() if payload.endswith("rvl") else png_floor())
            t = time.perf_counter()
            s = convert(ConvertSpec(source="rosbag", root=str(bag), out=str(d / f"o{i}")), progress=False)
            conv_rate = s.num_samples / (time.perf_counter() - t)
            floor_s = f"{max(floors):10.0f}" if payload != "raw" else f"{'(no decode)':>10s}"
            print(f"{kind:10s} {payload:22s} {bag_bytes(bag) / 1e6:7.1f} {max(reads):11.0f} {conv_rate:12.1f} "
                  f"{floor_s}")
        print("\npeak RSS of a process extracting a whole bag (ROS 1, raw 16UC1 640x480 frames):")
        print(f"{'frames':>7s} {'bag MB':>8s} {'peak RSS MB':>12s}")
        for n in (a.frames, a.frames * a.big):
            bag = write_bag(d / f"mem{n}.bag", "ros1", "raw", frames, n)
            got, rss = peak_rss_mb(bag)
            assert got == n
            print(f"{n:7d} {bag_bytes(bag) / 1e6:8.1f} {rss:12.1f}")
            bag.unlink()


if __name__ == "__main__":
    main()
