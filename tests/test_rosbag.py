"""The rosbag converter on bags written by the rosbags writers (ROS 1, ROS 2 sqlite3, ROS 2 MCAP) and the mcap
writers (bare MCAP, ROS 2 and ROS 1 messages), filled with real depth frames (Redwood, GraspNet crops)."""
from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import cv2
import numpy as np
import pytest

import defm_data
from defm_data.convert.converter import get_converter
from defm_data.convert.engine import ConvertSpec, convert
from defm_data.convert.sources.ros.compressed_depth import (depth_format, encode_compressed_depth, encode_png16,
                                            quantisation)

from _bags import WRITERS, Msg, write_mcap, write_ros1, write_ros2  # noqa: F401 (the containers the tests fill)

REALDATA = Path(__file__).resolve().parents[1].parent / "shared" / "realdata"
ROS2_BAGS = REALDATA / "ros2_bags"

T0 = 1_700_000_000 * 10**9 + 123  # ns: exact nanoseconds must survive
PERIOD = 100_000_000  # 10 Hz
LATENCY = 1_000_000  # log time = stamp + 1 ms
H, W = 32, 40


def _need_realdata() -> None:
    if not (REALDATA / "open3d_rgbd" / "depth" / "00000.png").exists() or not (REALDATA / "graspnet").exists():
        pytest.skip("shared/realdata is absent")


def _png(path: Path) -> np.ndarray:
    arr = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
    assert arr is not None and arr.dtype == np.uint16, path
    return arr


@pytest.fixture(scope="module")
def frames() -> dict[str, list[np.ndarray]]:
    """Three 32x40 real millimetre crops per family, with holes (0) in each."""
    _need_realdata()
    redwood = [_png(REALDATA / "open3d_rgbd" / "depth" / f"0000{k}.png")[440:440 + H, 0:W] for k in range(3)]
    grasp = _png(REALDATA / "graspnet" / "depth.png")
    graspnet = [grasp[300:300 + H, 600 + 8 * k:600 + 8 * k + W] for k in range(3)]
    for f in redwood + graspnet:
        assert (f == 0).any() and (f > 0).mean() > 0.5
    return {"redwood": redwood, "graspnet": graspnet}


# ------------------------------------------------------------------------------------------------------------
# bag content, independent of the container

def image(topic: str, k: int, arr: np.ndarray, encoding: str, *, bigendian: bool = False, pad: int = 0) -> Msg:
    """A sensor_msgs/Image of ``arr`` with ``pad`` junk bytes after every row."""
    dt = arr.dtype.newbyteorder(">" if bigendian else "<")
    rows = np.ascontiguousarray(arr.astype(dt)).view(np.uint8).reshape(arr.shape[0], -1)
    junk = np.full((arr.shape[0], pad), 0xAB, np.uint8)
    data = np.concatenate([rows, junk], axis=1).tobytes()
    stamp = T0 + k * PERIOD
    return Msg(topic, "sensor_msgs/msg/Image", stamp + LATENCY, stamp, "cam_optical",
               dict(height=arr.shape[0], width=arr.shape[1], encoding=encoding, is_bigendian=int(bigendian),
                    step=rows.shape[1] + pad, data=data))


def compressed(topic: str, k: int, fmt: str, data: bytes) -> Msg:
    stamp = T0 + k * PERIOD
    return Msg(topic, "sensor_msgs/msg/CompressedImage", stamp + LATENCY, stamp, "cam_optical",
               dict(format=fmt, data=data))


def camera_info(topic: str, log_ns: int, stamp_ns: int, fx: float, *, width: int = W, height: int = H,
                binning: int = 0, p_shift: float = 0.0) -> Msg:
    k = [fx, 0.0, 19.25, 0.0, fx + 1.5, 15.75, 0.0, 0.0, 1.0]
    p = [fx - p_shift, 0.0, 19.0, 0.0, 0.0, fx + 1.5 - p_shift, 15.5, 0.0, 0.0, 0.0, 1.0, 0.0]
    return Msg(topic, "sensor_msgs/msg/CameraInfo", log_ns, stamp_ns, "cam_optical",
               dict(height=height, width=width, distortion_model="plumb_bob", d=[0.1, -0.2, 0.0, 0.0, 0.0], k=k,
                    r=[1.0, 0, 0, 0, 1.0, 0, 0, 0, 1.0], p=p, binning_x=binning, binning_y=binning))


