"""ROS depth decoding pieces: Image arrays, CompressedImage formats, compressedDepth, RVL, camera_info matching."""
from __future__ import annotations

import struct
from pathlib import Path

import cv2
import numpy as np
import pytest

from defm_data.convert.sources.ros.camera_info import (Calibration, CameraInfoTrack, calibration_from_msg, camera_info_topic_for,
                                       image_topic_base, uses_rectified_matrix)
from defm_data.convert.sources.ros.compressed_depth import (CONFIG_HEADER, decode_compressed, encode_compressed_depth, encode_png16,
                                            inverse_depth_to_metres, parse_format, quantisation)
from defm_data.convert.sources.ros.image_decode import DepthDecodeError, decode_image, image_array
from defm_data.convert.sources.ros.rvl import RVLError, decode_rvl, encode_rvl

REALDATA = Path(__file__).resolve().parents[1].parent / "shared" / "realdata"


def _real(name: str) -> np.ndarray:
    p = REALDATA / name
    if not p.exists():
        pytest.skip(f"{p} is absent")
    return cv2.imread(str(p), cv2.IMREAD_UNCHANGED)


# ------------------------------------------------------------------------------------------------------------
# sensor_msgs/Image

def test_image_row_padding_and_byte_order() -> None:
    vals = np.array([[1, 2, 300], [40000, 0, 65535]], np.uint16)
    be = vals.astype(">u2").view(np.uint8)
    data = b"".join(row.tobytes() + b"\xee\xee\xee\xee" for row in be)  # step = 6 + 4 padding bytes
    arr = image_array("16UC1", 2, 3, 10, 1, data)
    np.testing.assert_array_equal(arr, vals)
    assert arr.dtype == np.uint16 and arr.dtype.isnative and arr.flags.c_contiguous
    f = np.array([[0.5, np.nan], [np.inf, 12.25]], np.float32)
    le = f.astype("<f4").tobytes()
    np.testing.assert_array_equal(image_array("32FC1", 2, 2, 8, 0, le), f)
    d = decode_image("32FC1", 2, 2, 8, 0, np.frombuffer(le, np.uint8))
    assert d.codes is None and d.metres is not None and "metres" in d.encoding
    d = decode_image("16uc1", 2, 3, 10, 1, data)  # case-insensitive encoding name
    assert d.divisor == 1000.0 and "big-endian" in d.encoding


def test_image_errors() -> None:
    with pytest.raises(DepthDecodeError) as e:
        image_array("rgb8", 2, 2, 6, 0, bytes(12))
    assert e.value.reason == "unknown_encoding"
    with pytest.raises(DepthDecodeError) as e:
        image_array("16UC1", 2, 3, 4, 0, bytes(12))
    assert e.value.reason == "bad_image_step"
    with pytest.raises(DepthDecodeError) as e:
        image_array("16UC1", 2, 3, 6, 0, bytes(11))
    assert e.value.reason == "truncated_image"
    with pytest.raises(DepthDecodeError) as e:
        decode_image("mono16", 1, 1, 2, 0, bytes(2))
    assert e.value.reason == "mono16_needs_unit"
    d = decode_image("mono16", 1, 1, 2, 0, struct.pack("<H", 1234), mono16_scale=0.0001)
    assert d.divisor == 10000.0 and d.codes.tolist() == [[1234]]


# ------------------------------------------------------------------------------------------------------------
# CompressedImage

@pytest.mark.parametrize("fmt, want", [
    ("16UC1; compressedDepth png", ("16UC1", "compressedDepth", "png")),
    ("32FC1; compressedDepth rvl", ("32FC1", "compressedDepth", "rvl")),
    ("16UC1; compressedDepth", ("16UC1", "compressedDepth", "png")),  # melodic / humble: no codec word
    ("16UC1; png compressed ", ("16UC1", "compressed", "png")),
    ("mono16; compressed png", ("mono16", "compressed", "png")),
    ("bgr8; jpeg compressed bgr8", ("bgr8", "compressed", "jpeg")),
    ("png", ("", "compressed", "png")),
    ("16UC1", ("16UC1", "compressed", "")),
])
def test_parse_format(fmt: str, want: tuple[str, str, str]) -> None:
    f = parse_format(fmt)
    assert (f.encoding, f.transport, f.codec) == want
    assert f.is_depth == (want[0] in ("16UC1", "32FC1", "mono16") and want[2] != "jpeg")


