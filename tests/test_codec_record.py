"""The stored format: exact round trips, the documented decode, keys, records."""
from __future__ import annotations

import json

import cv2
import numpy as np
import pytest
import zstandard

from defm_data.format import codec
from defm_data.format.keys import check_key, make_key, sanitize_component
from defm_data.format.record import SampleError, decode_members, encode_sample
from defm_data.format.sample import DepthSample, Intrinsics, codes_to_metres, divisor_from_scale, from_raw


def _decode_like_a_stranger(payload: bytes, storage: dict) -> np.ndarray:
    """FORMAT.md's recipe, with numpy + zstandard only (no defm_data code)."""
    raw = zstandard.ZstdDecompressor().decompress(payload)
    a = np.frombuffer(raw, np.uint8)
    dt = np.dtype(storage["dtype"])
    if storage["filter"] == "shuffle":
        a = a.reshape(dt.itemsize, -1).T
    arr = np.ascontiguousarray(a).reshape(-1).view(dt).reshape(storage["shape"])
    if dt.kind in "ui":
        return arr.astype(np.float32) / np.float32(storage["divisor"])
    return arr.astype(np.float32)


@pytest.mark.parametrize("divisor", [1000.0, 5000.0, 256.0, 512.0, 100.0, 6553.5])
@pytest.mark.parametrize("filt", ["none", "shuffle"])
def test_integer_codes_round_trip_bit_exact(divisor, filt):
    rng = np.random.default_rng(0)
    codes = rng.integers(0, 65536, size=(37, 53), dtype=np.uint16)
    s = DepthSample(origin={"path": "a.png"}, codes=codes, divisor=divisor, max_depth=1e9)
    members, rec = encode_sample(s, source="t", key="t_a", filter=filt)
    stored = codec.decode_array(members["depth.zst"], rec["storage"])
    assert stored.dtype == np.uint16 and np.array_equal(stored, codes)  # native unit, bit-exact
    out = decode_members("t_a", members)
    expect = codes.astype(np.float32) / np.float32(divisor)
    assert np.array_equal(out["depth"], expect)
    assert np.array_equal(_decode_like_a_stranger(members["depth.zst"], rec["storage"]), expect)


def test_float_storage_error_bound_over_range():
    d = np.geomspace(0.05, 1000.0, 200 * 300).astype(np.float32).reshape(200, 300)
    s = DepthSample(origin={"path": "f"}, depth=d)
    members, rec = encode_sample(s, source="t", key="t_f")
    out = decode_members("t_f", members)["depth"]
    rel = np.abs(out.astype(np.float64) - d) / d
    assert rel.max() < 1e-3
    assert rec["storage"]["dtype"] == "<f2"
    members32, rec32 = encode_sample(s, source="t", key="t_f", float_storage="f32")
    assert np.array_equal(decode_members("t_f", members32)["depth"], d)
    assert np.array_equal(_decode_like_a_stranger(members["depth.zst"], rec["storage"]), out)


def test_invalid_values_become_zero_and_summary():
    d = np.array([[np.nan, np.inf, -np.inf, -1.0], [0.0, 2.0, 4.0, 2000.0]], np.float32)
    members, rec = encode_sample(DepthSample(origin={"path": "x"}, depth=d), source="t", key="t_x")
    out = decode_members("t_x", members)["depth"]
    assert np.array_equal(out, np.array([[0, 0, 0, 0], [0, 2, 4, 0]], np.float32))
    assert rec["valid_fraction"] == pytest.approx(2 / 8)
    assert (rec["depth_min"], rec["depth_median"], rec["depth_max"]) == (2.0, 3.0, 4.0)


def test_codes_beyond_max_depth_are_zeroed_in_storage():
    codes = np.array([[1000, 20000]], np.uint16)
    s = DepthSample(origin={"path": "x"}, codes=codes, divisor=1000.0, max_depth=10.0)
    members, rec = encode_sample(s, source="t", key="t_x")
    assert np.array_equal(codec.decode_array(members["depth.zst"], rec["storage"]), [[1000, 0]])