def metres_f32(mm: np.ndarray) -> np.ndarray:
    return mm.astype(np.float32) / np.float32(1000.0)


def scene(frames: dict[str, list[np.ndarray]]) -> tuple[list[Msg], dict[str, dict]]:
    """Every depth encoding, each with its camera_info case; returns messages and per-topic expectations."""
    rw, gn = frames["redwood"], frames["graspnet"]
    msgs: list[Msg] = []
    exp: dict[str, dict] = {}
    a, b = quantisation()
    for k in range(3):
        st = T0 + k * PERIOD
        # A: 16UC1, rows padded; camera_info with exactly the frame's stamp, fx changing per frame
        msgs.append(image("/cam_a/depth/image_raw", k, rw[k], "16UC1", pad=6))
        msgs.append(camera_info("/cam_a/depth/camera_info", st + 2 * LATENCY, st, 500.0 + k))
        # B: 32FC1 big-endian metres with NaN / inf; camera_info stamps 2 ms off: nearest within half a period
        m = metres_f32(gn[k])
        m[m == 0] = np.nan
        m[0, 0], m[0, 1] = np.inf, -np.inf
        msgs.append(image("/cam_b/depth/image_raw", k, m, "32FC1", bigendian=True))
        msgs.append(camera_info("/cam_b/depth/camera_info", st + LATENCY, st + 2_000_000, 600.0 + k))
        # C: compressedDepth png 16UC1; one camera_info before the bag's frames, stamp far away: latest
        msgs.append(compressed("/cam_c/depth/image_raw/compressedDepth", k, depth_format("16UC1", codec="png"),
                               encode_compressed_depth(rw[k], codec="png")))
        # D: compressedDepth rvl 32FC1 inverse depth; exact camera_info
        msgs.append(compressed("/cam_d/depth/image_raw/compressedDepth", k, depth_format("32FC1", codec="rvl"),
                               encode_compressed_depth(metres_f32(gn[k]), codec="rvl")))
        msgs.append(camera_info("/cam_d/depth/camera_info", st + LATENCY, st, 700.0))
        # E: plain PNG (compressed transport); camera_info one namespace up
        msgs.append(compressed("/cam_e/depth/image_raw/compressed", k, depth_format("16UC1", "compressed"),
                               encode_png16(rw[k])))
        msgs.append(camera_info("/cam_e/camera_info", st + LATENCY, st, 800.0))
        # F: compressedDepth without codec word and without the ConfigHeader; no camera_info at all
        msgs.append(compressed("/cam_f/depth/image_raw/compressedDepth", k, depth_format("16UC1", codec=None),
                               encode_compressed_depth(gn[k], header=False)))
        # G: rectified topic, compressedDepth rvl 16UC1: P, not K
        msgs.append(compressed("/cam_g/depth/image_rect_raw/compressedDepth", k, depth_format("16UC1", codec="rvl"),
                               encode_compressed_depth(rw[k], codec="rvl")))
        msgs.append(camera_info("/cam_g/depth/camera_info", st + LATENCY, st, 900.0, p_shift=7.0))
        # H: compressedDepth png 32FC1 with pixels beyond depth_max (invalid); camera_info at 2x2 binning
        mh = metres_f32(rw[k])
        mh[1, :5] = 12.5
        msgs.append(compressed("/cam_h/depth/image_raw/compressedDepth", k, depth_format("32FC1", codec="png"),
                               encode_compressed_depth(mh, codec="png")))
        msgs.append(camera_info("/cam_h/depth/camera_info", st + LATENCY, st, 1000.0, width=2 * W, height=2 * H,
                                binning=2))
        # I: mono16, unit unknown; J: colour, not depth
        msgs.append(image("/cam_i/depth/image_raw", k, gn[k], "mono16"))
        msgs.append(image("/cam_j/color/image_raw", k, np.zeros((H, W * 3), np.uint8), "rgb8"))
        msgs.append(Msg("/chatter", "std_msgs/msg/String", st + 5, 0, f=dict(text=f"frame {k}")))
    msgs.append(camera_info("/cam_c/depth/camera_info", T0 - 10**9, 42, 1100.0))
    msgs.sort(key=lambda m: m.log_ns)

    def intr(fx: float, cx: float = 19.25, cy: float = 15.75, dfy: float = 1.5) -> dict:
        return {"fx": fx, "fy": fx + dfy, "cx": cx, "cy": cy}

    exp["/cam_a/depth/image_raw"] = dict(mm=rw, intr=[intr(500.0 + k) for k in range(3)], match="exact")
    exp["/cam_b/depth/image_raw"] = dict(m=[metres_f32(g) for g in gn], intr=[intr(600.0 + k) for k in range(3)],
                                         match="nearest", invalid00=True)
    exp["/cam_c/depth/image_raw/compressedDepth"] = dict(mm=rw, intr=[intr(1100.0)] * 3, match="latest")
    exp["/cam_d/depth/image_raw/compressedDepth"] = dict(q=[metres_f32(g) for g in gn], ab=(a, b),
                                                         intr=[intr(700.0)] * 3, match="exact")
    exp["/cam_e/depth/image_raw/compressed"] = dict(mm=rw, intr=[intr(800.0)] * 3, match="exact")
    exp["/cam_f/depth/image_raw/compressedDepth"] = dict(mm=gn, intr=[None] * 3, match=None)
    exp["/cam_g/depth/image_rect_raw/compressedDepth"] = dict(
        mm=rw, intr=[{"fx": 893.0, "fy": 894.5, "cx": 19.0, "cy": 15.5}] * 3, match="exact")
    mhs = []
    for k in range(3):
        mh = metres_f32(rw[k])
        mh[1, :5] = 0.0  # beyond depth_max: q = 0, invalid
        mhs.append(mh)
    exp["/cam_h/depth/image_raw/compressedDepth"] = dict(
        q=mhs, ab=(a, b), match="exact",
        intr=[{"fx": 500.0, "fy": 500.75, "cx": (19.25 + 0.5) / 2 - 0.5, "cy": (15.75 + 0.5) / 2 - 0.5}] * 3)
    return msgs, exp