def test_compressed_depth_16uc1_png_with_and_without_header() -> None:
    mm = _real("graspnet/depth.png")[300:364, 600:680]
    for fmt in ("16UC1; compressedDepth png", "16UC1; compressedDepth"):
        for header in (True, False):
            d = decode_compressed(fmt, encode_compressed_depth(mm, header=header))
            np.testing.assert_array_equal(d.codes, mm)
            assert d.divisor == 1000.0 and ("no ConfigHeader" in d.encoding) == (not header)
    # uninitialised depthParam (rolling) is ignored for 16UC1
    junk = CONFIG_HEADER.pack(-1, float("nan"), 3e38) + encode_compressed_depth(mm, header=False)
    np.testing.assert_array_equal(decode_compressed("16UC1; compressedDepth png", junk).codes, mm)
    # a third-party prefix of another length: the PNG is found by its magic
    odd = b"\x00" * 5 + encode_compressed_depth(mm, header=False)
    np.testing.assert_array_equal(decode_compressed("16UC1; compressedDepth", odd).codes, mm)
    # depth beyond the publisher's depth_max (10 m) was zeroed by the publisher
    far = mm.copy()
    far[0, 0] = 12000
    assert decode_compressed("16UC1; compressedDepth", encode_compressed_depth(far)).codes[0, 0] == 0


def test_inverse_depth_formula_by_hand() -> None:
    a, b = quantisation()
    assert (a, b) == (10100.0, -1009.0)  # z0 = 100, depth_max = 10
    q = np.array([[0, 1000, 65535]], np.uint16)
    d = inverse_depth_to_metres(q, a, b)
    assert d[0, 0] == 0.0
    assert d[0, 1] == np.float32(10100.0) / np.float32(1000.0 + 1009.0)
    assert d[0, 2] == pytest.approx(10100.0 / 66544.0, rel=1e-7)


@pytest.mark.parametrize("codec", ["png", "rvl"])
def test_compressed_depth_32fc1_within_quantisation_bound(codec: str) -> None:
    depth = np.linspace(0.2, 9.99, 64 * 50, dtype=np.float32).reshape(64, 50)
    depth[0, :3] = [0.0, np.nan, 11.0]  # invalid, invalid, beyond depth_max
    d = decode_compressed(f"32FC1; compressedDepth {codec}", encode_compressed_depth(depth, codec=codec)).metres
    assert d[0, :3].tolist() == [0.0, 0.0, 0.0]
    a, _ = quantisation()
    ok = np.isfinite(depth) & (depth > 0) & (depth < 10)
    x, y = depth[ok].astype(np.float64), d[ok].astype(np.float64)
    assert np.all(y >= x * (1 - 1e-6)) and np.all(y - x <= x * x / (a - x) + 1e-6 * x)
    assert (y - x).max() > 1e-3  # a real quantisation at several metres


def test_compressed_errors() -> None:
    mm = np.array([[1, 2], [3, 0]], np.uint16)
    png8 = cv2.imencode(".png", mm.astype(np.uint8))[1].tobytes()
    cases = [
        ("16UC1; png compressed ", png8, "png_not_16bit"),
        ("bgr8; jpeg compressed bgr8", b"\xff\xd8\xff", "not_depth_codec"),
        ("16UC1; compressedDepth png", b"\x00" * 12 + b"not a png", "bad_compressed_depth"),
        ("16UC1; compressedDepth zstd", encode_compressed_depth(mm), "unknown_codec"),
        ("32FC1; compressedDepth png", encode_compressed_depth(mm.astype(np.float32), header=False),
         "missing_config_header"),
        ("32FC1; compressedDepth png", CONFIG_HEADER.pack(0, float("nan"), 0.0) + encode_png16(mm),
         "bad_config_header"),
        ("32FC1; compressedDepth rvl", CONFIG_HEADER.pack(0, 10100.0, -1009.0) + encode_rvl(mm)[:-4], "bad_rvl"),
        ("rgb8; compressedDepth png", encode_compressed_depth(mm), "unknown_encoding"),
        ("png", encode_png16(mm), "mono16_needs_unit"),
    ]
    for fmt, data, reason in cases:
        with pytest.raises(DepthDecodeError) as e:
            decode_compressed(fmt, data)
        assert e.value.reason == reason, fmt
    d = decode_compressed("png", encode_png16(mm), mono16_scale=0.001)
    np.testing.assert_array_equal(d.codes, mm)


