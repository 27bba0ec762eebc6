"""Real-sensor converters and the common extras: miniature trees in each publisher's layout, and real frames.

Every converter runs through the engine; values are checked in metres (integer sources bit-exactly), with
intrinsics and invalid pixels. Real files from ../shared/realdata: Redwood, GraspNet, TUM, SUN RGB-D, NYU raw PGM
(the .sens test is written from real Redwood frames).
"""
from __future__ import annotations

import json
import math
import shutil
import struct
import zlib
from pathlib import Path

import cv2
import h5py
import numpy as np
import pytest
import scipy.io

from defm_data import iter_samples
from defm_data.convert.converter import ConversionError, all_converters
from defm_data.convert.sources.common import (SideFileError, camera_info_intrinsics, read_calib_kv, read_matrix_intrinsics,
                                       read_open3d_intrinsics, read_pincam, rotate_right_3)
from defm_data.convert.engine import ConvertSpec, convert, iter_plan_items

REAL_SOURCES = ("taskonomy", "arkitscenes", "scannet", "graspnet", "sun3d", "droid", "grandtour", "diml",
                "drivingstereo", "kitti", "nyu", "tum", "vkitti2", "sunrgbd", "redwood")


# ---------------------------------------------------------------------------------------------------------
# helpers

def png16(path: Path, arr: np.ndarray) -> Path:
    path.parent.mkdir(parents=True, exist_ok=True)
    assert cv2.imwrite(str(path), np.asarray(arr, np.uint16))
    return path


def png8(path: Path, arr: np.ndarray) -> Path:
    path.parent.mkdir(parents=True, exist_ok=True)
    assert cv2.imwrite(str(path), np.asarray(arr, np.uint8))
    return path


def write(path: Path, text: str) -> Path:
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(text)
    return path


def run(source: str, root: Path, tmp_path: Path, options: dict | None = None, *, f32: bool = False,
        curation: dict | None = None):
    """Convert through the engine; returns (summary, {origin key: sample}) with key = path[#frame|#index].
    Curation keeps every frame unless ``curation`` is given (then the source's defaults apply under it)."""
    out = tmp_path / f"out-{source}-{len(list(tmp_path.glob('out-*')))}"
    spec = ConvertSpec(source=source, root=str(root), out=str(out), options=options or {},
                       curation={"min_valid_fraction": 0.0} if curation is None else curation,
                       float_storage="f32" if f32 else "f16")
    summary = convert(spec, progress=False)
    assert summary.finished
    got = {}
    for s in iter_samples(out):
        o = s["meta"]["origin"]
        key = o["path"] + (f"#{o['frame']}" if "frame" in o else "") + (f"#{o['index']}" if "index" in o else "")
        got[key] = s
    return summary, got


def metres(codes: np.ndarray, divisor: float) -> np.ndarray:
    """The documented decode of integer codes (float32 division, one rounding)."""
    return codes.astype(np.float32) / np.float32(divisor)


def intr(sample) -> tuple[float, float, float, float]:
    k = sample["meta"]["intrinsics"]
    return k["fx"], k["fy"], k["cx"], k["cy"]


def skips(summary) -> dict[str, int]:
    return {k: v["count"] for k, v in summary.skipped.items()}


# ---------------------------------------------------------------------------------------------------------
# shared pieces

def test_every_source_is_registered_with_a_documented_layout():
    convs = all_converters()
    for name in REAL_SOURCES:
        cls = convs[name]
        assert cls.layout.strip() and cls.summary and "[" not in cls.layout, name  # '[' breaks rich help
        assert cls.__module__.endswith(f"converters.{name}") and (cls.__doc__ or "").strip()


def test_rotate_right_3_matches_the_definition_for_every_value():
    v = np.arange(65536, dtype=np.uint16)
    expected = np.array([((x >> 3) | (x << 13)) & 0xFFFF for x in range(65536)], np.uint16)
    assert np.array_equal(rotate_right_3(v), expected)
    # storing rotates left by 3; decoding must give the millimetres back
    mm = np.array([0, 1, 1057, 8191], np.uint16)
    stored = ((mm.astype(np.uint32) << 3) | (mm.astype(np.uint32) >> 13)).astype(np.uint16)
    assert np.array_equal(rotate_right_3(stored), mm)


def test_side_file_parsers(tmp_path):
    k3 = write(tmp_path / "k3.txt", "570.3 0 310.0\n0 570.3 225.0\n0 0 1\n")
    assert read_matrix_intrinsics(k3).to_json() == {"fx": 570.3, "fy": 570.3, "cx": 310.0, "cy": 225.0}
    k4 = write(tmp_path / "k4.txt", "577.87 0 319.5 0\n0 577.87 239.5 0\n0 0 1 0\n0 0 0 1\n")
    assert read_matrix_intrinsics(k4).cx == 319.5
    w, h, k = read_pincam(write(tmp_path / "a.pincam", "256 192 211.8 211.9 127.4 95.6\n"))
    assert (w, h, k.fx, k.fy, k.cx, k.cy) == (256, 192, 211.8, 211.9, 127.4, 95.6)
    kv = read_calib_kv(write(tmp_path / "c.txt", "calib_time: 09-Jan-2012 13:57:47\nS_rect_02: 1242 375\n"
                                                 "P_rect_02: 721.5 0 609.6 44.9 0 721.5 172.9 0.2 0 0 1 0.003\n"))
    assert "calib_time" not in kv and kv["P_rect_02"].shape == (12,)
    o3d = write(tmp_path / "camera_intrinsic.json",
                json.dumps({"width": 640, "height": 480, "intrinsic_matrix": [525, 0, 0, 0, 526, 0, 319.5, 239.5, 1]}))
    assert read_open3d_intrinsics(o3d)[2].to_json() == {"fx": 525.0, "fy": 526.0, "cx": 319.5, "cy": 239.5}
    ros = {"camera_info": {"width": 848, "height": 480, "K": [420, 0, 424, 0, 421, 240, 0, 0, 1]}}
    assert camera_info_intrinsics(ros, where="x") == (848, 480, camera_info_intrinsics(ros["camera_info"],
                                                                                        where="y")[2])
    assert camera_info_intrinsics(ros, where="x")[2].to_json() == {"fx": 420.0, "fy": 421.0, "cx": 424.0, "cy": 240.0}
    with pytest.raises(SideFileError, match="missing"):
        read_pincam(tmp_path / "nope.pincam")
    with pytest.raises(SideFileError, match="bad.txt"):
        read_matrix_intrinsics(write(tmp_path / "bad.txt", "1 2 3 4 5\n"))