def run(root: Path, out: Path, **options: Any) -> Any:
    return convert(ConvertSpec(source="rosbag", root=str(root), out=str(out), options=options, float_storage="f32",
                               curation={"min_valid_fraction": 0.0}), progress=False)


def by_topic(out: Path) -> dict[str, list[dict]]:
    got: dict[str, list[dict]] = {}
    for s in defm_data.iter_samples(out):
        got.setdefault(s["meta"]["origin"]["topic"], []).append(s)
    for v in got.values():
        v.sort(key=lambda s: s["meta"]["origin"]["stamp"])
    return got


def check_scene(got: dict[str, list[dict]], exp: dict[str, dict], bag_name: str) -> None:
    assert set(got) == set(exp), sorted(set(got) ^ set(exp))
    for topic, e in exp.items():
        samples = got[topic]
        assert len(samples) == 3, topic
        for k, s in enumerate(samples):
            meta, depth = s["meta"], s["depth"]
            assert meta["origin"] == {"bag": bag_name, "topic": topic, "stamp": T0 + k * PERIOD,
                                      "frame_id": "cam_optical"}
            assert meta["extra"]["log_time"] == T0 + k * PERIOD + LATENCY
            assert (meta["width"], meta["height"]) == (W, H)
            if "mm" in e:  # integer millimetres: bit-exact
                assert meta["storage"]["divisor"] == 1000.0
                np.testing.assert_array_equal(depth, metres_f32(e["mm"][k]), err_msg=topic)
            elif "m" in e:  # float metres: exact in f32 storage, NaN/inf invalid
                want = np.nan_to_num(e["m"][k], nan=0.0)
                if e.get("invalid00"):
                    want[0, :2] = 0.0
                np.testing.assert_array_equal(depth, want, err_msg=topic)
            else:  # 32FC1 inverse-depth quantisation: d <= d' < d A / (A - d), invalid where q = 0
                a, _ = e["ab"]
                want = e["q"][k]
                valid = want > 0
                np.testing.assert_array_equal(depth > 0, valid, err_msg=topic)
                np.testing.assert_array_equal(depth[~valid], 0.0)
                d, got_d = want[valid].astype(np.float64), depth[valid].astype(np.float64)
                bound = d * d / (a - d) + 1e-6 * d
                assert np.all(got_d >= d - 1e-6 * d) and np.all(got_d - d <= bound), topic
                assert np.abs(got_d - d).max() > 0  # it is a quantisation, not a copy
            if e["intr"][k] is None:
                assert meta["intrinsics"] is None and "camera_info" not in meta["extra"], topic
            else:
                assert meta["intrinsics"] == pytest.approx(e["intr"][k], abs=1e-9), topic
                assert meta["extra"]["camera_info"]["match"] == e["match"], topic


