"""LiDAR clouds as depth: PointCloud2 layouts and hostile messages, the file readers, the two projections checked
against known geometry (the synthetic renderer's ray-cast scenes, an analytic box around the sensor), determinism
whatever the point order, the record's projection rules, and the kitti-lidar and pointclouds converters on
miniature trees in the publishers' layouts."""
from __future__ import annotations

import json
import math
import struct
from pathlib import Path

import numpy as np
import pytest

import defm_data
from defm_data.convert.engine import ConvertSpec, convert
from defm_data.convert.sources.lidar.camera import CameraProjection, project_to_camera
from defm_data.convert.sources.lidar.cloud import CloudError
from defm_data.convert.sources.lidar.extrinsics import (ExtrinsicsError, TransformTree, check_rigid, from_quaternion,
                                                        invert, read_calibration)
from defm_data.convert.sources.lidar.files import lzf_decompress, read_cloud
from defm_data.convert.sources.lidar.pointcloud2 import decode_pointcloud2, encode_pointcloud2
from defm_data.convert.sources.lidar.rangeimage import RangeGrid, range_image
from defm_data.convert.sources.lidar.sensors import MODELS, sensor_model
from defm_data.convert.sources.synth import render
from defm_data.format.projection import NotPinholeError, pinhole_intrinsics, points_from_depth, spherical_rays
from defm_data.format.sample import Intrinsics
from defm_data.format.validate import RecordError, check_record

# the real 2011_09_26 Velodyne → camera 0 calibration (KITTI raw, calib_velo_to_cam.txt)
VELO_R = [7.533745e-03, -9.999714e-01, -6.166020e-04, 1.480249e-02, 7.280733e-04, -9.998902e-01,
          9.998621e-01, 7.523790e-03, 1.480755e-02]
VELO_T = [-4.069766e-03, -7.631618e-02, -2.717806e-01]
# that day's calib_cam_to_cam.txt rectification and camera 2 / 3 projections
R_RECT_00 = [9.999239e-01, 9.837760e-03, -7.445048e-03, -9.869795e-03, 9.999421e-01, -4.278459e-03,
             7.402527e-03, 4.351614e-03, 9.999631e-01]
P_RECT_02 = [7.215377e+02, 0.0, 6.095593e+02, 4.485728e+01, 0.0, 7.215377e+02, 1.728540e+02, 2.163791e-01,
             0.0, 0.0, 1.0, 2.745884e-03]
P_RECT_03 = [7.215377e+02, 0.0, 6.095593e+02, -3.395242e+02, 0.0, 7.215377e+02, 1.728540e+02, 2.199936e+00,
             0.0, 0.0, 1.0, 2.729905e-03]


def _decode(m: dict) -> object:
    return decode_pointcloud2(m["height"], m["width"], m["fields"], m["is_bigendian"], m["point_step"],
                              m["row_step"], m["data"])


def _scan(n: int = 3000, seed: int = 0) -> np.ndarray:
    rng = np.random.default_rng(seed)
    d = rng.normal(size=(n, 3))
    d[:, 2] *= 0.2
    return (d / np.linalg.norm(d, axis=1, keepdims=True) * rng.uniform(2, 60, (n, 1))).astype(np.float32)


# ------------------------------------------------------------------------------------------------------------
# PointCloud2

@pytest.mark.parametrize("dtype,bigendian,pad,height,row_pad,leading", [
    ("f4", False, 0, 1, 0, 0), ("f8", False, 0, 1, 0, 0), ("f4", True, 0, 1, 0, 0), ("f8", True, 7, 1, 0, 4),
    ("f4", False, 16, 30, 0, 0), ("f4", True, 3, 30, 9, 2)])
def test_pointcloud2_layouts_decode_exactly(dtype, bigendian, pad, height, row_pad, leading):
    pts = _scan(1500).astype(dtype)
    pts[5] = np.nan
    pts[6] = [np.inf, 0, 1]
    pts[7] = 0.0
    ring = np.arange(1500) % 64
    m = encode_pointcloud2(pts, ring=ring, dtype=dtype, bigendian=bigendian, pad=pad, height=height,
                           row_pad=row_pad, leading=leading)
    c = _decode(m)
    assert c.points.dtype == np.dtype(dtype).newbyteorder("=")
    np.testing.assert_array_equal(c.points, pts)
    np.testing.assert_array_equal(c.ring, ring)