# ---------------------------------------------------------------------------------------------------------
# real files

def test_redwood_real_frames_exact(tmp_path, realdata):
    tree = tmp_path / "redwood"
    for i in range(3):
        dst = tree / "livingroom" / "depth" / f"0000{i}.png"
        dst.parent.mkdir(parents=True, exist_ok=True)
        shutil.copy(realdata / f"open3d_rgbd/depth/0000{i}.png", dst)
    summary, got = run("redwood", tree, tmp_path)
    assert summary.num_samples == 3 and not summary.skipped
    for i in range(3):
        raw = cv2.imread(str(tree / f"livingroom/depth/0000{i}.png"), cv2.IMREAD_UNCHANGED)
        s = got[f"livingroom/depth/0000{i}.png"]
        assert np.array_equal(s["depth"], metres(raw, 1000))
        assert np.array_equal(s["depth"] == 0, raw == 0)
        assert intr(s) == (525.0, 525.0, 319.5, 239.5)
        assert s["meta"]["storage"]["divisor"] == 1000.0 and s["meta"]["depth_max"] <= 2.702 + 1e-6
    # an Open3D camera_intrinsic.json in the sequence wins over the defaults
    write(tree / "livingroom" / "camera_intrinsic.json",
          json.dumps({"width": 640, "height": 480, "intrinsic_matrix": [530, 0, 0, 0, 531, 0, 320, 240, 1]}))
    _, got = run("redwood", tree, tmp_path)
    assert intr(got["livingroom/depth/00000.png"]) == (530.0, 531.0, 320.0, 240.0)


def test_graspnet_real_frame_with_its_meta(tmp_path, realdata):
    cam = tmp_path / "gn" / "scenes" / "scene_0000" / "realsense"
    (cam / "depth").mkdir(parents=True)
    (cam / "meta").mkdir()
    shutil.copy(realdata / "graspnet/depth.png", cam / "depth" / "0000.png")
    shutil.copy(realdata / "graspnet/meta.mat", cam / "meta" / "0000.mat")
    # a kinect frame of a test_seen scene with only camK.npy, and one frame with no calibration at all
    kin = tmp_path / "gn" / "scenes" / "scene_0105" / "kinect"
    png16(kin / "depth" / "0000.png", np.full((4, 6), 700))
    np.save(kin / "camK.npy", np.array([[631.5, 0, 638.4], [0, 631.2, 366.5], [0, 0, 1.0]]))
    png16(tmp_path / "gn" / "scenes" / "scene_0170" / "kinect" / "depth" / "0003.png", np.full((4, 6), 700))
    summary, got = run("graspnet", tmp_path / "gn", tmp_path)
    raw = cv2.imread(str(realdata / "graspnet/depth.png"), cv2.IMREAD_UNCHANGED)
    meta = scipy.io.loadmat(str(realdata / "graspnet/meta.mat"))
    factor = float(np.squeeze(meta["factor_depth"]))
    k = meta["intrinsic_matrix"]
    s = got["scenes/scene_0000/realsense/depth/0000.png"]
    assert factor == 1000.0 and s["depth"].shape == (720, 1280)
    assert np.array_equal(s["depth"], metres(raw, factor)) and np.array_equal(s["depth"] == 0, raw == 0)
    assert s["meta"]["depth_max"] == pytest.approx(1.590, abs=1e-6)
    assert intr(s) == (k[0, 0], k[1, 1], k[0, 2], k[1, 2])
    assert s["meta"]["sensor"] == "realsense-d435" and s["meta"]["split"] == "train"
    k2 = got["scenes/scene_0105/kinect/depth/0000.png"]
    assert intr(k2) == (631.5, 631.2, 638.4, 366.5) and k2["meta"]["split"] == "test_seen"
    assert np.all(k2["depth"] == np.float32(0.7))
    assert skips(summary) == {"missing_calibration": 1}
    _, only_rs = run("graspnet", tmp_path / "gn", tmp_path, {"camera": "realsense"})
    assert list(only_rs) == ["scenes/scene_0000/realsense/depth/0000.png"]


