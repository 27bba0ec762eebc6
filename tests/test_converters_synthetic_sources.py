"""Synthetic-source converters (TartanAir v1/v2, TartanGround, Hypersim, Replica, MetaGraspNet, SHIFT, Habitat)
and the ray-geometry helpers they rely on.

Every converter runs through the engine on a miniature tree in the publisher's layout (names, dtypes, encodings,
side files); values are checked against an independent computation of the documented formula.
"""
from __future__ import annotations

import csv
import json
import math
import shutil
import zipfile
from pathlib import Path

import cv2
import h5py
import numpy as np
import pytest

import defm_data
from defm_data.convert.sources import raygeom
from defm_data.convert.engine import ConvertSpec, convert
from defm_data.format.manifest import load_manifest

REALDATA = Path(__file__).resolve().parents[1].parent / "shared" / "realdata"
HYPERSIM_REAL = REALDATA / "hypersim"

cv2.setNumThreads(1)


def run(source: str, root: Path, out: Path, options: dict | None = None, *, f32: bool = True,
        curation: dict | None = None) -> tuple[dict[str, dict], dict]:
    """Convert and return ({origin path: decoded sample}, manifest)."""
    convert(ConvertSpec(source=source, root=str(root), out=str(out), options=options or {},
                        curation=curation or {}, float_storage="f32" if f32 else "f16", zstd_level=1),
            progress=False)
    samples = {s["meta"]["origin"]["path"]: s for s in defm_data.iter_samples(out)}
    return samples, load_manifest(out)


def smooth_depth(h: int, w: int, lo: float, hi: float, seed: int) -> np.ndarray:
    """A varied, smooth depth map in [lo, hi] metres (distinct per seed, so no curation filter drops it)."""
    rng = np.random.default_rng(seed)
    y, x = np.mgrid[0:h, 0:w]
    a, b, c = rng.uniform(0.5, 2.0, 3)
    t = 0.5 + 0.25 * np.sin(a * x / w * 6 + c) + 0.25 * np.cos(b * y / h * 5)
    return (lo + (hi - lo) * t).astype(np.float32)


def skipped(man: dict) -> dict[str, int]:
    return {k: v["count"] for k, v in man["skipped"].items()}


# ---------------------------------------------------------------------------------------------------------
# raygeom

def test_raygeom_pinhole_formula_roundtrip_and_uv_matrix_agree():
    h, w, fx, fy, cx, cy = 5, 7, 4.0, 5.0, 3.0, 2.0
    dist = np.full((h, w), 10.0)
    z = raygeom.ray_to_planar(dist, fx, fy, cx, cy)
    for y, x in [(0, 0), (2, 3), (4, 6), (1, 5)]:
        expect = 10.0 / math.sqrt(((x - cx) / fx) ** 2 + ((y - cy) / fy) ** 2 + 1.0)
        assert z[y, x] == pytest.approx(expect, rel=1e-7)
    assert z[2, 3] == pytest.approx(10.0)  # the principal point looks straight ahead
    back = raygeom.planar_to_ray(z, fx, fy, cx, cy)
    np.testing.assert_allclose(back, dist, rtol=1e-6)
    # NaN (no geometry) stays NaN for the caller to mask
    d2 = dist.copy()
    d2[0, 0] = np.nan
    assert np.isnan(raygeom.ray_to_planar(d2, fx, fy, cx, cy)[0, 0])
    # a plain-pinhole M_cam_from_uv (with lens shift): its derived intrinsics give the same planar depth
    m = np.array([[0.6, 0.0, 0.05], [0.0, 0.45, -0.03], [0.0, 0.0, -1.0]])
    k = raygeom.pinhole_from_cam_from_uv(m, h, w)
    assert k is not None and raygeom.is_plain_pinhole(m)
    np.testing.assert_allclose(raygeom.planar_from_rays(dist, raygeom.rays_from_cam_from_uv(m, h, w)),
                               raygeom.ray_to_planar(dist, k.fx, k.fy, k.cx, k.cy), rtol=1e-6)
    # the standard Hypersim camera: f = 886.81 px at 1024 px, principal point at the centre
    std = np.array([[math.tan(math.pi / 6), 0, 0], [0, math.tan(math.pi / 6) * 0.75, 0], [0, 0, -1.0]])
    k = raygeom.pinhole_from_cam_from_uv(std, 768, 1024)
    assert (k.fx, k.fy, k.cx, k.cy) == pytest.approx((886.81, 886.81, 511.5, 383.5), abs=5e-3)
    tilted = m.copy()
    tilted[2, 1] = 0.004
    assert raygeom.pinhole_from_cam_from_uv(tilted, h, w) is None


