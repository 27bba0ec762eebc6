"""The demo's sets and the demo's tiny ViT pretrained on them, for the benchmarks that need labelled depth or a
trained encoder (``bench_pretrain_knn``, ``bench_curate_depth``, ``bench_curate_downstream``)."""
from __future__ import annotations

from pathlib import Path

from defm_data.demo import REGIMES, demo_mixture
from defm_data.demo import main as demo_main


def demo_sets(data: Path) -> tuple[list[Path], Path]:
    """The demo's three train sets and its validation set in ``data`` (a ``make demo`` output), generated there
    with ``--data-only`` when missing."""
    sets = [data / "sets" / r for r in REGIMES]
    val = data / "sets" / "val"
    if not all((s / "manifest.json").exists() for s in sets + [val]):
        print(f"generating the demo sets in {data} (make demo's data steps)")
        demo_main(["--out", str(data), "--data-only"])
    return sets, val


def tiny_encoder(data: Path, out: Path, iters: int) -> Path:
    """The demo's pretraining (the ``tiny`` ViT, DINO + iBOT + KoLeo on the demo mixture) for ``iters`` steps into
    ``out``; a finished run there of the same length is reused."""
    from defm_data.demo import pretrain

    done = out / "bench_iters.txt"
    if done.exists() and done.read_text().strip() == str(iters):
        return out
    sets, val = demo_sets(data)
    run = pretrain(out, demo_mixture(data), sets, val, iters)
    print("tiny ViT pretrained: " + ", ".join(f"iter {r.iter} kNN top-1 {r.knn_top1:.1f}" for r in run.knn))
    done.write_text(f"{iters}\n")
    return out