def test_record_fields_and_seg():
    seg = np.arange(12, dtype=np.uint8).reshape(3, 4)
    s = DepthSample(origin={"path": "d/x.png"}, codes=np.full((3, 4), 1500, np.uint16), divisor=1000.0,
                    intrinsics=Intrinsics(500, 501, 1.5, 1.0), labels={"class": 2, "class_name": "cone"},
                    seg=seg, seg_classes=["a"] * 12, seg_ignore=255, sensor="cam", split="val",
                    source_encoding="uint16 png, mm")
    members, rec = encode_sample(s, source="src", key="src_k")
    meta = json.loads(members["json"])
    assert meta == rec
    for f in ("source", "split", "origin", "sensor", "width", "height", "intrinsics", "depth_type", "storage",
              "valid_fraction", "depth_min", "depth_median", "depth_max", "labels", "source_encoding"):
        assert f in meta
    assert meta["intrinsics"] == {"fx": 500.0, "fy": 501.0, "cx": 1.5, "cy": 1.0}
    assert meta["depth_type"] == "planar" and meta["storage"]["divisor"] == 1000.0
    out = decode_members("src_k", members)
    assert np.array_equal(out["seg"], seg)


def test_corrupt_members_raise_sample_error():
    s = DepthSample(origin={"path": "x"}, codes=np.ones((8, 8), np.uint16), divisor=1000.0)
    members, _ = encode_sample(s, source="t", key="t_x")
    bad = dict(members)
    bad["depth.zst"] = members["depth.zst"][:-3]
    with pytest.raises(SampleError, match="t_x.depth.zst"):
        decode_members("t_x", bad)
    with pytest.raises(SampleError, match="json"):
        decode_members("t_x", {**members, "json": b"{not json"})
    with pytest.raises(SampleError, match="missing"):
        decode_members("t_x", {"json": members["json"]})
    meta = json.loads(members["json"])
    meta["storage"]["dtype"] = "|O"
    with pytest.raises(SampleError):
        decode_members("t_x", {**members, "json": json.dumps(meta).encode()})


def test_keys_are_safe_unique_and_deterministic():
    k1 = make_key("src", {"path": "a/b.c/../d.png"})
    k2 = make_key("src", {"path": "a_b_c_d.png"})
    assert k1 != k2
    for k in (k1, k2, make_key("s.x", {"bag": "x.bag", "topic": "/cam/depth", "stamp": 12})):
        assert check_key(k) == k
        assert "." not in k and "/" not in k
    assert make_key("src", {"path": "z.png"}) == make_key("src", {"path": "z.png"})
    assert sanitize_component("../..") == "x"
    with pytest.raises(ValueError):
        check_key("a.b")
    with pytest.raises(ValueError):
        check_key("../etc")


def test_from_raw_and_divisor():
    assert divisor_from_scale(0.001) == 1000.0
    assert divisor_from_scale(1 / 6553.5) == 6553.5
    assert divisor_from_scale(0.0002) == 5000.0
    s = from_raw(np.array([[0, 65535, 1234]], np.uint16), origin={"path": "x"}, divisor=1000.0, invalid=(65535,))
    assert np.array_equal(s.codes, [[0, 0, 1234]])
    assert codes_to_metres(s.codes, 1000.0)[0, 2] == np.float32(1.234)


def test_png16_vs_stored_size_on_real_frame(realdata):
    """The chosen default is no larger than 16-bit PNG on the real Redwood and GraspNet frames."""
    for p in (realdata / "open3d_rgbd/depth/00000.png", realdata / "graspnet/depth.png"):
        codes = cv2.imread(str(p), cv2.IMREAD_UNCHANGED)
        payload, _ = codec.encode_array(codes)
        png = cv2.imencode(".png", codes)[1]
        assert len(payload) <= len(png), p


def test_flipped_bit_inside_a_member_fails_to_decode():
    rng = np.random.default_rng(1)
    s = DepthSample(origin={"path": "x"}, codes=rng.integers(1, 5000, (64, 64)).astype(np.uint16), divisor=1000.0)
    members, _ = encode_sample(s, source="t", key="t_x")
    for pos in (20, len(members["depth.zst"]) // 2, len(members["depth.zst"]) - 6):
        bad = bytearray(members["depth.zst"])
        bad[pos] ^= 0x10
        with pytest.raises(SampleError):
            decode_members("t_x", {**members, "depth.zst": bytes(bad)})