# ---------------------------------------------------------------------------------------------------------
# TartanAir v1

def test_tartanair_v1_npy_metres_sky_and_dtypes(tmp_path):
    root = tmp_path / "tartanair"
    files = {
        "abandonedfactory/Easy/P000/depth_left/000000_left_depth.npy": (np.float32, 1),
        "abandonedfactory/Easy/P000/depth_right/000000_right_depth.npy": (np.float32, 2),
        "abandonedfactory/Hard/P001/depth_left/000000_left_depth.npy": (np.float16, 3),  # "16-bit" (U)
    }
    arrays = {}
    for rel, (dt, seed) in files.items():
        d = smooth_depth(480, 640, 1.0, 40.0, seed).astype(dt)
        d[:20, :] = 10000.0 if dt == np.float32 else 65504.0  # sky band: a huge value
        (root / rel).parent.mkdir(parents=True, exist_ok=True)
        np.save(root / rel, d)
        arrays[rel] = d
    bad = "abandonedfactory/Hard/P001/depth_right/000000_right_depth.npy"
    (root / bad).parent.mkdir(parents=True)
    np.save(root / bad, np.ones((480, 640), np.int32))
    (root / "abandonedfactory/Easy/P000/pose_left.txt").write_text("0 0 0 0 0 0 1\n")  # side file, ignored
    got, man = run("tartanair", root, tmp_path / "out")
    assert sorted(got) == sorted(files)
    for rel, d in arrays.items():
        s = got[rel]
        expect = d.astype(np.float32)
        expect[:20, :] = 0.0  # sky → invalid
        np.testing.assert_array_equal(s["depth"], expect)
        assert s["meta"]["intrinsics"] == {"fx": 320.0, "fy": 320.0, "cx": 320.0, "cy": 240.0}
        assert s["meta"]["depth_type"] == "planar"
    assert got[list(files)[2]]["meta"]["extra"] == {"env": "abandonedfactory", "difficulty": "Hard",
                                                     "trajectory": "P001", "camera": "left"}
    assert skipped(man) == {"bad_dtype": 1}
    only_left, _ = run("tartanair", root, tmp_path / "out_left", {"cameras": ["left"]})
    assert sorted(only_left) == sorted(k for k in files if "depth_left" in k)


# ---------------------------------------------------------------------------------------------------------
# TartanAir v2 / TartanGround: float32 bytes in RGBA8 PNGs

def write_packed_float_png(path: Path, depth: np.ndarray) -> None:
    """As the publisher writes them: the float32 bytes as a 4-channel 8-bit image through cv2.imwrite."""
    path.parent.mkdir(parents=True, exist_ok=True)
    rgba = np.ascontiguousarray(depth.astype("<f4")).view(np.uint8).reshape(*depth.shape, 4)
    assert cv2.imwrite(str(path), rgba)


def test_packed_float_png_byte_order(tmp_path):
    # 1.5 = 0x3FC00000 little-endian bytes 00 00 C0 3F; cv2 keeps them in its (B, G, R, A) channel order
    from defm_data.converters.tartanair2 import decode_float_png

    img = np.zeros((2, 3, 4), np.uint8)
    img[..., 2], img[..., 3] = 0xC0, 0x3F
    ok, png = cv2.imencode(".png", img)
    assert ok
    p = tmp_path / "x.png"
    p.write_bytes(png.tobytes())
    np.testing.assert_array_equal(decode_float_png(p, "x.png"), np.full((2, 3), 1.5, np.float32))


