"""One curation run over a :class:`~.embeddings.MixtureEmbeddings`: every sample's decision and its reason.

In order, each step deciding only about the samples the steps before it kept:

1. no usable embedding (``no_embedding``, ``nonfinite_embedding``, ``zero_embedding``: the rows' status);
2. ``eval_leak`` — within ε′ of a sample of an evaluation set (:mod:`.leaks`);
3. ``semantic_duplicate`` — :mod:`.dedup` with the configured mode and keep policy. In ``components`` mode a
   component that holds a leak goes whole, as ``eval_leak`` (DINOv2);
4. ``balance`` — not drawn by the hierarchical balanced sampling to the target count (:mod:`.hierarchy`,
   :mod:`.balance`). With ``balance: source`` (the default) every source is balanced on its own, with a budget
   in proportion to its share of the mixture's epoch: the mixture's weights are the user's decision about
   domains and sensors, and the stream applies them again per epoch, so a kept pool in the same proportions
   is drawn about once per epoch everywhere, and no source's few survivors are repeated to fill its weight.
   Cross-source redundancy is the dedup's job, which compares all sources with each other. ``balance:
   mixture`` balances one hierarchy over all sources (Vo et al.'s setting: one pool).

Every usable sample gets a cluster at each level: a sample of the balanced pool its own, a semantic duplicate
that of the sample it duplicates.
"""
from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any, Mapping

import numpy as np

from .balance import LEAF_STRATEGIES, entropy_bits, sample, split_budget
from .config import CurateConfig, CurateError, resolve_levels
from .dedup import DEDUP_MODES, decide, duplicate_graph, groups_of
from .embeddings import EMBEDDING_STATUS, MixtureEmbeddings
from .executor import Runner
from .kmeans import faiss_threads
from .hierarchy import Hierarchy, build
from .leaks import find_leaks
from .pairs import thresholds
from .policy import KEEP_POLICIES, key_hash, priority
from .vectors import unit_rows

#: reason codes of the selection (0 = kept); the status reasons first, in EMBEDDING_STATUS's order
REASONS = (None, "no_embedding", "nonfinite_embedding", "zero_embedding", "eval_leak", "semantic_duplicate",
           "balance")
KEPT, EVAL_LEAK, SEMANTIC_DUPLICATE, BALANCE = 0, 4, 5, 6


def check_names(cfg: CurateConfig) -> None:
    for what, name, registry in (("mode", cfg.mode, DEDUP_MODES), ("policy", cfg.policy, KEEP_POLICIES),
                                 ("leaf_strategy", cfg.leaf_strategy, LEAF_STRATEGIES)):
        if name not in registry:
            raise CurateError(f"{what} must be one of {', '.join(registry)}, got {name!r}")


@dataclass
class CurateResult:
    reason: np.ndarray             # int8 (N,): index into REASONS
    duplicate_of: np.ndarray       # int64 (N,): row of the kept duplicate, or of the evaluation sample; -1
    similarity: np.ndarray         # float32 (N,), NaN where none
    clusters: list[np.ndarray]     # per level (level 1 first): int32 (N,), -1 where not clustered
    config: dict[str, Any]
    levels: tuple[int, ...]        # clusters per level asked for
    entropy: dict[str, Any]
    stats: dict[str, Any] = field(default_factory=dict)
    hierarchies: list[Hierarchy] = field(default_factory=list)

    @property
    def keep(self) -> np.ndarray:
        return self.reason == KEPT


def _entropy(clusters: list[np.ndarray], usable: np.ndarray, keep: np.ndarray) -> dict[str, Any]:
    out: dict[str, Any] = {}
    for level, lab in enumerate(clusters, 1):
        k = int(lab.max()) + 1 if len(lab) and lab.max() >= 0 else 0
        before = np.bincount(lab[usable & (lab >= 0)], minlength=k)
        after = np.bincount(lab[keep & (lab >= 0)], minlength=k)
        hb, ha = entropy_bits(before), entropy_bits(after)
        norm = np.log2(k) if k > 1 else 1.0
        out[f"level_{level}"] = {"clusters": k, "before_bits": round(hb, 6), "after_bits": round(ha, 6),
                                 "before_normalised": round(float(hb / norm), 6),
                                 "after_normalised": round(float(ha / norm), 6),
                                 "largest_before": int(before.max()) if k else 0,
                                 "largest_after": int(after.max()) if k else 0,
                                 "nonempty_after": int((after > 0).sum())}
    return out


def curate(emb: MixtureEmbeddings, cfg: CurateConfig, *, shares: Mapping[str, float] | None = None,
           evaluation: MixtureEmbeddings | None = None, runner: Runner | None = None,
           progress: bool = False) -> CurateResult:
    """Decide every sample of ``emb`` (see the module docstring).

    ``shares``: each source's share of the mixture's epoch (the budgets of ``balance: source``; default equal);
    ``evaluation``: the evaluation sets' embeddings for ``eval_leak``."""
    check_names(cfg)
    runner = runner or Runner()
    with faiss_threads(1), runner.session():  # one process per core is the parallelism (see executor.py)
        return _curate(emb, cfg, shares, evaluation, runner, progress)