def test_pointcloud2_hostile_messages_are_counted_reasons_not_crashes():
    pts = _scan(100)
    good = encode_pointcloud2(pts)

    def reason(**change) -> str:
        m = {**good, **change}
        with pytest.raises(CloudError) as e:
            _decode(m)
        return e.value.reason

    assert reason(data=good["data"][:-1]) == "truncated_cloud"
    assert reason(width=2**32 - 1, height=2**32 - 1) == "too_many_points"  # absurd claim: refused before allocation
    assert reason(width=10**6) == "truncated_cloud"
    assert reason(point_step=8) == "bad_fields"  # z at offset 8 does not fit in 8 bytes
    assert reason(point_step=0) == "bad_point_step"
    assert reason(height=10, width=10, row_step=5) == "bad_row_step"
    assert reason(fields=[f for f in good["fields"] if f["name"] != "z"]) == "no_xyz"
    assert reason(fields=[{**f, "datatype": 4} if f["name"] == "x" else f for f in good["fields"]]) == "bad_fields"
    assert reason(fields=[{**f, "datatype": 99} if f["name"] == "y" else f for f in good["fields"]]) == "bad_fields"
    assert reason(width=0) == "empty_cloud"
    # an unknown extra field is ignored, not fatal
    m = {**good, "fields": good["fields"] + [{"name": "weird", "offset": 1000, "datatype": 42, "count": 3}]}
    np.testing.assert_array_equal(_decode(m).points, pts)


# ------------------------------------------------------------------------------------------------------------
# files

def _pcd_header(fields, sizes, types, n, mode) -> bytes:
    return ("# .PCD v0.7 - Point Cloud Data file format\nVERSION 0.7\n"
            f"FIELDS {' '.join(fields)}\nSIZE {' '.join(map(str, sizes))}\nTYPE {' '.join(types)}\n"
            f"COUNT {' '.join('1' for _ in fields)}\nWIDTH {n}\nHEIGHT 1\nVIEWPOINT 0 0 0 1 0 0 0\nPOINTS {n}\n"
            f"DATA {mode}\n").encode()


def _lzf_literals(raw: bytes) -> bytes:
    """A valid LZF stream of literal runs only (control byte = run length − 1)."""
    out = bytearray()
    for i in range(0, len(raw), 32):
        chunk = raw[i:i + 32]
        out += bytes([len(chunk) - 1]) + chunk
    return bytes(out)


def test_pcd_ascii_binary_and_compressed(tmp_path):
    pts = _scan(200)
    ring = (np.arange(200) % 16).astype(np.uint16)
    inten = np.linspace(0, 1, 200, dtype=np.float32)
    st = np.dtype([("x", "<f4"), ("y", "<f4"), ("z", "<f4"), ("intensity", "<f4"), ("ring", "<u2")])
    arr = np.zeros(200, st)
    arr["x"], arr["y"], arr["z"], arr["intensity"], arr["ring"] = pts[:, 0], pts[:, 1], pts[:, 2], inten, ring
    head = (["x", "y", "z", "intensity", "ring"], [4, 4, 4, 4, 2], ["F", "F", "F", "F", "U"])
    (tmp_path / "b.pcd").write_bytes(_pcd_header(*head, 200, "binary") + arr.tobytes())
    text = "\n".join(" ".join(repr(float(v)) for v in row[:4]) + f" {int(row[4])}" for row in arr.tolist())
    (tmp_path / "a.pcd").write_bytes(_pcd_header(*head, 200, "ascii") + text.encode() + b"\n")
    soa = b"".join(np.ascontiguousarray(arr[name]).tobytes() for name in st.names)
    compressed = [("c_literal.pcd", _lzf_literals(soa))]
    try:
        import lzf  # python-lzf: liblzf's own compressor, back-references included

        compressed.append(("c_lzf.pcd", lzf.compress(soa)))
    except ImportError:
        pass
    for name, packed in compressed:
        (tmp_path / name).write_bytes(_pcd_header(*head, 200, "binary_compressed")
                                      + struct.pack("<II", len(packed), len(soa)) + packed)
    for name in ["a.pcd", "b.pcd"] + [c[0] for c in compressed]:
        c = read_cloud(tmp_path / name)
        np.testing.assert_array_equal(c.points, pts, err_msg=name)
        np.testing.assert_array_equal(c.ring, ring, err_msg=name)
    # cut short, or a compressed block that claims a different size: counted reasons
    (tmp_path / "t.pcd").write_bytes(_pcd_header(*head, 200, "binary") + arr.tobytes()[:-3])
    with pytest.raises(CloudError, match="truncated"):
        read_cloud(tmp_path / "t.pcd")
    (tmp_path / "huge.pcd").write_bytes(_pcd_header(*head, 10**12, "binary"))
    with pytest.raises(CloudError) as e:
        read_cloud(tmp_path / "huge.pcd")
    assert e.value.reason == "too_many_points"