def test_tum_real_frame_paired_by_the_lists(tmp_path, realdata):
    seq = tmp_path / "tum" / "rgbd_dataset_freiburg1_xyz"
    (seq / "depth").mkdir(parents=True)
    shutil.copy(realdata / "open3d_rgbd/other_formats/TUM_depth.png", seq / "depth" / "1305031102.160407.png")
    shutil.copy(realdata / "open3d_rgbd/other_formats/TUM_depth.png", seq / "depth" / "1305031102.194330.png")
    shutil.copy(realdata / "open3d_rgbd/other_formats/TUM_depth.png", seq / "depth" / "1305031199.000000.png")
    write(seq / "depth.txt", "# depth maps\n# file: 'rgbd_dataset_freiburg1_xyz.bag'\n# timestamp filename\n"
                             "1305031102.160407 depth/1305031102.160407.png\n"
                             "1305031102.194330 depth/1305031102.194330.png\n")  # the third file is not listed
    write(seq / "rgb.txt", "# color images\n# timestamp filename\n1305031102.175304 rgb/1305031102.175304.png\n"
                           "1305031102.213500 rgb/1305031102.213500.png\n1305031102.243211 rgb/1305031102.243211.png\n")
    summary, got = run("tum", tmp_path / "tum", tmp_path)
    assert sorted(got) == ["rgbd_dataset_freiburg1_xyz/depth/1305031102.160407.png",
                           "rgbd_dataset_freiburg1_xyz/depth/1305031102.194330.png"]
    raw = cv2.imread(str(realdata / "open3d_rgbd/other_formats/TUM_depth.png"), cv2.IMREAD_UNCHANGED)
    s = got["rgbd_dataset_freiburg1_xyz/depth/1305031102.160407.png"]
    assert np.array_equal(s["depth"], metres(raw, 5000)) and np.array_equal(s["depth"] == 0, raw == 0)
    assert s["meta"]["depth_max"] == pytest.approx(46655 / 5000, abs=1e-6)
    assert intr(s) == (517.3, 516.5, 318.6, 255.3)  # freiburg1 calibration
    assert s["meta"]["extra"]["rgb"] == "rgbd_dataset_freiburg1_xyz/rgb/1305031102.175304.png"
    assert s["meta"]["extra"]["rgb_time_offset"] == pytest.approx(0.014897, abs=1e-6)
    # greedy one-to-one: the second depth frame is nearest to .175304 (0.018974 s), but that one is taken
    assert got["rgbd_dataset_freiburg1_xyz/depth/1305031102.194330.png"]["meta"]["extra"]["rgb"].endswith("213500.png")
    _, ros = run("tum", tmp_path / "tum", tmp_path, {"intrinsics": "ros-default", "max_time_difference": 0.019})
    s2 = ros["rgbd_dataset_freiburg1_xyz/depth/1305031102.194330.png"]
    assert intr(s2) == (525.0, 525.0, 319.5, 239.5) and s2["meta"]["extra"]["rgb"] is None
    summary, strict = run("tum", tmp_path / "tum", tmp_path, {"max_time_difference": 0.015, "require_rgb": True})
    assert list(strict) == ["rgbd_dataset_freiburg1_xyz/depth/1305031102.160407.png"]
    assert skips(summary) == {"no_rgb_pair": 1}


def test_sunrgbd_real_frame_rotation_and_range(tmp_path, realdata):
    scene = tmp_path / "sun" / "SUNRGBD" / "kv1" / "NYUdata" / "NYU0001"
    (scene / "depth").mkdir(parents=True)
    shutil.copy(realdata / "open3d_rgbd/other_formats/SUN_depth.png", scene / "depth" / "NYU0001.png")
    write(scene / "intrinsics.txt", "518.857901 0.000000 284.582449\n0.000000 519.469611 208.736166\n0 0 1\n")
    v = cv2.imread(str(scene / "depth" / "NYU0001.png"), cv2.IMREAD_UNCHANGED).astype(np.int64)
    mm = ((v >> 3) | (v << 13)) & 0xFFFF  # independent of the converter's helper
    m = mm.astype(np.float32) / np.float32(1000)
    _, got = run("sunrgbd", tmp_path / "sun", tmp_path, {"max_depth": 10.0})
    s = got["SUNRGBD/kv1/NYUdata/NYU0001/depth/NYU0001.png"]
    assert np.array_equal(s["depth"], m)
    assert s["meta"]["depth_min"] == pytest.approx(1.057, abs=1e-6)  # the known range of this frame
    assert s["meta"]["depth_max"] == pytest.approx(9.870, abs=1e-6)
    assert intr(s) == (518.857901, 519.469611, 284.582449, 208.736166) and s["meta"]["sensor"] == "kinect-v1"
    _, clipped = run("sunrgbd", tmp_path / "sun", tmp_path)  # default: beyond 8 m is invalid, not clamped
    c = clipped["SUNRGBD/kv1/NYUdata/NYU0001/depth/NYU0001.png"]["depth"]
    assert (m > 8).any() and np.array_equal(c, np.where(m > 8, np.float32(0), m))
    # the plain-millimetre re-packs
    png16(tmp_path / "rep" / "SUNRGBD" / "test" / "gt" / "0001.png", np.array([[0, 1500], [7999, 8001]]))
    _, rep = run("sunrgbd", tmp_path / "rep", tmp_path, {"encoding": "mm", "depth_dir": "gt"})
    r = rep["SUNRGBD/test/gt/0001.png"]
    assert np.array_equal(r["depth"], np.array([[0, 1.5], [7.999, 0]], np.float32)) and r["meta"]["intrinsics"] is None


def test_nyu_raw_pgm_real_frame(tmp_path, realdata):
    src = realdata / "open3d_rgbd/other_formats/NYU_depth.pgm"
    scene = tmp_path / "nyu" / "bedroom_0001"
    scene.mkdir(parents=True)
    shutil.copy(src, scene / "d-1294886363.011060-3164794231.pgm")
    data = src.read_bytes()
    assert data.startswith(b"P5 640 480 65535")
    raw = np.frombuffer(data[-640 * 480 * 2:], "<u2").reshape(480, 640).astype(np.int64)  # samples are LE
    assert raw.min() == 839 and raw.max() == 2047
    m64 = 351.3 / (1092.5 - raw.astype(np.float64))
    expected = m64.astype(np.float32)
    expected[(raw == 2047) | (m64 <= 0) | (expected > np.float32(10))] = 0
    _, got = run("nyu", tmp_path / "nyu", tmp_path, f32=True)
    s = got["bedroom_0001/d-1294886363.011060-3164794231.pgm"]
    assert np.array_equal(s["depth"], expected)
    assert np.array_equal(s["depth"] == 0, (raw == 2047) | (m64 > 10) | (m64 <= 0))
    assert s["depth"][raw == 839][0] == np.float32(351.3 / (1092.5 - 839))
    assert intr(s) == pytest.approx((582.62448, 582.69103, 313.04476, 238.44390), abs=1e-5)
    # the same samples stored big-endian (a standard PGM) are refused, and read with --pgm-byteorder big
    swapped = tmp_path / "nyu_be" / "s" / "d-1.0-1.pgm"
    swapped.parent.mkdir(parents=True)
    swapped.write_bytes(data[:-640 * 480 * 2] + raw.astype(">u2").tobytes())
    summary, _ = run("nyu", tmp_path / "nyu_be", tmp_path)
    assert skips(summary) == {"not_kinect_disparity": 1}
    _, be = run("nyu", tmp_path / "nyu_be", tmp_path, {"pgm_byteorder": "big"}, f32=True)
    assert np.array_equal(be["s/d-1.0-1.pgm"]["depth"], expected)


