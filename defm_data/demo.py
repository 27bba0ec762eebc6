"""``make demo``: the main job on the embedded default, end to end, with nothing but this repository.

Generates the synthetic sets (three metric regimes + a validation set), converts and verifies them, writes a
preview, and prints a summary; the later stages (stats, curation in an embedding space, the HTML report and a
Rerun recording, pretraining, distillation, evaluation) follow. The curation's selection is shown in the report;
training uses the full sets (the selection is what a user would stream with ``selection:``).
"""
from __future__ import annotations

import argparse
import shutil
import time
from pathlib import Path
from typing import Any

from .convert.engine import ConvertSpec, convert
from .errors import DefmError
from .malloc import keep_freed_memory
from .report.build import build_report
from .sets.preview import preview_grid
from .sets.reader import iter_samples
from .sets.stats import compute_stats
from .sets.verify import verify_set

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


#: what the demo writes at the top of its output folder; a folder that holds anything else is not the demo's own
DEMO_NAMES = frozenset({"sets", "pretrain", "distill", "features", "preview.png", "stats.json", "stats.png",
                        "pca.png", "report.html", "demo.rrd", "embeddings", "selection"})
#: the demo's curation: thumbnails, copies and near-copies out (a small ε), then a balanced two thirds
CURATE_EPS = 0.005
CURATE_FRACTION = 2 / 3


class DemoOutputError(DefmError):
    """An output folder that holds files the demo did not write: the demo overwrites and deletes in its folder."""


def claim_output(out: Path, fresh: bool) -> None:
    """Make ``out`` the demo's folder: new, or holding nothing but what the demo writes (:data:`DEMO_NAMES`).

    The demo replaces its sets and runs in there, and ``fresh`` empties it first, so a folder with anything else in
    it is refused untouched rather than have files the demo did not write overwritten or deleted.
    """
    if out.is_symlink() or (out.exists() and not out.is_dir()):
        raise DemoOutputError(f"{out}: is a link or a file, not a folder of the demo's own; choose another --out")
    if out.exists():
        foreign = sorted(p.name for p in out.iterdir() if p.name not in DEMO_NAMES)
        if foreign:
            shown = ", ".join(foreign[:5]) + (f" and {len(foreign) - 5} more" if len(foreign) > 5 else "")
            raise DemoOutputError(f"{out}: holds {shown}, which the demo does not write; choose another --out")
        if fresh:
            for p in out.iterdir():
                if p.is_dir() and not p.is_symlink():
                    shutil.rmtree(p)
                else:
                    p.unlink()  # a link is removed, never followed
    out.mkdir(parents=True, exist_ok=True)


def main(argv: list[str] | None = None) -> None:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--out", type=Path, default=Path("demo_out"))
    ap.add_argument("--per-regime", type=int, default=600)
    ap.add_argument("--val", type=int, default=450)
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument("--fresh", action="store_true",
                    help="empty --out first (a folder holding anything the demo does not write is refused)")
    ap.add_argument("--train-iters", type=int, default=200)
    ap.add_argument("--distill-iters", type=int, default=80)
    ap.add_argument("--data-only", action="store_true", help="stop after the data steps")
    args = ap.parse_args(argv)
    keep_freed_memory()  # as every defm-data command does (malloc.py)
    try:
        claim_output(args.out, args.fresh)
    except DemoOutputError as e:
        raise SystemExit(f"error: {e}") from None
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

    t = step("4b. curation in an embedding space (thumbnails): dedup, the validation set's neighbours out, balance")
    selection = curate_demo(args.out, mixture, sets["val"])
    print(f"  ({time.perf_counter() - t:.1f} s)")

    t = step("4c. seeing the sets: the HTML report of the mixture and a Rerun recording")
    rep = build_report(mixture, args.out / "report.html", stats=args.out / "stats.json", selection=selection,
                       progress=False, title="the demo mixture (manifests/demo.yaml)")
    print(f"  wrote {rep.out} ({rep.bytes / 1e6:.1f} MB, {rep.grid} samples drawn, {rep.seconds:.1f} s)")
    try:
        from .report.view import write_recording

        rec = write_recording(mixture, args.out / "demo.rrd", limit=50, progress=False)
        print(f"  wrote {rec.out} ({sum(rec.frames.values())} frames); open it with `rerun {rec.out}`")
    except DefmError as e:  # rerun-sdk is an optional extra
        print(f"  no recording: {e}")

    if args.data_only:
        print(f"\n== done ({time.perf_counter() - t_all:.0f} s; --data-only)")
        return
    import torch

    torch.manual_seed(0)
    train_sets = [sets[r] for r in REGIMES]

    t = step(f"5. pretrain the tiny ViT (DINO + iBOT + KoLeo, Sinkhorn-Knopp) for {args.train_iters} iterations")
    run = pretrain(args.out / "pretrain", mixture, train_sets, sets["val"], args.train_iters)
    for r in run.knn:
        print(f"  iter {r.iter:5d}  teacher kNN top-1 {r.knn_top1:5.1f}  top-5 {r.knn_top5:5.1f}")
    print(f"  {run.iters_per_s:.2f} it/s, {time.perf_counter() - t:.0f} s; export {run.export}")

    t = step(f"6. distil the teacher into a small ResNet-18 + BiFPN for {args.distill_iters} iterations")
    dist = distil(args.out / "distill", args.out / "pretrain", mixture, train_sets, sets["val"], args.distill_iters)
    print(f"  {time.perf_counter() - t:.0f} s; export {dist.export}")

    t = step("7. evaluate frozen encoders on the synthetic validation set (shape classes; seg = per-pixel shapes)")
    rows = evaluate(args.out, train_sets, sets["val"], dist.export)
    from .eval import format_eval_table

    print(format_eval_table(rows))
    print(f"  ({time.perf_counter() - t:.0f} s)")

    t = step("8. PCA of the teacher's patch features")
    from .eval.pca import run_pca
    from .models.loading import load_encoder

    res = run_pca(load_encoder(args.out / "pretrain"), [str(sets["val"])], args.out / "pca.png", count=8)
    print(f"  wrote {res['out']} ({time.perf_counter() - t:.0f} s)")
    print(f"\n== done in {time.perf_counter() - t_all:.0f} s: {args.out}/report.html, preview.png, stats.png, pca.png")


