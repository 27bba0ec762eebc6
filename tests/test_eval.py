"""Evaluation tools: kNN / linear / seg probes, feature cache, PCA images, model benchmark, RGB baseline preset.

Metrics are checked on hand-computed cases (kNN on a constructed feature set, mIoU on a constructed prediction,
FLOPs of a single convolution, PCA on constructed features); the set-level entry points run on tiny random
models (defm_data.models.vit's vit_tiny14 and a narrow ResNet-18 student) and small synthetic sets.
"""
from __future__ import annotations

import math
from pathlib import Path

import cv2
import numpy as np
import pytest
import torch
import torch.nn.functional as F
from torch import nn

from defm_data.data.multicrop import resize_nearest
from defm_data.eval import (EncoderAdapter, as_encoder, compare_presets, confusion_matrix, evaluate_encoder,
                            extract_features, format_eval_table, iou_from_confusion, knn_classify, linear_probe, miou,
                            rgb_minmax, run_knn, run_linear, run_seg)
from defm_data.eval.baselines import IMAGENET_MEAN, IMAGENET_STD
from defm_data.eval.bench_models import bench_models, count_flops, format_bench_table
from defm_data.eval.pca import load_depth_inputs, pca_rgb, run_pca
from defm_data.eval.seg import train_seg_probe
from defm_data.models.students import count_parameters, create_student
from defm_data.models.vit import build_vit
from defm_data.sets.reader import iter_samples
from defm_data.convert.sources.synth import SEG_CLASSES, SEG_IGNORE
from defm_data.data.transforms import log1p3

torch.set_num_threads(1)
REALDATA = Path(__file__).resolve().parents[1].parent / "shared" / "realdata"
VIT_SIZE, CNN_SIZE = 56, 64  # 4x4 token grid / 4x4 F/16 map


# ---------------------------------------------------------------------------------------------------------
# fixtures

@pytest.fixture(scope="module")
def sets(tmp_path_factory, synthetic_set) -> dict[str, Path]:
    root = tmp_path_factory.mktemp("eval_sets")
    return {name: synthetic_set(root, name, count, seed) for name, seed, count in (("train", 1, 60), ("val", 2, 30))}


@pytest.fixture(scope="module")
def vit() -> nn.Module:
    torch.manual_seed(0)
    return build_vit("vit_tiny14", ffn="swiglu").eval()


@pytest.fixture(scope="module")
def cnn() -> nn.Module:
    torch.manual_seed(0)
    return create_student("resnet18", width_mult=0.25).eval()


# ---------------------------------------------------------------------------------------------------------
# kNN

def _unit(deg: float) -> list[float]:
    return [math.cos(math.radians(deg)), math.sin(math.radians(deg))]


def test_knn_weighting_hand_case() -> None:
    # query at 0 deg; neighbours: class 0 at 0 deg (sim 1), two class-1 points at +-36.87 deg (sim 0.8), class 2
    # opposite (sim -1). k=3: class 0 scores exp(1/T), class 1 scores 2 exp(0.8/T).
    train = np.array([[1, 0], [0.8, 0.6], [0.8, -0.6], [-1, 0]], np.float32)
    labels = np.array([0, 1, 1, 2])
    q, y = np.array([[1, 0]], np.float32), np.array([0])
    assert math.exp(1 / 0.07) > 2 * math.exp(0.8 / 0.07) and math.exp(1.0) < 2 * math.exp(0.8)
    assert knn_classify(train, labels, q, y, k=3, T=0.07)["top1"] == 100.0  # sharp weights: the closest wins
    assert knn_classify(train, labels, q, y, k=3, T=1.0)["top1"] == 0.0  # flat weights: the majority wins
    assert knn_classify(train, labels, q * 5.0, y, k=3, T=0.07)["top1"] == 100.0  # cosine: scale-free


def test_knn_top5_hand_case() -> None:
    # six classes at 0, 10, ..., 50 degrees, query at 0 deg, k=6: vote ranking is class 0, 1, ..., 5
    train = np.array([_unit(10 * c) for c in range(6)], np.float32)
    labels = np.arange(6)
    queries = np.array([_unit(0)] * 3, np.float32)
    res = knn_classify(train, labels, queries, np.array([4, 5, 0]), k=6, T=0.07)
    assert res["top1"] == pytest.approx(100 / 3)  # only the class-0 query is right at rank 1
    assert res["top5"] == pytest.approx(200 / 3)  # class 4 is rank 5 (hit), class 5 rank 6 (miss)
    with pytest.raises(ValueError, match="same D"):
        knn_classify(train, labels, np.zeros((1, 3), np.float32), np.array([0]))