# ---------------------------------------------------------------------------------------------------------
# miniature trees

def test_nyu_labeled_mat_transposed_with_official_splits(tmp_path):
    root = tmp_path / "nyu"
    root.mkdir()
    rng = np.random.default_rng(0)
    imgs = rng.uniform(0.5, 9.5, (3, 6, 8)).astype(np.float32)  # (N, H, W) as seen in MATLAB
    raws = imgs.copy()
    raws[:, 0, :] = 0
    with h5py.File(root / "nyu_depth_v2_labeled.mat", "w") as f:
        f["depths"] = np.transpose(imgs, (0, 2, 1))  # MATLAB column-major: h5py sees (N, W, H)
        f["rawDepths"] = np.transpose(raws, (0, 2, 1))
    scipy.io.savemat(root / "splits.mat", {"trainNdxs": np.array([[1], [3]]), "testNdxs": np.array([[2]])})
    _, got = run("nyu", root, tmp_path, f32=True)
    assert sorted(got) == [f"nyu_depth_v2_labeled.mat#{i}" for i in range(3)]
    for i in range(3):
        s = got[f"nyu_depth_v2_labeled.mat#{i}"]
        assert s["depth"].shape == (6, 8) and np.array_equal(s["depth"], imgs[i])
        assert intr(s) == pytest.approx((518.858, 519.470, 325.582, 253.736), abs=1e-3)
    assert [got[f"nyu_depth_v2_labeled.mat#{i}"]["meta"]["split"] for i in range(3)] == ["train", "test", "train"]
    _, raw = run("nyu", root, tmp_path, {"labeled_depth": "rawDepths"}, f32=True)
    assert np.array_equal(raw["nyu_depth_v2_labeled.mat#1"]["depth"], raws[1])
    assert (raw["nyu_depth_v2_labeled.mat#1"]["depth"][0] == 0).all()


def test_sun3d_rotated_millimetres_and_intrinsics(tmp_path):
    seq = tmp_path / "sun3d" / "brown_bm_1" / "brown_bm_1"
    mm = np.array([[0, 500, 1234], [4000, 8191, 65535 >> 3]], np.uint32)
    stored = ((mm << 3) | (mm >> 13)) & 0xFFFF
    png16(seq / "depth" / "0000001-000000000000.png", stored)
    write(seq / "intrinsics.txt", "570.342205 0 310.000000\n0 570.342205 225.000000\n0 0 1\n")
    _, got = run("sun3d", tmp_path / "sun3d", tmp_path)
    s = got["brown_bm_1/brown_bm_1/depth/0000001-000000000000.png"]
    assert np.array_equal(s["depth"], metres(mm, 1000)) and s["meta"]["storage"]["dtype"] == "<u2"
    assert intr(s) == (570.342205, 570.342205, 310.0, 225.0) and s["meta"]["sensor"] == "asus-xtion"


def test_kitti_groundtruth_velodyne_and_p_rect(tmp_path):
    root = tmp_path / "kitti"
    drive = root / "train" / "2011_09_26_drive_0001_sync" / "proj_depth"
    codes = np.array([[0, 256 * 10], [5000, 65535]], np.uint16)
    png16(drive / "groundtruth" / "image_02" / "0000000005.png", codes)
    png16(drive / "groundtruth" / "image_03" / "0000000005.png", codes)
    png16(drive / "velodyne_raw" / "image_02" / "0000000005.png", codes)
    write(root / "2011_09_26" / "calib_cam_to_cam.txt",
          "calib_time: 09-Jan-2012 13:57:47\ncorner_dist: 9.950000e-02\nS_rect_02: 2.000000e+00 2.000000e+00\n"
          "P_rect_02: 7.215377e+02 0.000000e+00 6.095593e+02 4.485728e+01 0.000000e+00 7.215377e+02 1.728540e+02 "
          "2.163791e-01 0.000000e+00 0.000000e+00 1.000000e+00 2.745884e-03\n"
          "P_rect_03: 7.215377e+02 0.000000e+00 6.095593e+02 -3.395242e+02 0.000000e+00 7.215377e+02 1.728540e+02 "
          "2.199936e+00 0.000000e+00 0.000000e+00 1.000000e+00 2.729905e-03\n")
    _, got = run("kitti", root, tmp_path)
    gt = "train/2011_09_26_drive_0001_sync/proj_depth/groundtruth/image_02/0000000005.png"
    assert sorted(got) == [gt, gt.replace("image_02", "image_03")]
    s = got[gt]
    assert np.array_equal(s["depth"], metres(codes, 256)) and s["depth"][0, 1] == 10.0
    assert intr(s) == (721.5377, 721.5377, 609.5593, 172.854) and s["meta"]["split"] == "train"
    assert s["meta"]["sensor"] == "velodyne-hdl64e-accumulated" and s["meta"]["extra"] == {"camera": "image_02"}
    _, both = run("kitti", root, tmp_path, {"maps": "both"})
    assert len(both) == 3 and both[gt.replace("groundtruth", "velodyne_raw")]["meta"]["sensor"] == "velodyne-hdl64e"
    # without the raw calibration there are no intrinsics
    _, nocal = run("kitti", root / "train", tmp_path)
    assert all(v["meta"]["intrinsics"] is None for v in nocal.values())
    # a single sweep covers a few per cent of the image: KITTI's curation default keeps it, the generic one not
    sparse = np.zeros((10, 20), np.uint16)
    sparse[5, :6] = 256 * 7  # 3 % valid
    png16(tmp_path / "sp" / "val" / "2011_09_26_drive_0002_sync" / "proj_depth" / "velodyne_raw" / "image_02" /
          "0000000005.png", sparse)
    summary, kept = run("kitti", tmp_path / "sp", tmp_path, {"maps": "velodyne_raw"}, curation={})
    assert len(kept) == 1 and next(iter(kept.values()))["meta"]["split"] == "val"
    summary, _ = run("kitti", tmp_path / "sp", tmp_path, {"maps": "velodyne_raw"},
                     curation={"min_valid_fraction": 0.05})
    assert summary.num_samples == 0 and summary.curation["dropped"] == {"low_valid_fraction": 1}