@pytest.mark.parametrize("container", list(WRITERS))
def test_every_encoding_every_container(tmp_path: Path, frames: dict, container: str) -> None:
    msgs, exp = scene(frames)
    bag = WRITERS[container](tmp_path, msgs)
    out = tmp_path / "out"
    summary = run(bag, out)
    check_scene(by_topic(out), exp, bag.name)
    # mono16 without a unit is refused per message (3 frames), counted in one record for the bag
    assert set(summary.skipped) == {"mono16_needs_unit"}
    assert summary.skipped["mono16_needs_unit"]["count"] == 3  # one per message
    man = json.loads((out / "manifest.json").read_text())
    assert man["num_samples"] == 24


def test_mono16_with_explicit_unit_and_selected_topics(tmp_path: Path, frames: dict) -> None:
    msgs, _ = scene(frames)
    bag = write_ros2(tmp_path / "run", msgs, "mcap")
    out = tmp_path / "out"
    summary = run(bag, out, topic=["/cam_i/depth/image_raw", "/cam_a/depth/image_raw"], mono16_scale=0.0005)
    got = by_topic(out)
    assert sorted(got) == ["/cam_a/depth/image_raw", "/cam_i/depth/image_raw"]
    for k, s in enumerate(got["/cam_i/depth/image_raw"]):
        assert s["meta"]["storage"]["divisor"] == 2000.0
        np.testing.assert_array_equal(s["depth"], frames["graspnet"][k].astype(np.float32) / np.float32(2000.0))
        assert s["meta"]["intrinsics"] is None
    assert summary.skipped == {}


def test_explicit_topic_that_is_not_depth_or_absent(tmp_path: Path, frames: dict) -> None:
    msgs, _ = scene(frames)
    bag = write_ros1(tmp_path / "run.bag", msgs)
    summary = run(bag, tmp_path / "out", topic=["/cam_j/color/image_raw", "/nope"])
    assert summary.num_samples == 0
    assert summary.skipped["topic_not_depth"]["count"] == 1 and summary.skipped["topic_missing"]["count"] == 1
    assert "/cam_j/color/image_raw" in summary.skipped["topic_not_depth"]["examples"][0]
    assert "/nope" in summary.skipped["topic_missing"]["examples"][0]