def test_run_knn_cache_and_extraction(sets, vit, tmp_path) -> None:
    cache = tmp_path / "cache"
    first = run_knn(vit, sets["train"], sets["val"], preset="defm", size=VIT_SIZE, cache_dir=cache, k=5)
    assert first.cache == ["miss", "miss"] and first.n_train == 60 and first.n_val == 30
    def no_forward(*args, **kwargs):
        raise AssertionError("a cache hit must not run the model")

    vit.forward_features = no_forward  # instance attribute shadows the method for this call only
    try:
        again = run_knn(vit, sets["train"], sets["val"], preset="defm", size=VIT_SIZE, cache_dir=cache, k=5)
    finally:
        del vit.forward_features
    assert again.cache == ["hit", "hit"]  # served from the .npy files
    assert (again.top1, again.top5) == (first.top1, first.top5)
    # the cached features are the model's cls tokens of the resized, defm-transformed frames
    fs = extract_features(vit, sets["val"], preset="defm", size=VIT_SIZE, cache_dir=cache)
    samples = list(iter_samples(sets["val"]))
    x = torch.stack([log1p3(torch.from_numpy(resize_nearest(s["depth"], VIT_SIZE, VIT_SIZE)), "defm")
                     for s in samples])
    with torch.no_grad():
        ref = vit.forward_features(x)["x_norm_clstoken"].numpy()
    np.testing.assert_allclose(fs.global_feats, ref, rtol=1e-4, atol=1e-5)
    assert fs.keys == [s["key"] for s in samples]
    assert fs.labels.tolist() == [s["meta"]["labels"]["class"] for s in samples]
    # a list of sets: extracted and cached one by one, concatenated in order
    both = extract_features(vit, [sets["val"], sets["train"]], preset="defm", size=VIT_SIZE, cache_dir=cache)
    assert both.cache == "hit" and len(both) == 90 and both.keys[:30] == fs.keys
    np.testing.assert_array_equal(both.global_feats[:30], fs.global_feats)
    # other preset or changed weights: a different cache entry
    assert extract_features(vit, sets["val"], preset="paper", size=VIT_SIZE, cache_dir=cache).cache == "miss"
    changed = build_vit("vit_tiny14", ffn="swiglu")
    changed.load_state_dict(vit.state_dict())
    with torch.no_grad():
        changed.norm.bias.add_(0.01)
    assert extract_features(changed, sets["val"], preset="defm", size=VIT_SIZE, cache_dir=cache).cache == "miss"


# ---------------------------------------------------------------------------------------------------------
# encoder protocol

def test_adapter_shapes_and_detection(vit, cnn) -> None:
    x = torch.randn(2, 3, VIT_SIZE, VIT_SIZE)
    enc = EncoderAdapter(vit)
    assert enc.kind == "vit" and enc.input_multiple == 14
    g, d = enc.features(x)
    with torch.no_grad():
        out = vit.forward_features(x)
    dim = vit.embed_dim
    assert g.shape == (2, dim) and d.shape == (2, 4, 4, dim)
    torch.testing.assert_close(d[0, 1, 2], out["x_norm_patchtokens"][0, 1 * 4 + 2])  # row-major patch grid
    c = EncoderAdapter(cnn)
    assert c.kind == "cnn" and c.input_multiple == 32
    xc = torch.randn(2, 3, CNN_SIZE, CNN_SIZE)
    with torch.no_grad():
        ref = cnn(xc)
        gc, dc = c.features(xc)
    torch.testing.assert_close(dc, ref["dense"]["p4"].permute(0, 2, 3, 1))
    assert gc.shape == ref["global"].shape and dc.shape[1:3] == (4, 4)
    with pytest.raises(TypeError, match="kind='cnn'"):
        EncoderAdapter(vit, kind="cnn").features(x)  # a ViT's forward returns a tensor, not the CNN dict

    class Holder:  # what defm_data.load_encoder may return
        def __init__(self):
            self.module, self.preset = vit, "defm"

    held = as_encoder(Holder())
    assert held.model is vit and held.preset == "defm" and as_encoder(Holder(), preset="paper").preset == "paper"
    with pytest.raises(TypeError, match="cannot use"):
        as_encoder(object())
    with pytest.raises(ValueError, match="multiple of 14"):
        extract_features(vit, "unused", preset="defm", size=50)
    with pytest.raises(ValueError, match="no input preset"):
        extract_features(vit, "unused", size=VIT_SIZE)


# ---------------------------------------------------------------------------------------------------------
# linear probe

