"""Balanced sampling on a heavy-tailed pool: concept entropy and tail coverage against a random selection.

The pool: ``--concepts`` concepts in 64 dimensions whose sizes are log-spaced over three orders of magnitude
(5 to 5000 samples), each a Gaussian around its own centre. For each target fraction the hierarchical balanced
sampling (3 levels, default configuration, leaf strategy random and closest) is compared with a uniform random
selection of the same size: the normalised entropy of the selection's concept distribution (1 = every concept
equally represented), the share of the tail (the smallest quarter of the concepts) covered by at least one
sample, and the share of the selection that the largest tenth of the concepts takes. Seeds 0..``--seeds``-1.

Run: ``python benchmarks/bench_curate_balance.py [--concepts 200] [--seeds 3]``.
"""
from __future__ import annotations

import argparse
import time

import numpy as np
import pyarrow as pa

from defm_data.curate.balance import entropy_bits
from defm_data.curate.config import CurateConfig
from defm_data.curate.embeddings import MixtureEmbeddings
from defm_data.curate.executor import Runner
from defm_data.curate.pipeline import curate


def pool(concepts: int, seed: int, dim: int = 64) -> tuple[np.ndarray, np.ndarray]:
    rng = np.random.default_rng(seed)
    sizes = np.round(np.logspace(np.log10(5), np.log10(5000), concepts)).astype(int)
    centres = rng.standard_normal((concepts, dim)) * 2.0
    x = np.concatenate([c + rng.standard_normal((s, dim)) for c, s in zip(centres, sizes)]).astype(np.float32)
    lab = np.repeat(np.arange(concepts), sizes)
    order = rng.permutation(len(x))
    return x[order], lab[order]


def measures(lab: np.ndarray, keep: np.ndarray, k: int) -> tuple[float, float, float]:
    sizes = np.bincount(lab, minlength=k)
    got = np.bincount(lab[keep], minlength=k)
    tail = np.argsort(sizes, kind="stable")[: k // 4]
    head = np.argsort(-sizes, kind="stable")[: max(1, k // 10)]
    return entropy_bits(got) / np.log2(k), float((got[tail] > 0).mean()), float(got[head].sum() / max(1, got.sum()))


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--concepts", type=int, default=200)
    ap.add_argument("--seeds", type=int, default=3)
    ap.add_argument("--fractions", default="0.05,0.1,0.3")
    ap.add_argument("--workers", type=int, default=2)
    a = ap.parse_args()
    rows: dict[tuple[float, str], list[tuple[float, float, float]]] = {}
    for seed in range(a.seeds):
        x, lab = pool(a.concepts, seed)
        n = len(x)
        emb = MixtureEmbeddings(("pool",), np.zeros(n, np.int32), pa.array([f"s{i}" for i in range(n)]), x,
                                np.zeros(n, np.uint8), np.ones(n, np.float32), f"pool-{seed}")
        rows.setdefault((0.0, "pool"), []).append(measures(lab, np.ones(n, bool), a.concepts))
        for f in (float(v) for v in a.fractions.split(",")):
            target = int(round(f * n))
            for strategy in ("random", "closest"):
                t = time.perf_counter()
                r = curate(emb, CurateConfig(target_count=target, leaf_strategy=strategy, seed=seed),
                           runner=Runner(workers=a.workers))
                rows.setdefault((f, f"balanced ({strategy})"), []).append(measures(lab, r.keep, a.concepts))
                print(f"seed {seed} n={n} fraction {f} {strategy}: {time.perf_counter() - t:.1f} s", flush=True)
            rnd = np.zeros(n, bool)
            rnd[np.random.default_rng(seed).choice(n, target, replace=False)] = True
            rows.setdefault((f, "random"), []).append(measures(lab, rnd, a.concepts))
    print(f"\n{a.concepts} concepts of 5..5000 samples, {a.seeds} seeds (mean, min-max):")
    print("| selection | fraction | concept entropy (normalised) | tail concepts covered | top-10 % concepts' share |")
    print("| --- | ---: | ---: | ---: | ---: |")
    for (f, name), vals in rows.items():
        v = np.asarray(vals)
        cells = " | ".join(f"{v[:, i].mean():.3f} ({v[:, i].min():.3f}-{v[:, i].max():.3f})" for i in range(3))
        print(f"| {name} | {f if f else 'all'} | {cells} |")


if __name__ == "__main__":
    main()