def test_tartanair2_all_12_cameras(tmp_path):
    from defm_data.converters.tartanair2 import CAMERAS

    root = tmp_path / "tartanair2"
    expect = {}
    for i, cam in enumerate(CAMERAS):
        rel = f"AbandonedCable/Data_easy/P000/depth_{cam}/000000_{cam}_depth.png"
        d = smooth_depth(640, 640, 0.5, 60.0, 100 + i)
        d[0, :5] = 1e8  # sky
        write_packed_float_png(root / rel, d)
        expect[rel] = d
    write_packed_float_png(root / "AbandonedCable/Data_easy/P000/depth_lcam_fish/000000_lcam_fish_depth.png",
                           smooth_depth(640, 640, 1, 2, 0))  # not pinhole: never taken
    grey = root / "AbandonedCable/Data_hard/P001/depth_lcam_front/000000_lcam_front_depth.png"
    grey.parent.mkdir(parents=True)
    cv2.imwrite(str(grey), np.zeros((640, 640, 3), np.uint8))
    got, man = run("tartanair2", root, tmp_path / "out")
    assert sorted(got) == sorted(expect)
    for rel, d in expect.items():
        e = d.copy()
        e[0, :5] = 0.0
        np.testing.assert_array_equal(got[rel]["depth"], e)
        assert got[rel]["meta"]["intrinsics"] == {"fx": 320.0, "fy": 320.0, "cx": 320.0, "cy": 320.0}
    assert {s["meta"]["extra"]["camera"] for s in got.values()} == set(CAMERAS)
    assert skipped(man) == {"not_packed_float": 1}


def test_tartanground_variants_and_glob_option(tmp_path):
    root = tmp_path / "tartanground"
    rels = ["ConstructionSite/Data_omni/P0000/depth_lcam_front/000000_lcam_front_depth.png",
            "ConstructionSite/Data_anymal/P0002/depth_rcam_bottom/000003_rcam_bottom_depth.png",
            "ConstructionSite/Data_ground/depth_lcam_top/000000_lcam_top_depth.png"]
    expect = {}
    for i, rel in enumerate(rels):
        expect[rel] = smooth_depth(640, 640, 0.3, 30.0, 7 + i)
        write_packed_float_png(root / rel, expect[rel])
    got, man = run("tartanground", root, tmp_path / "out")
    assert sorted(got) == sorted(rels) and not man["skipped"]
    for rel in rels:
        np.testing.assert_array_equal(got[rel]["depth"], expect[rel])
    assert got[rels[1]]["meta"]["extra"] == {"env": "ConstructionSite", "variant": "anymal", "trajectory": "P0002",
                                             "camera": "rcam_bottom"}
    assert got[rels[2]]["meta"]["extra"]["variant"] == "ground"
    omni, _ = run("tartanground", root, tmp_path / "out2", {"glob": "*/Data_omni/*/depth_*/*_depth.png"})
    assert list(omni) == [rels[0]]


# ---------------------------------------------------------------------------------------------------------
# Hypersim

HYPERSIM_REL = "ai_037_002/images/scene_cam_00_geometry_hdf5/frame.0000.depth_meters.hdf5"


def hypersim_row(scene: str) -> dict[str, str]:
    with open(HYPERSIM_REAL / "metadata_camera_parameters.csv", newline="") as f:
        return next(r for r in csv.DictReader(f) if r["scene_name"] == scene)


def independent_planar(dist: float, m: list[list[float]], x: int, y: int, w: int, h: int) -> float:
    """Scalar re-derivation: uv at the pixel centre, ray = M·(u, v, 1), camera looks down −z."""
    u = -1.0 + (2 * x + 1) / w
    v = 1.0 - (2 * y + 1) / h
    r = [m[i][0] * u + m[i][1] * v + m[i][2] for i in range(3)]
    return dist * abs(r[2]) / math.sqrt(r[0] ** 2 + r[1] ** 2 + r[2] ** 2)