def _noisy_axis(rng: np.random.Generator, n: int) -> tuple[np.ndarray, np.ndarray]:
    """Class = position along axis 0; 47 pure-noise axes dominate the cosine similarity (hard for kNN)."""
    y = rng.integers(0, 3, n)
    x = rng.normal(0, 1.0, (n, 48)).astype(np.float32)
    x[:, 0] = np.array([-3.0, 0.0, 3.0])[y] + rng.normal(0, 0.3, n)
    return x, y


def test_linear_probe_beats_knn_and_is_deterministic() -> None:
    rng = np.random.default_rng(0)
    (xtr, ytr), (xva, yva) = _noisy_axis(rng, 240), _noisy_axis(rng, 100)
    lrs = (0.01, 0.1, 0.3)
    a = linear_probe({"global": xtr}, ytr, {"global": xva}, yva, lrs=lrs, epochs=40, seed=3)
    b = linear_probe({"global": xtr}, ytr, {"global": xva}, yva, lrs=lrs, epochs=40, seed=3)
    assert a == b  # same features and seed: identical grid, choice and score
    assert [g["lr"] for g in a["grid"]] == list(lrs) and a["lr"] in lrs
    assert a["holdout_top1"] == max(g["holdout_top1"] for g in a["grid"])
    assert a["n_holdout"] == 24 and a["n_train"] == 240
    knn = knn_classify(xtr, ytr, xva, yva)["top1"]
    assert a["top1"] >= 90.0 and a["top1"] > knn + 5.0


def test_run_linear_on_sets(sets, cnn, tmp_path) -> None:
    r = run_linear(cnn, sets["train"], sets["val"], preset="defm", size=CNN_SIZE, cache_dir=tmp_path, epochs=5,
                   lrs=(0.01, 0.1))
    assert len(r.grid) == 4 and {g["feature"] for g in r.grid} == {"global", "global+pooled"}
    assert 0.0 <= r.top1 <= r.top5 <= 100.0 and r.n_val == 30 and r.num_classes <= 9
    again = run_linear(cnn, sets["train"], sets["val"], preset="defm", size=CNN_SIZE, cache_dir=tmp_path, epochs=5,
                       lrs=(0.01, 0.1))
    assert again.cache == ["hit", "hit"] and again.top1 == r.top1 and again.grid == r.grid


# ---------------------------------------------------------------------------------------------------------
# segmentation

GT = np.array([[0, 0, 1, 1], [0, 2, 1, 255], [2, 2, 255, 1]])
PRED = np.array([[0, 1, 1, 1], [0, 2, 0, 3], [2, 0, 3, 1]])  # class 3 predicted only on ignored pixels


def test_miou_hand_case() -> None:
    conf = confusion_matrix(PRED, GT, 4, ignore_index=255)
    assert conf.sum() == 10  # 12 pixels, 2 ignored (whatever was predicted there)
    res = iou_from_confusion(conf)
    # class 0: TP 2, FP 2, FN 1 -> 2/5; class 1: TP 3, FP 1, FN 1 -> 3/5; class 2: TP 2, FP 0, FN 1 -> 2/3;
    # class 3: in neither ground truth nor (evaluated) prediction -> no IoU, left out of the mean
    assert res["per_class"][:3] == pytest.approx([40.0, 60.0, 200 / 3]) and res["per_class"][3] is None
    assert res["miou"] == pytest.approx((40 + 60 + 200 / 3) / 3)
    assert res["pixel_acc"] == pytest.approx(70.0)
    # a class predicted on an evaluated pixel but never present scores 0 and counts in the mean
    pred2 = PRED.copy()
    pred2[0, 0] = 3  # was a class-0 TP: class 0 now TP 1, FP 2, FN 2 -> 1/5; class 3 TP 0, FP 1 -> 0
    r2 = iou_from_confusion(confusion_matrix(pred2, GT, 4, 255))
    assert r2["per_class"] == pytest.approx([20.0, 60.0, 200 / 3, 0.0])
    assert miou(pred2, GT, 4, 255) == pytest.approx((20 + 60 + 200 / 3) / 4)
    with pytest.raises(ValueError, match="outside"):
        confusion_matrix(np.array([0]), np.array([7]), 4, 255)