# ------------------------------------------------------------------------------------------------------------
# RVL

def test_rvl_hand_constructed_streams() -> None:
    # [[0,0,5],[6,6,0]]: zeros 2, non-zeros 3 (deltas 5, 1, 0 -> zigzag 10, 2, 0), zeros 1, non-zeros 0.
    # VLE nibbles: 2 | 3 | 10 = 0b001_010 -> 0xA (010 + continue), 0x1 | 2 | 0 | 1 | 0 -> one word 0x23A12010
    img = np.array([[0, 0, 5], [6, 6, 0]], np.uint16)
    stream = struct.pack("<II", 3, 2) + struct.pack("<I", 0x23A12010)
    np.testing.assert_array_equal(decode_rvl(stream), img)
    assert encode_rvl(img) == stream
    # [[7,0],[0,3]]: zeros 0, non-zeros 1 (delta 7 -> 14 = 0xE,0x1), zeros 2, non-zeros 1 (delta -4 -> 7);
    # nibbles 0,1,E,1,2,1,7 + one padding nibble -> 0x01E12170; previous value persists across runs
    img = np.array([[7, 0], [0, 3]], np.uint16)
    stream = struct.pack("<II", 2, 2) + struct.pack("<I", 0x01E12170)
    np.testing.assert_array_equal(decode_rvl(stream), img)
    assert encode_rvl(img) == stream


def test_rvl_round_trips_real_and_edge_frames() -> None:
    for name in ("open3d_rgbd/depth/00000.png", "open3d_rgbd/other_formats/TUM_depth.png"):
        d = _real(name)
        np.testing.assert_array_equal(decode_rvl(encode_rvl(d)), d)
    g = _real("graspnet/depth.png")[200:456, 400:720]
    np.testing.assert_array_equal(decode_rvl(encode_rvl(g)), g)
    rng = np.random.default_rng(7)
    edge = [np.zeros((3, 4), np.uint16), np.full((2, 5), 65535, np.uint16), np.array([[1]], np.uint16),
            np.array([[0]], np.uint16), np.array([[65535, 0, 1, 65535]], np.uint16)]
    for _ in range(50):
        x = rng.integers(0, 65536, tuple(rng.integers(1, 12, 2))).astype(np.uint16)
        x[rng.random(x.shape) < rng.random()] = 0
        edge.append(x)
    for x in edge:
        np.testing.assert_array_equal(decode_rvl(encode_rvl(x)), x)


def test_rvl_corrupt_streams() -> None:
    good = encode_rvl(np.array([[0, 0, 5], [6, 6, 0]], np.uint16))
    bad = [good[:8],  # no words at all
           good[:-1],  # not whole words
           struct.pack("<II", 3, 3) + good[8:],  # more pixels than the stream describes
           struct.pack("<II", 1, 2) + good[8:],  # runs overrun the image
           struct.pack("<II", 0, 5) + good[8:],  # empty image
           struct.pack("<II", 1 << 16, 1 << 16) + good[8:],  # implausible size
           struct.pack("<II", 3, 2) + b"\xff\xff\xff\xff" * 2,  # continuation nibbles, no value ends
           struct.pack("<II", 3, 2) + struct.pack("<II", 0xFFFFFFFF, 0xFF100000)]  # an 11-nibble value
    for b in bad:
        with pytest.raises(RVLError):
            decode_rvl(b)


# ------------------------------------------------------------------------------------------------------------
# camera_info