def test_camera_info_override(tmp_path: Path, frames: dict) -> None:
    msgs, _ = scene(frames)
    bag = write_mcap(tmp_path / "run.mcap", msgs)
    out = tmp_path / "out"
    run(bag, out, topic=["/cam_f/depth/image_raw/compressedDepth"], camera_info=["/cam_d/depth/camera_info"])
    for s in by_topic(out)["/cam_f/depth/image_raw/compressedDepth"]:
        assert s["meta"]["intrinsics"] == {"fx": 700.0, "fy": 701.5, "cx": 19.25, "cy": 15.75}
        assert s["meta"]["extra"]["camera_info"] == {"topic": "/cam_d/depth/camera_info", "match": "exact",
                                                      "matrix": "K", "distortion_model": "plumb_bob",
                                                      "distortion": [0.1, -0.2, 0.0, 0.0, 0.0]}


# ------------------------------------------------------------------------------------------------------------
# frame selection

def _stream(frames: dict, n: int = 10, dt: int = PERIOD) -> list[Msg]:
    rw = frames["redwood"]
    out = []
    for k in range(n):
        m = image("/cam/depth/image_raw", 0, rw[k % 3], "16UC1")
        m.stamp_ns, m.log_ns = T0 + k * dt, T0 + k * dt + LATENCY
        out.append(m)
    return out


def _stamps(out: Path) -> list[int]:
    return sorted(s["meta"]["origin"]["stamp"] for s in defm_data.iter_samples(out))


def test_every_min_interval_and_time_range(tmp_path: Path, frames: dict) -> None:
    bag = write_ros2(tmp_path / "run", _stream(frames), "sqlite3")
    want = [T0 + k * PERIOD for k in range(10)]
    run(bag, tmp_path / "every", every=3)
    assert _stamps(tmp_path / "every") == want[0::3]
    run(bag, tmp_path / "gap", min_interval=0.25)
    assert _stamps(tmp_path / "gap") == want[0::3]  # 0, 0.3, 0.6, 0.9 s
    # relative to the first message's log time: [0.2 s, 0.5 s) holds frames 2, 3, 4 (log = stamp + 1 ms)
    run(bag, tmp_path / "rel", start=0.2, end=0.5)
    assert _stamps(tmp_path / "rel") == want[2:5]
    t0 = (T0 + LATENCY) / 1e9
    run(bag, tmp_path / "abs", start=round(t0 + 0.2, 3), end=round(t0 + 0.5, 3), absolute_time=True)
    assert _stamps(tmp_path / "abs") == want[2:5]
    run(bag, tmp_path / "both", start=0.2, every=2)
    assert _stamps(tmp_path / "both") == want[2::2]


def test_options_are_validated(tmp_path: Path) -> None:
    from defm_data.convert.converter import ConversionError

    cls = get_converter("rosbag")
    for bad in ({"every": 0}, {"start": 2.0, "end": 1.0}, {"intrinsics": "Q"}, {"mono16_scale": -1.0},
                {"camera_info": ["/a/camera_info"], "topic": ["/x", "/y"]}):
        with pytest.raises(ConversionError):
            cls(tmp_path, cls.Options(**bad))
    with pytest.raises(ConversionError, match="no bags"):
        cls(tmp_path, cls.Options()).items()


# ------------------------------------------------------------------------------------------------------------
# bad input

