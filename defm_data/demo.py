"""``make demo``: the main job on the embedded default, end to end, with nothing but this repository.

Generates the synthetic sets (three metric regimes + a validation set), converts and verifies them, writes a
preview, and prints a summary; the later stages (stats, pretraining, distillation, evaluation) follow.
"""
from __future__ import annotations

import argparse
import shutil
import time
from pathlib import Path

from .engine import ConvertSpec, convert
from .preview import preview_grid
from .reader import iter_samples
from .stats import compute_stats
from .verify import verify_set

REGIMES = ("tabletop", "rooms", "outdoor")
MIXTURE_FILE = Path(__file__).resolve().parents[1] / "manifests" / "demo.yaml"


def step(title: str) -> float:
    print(f"\n== {title}", flush=True)
    return time.perf_counter()


def make_sets(out: Path, per_regime: int, val_count: int, workers: int) -> dict[str, Path]:
    sets = {}
    for i, regime in enumerate(REGIMES):
        sets[regime] = out / "sets" / regime
        spec = ConvertSpec(source="synthetic", root=None, out=str(sets[regime]),
                           options={"count": per_regime, "seed": 100 + i, "regime": regime, "split": "train"},
                           samples_per_shard=200)
        s = convert(spec, workers=workers, overwrite=True, progress=True)
        print(f"  {regime:9s} {s.num_samples} samples, {s.total_bytes / 1e6:.1f} MB, {s.seconds:.1f} s")
    sets["val"] = out / "sets" / "val"
    spec = ConvertSpec(source="synthetic", root=None, out=str(sets["val"]),
                       options={"count": val_count, "seed": 999, "regime": "all", "split": "val"}, samples_per_shard=200)
    s = convert(spec, workers=workers, overwrite=True, progress=True)
    print(f"  {'val':9s} {s.num_samples} samples, {s.total_bytes / 1e6:.1f} MB, {s.seconds:.1f} s")
    return sets


def demo_mixture(out: Path) -> dict:
    """manifests/demo.yaml with its set paths pointed at ``out`` (the file assumes ``demo_out``)."""
    import yaml

    mix = yaml.safe_load(MIXTURE_FILE.read_text())
    mix.pop("root", None)
    for s in mix["sources"]:
        s["path"] = str(out / "sets" / s["name"])
    return mix


def main(argv: list[str] | None = None) -> None:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--out", type=Path, default=Path("demo_out"))
    ap.add_argument("--per-regime", type=int, default=600)
    ap.add_argument("--val", type=int, default=450)
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument("--fresh", action="store_true", help="delete --out first")
    args = ap.parse_args(argv)
    if args.fresh and args.out.exists():
        shutil.rmtree(args.out)
    args.out.mkdir(parents=True, exist_ok=True)
    t_all = time.perf_counter()

    t = step("1. generate + convert the synthetic sets (tabletop 0.2-1.5 m, rooms 1-10 m, outdoor 5-100 m)")
    sets = make_sets(args.out, args.per_regime, args.val, args.workers)
    print(f"  done in {time.perf_counter() - t:.1f} s")

    t = step("2. verify every set (recount, rehash, decode)")
    for name, d in sets.items():
        rep = verify_set(d)
        print(f"  {name:9s} {'OK' if rep.ok else 'FAILED'}: {rep.shards_checked} shards, {rep.samples_checked} samples")
        if not rep.ok:
            raise SystemExit("\n".join(rep.problems))
    print(f"  done in {time.perf_counter() - t:.1f} s")

    t = step("3. preview")
    samples = []
    for regime in REGIMES:
        it = iter_samples(sets[regime])
        samples += [next(it) for _ in range(4)]
    p = preview_grid(samples, args.out / "preview.png", n=12, cols=4)
    print(f"  wrote {p}")

    t = step("4. dataset statistics of the demo mixture (manifests/demo.yaml, paper preset)")
    mixture = demo_mixture(args.out)
    st = compute_stats(mixture, args.out / "stats.json", preset="paper", mode="pixels", progress=False)
    print("  mean " + ", ".join(f"{v:.4f}" for v in st["mean"]) + "   std " + ", ".join(f"{v:.4f}" for v in st["std"]))
    print(f"  wrote {args.out / 'stats.json'} and {args.out / 'stats.png'} ({time.perf_counter() - t:.1f} s)")

    print(f"\n== summary ({time.perf_counter() - t_all:.0f} s)")
    from .inspect_set import summary_lines

    for name, d in sets.items():
        lines = summary_lines(d)
        print(f"  {name}: " + lines[2].split("    ", 1)[-1].strip())


if __name__ == "__main__":
    main()