def curate_demo(out: Path, mixture: dict, val: Path) -> Path:
    """``defm-data embed --model thumbnail`` of the mixture and the validation set (one store), then ``defm-data
    curate`` of the mixture against the validation set; prints the selection's counts by reason."""
    from .curate.config import CurateConfig
    from .curate.run import run_curate
    from .eval.embed_store import embed_mixture

    stored = {"sources": [{"name": s["name"], "path": s["path"], "weight": 1.0} for s in mixture["sources"]]
              + [{"name": "val", "path": str(val), "weight": 1.0}]}
    embed_mixture(stored, "thumbnail", out / "embeddings", overwrite=True, progress=False)
    cfg = CurateConfig(dedup_eps=CURATE_EPS, target_fraction=CURATE_FRACTION)
    meta, _ = run_curate(mixture, str(out / "embeddings"), out / "selection", cfg, against=[str(val)],
                         overwrite=True, progress=False)
    c = meta["counts"]
    print(f"  selection: kept {c['kept']} of {c['total']}" + "".join(
        f"; {reason} {n}" for reason, n in sorted(c["by_reason"].items())) + f" (ε {CURATE_EPS}, against val); "
        f"wrote {out / 'selection'}")
    return out / "selection"


TINY_OVERRIDES = ["train.log_every=25", "train.checkpoint_every=1000000"]


def pretrain(out: Path, mixture: dict, train_sets: list[Path], val: Path, iters: int) -> Any:
    from .eval.embed import labelled_images
    from .train.config import img_size, load_config
    from .train.data import pretrain_loader
    from .train.trainer import train

    shutil.rmtree(out, ignore_errors=True)  # the demo starts from scratch: never resume an older demo's run
    every = max(iters // 2, 1)
    cfg = load_config("tiny", TINY_OVERRIDES + [f"optim.iterations={iters}", f"train.knn_every={every}",
                                                f"optim.warmup_iters={max(iters // 10, 1)}"])
    size = img_size(cfg)
    knn = {"train": labelled_images(train_sets, size, "paper"), "val": labelled_images([val], size, "paper")}
    return train(cfg, pretrain_loader(mixture), out, True, knn, progress=True)


def distil(out: Path, teacher: Path, mixture: dict, train_sets: list[Path], val: Path, iters: int) -> Any:
    from .train.distill import distill, load_distill_config, mixture_loader

    shutil.rmtree(out, ignore_errors=True)
    cfg = load_distill_config("distill_tiny", [
        "students=[{name: resnet18, width_mult: 0.5}]", f"optim.iterations={iters}",
        f"optim.warmup_iters={max(iters // 10, 1)}", "train.knn_every=1000000", "train.checkpoint_every=1000000",
        "train.log_every=25"])
    cfg["teacher"]["path"] = str(teacher)
    s = distill(cfg, mixture_loader(mixture), out, progress=True)
    (student,) = s.students.values()
    return student


def evaluate(out: Path, train_sets: list[Path], val: Path, student_export: str) -> list[Any]:
    from .eval import FeatureOptions, evaluate_encoder, feature_similarity
    from .models.checkpoints import pretrain_vit_config
    from .models.encoder import Encoder
    from .models.loading import load_encoder
    from .models.registry import create_model
    from .models.vit import build_vit
    from .train.config import load_config

    teacher = load_encoder(out / "pretrain")
    torch_seed_model = build_vit(pretrain_vit_config(load_config("tiny"), drop_path=0.0))
    models = [
        ("ViT-tiny/14, random init", Encoder(torch_seed_model.eval(), name="vit random", preset=teacher.preset)),
        ("ViT-tiny/14, pretrained (teacher)", teacher),
        ("ResNet-18x0.5+BiFPN, random init",
         Encoder(create_model("resnet18", width_mult=0.5).eval(), name="resnet random", preset=teacher.preset)),
        ("ResNet-18x0.5+BiFPN, distilled", load_encoder(student_export)),
    ]
    rows = []
    for name, enc in models:
        size = 112 if enc.kind == "vit" else 128
        rows.append(evaluate_encoder(enc, train_sets, val, name=name, size=size, cache_dir=out / "features",
                                     linear_kwargs={"epochs": 20}, seg_kwargs={"epochs": 5}))
        if enc.kind == "cnn":  # what distillation is for: the student's features follow the teacher's
            sim = feature_similarity(enc, teacher, val, options=FeatureOptions(size=128, cache_dir=out / "features"),
                                     reference_options=FeatureOptions(size=112, cache_dir=out / "features"))
            rows[-1].teacher_cka, rows[-1].teacher_cka_dense = sim.global_cka, sim.dense_cka
            rows[-1].details["teacher_cka"] = sim
    return rows


if __name__ == "__main__":
    main()