@pytest.mark.skipif(not (HYPERSIM_REAL / "frame.0000.depth_meters.hdf5").exists(), reason="real Hypersim file absent")
def test_hypersim_real_frame_tilt_shift_rays(tmp_path):
    root = tmp_path / "hypersim"
    (root / HYPERSIM_REL).parent.mkdir(parents=True)
    shutil.copy(HYPERSIM_REAL / "frame.0000.depth_meters.hdf5", root / HYPERSIM_REL)  # a link would leave the root
    with h5py.File(HYPERSIM_REAL / "frame.0000.depth_meters.hdf5", "r") as f:
        dist = f["dataset"][()]
    assert dist.dtype == np.float16 and dist.shape == (768, 1024)
    row = hypersim_row("ai_037_002")
    m = [[float(row[f"M_cam_from_uv_{i}{j}"]) for j in range(3)] for i in range(3)]
    csv_path = HYPERSIM_REAL / "metadata_camera_parameters.csv"
    got, man = run("hypersim", root, tmp_path / "out", {"camera_params": str(csv_path)}, f32=False)
    s = got[HYPERSIM_REL]
    pixels = [(0, 0), (0, 1023), (767, 0), (767, 1023), (384, 512), (100, 900), (600, 200)]
    for y, x in pixels:
        expect = independent_planar(float(dist[y, x]), m, x, y, 1024, 768)
        assert s["depth"][y, x] == pytest.approx(expect, rel=1e-3), (y, x)
    assert s["meta"]["intrinsics"] is None  # tilted image plane: no (fx, fy, cx, cy) describes it
    extra = s["meta"]["extra"]
    assert extra["camera_model"] == "tilt_shift" and extra["scene"] == "ai_037_002" and extra["camera"] == "cam_00"
    np.testing.assert_allclose(extra["M_cam_from_uv"], m)
    assert extra["intrinsics_approx"]["fx"] == pytest.approx(886.81, abs=0.05)
    assert s["meta"]["valid_fraction"] == 1.0  # this frame has no NaN
    assert man["num_samples"] == 1 and not man["skipped"]

    # without the CSV: a warning, and the single-focal formula (which is off by several per cent here)
    with pytest.warns(UserWarning, match="camera-params"):
        fb, _ = run("hypersim", root, tmp_path / "out_fb", f32=False)
    f = fb[HYPERSIM_REL]
    assert f["meta"]["intrinsics"]["fx"] == pytest.approx(886.81, abs=0.01)
    assert f["meta"]["extra"]["ray_model"] == "single_focal_fallback"
    for y, x in pixels:
        uu, vv = x + 0.5 - 512, y + 0.5 - 384
        expect = float(dist[y, x]) * 886.81 / math.sqrt(uu * uu + vv * vv + 886.81 ** 2)
        assert f["depth"][y, x] == pytest.approx(expect, rel=1e-3)
    corner_err = abs(f["depth"][767, 1023] / s["depth"][767, 1023] - 1)
    assert corner_err > 0.02  # why the CSV matters for tilt-shift scenes


@pytest.mark.skipif(not (HYPERSIM_REAL / "metadata_camera_parameters.csv").exists(), reason="real Hypersim CSV absent")
def test_hypersim_plain_pinhole_scene_nan_and_missing_scene(tmp_path):
    root = tmp_path / "hypersim"
    rel = "ai_001_001/images/scene_cam_01_geometry_hdf5/frame.0007.depth_meters.hdf5"
    (root / rel).parent.mkdir(parents=True)
    dist = smooth_depth(768, 1024, 1.0, 9.0, 5).astype(np.float16)
    dist[10:20, 30:40] = np.nan
    with h5py.File(root / rel, "w") as f:
        f.create_dataset("dataset", data=dist, compression="gzip")
    other = "ai_999_999/images/scene_cam_00_geometry_hdf5/frame.0000.depth_meters.hdf5"
    (root / other).parent.mkdir(parents=True)
    with h5py.File(root / other, "w") as f:
        f.create_dataset("dataset", data=dist)
    (root / "ai_001_001/images/scene_cam_01_final_hdf5").mkdir()  # colour images folder, ignored
    got, man = run("hypersim", root, tmp_path / "out",
                   {"camera_params": str(HYPERSIM_REAL / "metadata_camera_parameters.csv")})
    s = got[rel]
    assert s["meta"]["extra"]["camera_model"] == "pinhole"
    k = s["meta"]["intrinsics"]
    assert (k["fx"], k["fy"], k["cx"], k["cy"]) == pytest.approx((886.81, 886.81, 511.5, 383.5), abs=5e-3)
    for y, x in [(0, 0), (767, 1023), (300, 700)]:
        uu, vv = x + 0.5 - 512, y + 0.5 - 384
        expect = float(dist[y, x]) * 886.81 / math.sqrt(uu * uu + vv * vv + 886.81 ** 2)
        assert s["depth"][y, x] == pytest.approx(expect, rel=1e-4)
    assert np.all(s["depth"][10:20, 30:40] == 0) and np.all(s["depth"][20:, 40:] > 0)
    assert skipped(man) == {"no_camera_params": 1}


# ---------------------------------------------------------------------------------------------------------
# Replica (NICE-SLAM renders)