def test_lzf_decoder_matches_liblzf_with_back_references():
    lzf = pytest.importorskip("lzf", reason="python-lzf (liblzf) is not installed")
    raw = (np.arange(20000) % 97).astype(np.uint8).tobytes() + bytes(3000) + b"abcabcabc" * 200
    packed = lzf.compress(raw)
    assert len(packed) < len(raw) / 3  # back-references, not just literals
    assert lzf_decompress(packed, len(raw)) == raw
    with pytest.raises(CloudError):
        lzf_decompress(packed, len(raw) - 1)  # would write past the end
    with pytest.raises(CloudError):
        lzf_decompress(b"\xe0\xff\x00", 300)  # a reference before the start


def test_ply_ascii_and_binary_big_endian_and_npy(tmp_path):
    pts = _scan(50).astype(np.float64)
    head = "ply\nformat {fmt} 1.0\ncomment made by a test\nelement vertex 50\nproperty double x\n" \
           "property double y\nproperty double z\nproperty uchar red\nelement face 0\n" \
           "property list uchar int vertex_indices\nend_header\n"
    rows = "\n".join(f"{x!r} {y!r} {z!r} 7" for x, y, z in pts.tolist())
    (tmp_path / "a.ply").write_bytes(head.format(fmt="ascii").encode() + rows.encode() + b"\n")
    st = np.dtype([("x", ">f8"), ("y", ">f8"), ("z", ">f8"), ("red", "u1")])
    arr = np.zeros(50, st)
    arr["x"], arr["y"], arr["z"] = pts.T
    (tmp_path / "b.ply").write_bytes(head.format(fmt="binary_big_endian").encode() + arr.tobytes())
    np.save(tmp_path / "c.npy", np.hstack([pts, np.ones((50, 1))]))
    for name in ("a.ply", "b.ply", "c.npy"):
        np.testing.assert_array_equal(read_cloud(tmp_path / name).points, pts, err_msg=name)
    (tmp_path / "short.ply").write_bytes(head.format(fmt="binary_big_endian").encode() + arr.tobytes()[:100])
    with pytest.raises(CloudError, match="truncated"):
        read_cloud(tmp_path / "short.ply")
    np.save(tmp_path / "flat.npy", np.zeros((10, 2)))
    with pytest.raises(CloudError, match="N x 3"):
        read_cloud(tmp_path / "flat.npy")


# ------------------------------------------------------------------------------------------------------------
# projections against known geometry

def test_camera_round_trip_gives_the_rendered_depth_at_every_hit_pixel():
    """Points back-projected from the renderer's ray-cast depth, moved into a LiDAR frame and projected again."""
    for regime, k in (("tabletop", 0), ("rooms", 1), ("outdoor", 2)):
        f = render(3, regime, k, artifacts=False)
        h, w = f.depth.shape
        intr = Intrinsics(f.fx, f.fy, f.cx, f.cy)
        ys, xs = np.nonzero(f.depth > 0)
        z = f.depth[ys, xs].astype(np.float64)
        cam_pts = np.stack([(xs - f.cx) / f.fx * z, (ys - f.cy) / f.fy * z, z], axis=1)
        # a LiDAR 0.3 m beside the camera, turned: x forward, y left, z up as REP 103 has it
        lidar_to_cam = np.array([[0, -1, 0, 0.3], [0, 0, -1, -0.1], [1, 0, 0, 0.05], [0, 0, 0, 1.0]])
        lidar_pts = (invert(lidar_to_cam) @ np.c_[cam_pts, np.ones(len(z))].T).T[:, :3]
        depth, counts = project_to_camera(lidar_pts, CameraProjection.pinhole(intr, lidar_to_cam, w, h))
        assert counts["kept"] == len(z) and counts["behind"] == 0 and counts["outside"] == 0
        np.testing.assert_array_equal(depth > 0, f.depth > 0)
        np.testing.assert_allclose(depth[ys, xs], f.depth[ys, xs], rtol=2e-7, atol=0)


