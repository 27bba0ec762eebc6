"""Water-filling, the hierarchy, and balanced sampling against a random selection of the same size."""
from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from _curate_data import mixture_embeddings
from defm_data.curate.balance import entropy_bits, split_budget, waterfill
from defm_data.curate.config import CurateConfig, CurateError, resolve_levels
from defm_data.curate.pipeline import BALANCE, KEPT, curate


@settings(max_examples=200, deadline=None)
@given(st.lists(st.integers(0, 500), min_size=1, max_size=40), st.integers(0, 20000), st.integers(0, 2**32))
def test_waterfill_is_exact_and_level(sizes, budget, seed):
    sizes = np.asarray(sizes)
    ties = np.random.default_rng(seed).integers(0, 2**63, len(sizes), dtype=np.uint64)
    a = waterfill(sizes, budget, ties)
    assert (a >= 0).all() and (a <= sizes).all()
    assert a.sum() == min(budget, sizes.sum())
    capped = a < sizes
    if capped.any():  # every cut cluster sits at the common cap (±1), every whole one is below it
        cap = a[capped].min()
        assert a[capped].max() <= cap + 1 and (sizes[~capped] <= cap + 1).all()
    # Σ min(x, size) = budget for the real cap x between the smallest and largest cut share
    assert np.array_equal(waterfill(sizes, budget, ties), a)  # deterministic


def test_split_budget_follows_shares_and_caps():
    assert split_budget(300, np.array([2.0, 1.0]), np.array([1000, 1000])).tolist() == [200, 100]
    assert split_budget(300, np.array([2.0, 1.0]), np.array([1000, 40])).tolist() == [260, 40]
    assert split_budget(10**6, np.array([1.0, 1.0]), np.array([7, 5])).tolist() == [7, 5]


def heavy_tail(n_concepts: int = 60, d: int = 24, seed: int = 0) -> tuple[np.ndarray, np.ndarray]:
    """Concept sizes spread over three orders of magnitude (5 to ~5000), well separated concepts."""
    rng = np.random.default_rng(seed)
    sizes = np.unique(np.round(np.logspace(np.log10(5), np.log10(5000), n_concepts)).astype(int))
    centres = rng.standard_normal((len(sizes), d)) * 3
    x = np.concatenate([c + rng.standard_normal((s, d)) for c, s in zip(centres, sizes)]).astype(np.float32)
    lab = np.repeat(np.arange(len(sizes)), sizes)
    return x, lab


def _norm_entropy(lab: np.ndarray, k: int) -> float:
    return entropy_bits(np.bincount(lab, minlength=k)) / np.log2(k)


def test_balanced_selection_beats_random_on_a_heavy_tail():
    x, lab = heavy_tail()
    k = lab.max() + 1
    target = 2000
    emb = mixture_embeddings(x)
    r = curate(emb, CurateConfig(target_count=target, levels=3, seed=0))
    keep = r.keep
    assert keep.sum() == target and ((r.reason == KEPT) | (r.reason == BALANCE)).all()
    rnd = np.zeros(len(x), bool)
    rnd[np.random.default_rng(0).choice(len(x), target, replace=False)] = True
    h_bal, h_rnd = _norm_entropy(lab[keep], k), _norm_entropy(lab[rnd], k)
    tail = np.bincount(lab, minlength=k) <= np.quantile(np.bincount(lab), 0.25)  # the smallest quarter of concepts
    cover_bal = np.isin(np.flatnonzero(tail), lab[keep]).mean()
    cover_rnd = np.isin(np.flatnonzero(tail), lab[rnd]).mean()
    assert h_bal > h_rnd + 0.05, (h_bal, h_rnd)
    assert cover_bal >= 0.9 and cover_bal > cover_rnd, (cover_bal, cover_rnd)
    # the recorded cluster-size entropy of the top level rises (level 1's k-means clusters are even already)
    top = r.entropy["level_3"]
    assert top["after_normalised"] > top["before_normalised"]
    # closest-to-centroid picks differ from random ones but keep the same budget per leaf
    c = curate(emb, CurateConfig(target_count=target, levels=3, seed=0, leaf_strategy="closest"))
    assert c.keep.sum() == target and (c.keep != keep).any()
    assert np.array_equal(np.bincount(c.clusters[0][c.keep], minlength=r.entropy["level_1"]["clusters"]),
                          np.bincount(r.clusters[0][keep], minlength=r.entropy["level_1"]["clusters"]))


def test_hierarchy_levels_nest_and_configs_are_checked():
    x, _ = heavy_tail(n_concepts=20)
    r = curate(mixture_embeddings(x), CurateConfig(clusters_per_level=(40, 8, 2), levels=3))
    l1, l2, l3 = r.clusters
    for lo, hi in ((l1, l2), (l2, l3)):  # every cluster of a level lies in one cluster of the level above
        pairs = np.unique(np.stack([lo, hi], 1), axis=0)
        assert len(np.unique(pairs[:, 0])) == len(pairs)
    assert len(np.unique(l3)) <= 2 and len(np.unique(l1)) >= 30
    assert resolve_levels(CurateConfig(), 64000) == (1000, 125, 16)
    for bad in (dict(clusters_per_level=(2, 8, 1)), dict(levels=0), dict(target_fraction=1.5),
                dict(target_count=5, target_fraction=0.5), dict(balance="world")):
        with pytest.raises(CurateError):
            CurateConfig(**bad)
