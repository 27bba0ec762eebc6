"""LiDAR range images in training beside camera depth: one mixture through MixtureStream, the trainer's crop
transform and collate; the azimuth-window crops; stats, preview and the model input path on both kinds."""
from __future__ import annotations

import json
import math

import numpy as np
import pytest
import torch

import defm_data
from defm_data.convert.engine import ConvertSpec, convert
from defm_data.data.collate import CropCollator
from defm_data.data.multicrop import DepthMultiCrop, _window, window_crop_params
from defm_data.data.transforms import Log1p3Transform, is_panorama, log1p3, prepare_input
from defm_data.sets.preview import fold_strips, preview_grid
from defm_data.sets.stats import compute_stats
from defm_data.sets.verify import verify_set
from defm_data.stream import MixtureStream
from defm_data.train.data import CropTransform

from test_lidar import _kitti_scan, _kitti_tree


@pytest.fixture(scope="module")
def mixed(tmp_path_factory, synthetic_set):
    d = tmp_path_factory.mktemp("mixed")
    cams = synthetic_set(d, "cams", 12, 3)
    root = _kitti_tree(d / "kitti", [_kitti_scan(k) for k in range(4)])
    convert(ConvertSpec(source="kitti-lidar", root=str(root), out=str(d / "scans"),
                        options={"projection": "range", "rows": 32, "cols": 512, "fov_up": 3.0, "fov_down": -25.0}),
            progress=False)
    mixture = {"seed": 3, "epoch_samples": 24, "sources": [{"name": "cams", "path": str(cams), "weight": 1.0},
                                                           {"name": "scans", "path": str(d / "scans"), "weight": 1.0}]}
    return d, mixture


def test_a_mixture_of_camera_depth_and_range_images_streams_crops_and_collates(mixed):
    d, mixture = mixed
    mc = DepthMultiCrop(global_size=32, local_size=16, n_global=2, n_local=2, transform=Log1p3Transform("paper"))
    stream = MixtureStream(mixture, index_cache=d / "ix", with_seg=False)
    stream.transform = CropTransform(mc, stream, seed=0)
    collate = CropCollator(mask_probability=0.5, patch_size=8, global_size=32, local_size=16, seed=0)
    samples = list(stream)
    assert {s["source"] for s in samples} == {"cams", "scans"} and len(samples) == 24
    batch = collate(samples[:8])
    assert batch["global_crops"].shape == (16, 3, 32, 32) and torch.isfinite(batch["global_crops"]).all()
    assert batch["local_crops"].shape == (16, 3, 16, 16)
    # the same positions give the same crops (resume is exact for range images too)
    again = MixtureStream(mixture, index_cache=d / "ix", with_seg=False)
    again.transform = CropTransform(mc, again, seed=0)
    for a, b in zip(samples[:6], list(again)[:6]):
        assert all(torch.equal(x, y) for x, y in zip(a["crops"]["global"], b["crops"]["global"]))


def test_range_images_are_cropped_as_azimuth_windows_that_wrap():
    h, w = 64, 2048
    rng = np.random.default_rng(0)
    sizes = [window_crop_params(h, w, (0.32, 1.0), (3 / 4, 4 / 3), rng) for _ in range(400)]
    tops, lefts, chs, cws = (np.array(v) for v in zip(*sizes))
    assert (chs <= h).all() and (chs >= int(math.sqrt(0.32 * 3 / 4) * h) - 1).all()
    assert ((cws / chs >= 3 / 4 - 0.05) & (cws / chs <= 4 / 3 + 0.05)).all()
    assert lefts.min() < 100 and lefts.max() > w - 100 and ((lefts + cws) > w).any()  # any azimuth, some wrap
    scan = np.tile(np.arange(w, dtype=np.float32), (h, 1)) + 1
    crop = _window(scan, 0, w - 10, 8, 30)
    assert crop[0, :10].tolist() == list(range(w - 9, w + 1)) and crop[0, 10:].tolist() == list(range(1, 21))
    # a centred crop of the usual kind would be the same for every draw; windows differ
    mc = DepthMultiCrop(global_size=32, local_size=16, n_global=2, n_local=2, transform=Log1p3Transform("paper"))
    scan = np.random.default_rng(1).uniform(2, 50, (h, w)).astype(np.float32)
    a = mc(scan, np.random.default_rng(5), spherical=True)
    b = mc(scan, np.random.default_rng(5))  # by shape: 2048 / 64 >= 8, taken for a range image
    assert all(torch.equal(x, y) for x, y in zip(a["global"], b["global"]))
    assert not torch.equal(a["global"][0], a["global"][1])
    assert is_panorama((64, 1024)) and not is_panorama((375, 1242))
    # log1p3 applies to range as to depth: the same function of the metres
    np.testing.assert_array_equal(log1p3(scan[:, :64], "paper"), log1p3(scan[:, :64].copy(), "paper"))


def test_model_input_of_a_range_image_is_its_forward_window(mixed):
    scan = np.random.default_rng(2).uniform(2, 50, (32, 512)).astype(np.float32)
    x = prepare_input([scan], 32, "paper")
    want = prepare_input([scan[:, 240:272]], 32, "paper", spherical=False)  # the centred 32 x 32 window
    assert torch.equal(x, want)
    squashed = prepare_input([scan], 32, "paper", spherical=False)
    assert not torch.equal(x, squashed)
    # camera frames are untouched by the rule
    cam = np.random.default_rng(3).uniform(1, 5, (48, 64)).astype(np.float32)
    assert torch.equal(prepare_input([cam], 32, "paper"), prepare_input([cam], 32, "paper", spherical=False))


def test_stats_preview_and_verify_read_both_kinds(mixed, tmp_path):
    d, mixture = mixed
    stats = compute_stats(mixture, tmp_path / "stats.json", plot=tmp_path / "stats.png", progress=False)
    per = stats["per_source"]
    assert set(per) == {"cams", "scans"} and per["scans"]["num_pixels"] == 4 * 32 * 512
    assert per["scans"]["num_samples"] == 4 and not stats["errors"]
    assert all(math.isfinite(v) for v in stats["mean"] + stats["std"])
    from defm_data.sets.inspect_set import summary_lines

    assert "resolution 512x32 (4)" in "\n".join(summary_lines(d / "scans"))
    rep = verify_set(d / "scans")
    assert rep.ok and rep.samples_checked == 4, rep.problems
    # shard merges camera frames and range images into one set, records unchanged
    from defm_data.sets.setops import build_set

    build_set([d / "cams", d / "scans"], tmp_path / "merged", progress=False)
    kinds = sorted(s["meta"]["depth_type"] for s in defm_data.iter_samples(tmp_path / "merged"))
    assert kinds == ["planar"] * 12 + ["range"] * 4
    rep2 = verify_set(tmp_path / "merged")
    assert rep2.ok and rep2.samples_checked == 16, rep2.problems
    samples = list(defm_data.iter_samples(d / "scans"))[:2] + list(defm_data.iter_samples(d / "cams"))[:2]
    out = preview_grid(samples, tmp_path / "grid.png", n=4, cols=2, tile=128)
    assert out.exists()
    folded = fold_strips(np.zeros((32, 512, 3), np.uint8))
    assert folded.shape == (4 * 32 + 6, 128, 3)
    meta = samples[0]["meta"]
    assert json.loads(json.dumps(meta))["projection"]["model"] == "spherical"