def test_vkitti2_centimetres_sky_and_intrinsic_txt(tmp_path):
    depth_root, text_root = tmp_path / "vk_depth", tmp_path / "vk_text"
    codes = np.array([[100, 65535], [12345, 0]], np.uint16)
    png16(depth_root / "Scene01" / "clone" / "frames" / "depth" / "Camera_0" / "depth_00000.png", codes)
    png16(depth_root / "Scene01" / "clone" / "frames" / "depth" / "Camera_1" / "depth_00000.png", codes)
    png16(depth_root / "Scene01" / "fog" / "frames" / "depth" / "Camera_0" / "depth_00000.png", codes)
    write(text_root / "Scene01" / "clone" / "intrinsic.txt",
          "frame cameraID K[0,0] K[1,1] K[0,2] K[1,2]\n0 0 725.0087 725.0087 620.5 187\n0 1 725.0087 725.0087 620.5 "
          "187.5\n")
    _, got = run("vkitti2", depth_root, tmp_path, {"textgt": str(text_root), "variants": ["clone"]})
    assert len(got) == 2
    s = got["Scene01/clone/frames/depth/Camera_0/depth_00000.png"]
    assert np.array_equal(s["depth"], np.array([[1.0, 0.0], [123.45, 0.0]], np.float32))  # 65535 = sky → invalid
    assert intr(s) == (725.0087, 725.0087, 620.5, 187.0)
    assert intr(got["Scene01/clone/frames/depth/Camera_1/depth_00000.png"])[3] == 187.5
    _, allv = run("vkitti2", depth_root, tmp_path)
    assert len(allv) == 3 and allv["Scene01/fog/frames/depth/Camera_0/depth_00000.png"]["meta"]["intrinsics"] is None


def test_taskonomy_zbuffer_and_euclidean_to_planar(tmp_path):
    root = tmp_path / "tk"
    fov = 1.0
    h = w = 16
    f = (w / 2) / math.tan(fov / 2)
    z = np.array([[0, 1024], [65535, 512 * 100]], np.uint16)
    png16(root / "allensville" / "depth_zbuffer" / "point_3_view_1_domain_depth_zbuffer.png", z)
    write(root / "allensville" / "point_info" / "point_3_view_1_domain_point_info.json",
          json.dumps({"field_of_view_rads": fov, "resolution": 512, "point_uuid": "x"}))
    # a fronto-parallel wall at z = 3 m, stored as ray distance (rounded to 1/512 m), plus one invalid pixel
    yy, xx = np.mgrid[0:h, 0:w].astype(np.float64)
    ray = 3.0 * np.sqrt((xx - (w - 1) / 2) ** 2 + (yy - (h - 1) / 2) ** 2 + f * f) / f
    codes = np.round(ray * 512).astype(np.uint16)
    codes[0, 0] = 65535
    png16(root / "allensville" / "depth_euclidean" / "point_3_view_1_domain_depth_euclidean.png", codes)
    png16(root / "allensville" / "depth_euclidean" / "point_9_view_0_domain_depth_euclidean.png", codes)  # no JSON
    summary, got = run("taskonomy", root, tmp_path, {"domain": "both"}, f32=True)
    zb = got["allensville/depth_zbuffer/point_3_view_1_domain_depth_zbuffer.png"]
    assert np.array_equal(zb["depth"], np.array([[0, 2.0], [0, 100.0]], np.float32))
    f2 = 1.0 / math.tan(fov / 2)  # this map is 2×2: fx = (W/2)/tan(fov/2), cx = (W−1)/2
    assert intr(zb) == pytest.approx((f2, f2, 0.5, 0.5)) and zb["meta"]["depth_type"] == "planar"
    eu = got["allensville/depth_euclidean/point_3_view_1_domain_depth_euclidean.png"]
    assert intr(eu) == pytest.approx((f, f, 7.5, 7.5))
    expected = codes / 512.0 * f / np.sqrt((xx - 7.5) ** 2 + (yy - 7.5) ** 2 + f * f)
    expected[0, 0] = 0
    np.testing.assert_allclose(eu["depth"], expected.astype(np.float32), rtol=1e-6)
    valid = eu["depth"] > 0
    assert not valid[0, 0] and np.abs(eu["depth"][valid] - 3.0).max() < 1.0 / 512  # planar, not ray
    assert eu["meta"]["depth_type"] == "planar"
    assert skips(summary) == {"missing_fov": 1}
    # the Omnidata nesting, zbuffer without its JSON: converted, no intrinsics
    png16(tmp_path / "omni" / "depth_zbuffer" / "taskonomy" / "b" / "point_0_view_0_domain_depth_zbuffer.png", z)
    _, om = run("taskonomy", tmp_path / "omni", tmp_path)
    assert om["depth_zbuffer/taskonomy/b/point_0_view_0_domain_depth_zbuffer.png"]["meta"]["intrinsics"] is None


