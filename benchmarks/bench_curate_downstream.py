"""Downstream: does a tiny pretraining on a curated subset of an unbalanced mixture beat one on a random subset?

Run: ``python benchmarks/bench_curate_downstream.py [--data demo_out] [--iters 200] [--encoder RUN]``

The pool is the demo mixture made unbalanced: each of its three sources (tabletop, rooms, outdoor; 600 frames, the
nine shape classes about equally often) gets a second set of the same regime whose frames all show class 0
(sphere): ``--extra`` new renders, each with ``--copies`` near-copies (2 mm of noise and 5 % holes, as a video
repeats a view). With the defaults class 0 is 667 of each source's 1200 frames, ten times any other class, and
two thirds of those are near-copies.

From the pool, two subsets of the same size per source (``--target``, default the demo's 1800 in all):

* **curated**: ``embed`` (``thumbnail``, or ``--encoder``'s global feature) and ``curate --dedup-eps E
  --target-count N`` (semantic dedup, then hierarchical balanced sampling within each source), materialised with
  ``shard --selection``;
* **random**: ``shard --target-count n`` per source (the tool's seeded uniform subsample) to the curated sizes.

Each subset trains the demo's tiny ViT (the ``tiny`` config, DINO + iBOT + KoLeo) for the same steps with the same
seed; the teacher is then read by weighted kNN (k = 20) with the demo's balanced train sets (1800 frames) as memory
on the demo's validation set (450 frames), per class and as the mean over classes (a balanced score).
"""
from __future__ import annotations

import argparse
import dataclasses
import json
import time
from pathlib import Path

import numpy as np
import torch
import yaml

from _demo_data import demo_sets
from bench_curate_depth import holes
from defm_data.convert.converter import option, register
from defm_data.convert.engine import ConvertSpec, convert
from defm_data.convert.sources.synth import SHAPES, Frame, render
from defm_data.converters.synthetic import Synthetic, SyntheticOptions
from defm_data.curate.config import CurateConfig
from defm_data.curate.run import run_curate
from defm_data.demo import REGIMES, TINY_OVERRIDES
from defm_data.eval.embed import labelled_images, set_labels
from defm_data.eval.embed_store import embed_mixture
from defm_data.eval.knn import knn_predictions
from defm_data.models.loading import load_encoder
from defm_data.sets.setops import build_set
from defm_data.train.config import img_size, load_config
from defm_data.train.data import pretrain_loader
from defm_data.train.knn_monitor import embed
from defm_data.train.trainer import train


@dataclasses.dataclass
class OneClassOptions(SyntheticOptions):
    label: int = option(0, "the dominant object's class of every frame")
    copies: int = option(2, "near-copies after each frame (2 mm of noise, 5 % holes)")


@register
class OneClass(Synthetic):
    """The demo's renderer with the dominant object's class fixed, each frame followed by near-copies of it."""
    name = "bench_one_class"
    Options = OneClassOptions
    options: OneClassOptions

    def items(self) -> list[str]:
        return [f"{i:08d}_{self._regime(i // (1 + self.options.copies))}"
                for i in range(self.options.count * (1 + self.options.copies))]

    def frame(self, index: int, regime: str) -> Frame:
        o = self.options
        base, copy = divmod(index, 1 + o.copies)
        f = render(o.seed, regime, base, width=o.width, height=o.height, artifacts=o.artifacts, label=o.label)
        if not copy:
            return f
        rng = np.random.default_rng([o.seed, base, copy])
        d = holes(np.where(f.depth > 0, f.depth + rng.normal(0, 0.002, f.depth.shape), 0).astype(np.float32), rng)
        return dataclasses.replace(f, depth=d, seg=np.where(d > 0, f.seg, 255).astype(np.uint8))


def unbalanced_pool(data: Path, work: Path, extra: int, copies: int) -> tuple[dict, dict[str, list[Path]]]:
    sets, _ = demo_sets(data)
    paths = {}
    for i, (regime, s) in enumerate(zip(REGIMES, sets)):
        out = work / "extra" / regime
        if not (out / "manifest.json").exists():
            convert(ConvertSpec(source="bench_one_class", root=None, out=str(out), samples_per_shard=200,
                                options={"count": extra, "copies": copies, "seed": 500 + i, "regime": regime}),
                    progress=False)
        paths[regime] = [s, out]
    mixture = {"seed": 0, "sources": [{"name": r, "path": [str(p) for p in ps], "weight": 1.0}
                                      for r, ps in paths.items()]}
    return mixture, paths


def class_counts(sets: list[Path]) -> np.ndarray:
    labels = [lab for s in sets for lab in set_labels(s)]
    return np.bincount(np.asarray(labels, np.int64), minlength=len(SHAPES))


def curated_subset(mixture: dict, paths: dict[str, list[Path]], work: Path, name: str, embeddings: str,
                   eps: float, target: int) -> dict[str, Path]:
    """The pool curated with ``embeddings`` and materialised, one set per source under work/name."""
    root = work / name
    sel = root / "selection"
    if not (sel / "selection.json").exists():
        t0 = time.perf_counter()
        meta, _ = run_curate(mixture, str(embeddings), sel, CurateConfig(dedup_eps=eps, target_count=target),
                             progress=False)
        print(f"{name}: curate {time.perf_counter() - t0:.1f} s, kept {meta['counts']['kept']}, dropped "
              f"{meta['counts']['by_reason']}")
    out = {}
    for src, ps in paths.items():
        out[src] = root / "curated" / src
        if not (out[src] / "manifest.json").exists():
            build_set([str(p) for p in ps], out[src], name=src, selection=str(sel))
    return out