@pytest.mark.parametrize("compression", ["lz4", "bz2"])
def test_corrupt_chunk_in_ros1_bag_skips_that_chunk_only(tmp_path: Path, frames: dict, compression: str) -> None:
    msgs = _stream(frames, n=12)
    bag = write_ros1(tmp_path / "run.bag", msgs, compression=compression, chunk=2048)
    from rosbags.rosbag1 import Reader

    with Reader(bag) as r:
        chunks = [(c.pos, c.start_time, c.end_time) for c in r.chunk_infos]
    assert len(chunks) >= 4
    pos, lo, hi = chunks[len(chunks) // 2]
    lost = [m.stamp_ns for m in msgs if lo <= m.log_ns < hi]
    raw = bytearray(bag.read_bytes())
    for i in range(pos + 200, pos + 260):
        raw[i] ^= 0x5A  # garble the middle chunk's compressed data
    bag.write_bytes(bytes(raw))
    out = tmp_path / "out"
    summary = run(bag, out)
    assert _stamps(out) == sorted(set(m.stamp_ns for m in msgs) - set(lost))
    assert len(lost) >= 1
    assert list(summary.skipped) == ["corrupt_chunk"]


def test_truncated_ros1_bag_yields_what_precedes_the_cut(tmp_path: Path, frames: dict) -> None:
    msgs = _stream(frames, n=10)
    bag = write_ros1(tmp_path / "run.bag", msgs, chunk=4096)
    data = bag.read_bytes()
    cut = tmp_path / "cut.bag"
    cut.write_bytes(data[: int(len(data) * 0.6)])
    out = tmp_path / "out"
    summary = run(cut, out)
    got = _stamps(out)
    assert 3 <= len(got) < 10 and got == [m.stamp_ns for m in msgs[: len(got)]]
    assert list(summary.skipped) == ["truncated"]
    # the frames that survive are exact
    for s in defm_data.iter_samples(out):
        k = (s["meta"]["origin"]["stamp"] - T0) // PERIOD
        np.testing.assert_array_equal(s["depth"], metres_f32(frames["redwood"][k % 3]))


def test_corrupt_and_truncated_mcap(tmp_path: Path, frames: dict) -> None:
    msgs = _stream(frames, n=10)
    bag = write_mcap(tmp_path / "run.mcap", msgs, chunk_size=2048)
    from mcap.reader import make_reader

    with bag.open("rb") as f:
        idx = sorted(make_reader(f).get_summary().chunk_indexes, key=lambda c: c.chunk_start_offset)
    mid = idx[len(idx) // 2]
    lost = {m.stamp_ns for m in msgs if mid.message_start_time <= m.log_ns <= mid.message_end_time}
    raw = bytearray(bag.read_bytes())
    for i in range(mid.chunk_start_offset + 80, mid.chunk_start_offset + 120):
        raw[i] ^= 0x33
    bad = tmp_path / "bad.mcap"
    bad.write_bytes(bytes(raw))
    summary = run(bad, tmp_path / "out_bad")
    assert _stamps(tmp_path / "out_bad") == sorted({m.stamp_ns for m in msgs} - lost)
    assert list(summary.skipped) == ["corrupt_chunk"]
    cut = tmp_path / "cut.mcap"
    data = bag.read_bytes()
    cut.write_bytes(data[: int(len(data) * 0.5)])
    summary = run(cut, tmp_path / "out_cut")
    got = _stamps(tmp_path / "out_cut")
    assert 2 <= len(got) < 10 and got == [m.stamp_ns for m in msgs[: len(got)]]
    assert list(summary.skipped) == ["truncated"]


def test_corrupt_chunk_in_rosbag2_mcap_resumes_after_it(tmp_path: Path, frames: dict) -> None:
    msgs = _stream(frames, n=12)
    bag = write_ros2(tmp_path / "run", msgs, "mcap")
    (storage,) = bag.glob("*.mcap")
    write_mcap(tmp_path / "chunked.mcap", msgs, chunk_size=2048)  # as rosbag2's own writer: zstd chunks + CRCs
    from mcap.reader import make_reader

    with (tmp_path / "chunked.mcap").open("rb") as f:
        idx = sorted(make_reader(f).get_summary().chunk_indexes, key=lambda c: c.chunk_start_offset)
    mid = idx[len(idx) // 2]
    lost = {m.stamp_ns for m in msgs if mid.message_start_time <= m.log_ns <= mid.message_end_time}
    raw = bytearray((tmp_path / "chunked.mcap").read_bytes())
    for i in range(mid.chunk_start_offset + 80, mid.chunk_start_offset + 120):
        raw[i] ^= 0x33
    storage.write_bytes(bytes(raw))
    from defm_data.convert.sources.ros.bagreader import open_bag

    with open_bag(bag) as b:
        assert b.kind == "ros2-mcap" and type(b).__name__ == "RosbagsBag"  # rosbags reads it until the bad chunk
    summary = run(bag, tmp_path / "out")
    assert _stamps(tmp_path / "out") == sorted({m.stamp_ns for m in msgs} - lost) and lost
    assert list(summary.skipped) == ["corrupt_chunk"]


def test_truncated_rosbag2_mcap_says_so(tmp_path: Path, frames: dict) -> None:
    bag = write_ros2(tmp_path / "run", _stream(frames, n=6), "mcap")
    f = next(bag.glob("*.mcap"))  # rosbags writes these few frames as one chunk: the cut loses all of them
    f.write_bytes(f.read_bytes()[: f.stat().st_size // 2])
    summary = run(bag, tmp_path / "out")
    assert summary.num_samples == 0
    (ex,) = summary.skipped["truncated"]["examples"]
    assert "run.mcap" in ex and "the rest of the file is unreadable" in ex


def test_undecodable_payloads_are_skipped_per_message(tmp_path: Path, frames: dict) -> None:
    rw = frames["redwood"]
    good = encode_compressed_depth(rw[0], codec="png")
    msgs = [compressed("/d/image_raw/compressedDepth", 0, "16UC1; compressedDepth png", good),
            compressed("/d/image_raw/compressedDepth", 1, "16UC1; compressedDepth png", good[:12] + b"garbage" * 9),
            compressed("/d/image_raw/compressedDepth", 2, "16UC1; compressedDepth rvl",
                       encode_compressed_depth(rw[2], codec="rvl")[:-8]),
            compressed("/d/image_raw/compressedDepth", 3, "16UC1; compressedDepth zstd", good),
            compressed("/d/image_raw/compressedDepth", 4, "32FC1; compressedDepth png",
                       encode_compressed_depth(metres_f32(rw[1]), header=False))]
    bag = write_ros2(tmp_path / "run", msgs, "mcap")
    summary = run(bag, tmp_path / "out")
    assert _stamps(tmp_path / "out") == [T0]
    assert summary.num_skipped == 4  # one per bad message, the good frame kept
    for reason in ("bad_compressed_depth", "bad_rvl", "unknown_codec", "missing_config_header"):
        assert summary.skipped[reason]["count"] == 1, summary.skipped


def test_find_bags(tmp_path: Path) -> None:
    from defm_data.convert.sources.ros.bagreader import find_bags

    (tmp_path / "a" / "r2").mkdir(parents=True)
    (tmp_path / "a" / "r2" / "metadata.yaml").write_text("rosbag2_bagfile_information: {}")
    (tmp_path / "a" / "r2" / "x.mcap").write_bytes(b"")  # inside a rosbag2 bag: part of it, not a bag
    (tmp_path / "a" / "crash.bag.active").write_bytes(b"")
    (tmp_path / "b.mcap").write_bytes(b"")
    (tmp_path / "notes.txt").write_text("")
    assert [p.relative_to(tmp_path).as_posix() for p in find_bags(tmp_path)] == [
        "a/crash.bag.active", "a/r2", "b.mcap"]
    assert find_bags(tmp_path / "a" / "r2") == [tmp_path / "a" / "r2"]


def test_unreadable_bag_and_bag_without_depth(tmp_path: Path, frames: dict) -> None:
    (tmp_path / "junk.bag").write_bytes(b"not a bag at all")
    write_ros2(tmp_path / "chat", [Msg("/chatter", "std_msgs/msg/String", T0, 0, f=dict(text="hi"))], "sqlite3")
    summary = run(tmp_path, tmp_path.parent / f"{tmp_path.name}_out")
    assert summary.skipped["unreadable_bag"]["count"] == 1
    assert "junk.bag" in summary.skipped["unreadable_bag"]["examples"][0]
    (ex,) = summary.skipped["no_depth_topics"]["examples"]
    assert ex.startswith("chat: no depth topics") and "/chatter (std_msgs/msg/String, 1 msgs)" in ex


# ------------------------------------------------------------------------------------------------------------
# real rosbag2 bags (no images), topic listing, CLI

def test_real_rosbag2_bags_have_no_depth_topics(tmp_path: Path) -> None:
    if not ROS2_BAGS.exists():
        pytest.skip("shared/realdata/ros2_bags is absent")
    from defm_data.convert.sources.ros.bagreader import open_bag

    for name in ("talker_mcap", "talker_sqlite3"):  # the reader really reads them
        with open_bag(ROS2_BAGS / name) as bag:
            texts = [m.decode().data for m in bag.messages(["/topic"])]
        assert texts[0] == "Hello, world! 0" and len(texts) == 10
    summary = run(ROS2_BAGS, tmp_path / "out")
    assert summary.num_samples == 0
    assert summary.skipped["no_depth_topics"]["count"] == 2
    for ex in summary.skipped["no_depth_topics"]["examples"]:
        assert "no depth topics" in ex and "/topic (std_msgs/msg/String, 10 msgs)" in ex
    cls = get_converter("rosbag")
    lines = cls(ROS2_BAGS, cls.Options(list_topics=True)).info()
    text = "\n".join(lines)
    assert "talker_mcap  [ros2-mcap" in text and "talker_sqlite3  [ros2-sqlite3" in text
    assert text.count("no depth topics") == 2 and "std_msgs/msg/String" in text


def test_list_topics(tmp_path: Path, frames: dict) -> None:
    msgs, exp = scene(frames)
    bag = write_ros1(tmp_path / "run.bag", msgs)
    cls = get_converter("rosbag")
    assert cls(bag, cls.Options()).info() is None
    lines = cls(bag, cls.Options(list_topics=True)).info()
    text = "\n".join(lines)
    assert lines[0].startswith("run.bag  [ros1,")
    depth_part, other = text.split("other topics", 1)
    depth_rows = {ln.split()[0]: ln for ln in depth_part.splitlines() if ln.startswith("    /")}
    assert set(exp) | {"/cam_i/depth/image_raw"} == set(depth_rows)
    row = depth_rows["/cam_d/depth/image_raw/compressedDepth"]
    assert "32FC1; compressedDepth rvl" in row and " 3 " in row and "40x32" in row
    assert "/cam_d/depth/camera_info" in row and "needs --mono16-scale" in depth_rows["/cam_i/depth/image_raw"]
    assert "/cam_e/camera_info" in depth_rows["/cam_e/depth/image_raw/compressed"]
    assert "/cam_j/color/image_raw" in other and "/chatter" in other and "sensor_msgs/msg/CameraInfo" in other


def test_cli(tmp_path: Path, frames: dict) -> None:
    from typer.testing import CliRunner

    from defm_data.cli import app

    msgs, exp = scene(frames)
    bag = write_ros2(tmp_path / "run", msgs, "mcap")
    out = tmp_path / "out"
    res = CliRunner().invoke(app, ["convert", "rosbag", str(bag), "--out", str(out), "--topic",
                                   "/cam_a/depth/image_raw", "--topic", "/cam_c/depth/image_raw/compressedDepth",
                                   "--every", "2", "--no-progress", "--float-storage", "f32"])
    assert res.exit_code == 0, res.output
    got = by_topic(out)
    assert sorted(got) == ["/cam_a/depth/image_raw", "/cam_c/depth/image_raw/compressedDepth"]
    assert [s["meta"]["origin"]["stamp"] for s in got["/cam_a/depth/image_raw"]] == [T0, T0 + 2 * PERIOD]
    # --list-topics prints the table, converts nothing and needs no --out
    res = CliRunner().invoke(app, ["convert", "rosbag", str(bag), "--list-topics"])
    assert res.exit_code == 0, res.output
    assert "/cam_b/depth/image_raw" in res.output and "depth topics (9)" in res.output