def test_arkitscenes_lowres_confidence_highres_and_pincams(tmp_path):
    vid = tmp_path / "ark" / "raw" / "Validation" / "41069021"
    codes = np.array([[0, 1000, 2000], [3000, 4000, 5000]], np.uint16)
    conf = np.array([[0, 0, 1], [2, 1, 2]], np.uint8)
    png16(vid / "lowres_depth" / "41069021_305.244.png", codes)
    png8(vid / "confidence" / "41069021_305.244.png", conf)
    write(vid / "lowres_wide_intrinsics" / "41069021_305.245.pincam", "3 2 211.0 212.0 1.0 0.5\n")  # 1 ms off
    png16(vid / "highres_depth" / "41069021_305.244.png", codes)
    write(vid / "wide_intrinsics" / "41069021_305.244.pincam", "6 4 1400.0 1400.0 2.5 1.5\n")  # twice the size
    _, got = run("arkitscenes", tmp_path / "ark", tmp_path)
    lo = got["raw/Validation/41069021/lowres_depth/41069021_305.244.png"]
    assert np.array_equal(lo["depth"], metres(codes, 1000)) and lo["meta"]["split"] == "val"
    assert intr(lo) == (211.0, 212.0, 1.0, 0.5) and lo["meta"]["sensor"] == "ipad-lidar-arkit"
    hi = got["raw/Validation/41069021/highres_depth/41069021_305.244.png"]
    assert intr(hi) == (700.0, 700.0, 1.0, 0.5) and hi["meta"]["sensor"] == "faro-laser-scan"
    _, strict = run("arkitscenes", tmp_path / "ark", tmp_path, {"min_confidence": 2, "resolution": "lowres"})
    s = strict["raw/Validation/41069021/lowres_depth/41069021_305.244.png"]
    assert list(strict) == ["raw/Validation/41069021/lowres_depth/41069021_305.244.png"]
    assert np.array_equal(s["depth"], np.where(conf >= 2, metres(codes, 1000), np.float32(0)))
    _, tight = run("arkitscenes", tmp_path / "ark", tmp_path, {"intrinsics_tolerance": 0.0, "resolution": "lowres"})
    assert next(iter(tight.values()))["meta"]["intrinsics"] is None


