"""Depth augmentations, hole-preserving resizing and the depth multi-crop."""
from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import torch

from defm_data.data.augmentations import (
    DEFAULT_GLOBAL_AUGMENT,
    DEFAULT_LOCAL_AUGMENT,
    REGISTRY,
    AxialNoise,
    DepthAugment,
    EdgeDropout,
    FarClip,
    GaussianNoise,
    GlobalScale,
    KinectNoise,
    PixelDropout,
    RandomHoles,
    Speckle,
    Sticks,
)
from defm_data.data.multicrop import DepthMultiCrop, random_resized_crop_params, resize_hole_aware, resize_nearest
from defm_data.data.transforms import Log1p3Transform, log1p3

torch.set_num_threads(1)
REALDATA = Path(__file__).resolve().parents[1].parent / "shared" / "realdata"


def scene(h: int = 96, w: int = 128, seed: int = 0) -> np.ndarray:
    """A slanted floor, a near box (depth step), far background beyond 20 m and holes of several shapes."""
    rng = np.random.default_rng(seed)
    y, x = np.mgrid[0:h, 0:w].astype(np.float32)
    d = 1.0 + 3.0 * (y / h) + 0.2 * (x / w)
    d[h // 4:h // 2, w // 4:w // 2] = 0.8  # box in front: sharp discontinuity
    d[:6, :] = 30.0  # far strip
    d[rng.random((h, w)) < 0.05] = 0.0  # sparse holes
    d[h // 2 + 5:h // 2 + 15, w // 2:w // 2 + 20] = 0.0  # a block hole
    return d.astype(np.float32)


def real_crop() -> np.ndarray | None:
    path = REALDATA / "open3d_rgbd" / "depth" / "00000.png"
    if not path.exists():
        return None
    import cv2

    d = cv2.imread(str(path), cv2.IMREAD_UNCHANGED).astype(np.float32) / np.float32(1000.0)
    return d[100:260, 200:400].copy()


def every_op_p1() -> list:
    return [cls(p=1.0) for cls in REGISTRY.values()]


def all_on_config(cfg: list[dict]) -> list[dict]:
    return [{**c, "p": 1.0} for c in cfg]


def _inputs():
    yield "scene", scene()
    r = real_crop()
    if r is not None:
        yield "real", r


@pytest.mark.parametrize("op", every_op_p1(), ids=lambda o: o.name)
def test_each_aug_keeps_holes_and_stays_non_negative(op):
    for label, d in _inputs():
        holes = d == 0
        before = d.copy()
        for seed in range(4):
            out = op(d, np.random.default_rng(seed))
            assert out.shape == d.shape and out.dtype == np.float32, label
            assert (out[holes] == 0).all(), f"{op.name} filled a hole ({label}, seed {seed})"
            assert np.isfinite(out).all() and (out >= 0).all(), f"{op.name} made invalid depth ({label})"
        np.testing.assert_array_equal(d, before)  # input untouched


def test_composed_pipeline_keeps_holes_all_probabilities_one():
    aug = DepthAugment(every_op_p1())
    aug2 = DepthAugment.from_dict(all_on_config(DEFAULT_GLOBAL_AUGMENT + DEFAULT_LOCAL_AUGMENT))
    for _, d in _inputs():
        holes = d == 0
        for seed in range(3):
            for a in (aug, aug2):
                out = a(d, np.random.default_rng(seed))
                assert (out[holes] == 0).all() and (out >= 0).all() and np.isfinite(out).all()
                assert (out > 0).sum() < (d > 0).sum()  # dropout-type ops did remove pixels


def test_input_nan_and_negative_become_holes():
    d = scene()
    d[3, 3], d[4, 4], d[5, 5] = np.nan, -2.0, np.inf
    out = GlobalScale(p=1.0, scale=1.0)(d, np.random.default_rng(0))
    assert out[3, 3] == 0 and out[4, 4] == 0 and out[5, 5] == 0


@pytest.mark.parametrize("op", every_op_p1(), ids=lambda o: o.name)
def test_each_aug_deterministic_from_generator(op):
    d = scene()
    a = op(d, np.random.default_rng(11))
    b = op(d, np.random.default_rng(11))
    np.testing.assert_array_equal(a, b)


def test_probability_zero_is_identity_and_consumes_one_draw():
    d = scene()
    rng = np.random.default_rng(3)
    assert AxialNoise(p=0.0)(d, rng) is d
    ref = np.random.default_rng(3)
    ref.random()
    assert rng.random() == ref.random()


def test_axial_noise_sigma_follows_formula():
    for z in (1.0, 3.0):
        d = np.full((256, 256), z, np.float32)
        out = AxialNoise(p=1.0, scale=1.0)(d, np.random.default_rng(0))
        want = 0.0012 + 0.0019 * (z - 0.4) ** 2
        assert np.std(out - d) == pytest.approx(want, rel=0.03)
        assert abs(np.mean(out - d)) < 3 * want / 256


def test_gaussian_noise_sigma_and_dropout_rate():
    d = np.full((256, 256), 2.0, np.float32)
    out = GaussianNoise(p=1.0, sigma=0.02)(d, np.random.default_rng(0))
    assert np.std(out - d) == pytest.approx(0.02, rel=0.03)
    out = PixelDropout(p=1.0, rate=0.1)(d, np.random.default_rng(0))
    assert (out == 0).mean() == pytest.approx(0.1, abs=0.005)
    assert (out[out > 0] == 2.0).all()


def test_noise_never_goes_negative_near_zero_depth():
    d = np.full((64, 64), 0.01, np.float32)
    out = GaussianNoise(p=1.0, sigma=0.05)(d, np.random.default_rng(0))
    assert (out >= 0).all() and (out == 0).any() and (out > 0).any()  # clamped to holes, not to negatives


def test_far_clip_and_global_scale():
    d = scene()
    out = FarClip(p=1.0, max_depth=10.0)(d, np.random.default_rng(0))
    assert (out <= 10.0).all() and (out[:6] == 0).all()
    keep = (d > 0) & (d <= 10.0)
    np.testing.assert_array_equal(out[keep], d[keep])
    out = GlobalScale(p=1.0, scale=(0.9, 1.1))(d, np.random.default_rng(0))
    ratio = out[d > 0] / d[d > 0]
    assert 0.9 <= ratio.min() and ratio.max() <= 1.1 and np.ptp(ratio) < 1e-6


def test_edge_dropout_hits_discontinuities_only():
    d = np.full((40, 40), 2.0, np.float32)
    d[:, 20:] = 4.0
    out = EdgeDropout(p=1.0, threshold=0.05, drop=1.0)(d, np.random.default_rng(0))
    dropped = (out == 0)
    assert dropped[:, 19:21].all() and not dropped[:, :19].any() and not dropped[:, 21:].any()
    slope = (1.0 + 0.01 * np.arange(40, dtype=np.float32))[None].repeat(40, 0)  # smooth ramp: no edges
    assert (EdgeDropout(p=1.0, threshold=0.05, drop=1.0)(slope, np.random.default_rng(0)) > 0).all()


def test_kinect_quantises_disparity_and_drops_edges():
    op = KinectNoise(p=1.0, shift_std=0.0, disparity_std=0.0)
    d = np.full((60, 60), 2.0, np.float32)
    d[:, 30:] = 1.0
    out = op(d, np.random.default_rng(0))
    valid = out > 0
    disp = 480 * 0.075 / out[valid].astype(np.float64)
    np.testing.assert_allclose(disp * 8, np.round(disp * 8), atol=1e-3)  # 1/8 px steps
    assert not valid[:, 28:32].any()  # both sides of the step lost
    assert valid[:, :28].all() and valid[:, 32:].all()  # flat surfaces survive, image border included
    # Quantisation error grows with range (step ≈ z²/(8·f·b)): ≈ 0.007 m at 1 m, ≈ 0.18 m at 5 m.
    far = op(np.full((30, 30), 5.0, np.float32), np.random.default_rng(0))
    assert np.abs(far[far > 0] - 5.0).max() <= 25 / (8 * 36) / 2 + 1e-4
    noisy = KinectNoise(p=1.0)(d, np.random.default_rng(0))
    assert (noisy > 0).mean() > 0.6  # jitter and noise keep most of the flat areas


def test_holes_speckle_sticks_behaviour():
    d = scene()
    rng = np.random.default_rng(0)
    out = RandomHoles(p=1.0, count=3, size=0.3)(d, rng)
    assert (out == 0).sum() > (d == 0).sum() + 100
    out = Speckle(p=1.0, rate=0.05, blob=2)(d, rng)
    changed = out != d
    assert changed.any() and (d[changed] > 0).all()
    assert out[d > 0].min() >= d[d > 0].min() and out.max() <= d.max()
    out = Sticks(p=1.0, rate=0.005, value="hole")(d, rng)
    assert (out == 0).sum() > (d == 0).sum() and ((out == d) | (out == 0)).all()
    out = Sticks(p=1.0, rate=0.005, value="random")(d, rng)
    assert ((out != d) & (d > 0)).any() and (out[d == 0] == 0).all()


def test_config_forms_and_errors():
    a = DepthAugment.from_dict([{"name": "axial_noise", "p": 1.0}, {"name": "far_clip", "p": 1.0, "max_depth": 5}])
    b = DepthAugment.from_dict({"axial_noise": {"p": 1.0}, "far_clip": {"p": 1.0, "max_depth": 5}})
    c = DepthAugment.from_dict({"ops": a.to_json()})
    d = scene()
    outs = [x(d, np.random.default_rng(1)) for x in (a, b, c)]
    np.testing.assert_array_equal(outs[0], outs[1])
    np.testing.assert_array_equal(outs[0], outs[2])
    assert len(DepthAugment.from_dict(None)) == 0
    with pytest.raises(ValueError, match="unknown depth augmentation 'blur'"):
        DepthAugment.from_dict([{"name": "blur"}])
    with pytest.raises(ValueError, match="bad parameters"):
        DepthAugment.from_dict({"far_clip": {"depth": 3}})
    with pytest.raises(ValueError, match="p must be"):
        GaussianNoise(p=1.5)
    with pytest.raises(ValueError, match="low <= high"):
        GaussianNoise(sigma=(0.1, 0.01))


# ---------------------------------------------------------------- resizing


@pytest.mark.parametrize("size", [(40, 50), (96, 128), (150, 170), (200, 90)])
def test_resizing_never_blends_holes(size):
    for _, d in _inputs():
        oh, ow = size
        near = resize_nearest(d, oh, ow)
        ha = resize_hole_aware(d, oh, ow)
        assert near.shape == ha.shape == (oh, ow)
        np.testing.assert_array_equal(near == 0, ha == 0)  # same hole mask: the nearest source pixel's
        assert np.isin(near, d).all()  # nearest only copies input values
        v = d[d > 0]
        assert ha[ha > 0].min() >= v.min() - 1e-6 and ha.max() <= v.max() + 1e-6


def test_identity_resize_keeps_every_hole_and_value():
    for _, d in _inputs():
        for fn in (resize_nearest, resize_hole_aware):
            out = fn(d, *d.shape)
            assert (out[d == 0] == 0).all()
            np.testing.assert_allclose(out, d, rtol=1e-6)


def test_hole_aware_average_excludes_holes():
    d = np.full((64, 64), 2.0, np.float32)
    d[np.random.default_rng(0).random(d.shape) < 0.4] = 0.0
    for size in (16, 30, 100):
        out = resize_hole_aware(d, size, size)
        assert (out > 0).any()
        np.testing.assert_allclose(out[out > 0], 2.0, rtol=1e-6)  # a blend with a 0-hole would be < 2
    # and a down-scaled 2x2 block of valid values averages them
    e = np.array([[1.0, 3.0], [0.0, 5.0]], np.float32)
    assert resize_hole_aware(e, 1, 1)[0, 0] == pytest.approx(3.0)


# ---------------------------------------------------------------- multi-crop


def test_random_resized_crop_params_in_bounds_and_deterministic():
    rng = np.random.default_rng(0)
    for _ in range(200):
        t, l, h, w = random_resized_crop_params(480, 640, (0.05, 1.0), (3 / 4, 4 / 3), rng)
        assert 0 <= t and t + h <= 480 and 0 <= l and l + w <= 640 and h > 0 and w > 0
    a = random_resized_crop_params(480, 640, (0.3, 1.0), (0.75, 1.33), np.random.default_rng(7))
    assert a == random_resized_crop_params(480, 640, (0.3, 1.0), (0.75, 1.33), np.random.default_rng(7))
    assert random_resized_crop_params(10, 100, (0.9, 1.0), (1.0, 1.0), np.random.default_rng(0))[2:] == (10, 10)


def test_multicrop_shapes_determinism_and_per_crop_minmax():
    d = real_crop() if real_crop() is not None else scene()
    mc = DepthMultiCrop(global_size=56, local_size=28, n_global=2, n_local=3,
                        global_augment=DEFAULT_GLOBAL_AUGMENT, local_augment=DEFAULT_LOCAL_AUGMENT,
                        transform=Log1p3Transform("defm", normalize=False))
    a = mc(d, np.random.default_rng(5))
    b = mc(d, np.random.default_rng(5))
    c = mc(d, np.random.default_rng(6))
    assert [t.shape for t in a["global"]] == [(3, 56, 56)] * 2
    assert [t.shape for t in a["local"]] == [(3, 28, 28)] * 3
    assert all(t.dtype == torch.float32 for t in a["global"] + a["local"])
    for x, y in zip(a["global"] + a["local"], b["global"] + b["local"]):
        assert torch.equal(x, y)
    assert not torch.equal(a["global"][0], c["global"][0])
    for t in a["global"] + a["local"]:
        if t[2].max() > 0:  # min-max channel spans [0, 1] within each crop
            assert t[2].max().item() == pytest.approx(1.0) and t[2].min().item() == pytest.approx(0.0)


@pytest.mark.parametrize("resample", ["nearest", "hole_aware"])
def test_multicrop_keeps_holes_through_resize_and_augment(resample):
    """Full-frame crop (scale 1, the frame's aspect, no flip) with every augmentation on: each pixel that is a
    hole after resizing the input is still a hole in the output crop."""
    d = scene(96, 128)
    g = 64
    mc = DepthMultiCrop(global_size=g, local_size=32, n_global=2, n_local=0, global_scale=(1.0, 1.0),
                        ratio=(4 / 3, 4 / 3), hflip_p=0.0, resample=resample,
                        global_augment=[every_op_p1(), all_on_config(DEFAULT_GLOBAL_AUGMENT)],
                        transform=lambda x: np.repeat(x[:, None], 3, axis=1))  # identity: crops stay metres
    assert len(mc.global_augment) == 2 and mc.global_augment[0] is not mc.global_augment[1]
    holes = resize_nearest(d, g, g) == 0
    for seed in range(3):
        out = mc(d, np.random.default_rng(seed))
        assert out["local"] == []
        for t in out["global"]:
            m = t[0].numpy()
            assert (m[holes] == 0).all() and (m >= 0).all()
            assert (m == 0).sum() > holes.sum()  # the augmentations did add holes


def test_multicrop_from_dict_and_transform_presets():
    cfg = {"global_size": 28, "local_size": 14, "n_global": 2, "n_local": 2, "resample": "hole_aware",
           "global_augment": [{"name": "axial_noise", "p": 1.0}], "local_augment": {"pixel_dropout": {"p": 1.0}},
           "transform": {"preset": "paper"}}
    mc = DepthMultiCrop.from_dict(cfg)
    assert len(mc.global_augment) == 2 and mc.global_augment[0] is mc.global_augment[1]
    out = mc(scene(), np.random.default_rng(0))
    assert out["global"][0].shape == (3, 28, 28) and len(out["local"]) == 2
    assert mc.to_json()["transform"] == {"preset": "paper", "normalize": True, "mean": None, "std": None}
    with pytest.raises(ValueError, match="unknown keys"):
        DepthMultiCrop.from_dict({"global_sz": 3})
    with pytest.raises(ValueError, match="resample"):
        DepthMultiCrop(resample="bilinear")
    with pytest.raises(TypeError, match="Generator"):
        mc(scene(), 0)


def test_multicrop_transform_matches_log1p3_on_crop():
    """With no augmentation and a full-frame crop, the output equals log1p3 of the nearest-resized frame."""
    d = scene(96, 128)
    mc = DepthMultiCrop(global_size=48, n_global=1, n_local=0, global_scale=(1.0, 1.0), ratio=(4 / 3, 4 / 3),
                        hflip_p=0.0)
    out = mc(d, np.random.default_rng(0))["global"][0]
    np.testing.assert_array_equal(out.numpy(), log1p3(resize_nearest(d, 48, 48), "defm"))
    flipped = DepthMultiCrop(global_size=48, n_global=1, n_local=0, global_scale=(1.0, 1.0), ratio=(4 / 3, 4 / 3),
                             hflip_p=1.0)(d, np.random.default_rng(0))["global"][0]
    np.testing.assert_array_equal(flipped.numpy(), out.numpy()[:, :, ::-1])
