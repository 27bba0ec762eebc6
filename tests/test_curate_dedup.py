"""Semantic dedup against brute force, both modes, per-source eps, evaluation leaks, the keep policy, and the
same decisions whatever the workers or the executor."""
from __future__ import annotations

import numpy as np
import pytest

from _curate_data import brute_pairs, mixture_embeddings, planted, unit
from defm_data.curate.config import CurateConfig, CurateError
from defm_data.curate.dedup import DEDUP_MODES, find_pairs
from defm_data.curate.executor import Runner
from defm_data.curate.pairs import thresholds
from defm_data.curate.pipeline import EVAL_LEAK, KEPT, REASONS, SEMANTIC_DUPLICATE, curate

EPS = 0.01
#: small clusters and a coarse cut into 8: many boundaries for near-duplicates to straddle
SMALL = dict(dedup_cluster_size=150, coarse_clusters=8)
#: one cluster: every pair compared, so the decisions are exactly the brute-force ones
ONE = dict(dedup_cluster_size=100000, max_cluster_size=100000)


@pytest.fixture(scope="module")
def x() -> np.ndarray:
    return planted()


def test_pairs_match_brute_force(x):
    truth = brute_pairs(x, EPS)
    assert len(truth) > 500
    n = len(x)
    for margin, floor in ((0.0, 0.95), (None, 0.99)):
        cfg = CurateConfig(dedup_eps=EPS, guest_margin=margin, **SMALL)
        i, j, s = find_pairs(x, np.arange(n), thresholds(np.full(n, EPS)), cfg)
        found = set(zip(i.tolist(), j.tolist()))
        assert len(found) == len(i)  # no pair reported twice
        assert len(found & truth) / len(truth) >= floor, (margin, len(found & truth), len(truth))
        u = unit(x).astype(np.float64)
        assert (1 - np.einsum("ij,ij->i", u[i], u[j]) < EPS + 1e-6).all()  # every reported pair truly within eps
        assert np.allclose(s, np.einsum("ij,ij->i", u[i], u[j]), atol=1e-5)
    # the guests are what recovers the pairs a boundary cuts
    plain = find_pairs(x, np.arange(n), thresholds(np.full(n, EPS)), CurateConfig(dedup_eps=EPS, guest_margin=0.0, **SMALL))
    assert len(i) > len(plain[0])


def _greedy_reference(x: np.ndarray, eps: float, order: np.ndarray) -> tuple[set[int], dict[int, int]]:
    """SemDeDup's rule by brute force: best first, a row goes when within eps of an already kept row."""
    u = unit(x).astype(np.float64)
    kept: list[int] = []
    dropped: dict[int, int] = {}
    for r in order:
        if kept:
            s = u[kept] @ u[r]
            if (s > 1 - eps).any():
                dropped[int(r)] = kept[int(np.argmax(np.where(s > 1 - eps, s, -np.inf)))]
                continue
        kept.append(int(r))
    return set(kept), dropped


def test_semdedup_is_the_greedy_rule(x):
    emb = mixture_embeddings(x, valid_fraction=np.random.default_rng(1).random(len(x)))
    r = curate(emb, CurateConfig(dedup_eps=EPS, policy="hash", seed=3, **ONE))
    from defm_data.curate.policy import priority

    order = np.argsort(priority(emb, "hash", 3))
    kept, dropped = _greedy_reference(x, EPS, order)
    got = set(np.flatnonzero(r.reason == SEMANTIC_DUPLICATE).tolist())
    assert got == set(dropped)
    assert r.keep.sum() == len(kept)
    d = np.flatnonzero(r.reason == SEMANTIC_DUPLICATE)
    assert r.keep[r.duplicate_of[d]].all()  # every duplicate names a kept sample, within eps of it
    assert (r.similarity[d] > 1 - EPS - 1e-6).all()
    assert all(r.duplicate_of[i] == dropped[i] for i in d.tolist())
    # no two kept samples are duplicates
    k = np.flatnonzero(r.keep)
    assert not (brute_pairs(x, EPS, k))


def test_components_keep_one_per_component(x):
    from scipy.sparse import coo_matrix
    from scipy.sparse.csgraph import connected_components

    emb = mixture_embeddings(x, valid_fraction=np.random.default_rng(2).random(len(x)))
    r = curate(emb, CurateConfig(dedup_eps=EPS, mode="components", **ONE))
    pairs = np.array(sorted(brute_pairs(x, EPS)))
    g = coo_matrix((np.ones(len(pairs)), (pairs[:, 0], pairs[:, 1])), shape=(len(x), len(x)))
    ncomp, comp = connected_components(g, directed=False)
    assert r.keep.sum() == ncomp
    assert len(np.unique(comp[r.keep])) == ncomp  # exactly one kept per component
    d = np.flatnonzero(r.reason == SEMANTIC_DUPLICATE)
    assert (comp[r.duplicate_of[d]] == comp[d]).all() and r.keep[r.duplicate_of[d]].all()
    # the default policy keeps the highest valid fraction of each component
    vf = emb.valid_fraction
    for c in np.unique(comp[d])[:50]:
        members = np.flatnonzero(comp == c)
        assert r.keep[members[np.argmax(vf[members])]]
    u = unit(x).astype(np.float64)
    assert np.allclose(r.similarity[d], np.einsum("ij,ij->i", u[d], u[r.duplicate_of[d]]), atol=1e-5)
    # a chain: components drop at least what semdedup drops
    s = curate(emb, CurateConfig(dedup_eps=EPS, **ONE))
    assert (r.reason == SEMANTIC_DUPLICATE).sum() >= (s.reason == SEMANTIC_DUPLICATE).sum()