def test_camera_keeps_the_closest_point_whatever_the_order_and_drops_behind_and_outside():
    intr = Intrinsics(100.0, 100.0, 31.5, 23.5)
    cam = CameraProjection.pinhole(intr, np.eye(4), 64, 48)
    pts = np.array([[0, 0, 5.0], [0, 0, 3.0], [0, 0, 4.0], [0, 0, -2.0], [100.0, 0, 1.0], [np.nan, 0, 1]])
    depth, counts = project_to_camera(pts, cam)
    assert depth[24, 32] == 3.0  # u = cx = 31.5 and v = cy = 23.5 lie on the edges of pixels 32 and 24
    assert depth.max() == 3.0 and np.count_nonzero(depth) == 1
    assert counts == {"points": 6, "nonfinite": 1, "zero": 0, "behind": 1, "outside": 1, "kept": 3}
    cloud = np.random.default_rng(1).normal(size=(20000, 3)) + [0, 0, 6]
    ref, _ = project_to_camera(cloud, cam)
    for seed in range(3):
        perm = np.random.default_rng(seed).permutation(len(cloud))
        got, _ = project_to_camera(cloud[perm], cam)
        assert got.tobytes() == ref.tobytes()


def test_pixel_convention_centres_on_integers():
    intr = Intrinsics(50.0, 50.0, 10.0, 8.0)
    cam = CameraProjection.pinhole(intr, np.eye(4), 21, 17)
    # u = 10 + 50 x / z: x/z = 0.0099 -> u = 10.495 (pixel 10), 0.0101 -> 10.505 (pixel 11)
    depth, _ = project_to_camera(np.array([[0.0099, 0.0, 1.0], [0.0101 * 2, 0.0, 2.0]]), cam)
    assert depth[8, 10] == 1.0 and depth[8, 11] == 2.0


def _box_points(grid: RangeGrid, half: tuple[float, float, float]) -> tuple[np.ndarray, np.ndarray]:
    """One ray per cell centre to the walls of an axis-aligned box around the sensor, and its analytic range."""
    rays = spherical_rays({"rows": grid.rows, "cols": grid.cols, "fov_up_deg": grid.fov_up_deg,
                           "fov_down_deg": grid.fov_down_deg, "azimuth_start_deg": 180.0})
    with np.errstate(divide="ignore"):
        t = np.min(np.abs(np.asarray(half) / rays), axis=2)  # the first wall each ray meets
    return (rays * t[..., None]).reshape(-1, 3), t


def test_range_image_of_a_box_around_the_sensor_gives_the_analytic_ranges():
    grid = RangeGrid(*MODELS["ouster-os1-64"].grid())
    pts, want = _box_points(grid, (6.0, 4.0, 2.5))
    img, proj, counts = range_image(pts, grid)
    assert counts["kept"] == pts.shape[0] and counts["outside_fov"] == 0
    # float64 points: the stored float32 is the analytic range correctly rounded (within half a float32 ulp)
    assert (np.abs(img - want) <= want * 2.0 ** -24).all()
    # and back: every pixel's point lies on the box
    back, _ = points_from_depth(img, {"projection": proj})
    on_wall = np.isclose(np.abs(back), [6.0, 4.0, 2.5], rtol=1e-6).any(axis=1)
    assert on_wall.all()


def test_range_image_of_a_sphere_and_the_field_of_view_is_not_clamped():
    grid = RangeGrid(16, 360, 15.0, -15.0)
    rng = np.random.default_rng(0)
    d = rng.normal(size=(300000, 3))
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    img, _, counts = range_image(d * 7.5, grid)
    elev = np.degrees(np.arcsin(d[:, 2]))
    assert counts["outside_fov"] == int(np.count_nonzero((elev > 15) | (elev <= -15)))
    assert np.allclose(img[img > 0], 7.5, rtol=1e-7) and (img > 0).all()
    # points above the field of view are dropped, not written onto row 0
    img2, _, c2 = range_image(np.array([[10.0, 0, 10.0], [10.0, 0, 0.0]]), grid)
    assert c2["outside_fov"] == 1 and np.count_nonzero(img2) == 1 and img2[7:9].any()


def test_range_image_conventions_and_ring_rows():
    grid = RangeGrid(4, 8, 20.0, -20.0)
    # straight ahead: the middle column; to the left (+y): the left half; behind: column 0
    img, _, _ = range_image(np.array([[5.0, -1e-9, 0.0], [0.0, 3.0, 0.0], [-2.0, 1e-9, 0.0]]), grid)
    assert img[1, 4] == 5.0 or img[2, 4] == 5.0
    assert img[1:3, 2].max() == 3.0 and img[1:3, 0].max() == 2.0
    # rings: Velodyne numbers them bottom-up, Ouster top-down; either way row 0 is the highest beam
    pts = np.array([[10.0, 0, z] for z in (-3.0, -1.0, 1.0, 3.0)])
    for ring, top_row_range in ((np.array([0, 1, 2, 3]), 10.0), (np.array([3, 2, 1, 0]), 10.0)):
        img, proj, counts = range_image(pts, RangeGrid(4, 8, 90.0, -90.0), ring)
        assert counts["kept"] == 4
        elev = proj["row_elevation_deg"]
        assert elev == sorted(elev, reverse=True)  # row 0 the highest
        np.testing.assert_allclose(elev[0], math.degrees(math.atan2(3, 10)), rtol=1e-6)
        assert img[0].max() == pytest.approx(math.hypot(10, 3), rel=1e-7)
    _, _, c = range_image(pts, RangeGrid(2, 8, 90.0, -90.0), np.array([0, 1, 2, 3]))
    assert c["ring_outside"] == 2