def _curate(emb: MixtureEmbeddings, cfg: CurateConfig, shares: Mapping[str, float] | None,
            evaluation: MixtureEmbeddings | None, runner: Runner, progress: bool) -> CurateResult:
    n = emb.n
    status = np.asarray(emb.status, np.uint8)
    if status.max(initial=0) >= len(EMBEDDING_STATUS):
        raise CurateError(f"embeddings {emb.digest}: unknown status code {int(status.max())}")
    reason = status.astype(np.int8)  # status codes 1..3 are REASONS 1..3
    dup = np.full(n, -1, np.int64)
    sim = np.full(n, np.nan, np.float32)
    ok = np.flatnonzero(status == 0)
    src = np.asarray(emb.source_id, np.int64)
    eps = np.asarray([cfg.eps_for(s) for s in emb.sources], np.float64)[src] if n else np.zeros(0)
    thr = thresholds(eps)
    stats: dict[str, Any] = {"usable": int(len(ok))}

    leaked = np.zeros(n, bool)
    if evaluation is not None and evaluation.n:
        if evaluation.dim != emb.dim:
            raise CurateError(f"evaluation embeddings have {evaluation.dim} dimensions, the mixture's {emb.dim}")
        e_ok = np.flatnonzero(np.asarray(evaluation.status) == 0)
        e_vec = unit_rows(evaluation.vectors, e_ok)
        lk = find_leaks(emb.vectors, ok, e_vec, cfg.leak_eps, runner, progress=progress)
        leaked = lk.leaked
        nearest_eval = np.where(lk.nearest >= 0, e_ok[np.maximum(lk.nearest, 0)], -1)
        stats["eval_searched"] = int(len(e_ok))
    rank = priority(emb, cfg.policy, cfg.seed)

    dedup_rows = ok[~leaked[ok]] if cfg.mode == "semdedup" else ok
    dropped = np.zeros(n, bool)
    if eps.max(initial=0) > 0 and len(dedup_rows) > 1:
        graph = duplicate_graph(emb.vectors, dedup_rows, thr, cfg, runner, progress=progress)
        groups = groups_of(graph.component, dedup_rows, rank)
        stats.update(dedup_clusters=graph.partition.units, pairs_found=graph.pairs_found, guests=graph.guests,
                     components=len(groups))
        if cfg.mode == "components" and leaked.any():  # DINOv2: a component that leaks goes whole
            with_leak = [g for g in groups if leaked[g].any()]
            for g in with_leak:
                leaked[g] = True
            groups = [g for g in groups if not leaked[g].any()]
        d = decide(emb.vectors, groups, thr, cfg.mode, runner, progress=progress)
        dropped = d.dropped
        reason[dropped] = SEMANTIC_DUPLICATE
        dup[dropped], sim[dropped] = d.duplicate_of[dropped], d.similarity[dropped]
    if leaked.any():
        reason[leaked] = EVAL_LEAK
        dup[leaked] = nearest_eval[leaked]
        sim[leaked] = lk.similarity[leaked]

    pool = np.flatnonzero(reason == KEPT)
    target = cfg.target_count
    if cfg.target_fraction is not None:
        target = int(round(cfg.target_fraction * n))
    clusters, hierarchies, keep_pool, ks = _balance(emb, pool, cfg, shares, target, runner, progress)
    reason[pool[~keep_pool]] = BALANCE
    # a semantic duplicate sits in the clusters of the sample it duplicates
    sd = np.flatnonzero(reason == SEMANTIC_DUPLICATE)
    for lab in clusters:
        lab[sd] = lab[dup[sd]]
    usable = np.zeros(n, bool)
    usable[ok] = True
    usable &= reason != EVAL_LEAK
    entropy = _entropy(clusters, usable, reason == KEPT)
    stats["target"] = target
    return CurateResult(reason, dup, sim, clusters, cfg.to_json(), ks, entropy, stats, hierarchies)


def _balance(emb: MixtureEmbeddings, pool: np.ndarray, cfg: CurateConfig, shares: Mapping[str, float] | None,
             target: int | None, runner: Runner, progress: bool
             ) -> tuple[list[np.ndarray], list[Hierarchy], np.ndarray, tuple[int, ...]]:
    """Cluster labels per level (N,), the hierarchies, which pool rows are kept, clusters per level asked."""
    n = emb.n
    clusters = [np.full(n, -1, np.int32) for _ in range(cfg.levels)]
    keep = np.ones(len(pool), bool)
    if not len(pool):
        return clusters, [], keep, resolve_levels(cfg, 0)
    src = np.asarray(emb.source_id)[pool]
    if cfg.balance == "source":
        scopes = [np.flatnonzero(src == s) for s in range(len(emb.sources))]
    else:
        scopes = [np.arange(len(pool))]
    scopes = [s for s in scopes if len(s)]
    if target is None:
        budgets = [len(s) for s in scopes]
    elif cfg.balance == "source":
        w = np.asarray([float((shares or {}).get(emb.sources[src[s[0]]], 1.0)) for s in scopes])
        budgets = list(split_budget(int(target), w, np.asarray([len(s) for s in scopes])))
    else:
        budgets = [min(int(target), len(pool))]
    hierarchies = []
    offsets = [0] * cfg.levels
    hashes = key_hash(emb.keys, cfg.seed)
    asked = resolve_levels(cfg, len(pool))
    for s, budget in zip(scopes, budgets):
        rows = pool[s]
        ks = resolve_levels(cfg, len(rows)) if cfg.clusters_per_level is None else asked
        h = build(emb.vectors, rows, ks, resampling_steps=cfg.resampling_steps, sample_size=cfg.sample_size,
                  coarse=cfg.coarse_clusters, seed=cfg.seed, niter=cfg.niter, runner=runner, progress=progress)
        hierarchies.append(h)
        for level in range(cfg.levels):
            clusters[level][rows] = h.labels[level] + offsets[level]
            offsets[level] += h.counts[level]
        if budget < len(rows):
            keep[s] = sample(h, int(budget), strategy=cfg.leaf_strategy, key_hash=hashes[rows], seed=cfg.seed)
    return clusters, hierarchies, keep, asked