def random_subset(paths: dict[str, list[Path]], work: Path, sizes: dict[str, int]) -> dict[str, Path]:
    """A seeded uniform subsample of each source of the pool (``shard --target-count``), ``sizes`` samples each."""
    root = work / ("random_" + "_".join(str(sizes[s]) for s in paths))
    out = {}
    for src, ps in paths.items():
        out[src] = root / src
        if not (out[src] / "manifest.json").exists():
            build_set([str(p) for p in ps], out[src], name=src, target_count=sizes[src], seed=0)
    return out


def num_samples(d: Path) -> int:
    return int(json.loads((d / "manifest.json").read_text())["num_samples"])


def per_class_knn(run: Path, memory: list[Path], val: Path, size: int) -> np.ndarray:
    enc = load_encoder(run)
    mem_x, mem_y = labelled_images(memory, size, enc.preset)
    val_x, val_y = labelled_images([val], size, enc.preset)
    mf, _ = embed(enc.model, (mem_x, mem_y), device=torch.device("cpu"))
    vf, _ = embed(enc.model, (val_x, val_y), device=torch.device("cpu"))
    pred = knn_predictions(mf, mem_y, vf, num_classes=len(SHAPES))[:, 0].numpy()
    y = val_y.numpy()
    return np.asarray([100.0 * float((pred[y == c] == c).mean()) for c in range(len(SHAPES))])


def pretrain(sets: dict[str, Path], out: Path, iters: int, seed: int) -> Path:
    if (out / "bench_done.txt").exists():
        return out
    cfg = load_config("tiny", TINY_OVERRIDES + [f"optim.iterations={iters}", f"optim.warmup_iters={max(iters // 10, 1)}",
                                                "train.knn_every=1000000000", f"train.seed={seed}"])
    mixture = {"seed": seed, "sources": [{"name": n, "path": str(p), "weight": 1.0} for n, p in sets.items()]}
    torch.manual_seed(seed)
    t0 = time.perf_counter()
    train(cfg, pretrain_loader(mixture), out, False, None, progress=True)
    (out / "bench_done.txt").write_text(f"{time.perf_counter() - t0:.0f} s\n")
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--data", type=Path, default=Path("demo_out"), help="a `make demo` output (sets/...)")
    ap.add_argument("--work", type=Path, default=Path("/tmp/bench-curate"))
    ap.add_argument("--extra", type=int, default=200, help="class-0 renders added to each source")
    ap.add_argument("--copies", type=int, default=2, help="near-copies of each of them")
    ap.add_argument("--target", type=int, default=1800, help="samples the curated (and random) subsets keep")
    ap.add_argument("--eps", type=float, default=0.01, help="the thumbnail's dedup ε")
    ap.add_argument("--encoder", default=None, help="also curate with this encoder's embeddings (load_encoder)")
    ap.add_argument("--encoder-eps", type=float, default=0.01, help="the encoder's dedup ε")
    ap.add_argument("--iters", type=int, default=200)
    ap.add_argument("--seeds", type=int, nargs="+", default=[0])
    ap.add_argument("--threads", type=int, default=1)
    a = ap.parse_args()
    torch.set_num_threads(a.threads)
    train_sets, val = demo_sets(a.data)
    mixture, paths = unbalanced_pool(a.data, a.work, a.extra, a.copies)
    pool = class_counts([p for ps in paths.values() for p in ps])
    print(f"pool: {int(pool.sum())} frames, per class {pool.tolist()}")
    embedders = [("thumbnail", "thumbnail", a.eps)] + ([("encoder", a.encoder, a.encoder_eps)] if a.encoder else [])
    subsets: list[tuple[str, str, dict[str, Path]]] = []  # (label, run name, sets)
    for name, model, eps in embedders:
        store = a.work / f"emb_{name}"
        if not (store / "manifest.json").exists():
            t0 = time.perf_counter()
            embed_mixture(mixture, model, store, progress=False)
            print(f"{name}: embed {time.perf_counter() - t0:.1f} s")
        curated = curated_subset(mixture, paths, a.work, name, str(store), eps, a.target)
        subsets.append((f"curated ({name}, ε {eps:g})", f"curated_{name}", curated))
        rnd = random_subset(paths, a.work, {s: num_samples(d) for s, d in curated.items()})
        if all(rnd != other for *_, other in subsets):  # the same sizes draw the same random subset
            subsets.append(("random", rnd[REGIMES[0]].parent.name, rnd))
    rows: list[tuple[str, int, np.ndarray, np.ndarray]] = []
    for label, tag, sets in subsets:
        counts = class_counts(list(sets.values()))
        for seed in a.seeds:
            run = pretrain(sets, a.work / "runs" / f"{tag}_{a.iters}_{seed}", a.iters, seed)
            acc = per_class_knn(run, train_sets, val, img_size(load_config("tiny")))
            rows.append((label, seed, counts, acc))
            print(f"{label}, seed {seed}: mean {acc.mean():.1f}; per class {np.round(acc, 1).tolist()}")
    print(f"\nkNN top-1 per class (%), teacher after {a.iters} steps; memory: the demo's balanced train sets "
          f"(1800), eval: its validation set ({sum(1 for _ in set_labels(val))})")
    print("| subset | samples | seed | class-0 share | " + " | ".join(SHAPES) + " | mean over classes |")
    print("| --- | ---: | ---: | ---: | " + "---: | " * len(SHAPES) + "---: |")
    for label, seed, counts, acc in rows:
        print(f"| {label} | {int(counts.sum())} | {seed} | {counts[0] / counts.sum():.2f} | "
              + " | ".join(f"{x:.1f}" for x in acc) + f" | **{acc.mean():.1f}** |")


if __name__ == "__main__":
    main()