def write_sens(path: Path, frames: list[np.ndarray], *, depth_shift: float = 1000.0,
               k_depth=(577.87, 577.87, 319.5, 239.5)) -> list[int]:
    """A ScanNet .sens v4 stream (little-endian, zlib_ushort depth, jpeg colour); returns each frame's end offset."""
    dh, dw = frames[0].shape
    name = b"StructureSensor"
    kc = np.array([[1170.19, 0, 647.75, 0], [0, 1170.19, 483.75, 0], [0, 0, 1, 0], [0, 0, 0, 1]], np.float32)
    fx, fy, cx, cy = k_depth
    kd = np.array([[fx, 0, cx, 0], [0, fy, cy, 0], [0, 0, 1, 0], [0, 0, 0, 1]], np.float32)
    ends = []
    with open(path, "wb") as f:
        f.write(struct.pack("<IQ", 4, len(name)) + name)
        for m in (kc, np.eye(4), kd, np.eye(4)):
            f.write(struct.pack("<16f", *np.asarray(m, np.float32).reshape(-1)))
        f.write(struct.pack("<2i", 2, 1))  # colour jpeg, depth zlib_ushort
        f.write(struct.pack("<4If", 1296, 968, dw, dh, depth_shift))
        f.write(struct.pack("<Q", len(frames)))
        for i, d in enumerate(frames):
            color = cv2.imencode(".jpg", np.full((968 // 8, 1296 // 8, 3), 40 * i, np.uint8))[1].tobytes()
            depth = zlib.compress(np.asarray(d, "<u2").tobytes())
            pose = np.eye(4, dtype=np.float32)
            pose[0, 3] = 0.1 * i
            f.write(struct.pack("<16f", *pose.reshape(-1)))
            f.write(struct.pack("<4Q", 33333 * i, 33333 * i + 7, len(color), len(depth)))
            f.write(color + depth)
            ends.append(f.tell())
    return ends


def test_scannet_sens_stream_from_real_frames(tmp_path, realdata):
    frames = [cv2.imread(str(realdata / f"open3d_rgbd/depth/0000{i}.png"), cv2.IMREAD_UNCHANGED) for i in range(3)]
    scan = tmp_path / "scannet" / "scans" / "scene0000_00"
    scan.mkdir(parents=True)
    write_sens(scan / "scene0000_00.sens", frames)
    test_scan = tmp_path / "scannet" / "scans_test" / "scene0707_00"
    test_scan.mkdir(parents=True)
    ends = write_sens(test_scan / "scene0707_00.sens", frames, depth_shift=4000.0)
    summary, got = run("scannet", tmp_path / "scannet", tmp_path)
    assert summary.num_samples == 6 and not summary.skipped
    assert summary.units_total == 2  # one .sens per work unit
    for i in range(3):
        s = got[f"scans/scene0000_00/scene0000_00.sens#{i}"]
        assert np.array_equal(s["depth"], metres(frames[i], 1000)) and s["meta"]["storage"]["divisor"] == 1000.0
        assert intr(s) == pytest.approx((577.87, 577.87, 319.5, 239.5)) and s["meta"]["split"] == "train"
        assert s["meta"]["extra"]["timestamp_depth"] == 33333 * i + 7 and s["meta"]["sensor"] == "StructureSensor"
        t = got[f"scans_test/scene0707_00/scene0707_00.sens#{i}"]
        assert np.array_equal(t["depth"], metres(frames[i], 4000)) and t["meta"]["split"] == "test"
    # a stream cut inside its last frame keeps the frames before the damage and says why
    cut = tmp_path / "cut" / "scene0001_00.sens"
    cut.parent.mkdir()
    cut.write_bytes((test_scan / "scene0707_00.sens").read_bytes()[: ends[2] - 100])
    summary, got = run("scannet", tmp_path / "cut", tmp_path)
    assert sorted(got) == ["scene0001_00.sens#0", "scene0001_00.sens#1"] and skips(summary) == {"bad_sens_frame": 1}
    assert "truncated in frame 2" in summary.skipped["bad_sens_frame"]["examples"][0]
    bad = tmp_path / "bad" / "x.sens"
    bad.parent.mkdir()
    bad.write_bytes(struct.pack("<I", 3) + b"\0" * 64)
    summary, _ = run("scannet", tmp_path / "bad", tmp_path)
    assert skips(summary) == {"bad_sens_header": 1} and "version 3" in summary.skipped["bad_sens_header"]["examples"][0]


def test_scannet_exported_pngs_in_frame_order(tmp_path):
    scene = tmp_path / "export" / "scene0000_00"
    for n in (0, 1, 2, 10):
        png16(scene / "depth" / f"{n}.png", np.full((3, 4), 1000 + n))
    write(scene / "intrinsic" / "intrinsic_depth.txt",
          "577.870605 0.000000 319.500000 0.000000\n0.000000 577.870605 239.500000 0.000000\n"
          "0.000000 0.000000 1.000000 0.000000\n0.000000 0.000000 0.000000 1.000000\n")
    summary, got = run("scannet", tmp_path / "export", tmp_path)
    assert list(iter_plan_items(summary.out)) == [f"scene0000_00/depth/{n}.png" for n in (0, 1, 2, 10)]
    s = got["scene0000_00/depth/10.png"]
    assert np.all(s["depth"] == np.float32(1.010)) and intr(s) == (577.870605, 577.870605, 319.5, 239.5)
    with pytest.raises(ConversionError, match="no .sens"):
        run("scannet", tmp_path / "export", tmp_path, {"input_format": "sens"})


def test_diml_indoor_and_outdoor_confidence(tmp_path):
    root = tmp_path / "diml"
    codes = np.array([[1000, 2000], [3000, 0]], np.uint16)
    png16(root / "indoor" / "16. Billiard Hall" / "170721" / "1" / "up_png" / "in_0001_ud.png", codes)
    batch = root / "outdoor" / "170721_C0" / "1"
    png16(batch / "depth" / "out_0001_depth.png", codes)
    png8(batch / "conf" / "out_0001_conf.png", np.array([[255, 229], [230, 255]]))  # 229/255 < 0.9 <= 230/255
    png16(batch / "depth" / "out_0002_depth.png", codes)  # no confidence map
    summary, got = run("diml", root, tmp_path)
    ind = got["indoor/16. Billiard Hall/170721/1/up_png/in_0001_ud.png"]
    assert np.array_equal(ind["depth"], metres(codes, 1000)) and ind["meta"]["sensor"] == "kinect-v2"
    out = got["outdoor/170721_C0/1/depth/out_0001_depth.png"]
    assert np.array_equal(out["depth"], np.array([[1.0, 0.0], [3.0, 0.0]], np.float32))
    assert out["meta"]["sensor"] == "zed-stereo" and out["meta"]["extra"] == {"scene_type": "outdoor"}
    assert skips(summary) == {"missing_confidence": 1}
    _, loose = run("diml", root, tmp_path, {"conf_threshold": 0.0, "scenes": "outdoor"})
    assert len(loose) == 2 and np.array_equal(loose["outdoor/170721_C0/1/depth/out_0001_depth.png"]["depth"],
                                              metres(codes, 1000))


def test_drivingstereo_depth_maps_and_disparity_with_calibrated_bf(tmp_path):
    root = tmp_path / "ds"
    seq = "2018-07-09-16-11-56"
    depth = np.array([[0, 256 * 20], [256 * 35, 1234]], np.uint16)
    disp = np.array([[0, 256 * 5], [128, 256 * 40]], np.uint16)
    png16(root / "train-depth-map" / seq / f"{seq}_{seq}-502.png", depth)
    png16(root / "train-disparity-map" / seq / f"{seq}_{seq}-502.png", disp)
    png16(root / "foggy" / "depth-map-full-size" / f"{seq}_{seq}-600.png", depth)
    t = np.array([-5.446076e-01, 1.2e-03, -3.0e-03])
    write(root / "calib" / "full-image-calib" / f"{seq}.txt",  # made for maps twice this size
          "calib_time: 2018-07-09\nS_rect_101: 4.000000e+00 4.000000e+00\n"
          "P_rect_101: 2.063200e+01 0 1.5 0 0 2.063200e+01 1.5 0 0 0 1 0\n"
          f"T_103: {t[0]:e} {t[1]:e} {t[2]:e}\n"
          "P_rect_103: 2.063200e+01 0 1.5 -2.247e+01 0 2.063200e+01 1.5 0 0 0 1 0\n")
    summary, got = run("drivingstereo", root, tmp_path, {"maps": "both"}, f32=True)
    d = got[f"train-depth-map/{seq}/{seq}_{seq}-502.png"]
    assert np.array_equal(d["depth"], metres(depth, 256)) and d["meta"]["split"] == "train"
    fx = (2.0632e01 * 0.5)  # rescaled from the 4x4 calibration to the 2x2 maps
    assert intr(d) == pytest.approx((fx, fx, 0.5, 0.5))
    bf = fx * float(np.linalg.norm(t))
    p = got[f"train-disparity-map/{seq}/{seq}_{seq}-502.png"]
    expected = np.array([[0, bf / 5], [bf / 0.5, bf / 40]], np.float64).astype(np.float32)
    np.testing.assert_allclose(p["depth"], expected, rtol=1e-6)
    assert p["depth"][0, 0] == 0 and p["meta"]["extra"]["bf"] == pytest.approx(bf)
    fog = got[f"foggy/depth-map-full-size/{seq}_{seq}-600.png"]
    assert fog["meta"]["extra"]["weather"] == "foggy" and fog["meta"]["split"] == "test"
    _, given = run("drivingstereo", root, tmp_path, {"maps": "disparity", "bf": 100.0, "disparity_divisor": 128.0},
                   f32=True)
    g = given[f"train-disparity-map/{seq}/{seq}_{seq}-502.png"]["depth"]
    np.testing.assert_allclose(g, np.array([[0, 10.0], [100.0, 1.25]], np.float32), rtol=1e-6)
    shutil.rmtree(root / "calib")
    summary, _ = run("drivingstereo", root, tmp_path, {"maps": "disparity"})
    assert skips(summary) == {"missing_calibration": 1}
    assert "--bf" in summary.skipped["missing_calibration"]["examples"][0]


def test_droid_exported_frames_and_svo_refusal(tmp_path):
    cam = tmp_path / "droid" / "AUTOLab" / "success" / "2023-07-07" / "ep1" / "depth" / "22008760"
    png16(cam / "000000.png", np.array([[0, 750], [1500, 20000]]))
    np.save(cam / "000001.npy", np.array([[np.nan, 750.0], [np.inf, 1234.5]], np.float32))
    write(cam / "intrinsics.json", json.dumps({"fx": 522.1, "fy": 522.1, "cx": 640.2, "cy": 360.7}))
    _, got = run("droid", tmp_path / "droid", tmp_path, f32=True)
    base = "AUTOLab/success/2023-07-07/ep1/depth/22008760/"
    assert np.array_equal(got[base + "000000.png"]["depth"], metres(np.array([[0, 750], [1500, 20000]]), 1000))
    assert np.array_equal(got[base + "000001.npy"]["depth"],
                          np.array([[0, 0.75], [0, np.float32(1234.5 * 0.001)]], np.float32))
    assert intr(got[base + "000000.png"]) == (522.1, 522.1, 640.2, 360.7)
    svo = tmp_path / "raw" / "ep1" / "recordings" / "SVO" / "22008760.svo"
    svo.parent.mkdir(parents=True)
    svo.write_bytes(b"\0" * 16)
    with pytest.raises(ConversionError, match="ZED SDK"):
        run("droid", tmp_path / "raw", tmp_path)
    with pytest.raises(ConversionError, match=r"\.svo recording.*ZED SDK"):
        run("droid", svo, tmp_path)


def test_grandtour_depth_tags_with_zarr_and_metadata_intrinsics(tmp_path):
    mission = tmp_path / "gt" / "2024-11-04-10-57-34"
    codes = np.array([[0, 1500], [2500, 9000]], np.uint16)
    png16(mission / "images" / "zed2i_depth_image" / "000000.png", codes)
    png16(mission / "images" / "depth_camera_front_upper" / "000000.png", codes)
    png8(mission / "images" / "zed2i_confidence_depth" / "000000.png", np.zeros((2, 2)))  # not depth
    png8(mission / "images" / "hdr_front" / "000000.png", np.zeros((2, 2)))
    write(mission / "data" / "zed2i_depth_image" / ".zattrs",
          json.dumps({"frame_id": "zed2i_right", "camera_info": {"width": 4, "height": 4, "distortion_model": "radtan",
                                                                  "K": [1000, 0, 1.5, 0, 1001, 1.5, 0, 0, 1]}}))
    write(mission / "metadata" / "depth_camera_front_caminfo.yaml",
          "camera_info:\n  width: 2\n  height: 2\n  K: [420.5, 0, 0.5, 0, 421.5, 0.5, 0, 0, 1]\n")
    summary, got = run("grandtour", tmp_path / "gt", tmp_path)
    assert sorted(got) == [f"2024-11-04-10-57-34/images/{t}/000000.png"
                           for t in ("depth_camera_front_upper", "zed2i_depth_image")]
    z = got["2024-11-04-10-57-34/images/zed2i_depth_image/000000.png"]
    assert np.array_equal(z["depth"], metres(codes, 1000)) and z["meta"]["sensor"] == "zed2i_depth_image"
    assert intr(z) == (500.0, 500.5, 0.5, 0.5)  # K for a 4x4 image, rescaled to the 2x2 frame
    rs = got["2024-11-04-10-57-34/images/depth_camera_front_upper/000000.png"]
    assert intr(rs) == (420.5, 421.5, 0.5, 0.5)
    _, only = run("grandtour", tmp_path / "gt", tmp_path, {"tags": ["zed2i_depth_image"]})
    assert list(only) == ["2024-11-04-10-57-34/images/zed2i_depth_image/000000.png"]


def test_cli_converts_a_real_source_and_lists_all(tmp_path, realdata):
    from typer.testing import CliRunner

    from defm_data.cli import app

    scene = tmp_path / "sun" / "SUNRGBD" / "xtion" / "sun3ddata" / "s1"
    (scene / "depth").mkdir(parents=True)
    shutil.copy(realdata / "open3d_rgbd/other_formats/SUN_depth.png", scene / "depth" / "0001.png")
    runner = CliRunner()
    res = runner.invoke(app, ["convert", "sunrgbd", str(tmp_path / "sun"), "--out", str(tmp_path / "o"),
                              "--max-depth", "10", "--no-progress"])
    assert res.exit_code == 0, res.output
    (s,) = list(iter_samples(tmp_path / "o"))
    assert s["meta"]["depth_max"] == pytest.approx(9.870, abs=1e-6) and s["meta"]["sensor"] == "asus-xtion"
    listing = runner.invoke(app, ["convert", "--list"])
    assert listing.exit_code == 0 and all(f"\n{n} " in "\n" + listing.output for n in REAL_SOURCES)
    for name in ("scannet", "droid", "redwood"):
        assert runner.invoke(app, ["convert", name, "--help"]).exit_code == 0