def test_azimuth_by_half_angles_is_arctan2():
    from defm_data.convert.sources.lidar.rangeimage import azimuth

    rng = np.random.default_rng(3)
    for dtype, tol in ((np.float64, 1e-15), (np.float32, 1e-6)):
        p = rng.normal(size=(200000, 2)).astype(dtype)
        p[:4] = [[-1.0, 0.0], [-1.0, -0.0], [0.0, 1.0], [0.0, -1.0]]  # ±180° on either side of the seam, ±90°
        x, y = p[:, 0], p[:, 1]
        got = azimuth(x, y, np.sqrt(x * x + y * y))
        np.testing.assert_allclose(got, np.arctan2(y, x), rtol=0, atol=tol * np.pi)
        assert got[0] == dtype(np.pi) and got[1] == -dtype(np.pi)


def test_range_image_is_the_same_bytes_whatever_the_point_order():
    grid = RangeGrid(*MODELS["velodyne-hdl64e"].grid())
    pts = _scan(50000, seed=4)
    ring = (np.arange(50000) % 64)
    for r in (None, ring):
        ref, proj, _ = range_image(pts, grid, r)
        perm = np.random.default_rng(9).permutation(len(pts))
        got, proj2, _ = range_image(pts[perm], grid, None if r is None else r[perm])
        assert got.tobytes() == ref.tobytes() and json.dumps(proj) == json.dumps(proj2)


def test_sensor_models_put_each_beam_in_the_middle_of_its_row():
    for name, m in MODELS.items():
        rows, cols, up, down = m.grid()
        beams = np.linspace(m.top_deg, m.bottom_deg, m.rows)
        t = (up - beams) / (up - down) * rows
        np.testing.assert_allclose(t - np.floor(t), 0.5, atol=1e-9, err_msg=name)
        assert np.array_equal(np.floor(t), np.arange(rows)) and m.source
    with pytest.raises(ValueError, match="known"):
        sensor_model("velodyne-hdl32")


# ------------------------------------------------------------------------------------------------------------
# extrinsics

def test_extrinsics_checks_and_transform_tree():
    r = np.asarray(VELO_R).reshape(3, 3)
    t = check_rigid(np.hstack([r, np.asarray(VELO_T)[:, None]]), "velo")
    with pytest.raises(ExtrinsicsError, match="NaN"):
        check_rigid(np.where(np.eye(4) > 0, np.nan, 0.0), "nan")
    with pytest.raises(ExtrinsicsError, match="not a rotation"):
        check_rigid(np.diag([2.0, 1.0, 1.0, 1.0]), "scaled")
    with pytest.raises(ExtrinsicsError, match="norm"):
        from_quaternion([0, 0, 0, 2], [0, 0, 0], "q")
    q = from_quaternion([0.5, -0.5, 0.5, 0.5], [0.1, 0.2, 0.3], "q")
    tree = TransformTree()
    tree.add("base", "lidar", q)
    tree.add("base", "cam", t)
    tree.add("cam", "cam_optical", from_quaternion([0, 0, 0, 1], [0.05, 0, 0], "o"))
    got = tree.lookup("cam_optical", "lidar")
    want = invert(from_quaternion([0, 0, 0, 1], [0.05, 0, 0], "o")) @ invert(t) @ q
    np.testing.assert_allclose(got, want, atol=1e-12)
    assert tree.lookup("cam", "elsewhere") is None


def test_calibration_yaml(tmp_path):
    p = tmp_path / "calib.yaml"
    p.write_text("lidar_to_camera:\n  quaternion: [0.5, -0.5, 0.5, 0.5]\n  translation: [0, -0.1, 0.05]\n"
                 "camera: {width: 64, height: 48, fx: 50, fy: 51, cx: 31.5, cy: 23.5}\n")
    c = read_calibration(p)
    assert (c.width, c.height) == (64, 48) and c.intrinsics == Intrinsics(50.0, 51.0, 31.5, 23.5)
    np.testing.assert_allclose(c.lidar_to_camera[:3, :3] @ [1, 0, 0], [0, 0, 1], atol=1e-12)  # forward -> +z
    p.write_text("lidar_to_camera: {matrix: [.nan, 0, 0, 0, 0, 1, 0, 0, 0, 0, 1, 0]}\n")
    with pytest.raises(ExtrinsicsError, match="NaN"):
        read_calibration(p)
    p.write_text("!!python/object:os.system {}\n")
    with pytest.raises(ExtrinsicsError):
        read_calibration(p)