def test_per_source_eps_and_status_reasons(x):
    n = len(x)
    src = (np.arange(n) % 2).astype(np.int32)
    status = np.zeros(n, np.uint8)
    status[:3] = [1, 2, 3]
    emb = mixture_embeddings(x, ("a", "b"), source_id=src, status=status)
    r = curate(emb, CurateConfig(dedup_eps=EPS, source_eps={"b": 0.0}, **ONE))
    assert [REASONS[c] for c in r.reason[:3]] == ["no_embedding", "nonfinite_embedding", "zero_embedding"]
    assert all((lab[:3] == -1).all() for lab in r.clusters)  # not clustered
    d = np.flatnonzero(r.reason == SEMANTIC_DUPLICATE)
    assert len(d) and (src[d] == 0).all() and (src[r.duplicate_of[d]] == 0).all()  # b never takes part
    with pytest.raises(CurateError, match="cosine distance"):
        CurateConfig(dedup_eps=EPS, source_eps={"b": -1})


def test_eval_leaks_and_whole_components(x):
    rng = np.random.default_rng(5)
    n = len(x)
    victims = rng.choice(np.arange(4000, n), 40, replace=False)  # members of planted duplicate groups
    ev = x[victims] + 0.003 * np.linalg.norm(x[victims], axis=1, keepdims=True) / np.sqrt(x.shape[1]) \
        * rng.standard_normal((40, x.shape[1])).astype(np.float32)
    evaluation = mixture_embeddings(ev.astype(np.float32), ("evalset",), keys=[f"e{i}" for i in range(40)])
    emb = mixture_embeddings(x)
    leak_eps = 0.002
    u, e = unit(x).astype(np.float64), unit(ev).astype(np.float64)
    sims = u @ e.T
    truth = np.flatnonzero((1 - sims.max(axis=1)) < leak_eps)
    r = curate(emb, CurateConfig(dedup_eps=EPS, against_eps=leak_eps, **ONE), evaluation=evaluation)
    got = np.flatnonzero(r.reason == EVAL_LEAK)
    assert set(truth.tolist()) <= set(got.tolist()) and len(truth) >= 40
    assert (r.duplicate_of[truth] == np.argmax(sims[truth], axis=1)).all()  # names its nearest evaluation sample
    assert np.allclose(r.similarity[truth], sims[truth].max(axis=1), atol=1e-5)
    assert set(got.tolist()) == set(truth.tolist())  # semdedup: only the leaks themselves go
    c = curate(emb, CurateConfig(dedup_eps=EPS, against_eps=leak_eps, mode="components", **ONE), evaluation=evaluation)
    cl = np.flatnonzero(c.reason == EVAL_LEAK)
    assert set(truth.tolist()) < set(cl.tolist())  # DINOv2: the leaks' whole components go
    from scipy.sparse import coo_matrix
    from scipy.sparse.csgraph import connected_components

    pairs = np.array(sorted(brute_pairs(x, EPS)))
    _, comp = connected_components(coo_matrix((np.ones(len(pairs)), (pairs[:, 0], pairs[:, 1])), shape=(n, n)),
                                   directed=False)
    assert set(cl.tolist()) == set(np.flatnonzero(np.isin(comp, comp[truth])).tolist())


def test_keep_policy_and_seed_are_deterministic(x):
    emb = mixture_embeddings(x)  # equal valid fractions: the seeded hash decides
    a = curate(emb, CurateConfig(dedup_eps=EPS, seed=0))
    b = curate(emb, CurateConfig(dedup_eps=EPS, seed=0))
    c = curate(emb, CurateConfig(dedup_eps=EPS, seed=1))
    assert (a.reason == b.reason).all() and (a.duplicate_of == b.duplicate_of).all()
    assert ((a.reason == SEMANTIC_DUPLICATE) != (c.reason == SEMANTIC_DUPLICATE)).any()
    assert (a.reason == SEMANTIC_DUPLICATE).sum() > 0
    with pytest.raises(CurateError, match="policy must be one of valid_fraction, hash"):
        curate(emb, CurateConfig(dedup_eps=EPS, policy="newest"))
    assert set(DEDUP_MODES) == {"semdedup", "components"}


def _same(r1, r2) -> None:
    assert (r1.reason == r2.reason).all()
    assert (r1.duplicate_of == r2.duplicate_of).all()
    assert np.array_equal(r1.similarity, r2.similarity, equal_nan=True)
    assert all(np.array_equal(p, q) for p, q in zip(r1.clusters, r2.clusters))
    assert r1.entropy == r2.entropy


def test_workers_give_the_same_decisions(x):
    emb = mixture_embeddings(x, ("a", "b"))
    cfg = CurateConfig(dedup_eps=EPS, target_count=2000, **SMALL)
    _same(curate(emb, cfg, runner=Runner(workers=1)), curate(emb, cfg, runner=Runner(workers=2)))


def test_ray_gives_the_same_decisions(x):
    pytest.importorskip("ray")
    emb = mixture_embeddings(x[:2000], ("a", "b"))
    cfg = CurateConfig(dedup_eps=EPS, target_count=900, dedup_cluster_size=400, coarse_clusters=4)
    _same(curate(emb, cfg), curate(emb, cfg, runner=Runner("ray")))