def _info(ros1: bool, *, k0: float = 525.0, binning: int = 0, roi: tuple[int, int, int, int] = (0, 0, 0, 0)):
    from rosbags.typesys import Stores, get_typestore

    ts = get_typestore(Stores.ROS1_NOETIC if ros1 else Stores.ROS2_HUMBLE)
    T, Hd = ts.types["builtin_interfaces/msg/Time"], ts.types["std_msgs/msg/Header"]
    hdr = Hd(seq=0, stamp=T(sec=1, nanosec=2), frame_id="f") if ros1 else Hd(stamp=T(sec=1, nanosec=2), frame_id="f")
    arrays = dict(d=np.zeros(5), k=np.array([k0, 0, 319.5, 0, 526.0, 239.5, 0, 0, 1.0]), r=np.eye(3).ravel(),
                  p=np.array([500.0, 0, 320.0, 0, 0, 501.0, 240.0, 0, 0, 0, 1.0, 0]))
    if ros1:
        arrays = {n.upper(): v for n, v in arrays.items()}
    ROI = ts.types["sensor_msgs/msg/RegionOfInterest"]
    return ts.types["sensor_msgs/msg/CameraInfo"](
        header=hdr, height=480, width=640, distortion_model="plumb_bob", binning_x=binning, binning_y=binning,
        roi=ROI(x_offset=roi[0], y_offset=roi[1], width=roi[2], height=roi[3], do_rectify=False), **arrays)


def test_calibration_k_p_ros1_ros2_binning_roi() -> None:
    for ros1 in (True, False):
        c = calibration_from_msg(_info(ros1))
        assert (c.fx, c.fy, c.cx, c.cy, c.width, c.height) == (525.0, 526.0, 319.5, 239.5, 640, 480)
        p = calibration_from_msg(_info(ros1), "P")
        assert (p.fx, p.fy, p.cx, p.cy) == (500.0, 501.0, 320.0, 240.0)
        assert calibration_from_msg(_info(ros1, k0=0.0)) is None  # K[0] == 0: uncalibrated
    b = calibration_from_msg(_info(False, binning=2))
    assert (b.fx, b.fy, b.cx, b.cy, b.width, b.height) == (262.5, 263.0, 159.5, 119.5, 320, 240)
    r = calibration_from_msg(_info(False, roi=(100, 40, 200, 160)))
    assert (r.cx, r.cy, r.width, r.height) == (219.5, 199.5, 200, 160)


def test_topic_pairing() -> None:
    infos = ["/cam/depth/camera_info", "/cam/camera_info", "/cam/aligned_depth_to_color/camera_info"]
    assert image_topic_base("/cam/depth/image_raw/compressedDepth") == "/cam/depth/image_raw"
    assert camera_info_topic_for("/cam/depth/image_raw/compressedDepth", infos) == "/cam/depth/camera_info"
    assert camera_info_topic_for("/cam/aligned_depth_to_color/image_raw", infos) == \
        "/cam/aligned_depth_to_color/camera_info"
    assert camera_info_topic_for("/cam/ir/image_raw", infos) == "/cam/camera_info"  # one namespace up
    assert camera_info_topic_for("/other/depth/image_raw", infos) is None
    assert uses_rectified_matrix("/cam/depth/image_rect_raw/compressed") and not uses_rectified_matrix(
        "/rect_cam/depth/image_raw")


def test_camera_info_matching_rules() -> None:
    cal = [Calibration(100.0 + i, 100.0, 1.0, 1.0, 4, 3) for i in range(4)]
    tr = CameraInfoTrack("/c/camera_info")
    assert tr.match(5, 5, 10.0) == (None, "none")
    tr.add(1000, 2000, cal[0])  # (stamp, log time)
    tr.add(1100, 2100, cal[1])
    tr.add(1100, 2150, cal[2])  # same stamp again: the first received wins
    tr.add(1300, 2300, cal[0])
    assert tr.distinct == 3 and len(tr) == 4
    assert tr.match(1100, 0, 100.0) == (cal[1], "exact")
    assert tr.match(1140, 0, 100.0) == (cal[1], "nearest")  # within half a period of 1100
    assert tr.match(1200, 0, 200.0) == (cal[1], "nearest")  # a tie: the earlier stamp, its first message
    assert tr.match(1160, 2160, 100.0) == (cal[2], "latest")  # 60 > 50 from every stamp: latest by log time
    assert tr.match(1160, 1500, 100.0) == (cal[0], "first")  # before any camera_info was received
    assert tr.match(1140, 2160, None) == (cal[2], "latest")  # unknown period: no nearest rule
