"""Linear CKA (defm_data.eval.similarity): against its definition through centred Gram matrices (HSIC), its
invariances, and the demo's use: a model's features against a reference's on the same samples."""
from __future__ import annotations

import numpy as np
import pytest
import torch

from defm_data.eval import EvalRow, feature_similarity, format_eval_table, linear_cka
from defm_data.models.encoder import Encoder
from defm_data.models.students import create_student
from defm_data.models.vit import build_vit

torch.set_num_threads(1)
VIT_SIZE, CNN_SIZE = 56, 64  # a 4x4 token grid and a 4x4 F/16 map


def cka_by_definition(x: np.ndarray, y: np.ndarray) -> float:
    """HSIC(K, L) / sqrt(HSIC(K, K) HSIC(L, L)) with linear kernels K = XXᵀ, L = YYᵀ and H = I − 11ᵀ/n."""
    n = len(x)
    h = np.eye(n) - np.ones((n, n)) / n
    k, l_ = h @ (x @ x.T) @ h, h @ (y @ y.T) @ h
    return float(np.sum(k * l_) / np.sqrt(np.sum(k * k) * np.sum(l_ * l_)))


def test_linear_cka_matches_its_definition_and_invariances():
    rng = np.random.default_rng(0)
    x = rng.normal(size=(50, 12))
    y = np.tanh(x @ rng.normal(size=(12, 7))) + 0.3 * rng.normal(size=(50, 7))
    assert linear_cka(x, y) == pytest.approx(cka_by_definition(x, y), rel=1e-10)
    q, _ = np.linalg.qr(rng.normal(size=(12, 12)))
    assert linear_cka(x, 3.7 * x @ q + 5.0) == pytest.approx(1.0, abs=1e-10)  # rotation, scale, shift
    unrelated = rng.normal(size=(50, 7))
    assert linear_cka(x, unrelated) < linear_cka(x, y) < 1.0
    assert linear_cka(x, np.ones((50, 3))) == 0.0
    with pytest.raises(ValueError, match="50 rows against 49"):
        linear_cka(x, y[:49])


def test_a_model_follows_itself_and_not_a_random_network(synthetic_set, tmp_path):
    val = synthetic_set(tmp_path / "sets", "val", 24, 2)
    torch.manual_seed(0)
    vit = Encoder(build_vit("vit_tiny14").eval(), preset="defm")
    cnn = Encoder(create_student("resnet18", width_mult=0.25).eval(), preset="defm")
    same = feature_similarity(vit, vit, val, options=_opts(VIT_SIZE, tmp_path))
    assert same.global_cka == pytest.approx(1.0, abs=1e-6) and same.dense_cka == pytest.approx(1.0, abs=1e-3)
    assert same.n == 24 and same.grid == [4, 4]
    other = feature_similarity(cnn, vit, val, options=_opts(CNN_SIZE, tmp_path),
                               reference_options=_opts(VIT_SIZE, tmp_path))
    assert 0.0 <= other.global_cka < 1.0 and other.dense_cka is not None and other.cache == ["miss", "hit"]
    apart = feature_similarity(cnn, vit, val, options=_opts(CNN_SIZE, tmp_path),
                               reference_options=_opts(2 * VIT_SIZE, tmp_path))
    assert apart.dense_cka is None and apart.grid is None  # 4x4 against 8x8: no position-wise comparison
    rows = [EvalRow(name="a", knn_top1=50.0), EvalRow(name="b", knn_top1=51.0, teacher_cka=other.global_cka,
                                                      teacher_cka_dense=other.dense_cka)]
    table = format_eval_table(rows)
    assert "CKA to teacher" in table and f"{other.global_cka:.2f}" in table
    assert "CKA" not in format_eval_table(rows[:1])  # the columns only where a row has them


def _opts(size: int, cache):
    from defm_data.eval import FeatureOptions

    return FeatureOptions(size=size, cache_dir=cache / "features")