# ------------------------------------------------------------------------------------------------------------
# the record

def _record(**kw) -> dict:
    base = {"record_version": 1, "key": "k", "source": "s", "split": "train", "source_encoding": "",
            "sensor": None, "origin": {}, "width": 8, "height": 4, "depth_type": "range", "intrinsics": None,
            "storage": {"member": "depth.zst", "codec": "zstd", "dtype": "<u2", "shape": [4, 8], "filter": "none",
                        "divisor": 256.0, "invalid": 0, "unit": "m"},
            "valid_fraction": 0.5, "depth_min": 1.0, "depth_median": 2.0, "depth_max": 3.0, "labels": {},
            "projection": {"model": "spherical", "rows": 4, "cols": 8, "fov_up_deg": 3.0, "fov_down_deg": -25.0,
                           "azimuth_start_deg": 180.0, "row_elevation_deg": None}}
    base.update(kw)
    return base


@pytest.mark.parametrize("change,field", [
    ({"depth_type": "planar"}, "depth_type"),
    ({"intrinsics": {"fx": 1.0, "fy": 1.0, "cx": 0.0, "cy": 0.0}}, "intrinsics"),
    ({"projection": None}, "projection"),
    ({"projection": {"model": "pinhole"}}, "projection.model"),
    ({"projection": "proj"}, "projection"),
    ("rows=5", "projection.rows"), ("cols=True", "projection.cols"),
    ("fov_up_deg=-30.0", "fov_up_deg"), ("fov_down_deg=nan", "fov_up_deg"), ("fov_up_deg=91.0", "fov_up_deg"),
    ("azimuth_start_deg=None", "azimuth_start_deg"),
    ("row_elevation_deg=[1.0, 2.0]", "row_elevation_deg"), ("row_elevation_deg=[1.0, None, 100.0, 2.0]",
                                                            "row_elevation_deg"),
])
def test_record_rules_for_range_images(change, field):
    assert check_record(_record(), "k")
    assert check_record(_record(projection={**_record()["projection"], "row_elevation_deg": [3.0, None, 1.0, -2.0]}),
                        "k")
    if isinstance(change, str):
        name, value = change.split("=")
        change = {"projection": {**_record()["projection"], name: eval(value, {"nan": float("nan")})}}
    with pytest.raises(RecordError, match=field):
        check_record(_record(**change), "k")
    planar = _record(depth_type="range")
    del planar["projection"]
    with pytest.raises(RecordError, match="without a projection"):
        check_record(planar, "k")


def test_pinhole_consumers_refuse_range_images_clearly():
    meta = _record()
    with pytest.raises(NotPinholeError, match="range image 4x8.*not a pinhole camera frame"):
        pinhole_intrinsics(meta)
    assert pinhole_intrinsics({"intrinsics": {"fx": 1.0}}) == {"fx": 1.0}


# ------------------------------------------------------------------------------------------------------------
# converters on miniature trees

def _kitti_tree(root: Path, scans: list[np.ndarray]) -> Path:
    day = root / "2011_09_26"
    data = day / "2011_09_26_drive_0001_sync" / "velodyne_points" / "data"
    data.mkdir(parents=True)
    for i, s in enumerate(scans):
        np.c_[s, np.full(len(s), 0.5, np.float32)].astype("<f4").tofile(data / f"{i:010d}.bin")
    fmt = lambda v: " ".join(f"{x:.6e}" for x in v)  # noqa: E731
    (day / "calib_velo_to_cam.txt").write_text(f"calib_time: 15-Mar-2012 11:37:16\nR: {fmt(VELO_R)}\nT: {fmt(VELO_T)}\n"
                                               "delta_f: 0.0 0.0\ndelta_c: 0.0 0.0\n")
    (day / "calib_cam_to_cam.txt").write_text(
        f"calib_time: 09-Jan-2012 13:57:47\ncorner_dist: 9.950000e-02\nR_rect_00: {fmt(R_RECT_00)}\n"
        f"S_rect_02: 1.242000e+03 3.750000e+02\nP_rect_02: {fmt(P_RECT_02)}\n"
        f"S_rect_03: 1.242000e+03 3.750000e+02\nP_rect_03: {fmt(P_RECT_03)}\n")
    return root