def _patch_world(rng: np.random.Generator, n: int, k: int = 3, grid: int = 4, cell: int = 4):
    """Dense features = one-hot of each patch's class + noise; label maps = the patch classes at full resolution
    (cell x cell pixels per patch) with a few ignored pixels."""
    cls = rng.integers(0, k, (n, grid, grid))
    dense = np.eye(k, dtype=np.float32)[cls] * 2.0 + rng.normal(0, 0.1, (n, grid, grid, k)).astype(np.float32)
    dense = np.concatenate([dense, rng.normal(0, 1, (n, grid, grid, 5)).astype(np.float32)], axis=-1)
    seg = np.repeat(np.repeat(cls, cell, axis=1), cell, axis=2).astype(np.uint8)
    seg[:, 0, :3] = 255
    return dense.astype(np.float16), list(seg)


def test_seg_probe_learns_constructed_features() -> None:
    rng = np.random.default_rng(1)
    (tr_d, tr_s), (va_d, va_s) = _patch_world(rng, 24), _patch_world(rng, 8)
    r = train_seg_probe(tr_d, tr_s, va_d, va_s, num_classes=3, ignore_index=255, lr=0.05, epochs=30, batch_size=8)
    # not 100: bilinear upsampling blends neighbouring patches' logits, so corners where the neighbours share
    # another class flip (inherent to the protocol)
    assert r["miou"] > 90.0 and r["n_pixels"] == 8 * (16 * 16 - 3)
    again = train_seg_probe(tr_d, tr_s, va_d, va_s, num_classes=3, ignore_index=255, lr=0.05, epochs=30, batch_size=8)
    assert again == r


def test_run_seg_on_synthetic_sets(sets, cnn, tmp_path) -> None:
    r = run_seg(cnn, sets["train"], sets["val"], preset="defm", size=CNN_SIZE, cache_dir=tmp_path, epochs=2)
    assert r.classes == list(SEG_CLASSES) and len(r.per_class) == len(SEG_CLASSES)
    assert r.ignore_index == SEG_IGNORE and 0.0 <= r.miou <= 100.0
    # scored at the label maps' full stored resolution (64x48), ignored pixels excluded
    expected = sum(int((s["seg"] != SEG_IGNORE).sum()) for s in iter_samples(sets["val"]))
    assert r.n_pixels == expected
    again = run_seg(cnn, sets["train"], sets["val"], preset="defm", size=CNN_SIZE, cache_dir=tmp_path, epochs=2)
    assert again.cache == ["hit", "hit"]  # dense maps (memory-mapped float16) and label maps from the cache
    fields = ("miou", "per_class", "n_pixels")
    assert {k: getattr(again, k) for k in fields} == {k: getattr(r, k) for k in fields}


# ---------------------------------------------------------------------------------------------------------
# PCA

def test_pca_rgb_constructed() -> None:
    rng = np.random.default_rng(0)
    n, h, w, c = 2, 4, 4, 8
    fg_true = np.zeros((n, h, w), bool)
    fg_true[:, 1:3, 1:3] = True  # 8 of 32 patches: the minority side
    dense = np.zeros((n, h, w, c))
    dense[..., 0] = (10.0 + rng.normal(0, 0.01, (n, h, w))) * ~fg_true  # background far from the foreground
    t = rng.normal(0, 1, (fg_true.sum(), 3)) * np.array([3.0, 2.0, 1.0])
    t -= t.mean(axis=0)
    q, _ = np.linalg.qr(t)  # decorrelate the three foreground directions so they are exactly the PCs
    t = q * np.array([3.0, 2.0, 1.0])
    dense[fg_true, 3:6] = t  # foreground varies along axes 3, 4, 5 with decreasing spread
    res = pca_rgb(dense.astype(np.float32))
    assert (res.foreground == fg_true).all() and not res.fell_back
    assert (res.rgb[~fg_true] == 0).all()
    for ch in range(3):
        v = t[:, ch]
        expect = (v - v.min()) / (v.max() - v.min())  # sign fixed: the loading on axis 3+ch is positive
        np.testing.assert_allclose(res.rgb[fg_true][:, ch], expect, atol=1e-4)
    assert res.explained_ratio[0] > res.explained_ratio[1] > res.explained_ratio[2]
    everything = pca_rgb(dense.astype(np.float32), remove_background=False)
    assert everything.foreground.all() and everything.rgb.max() == pytest.approx(1.0)


def test_run_pca_writes_grid(sets, vit, tmp_path) -> None:
    out = run_pca(vit, [sets["val"]], tmp_path / "pca.png", preset="defm", size=VIT_SIZE, count=3, tile=64, cols=2)
    img = cv2.imread(out["out"])
    assert img.shape == (2 * 64 + 4, 2 * (2 * 64 + 4) + 2 * 4, 3)  # 2 rows x 2 (depth | PCA) pairs, gaps 4 px
    assert out["grid"] == [4, 4] and len(out["images"]) == 3 and 0 < out["foreground_fraction"] <= 1