def test_replica_nice_slam_uint16_over_6553_5(tmp_path):
    root = tmp_path / "Replica"
    res = root / "office0" / "results"
    res.mkdir(parents=True)
    codes = {}
    for i in range(2):
        c = (smooth_depth(680, 1200, 0.4, 6.0, 20 + i) * 6553.5).astype(np.uint16)
        c[:3, :3] = 0
        cv2.imwrite(str(res / f"depth{i:06d}.png"), c)
        cv2.imwrite(str(res / f"frame{i:06d}.jpg"), np.zeros((680, 1200, 3), np.uint8))
        codes[f"office0/results/depth{i:06d}.png"] = c
    (root / "office0" / "traj.txt").write_text(" ".join(["1"] + ["0"] * 15) + "\n")
    got, man = run("replica", root, tmp_path / "out")
    assert sorted(got) == sorted(codes)
    for rel, c in codes.items():
        np.testing.assert_array_equal(got[rel]["depth"], c.astype(np.float32) / np.float32(6553.5))
        assert got[rel]["depth"][0, 0] == 0
        assert got[rel]["meta"]["intrinsics"] == {"fx": 600.0, "fy": 600.0, "cx": 599.5, "cy": 339.5}
        assert got[rel]["meta"]["storage"]["divisor"] == 6553.5
    # ROOT may be one scene folder
    one, _ = run("replica", root / "office0", tmp_path / "out1")
    assert sorted(one) == ["results/depth000000.png", "results/depth000001.png"]


# ---------------------------------------------------------------------------------------------------------
# MetaGraspNet

def test_metagraspnet_npz_centimetres_nan_and_camera_json(tmp_path):
    root = tmp_path / "MetaGraspNet"
    scene = root / "dataset_sim" / "scene1557"
    scene.mkdir(parents=True)
    cm = smooth_depth(720, 1280, 60.0, 140.0, 9)
    cm[100:110, 200:220] = np.nan
    np.savez_compressed(scene / "0.npz", depth=cm)
    (scene / "0_camera_params.json").write_text(json.dumps({"fx": 1108.5, "fy": 1110.25, "width": 1280}))
    cv2.imwrite(str(scene / "0_rgb.png"), np.zeros((720, 1280, 3), np.uint8))
    cv2.imwrite(str(scene / "0_depth.png"), np.zeros((720, 1280), np.uint8))  # a visualisation, never read
    np.savez_compressed(scene / "1.npz", depth=cm)  # no 1_camera_params.json
    np.savez_compressed(scene / "2.npz", rgb=cm)  # no "depth" key
    got, man = run("metagraspnet", root, tmp_path / "out")
    s = got["dataset_sim/scene1557/0.npz"]
    expect = (cm.astype(np.float64) / 100).astype(np.float32)
    expect[np.isnan(expect)] = 0
    np.testing.assert_array_equal(s["depth"], expect)
    assert s["depth"][105, 210] == 0 and s["depth"][0, 0] == pytest.approx(cm[0, 0] / 100)
    assert s["meta"]["intrinsics"] == {"fx": 1108.5, "fy": 1110.25, "cx": 640.0, "cy": 360.0}
    assert s["meta"]["extra"] == {"scene": "scene1557", "viewpoint": 0}
    assert skipped(man) == {"no_camera_params": 1, "no_depth_key": 1}


# ---------------------------------------------------------------------------------------------------------
# SHIFT: 24-bit RGB depth inside zip files