def _kitti_scan(seed: int) -> np.ndarray:
    """A street-like sweep: a ground plane and a wall ahead, seen from a Velodyne 1.73 m up."""
    rng = np.random.default_rng(seed)
    az = rng.uniform(-np.pi, np.pi, 60000)
    el = np.radians(rng.uniform(-24.8, 2.0, 60000))
    d = np.stack([np.cos(el) * np.cos(az), np.cos(el) * np.sin(az), np.sin(el)], 1)
    with np.errstate(divide="ignore"):
        t_ground = np.where(d[:, 2] < 0, -1.73 / d[:, 2], np.inf)
        t_wall = np.where(d[:, 0] > 0, 15.0 / d[:, 0], np.inf)
    t = np.minimum(np.minimum(t_ground, t_wall), 80.0)
    return (d * t[:, None]).astype(np.float32)


def _convert(source: str, root: Path, out: Path, **options) -> object:
    return convert(ConvertSpec(source=source, root=str(root), out=str(out), options=options), progress=False)


def test_kitti_lidar_camera_matches_the_dev_kit_projection(tmp_path):
    scans = [_kitti_scan(0), _kitti_scan(1)]
    root = _kitti_tree(tmp_path / "kitti", scans)
    _convert("kitti-lidar", root, tmp_path / "cam", projection="camera", camera="image_02")
    got = list(defm_data.iter_samples(tmp_path / "cam"))
    assert len(got) == 2
    tr = np.eye(4)
    tr[:3] = np.c_[np.asarray(VELO_R).reshape(3, 3), VELO_T]
    rr = np.eye(4)
    rr[:3, :3] = np.asarray(R_RECT_00).reshape(3, 3)
    m = np.asarray(P_RECT_02).reshape(3, 4) @ rr @ tr
    for s, scan in zip(got, scans):
        meta = s["meta"]
        assert (meta["width"], meta["height"]) == (1242, 375) and meta["depth_type"] == "planar"
        assert "projection" not in meta
        assert meta["intrinsics"] == {"fx": 721.5377, "fy": 721.5377, "cx": 609.5593, "cy": 172.854}
        assert meta["storage"]["divisor"] == 256.0 and meta["extra"]["camera"] == "image_02"
        # the dev kit's arithmetic, written out here: y = P R T x, pixel centres on integers, min depth per pixel
        y = np.c_[scan.astype(np.float64), np.ones(len(scan))] @ m.T
        front = y[:, 2] > 0
        u, v, w = y[front, 0] / y[front, 2], y[front, 1] / y[front, 2], y[front, 2]
        c, r = np.floor(u + 0.5).astype(int), np.floor(v + 0.5).astype(int)
        ok = (c >= 0) & (c < 1242) & (r >= 0) & (r < 375)
        want = np.full((375, 1242), np.inf)
        np.minimum.at(want, (r[ok], c[ok]), w[ok])
        want[np.isinf(want)] = 0
        want = np.rint(want * 256).astype(np.uint16).astype(np.float32) / np.float32(256)
        np.testing.assert_array_equal(s["depth"], want)
        counts = meta["extra"]["lidar"]["points"]
        assert counts["kept"] == int(ok.sum()) and counts["behind"] == int((~front).sum())
        assert meta["valid_fraction"] > 0.01


def test_kitti_lidar_range_images_and_a_missing_calibration(tmp_path):
    root = _kitti_tree(tmp_path / "kitti", [_kitti_scan(0)])
    _convert("kitti-lidar", root, tmp_path / "rng", projection="range")
    (s,) = list(defm_data.iter_samples(tmp_path / "rng"))
    meta = s["meta"]
    assert (meta["height"], meta["width"]) == (64, 2048) and meta["depth_type"] == "range"
    assert meta["intrinsics"] is None and meta["projection"]["rows"] == 64
    assert meta["extra"]["lidar"]["model"] == "velodyne-hdl64e"
    assert s["depth"].max() <= 80.0 + 1 / 256 and meta["valid_fraction"] > 0.05
    # RangeNet++'s grid through the flags
    _convert("kitti-lidar", root, tmp_path / "rn", projection="range", rows=64, cols=1024, fov_up=3.0, fov_down=-25.0)
    (s2,) = list(defm_data.iter_samples(tmp_path / "rn"))
    assert s2["meta"]["projection"]["fov_up_deg"] == 3.0 and s2["depth"].shape == (64, 1024)
    (root / "2011_09_26" / "calib_cam_to_cam.txt").unlink()
    summary = _convert("kitti-lidar", root, tmp_path / "nocal", projection="camera")
    assert summary.num_samples == 0 and summary.skipped["no_calibration"]["count"] == 1