def test_pca_inputs_from_real_files() -> None:
    cups = REALDATA / "defm_examples" / "cups"
    if not cups.exists():
        pytest.skip(f"real data not found at {cups}")
    depths, names = load_depth_inputs([cups], count=2, divisor=100.0)  # centimetre PNGs
    assert names == sorted(p.name for p in cups.glob("*.png"))[:2]
    for d in depths:
        assert d.dtype == np.float32 and d.ndim == 2 and 0 < d.max() <= 2.55  # 8-bit centimetres
        np.testing.assert_allclose(d * 100.0, np.round(d * 100.0), atol=1e-4)  # whole centimetres


# ---------------------------------------------------------------------------------------------------------
# baselines

def test_rgb_minmax_hand_values() -> None:
    depth = np.array([[0.0, 1.0], [3.0, 5.0]], np.float32)
    x = rgb_minmax(depth)
    base = np.array([[0.0, 0.0], [0.5, 1.0]])  # hole -> 0, min-max over valid pixels 1..5 m
    for c in range(3):
        np.testing.assert_allclose(x[c], (base - IMAGENET_MEAN[c]) / IMAGENET_STD[c], rtol=1e-6)
    flat = rgb_minmax(torch.full((1, 2, 2), 2.0), normalize=False)
    assert flat.shape == (1, 3, 2, 2) and (flat == 0).all()


def test_presets_side_by_side(sets, vit, tmp_path) -> None:
    rows = compare_presets(vit, sets["train"], sets["val"], presets=("defm", "rgb_minmax"), probes=("knn",),
                           name="tiny", size=VIT_SIZE, cache_dir=tmp_path, knn_kwargs={"k": 5})
    assert [r.preset for r in rows] == ["defm", "rgb_minmax"]
    # the preset reaches the encoder: each has its own cache entry, and the features differ
    a = extract_features(vit, sets["val"], preset="defm", size=VIT_SIZE, cache_dir=tmp_path)
    b = extract_features(vit, sets["val"], preset="rgb_minmax", size=VIT_SIZE, cache_dir=tmp_path)
    assert a.cache == b.cache == "hit" and not np.allclose(a.global_feats, b.global_feats)
    row = evaluate_encoder(vit, sets["train"], sets["val"], name="tiny-all", preset="defm", size=VIT_SIZE,
                           cache_dir=tmp_path, knn_kwargs={"k": 5}, linear_kwargs={"epochs": 3, "lrs": (0.1,)},
                           seg_kwargs={"epochs": 1})
    table = format_eval_table(rows + [row])
    assert "tiny [rgb_minmax]" in table and f"{row.seg_miou:.2f}" in table
    assert f"{row.linear_top1:.2f}" in table and row.details["knn"].k == 5


# ---------------------------------------------------------------------------------------------------------
# benchmark

def test_flop_counts_by_hand() -> None:
    conv = nn.Conv2d(3, 8, 3, padding=1, bias=False)
    assert count_flops(conv, 224) == 2 * 8 * 224 * 224 * 3 * 3 * 3  # 2 per multiply-add

    class Attn(nn.Module):
        def forward(self, x: torch.Tensor) -> torch.Tensor:  # (1, 3, S, S) -> heads 3, tokens S, dim S
            return F.scaled_dot_product_attention(x, x, x)

    assert count_flops(Attn(), 16) == 2 * 3 * 16 * 16 * 16 * 2  # QK^T and AV, 2 FLOPs per multiply-add


def test_bench_models_rows_and_table() -> None:
    rows = bench_models(models=["resnet18"], width_mult=0.25, image_size=64, batch_sizes=(1, 2), warmup=0, repeats=1,
                        device="cpu")
    (r,) = rows
    model = create_student("resnet18", width_mult=0.25)
    assert r.params_m == pytest.approx(count_parameters(model) / 1e6) and r.error is None
    assert r.gflops == pytest.approx(count_flops(model, 64) / 1e9) and r.gmacs == pytest.approx(r.gflops / 2)
    assert set(r.latency_ms) == {1, 2} and all(v > 0 for v in r.latency_ms.values())
    assert r.memory_kind in ("cpu_rss_delta", "unavailable")
    table = format_bench_table(rows)
    assert "resnet18 (x0.25)" in table and "bs2 ms" in table
    with pytest.raises(KeyError, match="unknown model"):
        bench_models(models=["resnet19"])
    with pytest.raises(ValueError, match="families"):
        bench_models(families=["transformers"])