def test_shift_rgb24_in_zip_read_in_place(tmp_path):
    from PIL import Image

    root = tmp_path / "shift"
    (root / "train" / "front").mkdir(parents=True)
    (root / "val" / "left_45").mkdir(parents=True)
    rng = np.random.default_rng(3)
    truth = {}

    def png_bytes(codes: np.ndarray) -> bytes:
        # written with PIL in R, G, B order (independent of OpenCV's BGR): code = R + 256 G + 65536 B
        rgb = np.stack([codes & 255, (codes >> 8) & 255, (codes >> 16) & 255], axis=-1).astype(np.uint8)
        import io
        buf = io.BytesIO()
        Image.fromarray(rgb, "RGB").save(buf, format="PNG")
        return buf.getvalue()

    for zrel, view in [("train/front/depth.zip", "front"), ("val/left_45/depth.zip", "left_45")]:
        with zipfile.ZipFile(root / zrel, "w", compression=zipfile.ZIP_STORED) as zf:
            for seq in ("0123-abcd", "4567-ef01"):
                for frame in (0, 10):
                    codes = (smooth_depth(800, 1280, 1.0, 400.0, int(rng.integers(1 << 30))) / 1000 * (1 << 24))
                    codes = codes.astype(np.int64)
                    codes[:50, :] = (1 << 24) - 1  # sky: far plane
                    member = f"{seq}/{frame:08d}_depth_{view}.png"
                    zf.writestr(member, png_bytes(codes))
                    truth[f"{zrel}::{member}"] = codes
            zf.writestr(f"broken/00000000_depth_{view}.png", b"not a png")
    with zipfile.ZipFile(root / "train/front/depth_8bit.zip", "w") as zf:  # lossy copy, never used
        zf.writestr("0123-abcd/00000000_depth_front.png", png_bytes(np.zeros((8, 8), np.int64)))
    before = sorted(p for p in root.rglob("*"))
    got, man = run("shift", root, tmp_path / "out")
    assert sorted(p for p in root.rglob("*")) == before  # nothing extracted
    assert sorted(got) == sorted(truth)
    for item, codes in truth.items():
        s = got[item]
        expect = (codes.astype(np.float64) / (1 << 24) * 1000).astype(np.float32)
        expect[:50, :] = 0.0
        np.testing.assert_array_equal(s["depth"], expect)
        assert s["meta"]["intrinsics"] == {"fx": 640.0, "fy": 640.0, "cx": 640.0, "cy": 400.0}
    one = got["val/left_45/depth.zip::4567-ef01/00000010_depth_left_45.png"]["meta"]
    assert one["split"] == "val" and one["extra"] == {"view": "left_45", "sequence": "4567-ef01"}
    assert skipped(man) == {"unreadable": 2}
    front, _ = run("shift", root, tmp_path / "out_front", {"views": ["front"], "sky_invalid": False})
    assert all(k.startswith("train/front/") for k in front) and len(front) == 4
    some = next(iter(front.values()))["depth"]
    assert some[0, 0] == pytest.approx(((1 << 24) - 1) / (1 << 24) * 1000, rel=1e-7)


# ---------------------------------------------------------------------------------------------------------
# Habitat

def test_habitat_metres_and_normalised(tmp_path):
    root = tmp_path / "habitat"
    (root / "hm3d" / "00800-TEEsavR23oF").mkdir(parents=True)
    d = smooth_depth(256, 320, 0.3, 8.0, 11)
    d[:4, :4] = 0.0  # no mesh
    np.save(root / "hm3d/00800-TEEsavR23oF/000000.npy", d)
    np.save(root / "hm3d/00800-TEEsavR23oF/000001.npy", np.ones((256, 320), np.uint16))  # not metres
    got, man = run("habitat", root, tmp_path / "out", {"hfov": 90.0})
    s = got["hm3d/00800-TEEsavR23oF/000000.npy"]
    np.testing.assert_array_equal(s["depth"], d)
    assert s["meta"]["intrinsics"] == {"fx": pytest.approx(160.0), "fy": pytest.approx(160.0), "cx": 159.5, "cy": 127.5}
    assert skipped(man) == {"needs_float": 1}

    norm_root = tmp_path / "habitat_norm"
    norm_root.mkdir()
    n16 = (smooth_depth(120, 160, 0.0, 1.0, 12) * 65535).astype(np.uint16)
    n16[0, :10] = 0  # no mesh / nearer than min
    n16[1, :10] = 65535  # at or beyond max (clipped)
    cv2.imwrite(str(norm_root / "ep0_000.png"), n16)
    opts = {"encoding": "normalized", "min_depth": 0.5, "max_depth": 10.0, "hfov": 79.0}
    got, _ = run("habitat", norm_root, tmp_path / "out_n", opts)
    s = got["ep0_000.png"]
    expect = (n16.astype(np.float64) / 65535 * 9.5 + 0.5).astype(np.float32)
    expect[0, :10] = 0
    expect[1, :10] = 0
    np.testing.assert_array_equal(s["depth"], expect)
    assert s["meta"]["intrinsics"]["fx"] == pytest.approx(80 / math.tan(math.radians(39.5)))
    kept, _ = run("habitat", norm_root, tmp_path / "out_k", {**opts, "keep_clipped_far": True})
    assert np.all(kept["ep0_000.png"]["depth"][1, :10] == 10.0)


def test_cli_lists_the_synthetic_sources():
    from typer.testing import CliRunner

    from defm_data.cli import app

    res = CliRunner().invoke(app, ["convert", "--list"])
    assert res.exit_code == 0
    for name in ("tartanair", "tartanair2", "tartanground", "hypersim", "replica", "metagraspnet", "shift", "habitat"):
        assert f"\n{name} " in "\n" + res.output