def test_pointclouds_folder_camera_and_range(tmp_path):
    root = tmp_path / "caps"
    (root / "seq_a").mkdir(parents=True)
    f = render(5, "rooms", 0, artifacts=False)
    h, w = f.depth.shape
    ys, xs = np.nonzero(f.depth > 0)
    z = f.depth[ys, xs].astype(np.float64)
    cam = np.stack([(xs - f.cx) / f.fx * z, (ys - f.cy) / f.fy * z, z], 1)
    lidar = np.c_[cam[:, 2], -cam[:, 0], -cam[:, 1]]  # optical → REP 103: forward, left, up
    np.save(root / "seq_a" / "000.npy", lidar)
    pcd_st = np.dtype([("x", "<f4"), ("y", "<f4"), ("z", "<f4")])
    arr = np.zeros(len(lidar), pcd_st)
    arr["x"], arr["y"], arr["z"] = lidar.T
    (root / "seq_a" / "001.pcd").write_bytes(_pcd_header(["x", "y", "z"], [4, 4, 4], ["F", "F", "F"], len(arr),
                                                         "binary") + arr.tobytes())
    (root / "seq_a" / "notes.txt").write_text("ignored")
    (root / "seq_a" / "002.ply").write_bytes(b"ply\nformat binary_little_endian 1.0\nelement vertex 99\n"
                                             b"property float x\nproperty float y\nproperty float z\nend_header\n")
    calib = tmp_path / "calib.yaml"
    calib.write_text("lidar_to_camera:\n  matrix: [0, -1, 0, 0,  0, 0, -1, 0,  1, 0, 0, 0,  0, 0, 0, 1]\n"
                     f"camera: {{width: {w}, height: {h}, fx: {float(f.fx)!r}, fy: {float(f.fy)!r}, cx: {float(f.cx)!r}, cy: {float(f.cy)!r}}}\n")
    _convert("pointclouds", root, tmp_path / "out", projection="camera", calib=str(calib))
    man = json.loads((tmp_path / "out" / "manifest.json").read_text())
    assert man["skipped"]["truncated"]["count"] == 1  # the cut-short .ply
    got = {s["meta"]["origin"]["path"]: s for s in defm_data.iter_samples(tmp_path / "out")}
    assert sorted(got) == ["seq_a/000.npy", "seq_a/001.pcd"]
    want = np.rint(f.depth.astype(np.float64) * 256).astype(np.uint16).astype(np.float32) / np.float32(256)
    np.testing.assert_array_equal(got["seq_a/000.npy"]["depth"], want)
    assert np.abs(got["seq_a/001.pcd"]["depth"] - want).max() <= 1 / 256
    _convert("pointclouds", root, tmp_path / "rng", projection="range", rows=32, cols=256, fov_up=40.0,
             fov_down=-40.0)
    r = next(iter(defm_data.iter_samples(tmp_path / "rng")))
    assert r["meta"]["depth_type"] == "range" and r["depth"].shape == (32, 256)
    calib.write_text("lidar_to_camera: {matrix: [1, 0, 0, 0, 0, 1, 0, 0, 0, 0, 1, .nan]}\n"
                     "camera: {width: 4, height: 4, fx: 1, fy: 1, cx: 1, cy: 1}\n")
    from defm_data.convert.converter import ConversionError
    with pytest.raises(ConversionError, match="NaN"):
        _convert("pointclouds", root, tmp_path / "bad", projection="camera", calib=str(calib))


def test_hostile_clouds_stay_within_a_small_address_space():
    """Claims of 39 M points (under the limit) or 4·10¹⁸ (over it) with a few hundred bytes of data, and a .bin
    and .pcd that declare more than they hold: refused before anything is sized from the claim."""
    from _memlimit import run_child

    got = run_child(r'''
import numpy as np
from defm_data.convert.sources.lidar.cloud import CloudError
from defm_data.convert.sources.lidar.pointcloud2 import decode_pointcloud2, encode_pointcloud2
m = encode_pointcloud2(np.ones((10, 3), np.float32))
limit_address_space(64 << 20)
reasons = []
for change in ({"width": 39_000_000}, {"width": 2**31, "height": 2**31}, {"height": 6_000, "width": 6_000,
               "row_step": 10**9}):
    c = {**m, **change}
    try:
        decode_pointcloud2(c["height"], c["width"], c["fields"], c["is_bigendian"], c["point_step"], c["row_step"],
                           c["data"])
    except CloudError as e:
        reasons.append(e.reason)
print(json.dumps(reasons))
''')
    assert got == ["truncated_cloud", "too_many_points", "truncated_cloud"]
