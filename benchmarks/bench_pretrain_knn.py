"""Does the tiny pretraining learn the synthetic shape classes, and how much could the same ViT learn at all?

Run: ``python benchmarks/bench_pretrain_knn.py [--data demo_out] [--iters 300] [--threads 2] [override ...]``

One run prints, side by side, weighted kNN top-1 (k = 20, T = 0.07, cls token, 9 shape classes) on the demo's
validation set, with the demo's three train sets as the kNN memory, for:

* **ssl** — the ``tiny`` config pretrained with DINO + iBOT + KoLeo (the real trainer, stream, multi-crop and masks),
  the teacher at random init (step 0) and at the end;
* **supervised ViT** — the *same* backbone and the same number of steps and batch size, trained with the class
  labels (cross-entropy on the cls token through a linear layer, one augmented global crop per image, AdamW with
  the config's lr, warm-up and cosine): how far labels get this architecture in the same budget;
* **supervised CNN** — a ResNet-18×0.5 student (GroupNorm) trained the same way on 128² crops (a CNN needs a
  multiple of 32): the same budget with a convolutional prior.

The supervised rows are controls, not pretraining methods: they say whether the SSL number is limited by the
objective or by what the architecture can learn from this data in a few CPU minutes. Extra ``key=value`` arguments
are config overrides for the ssl run (e.g. ``dino.koleo_loss_weight=1.0``). ``--data`` is a ``make demo`` output
(``sets/{tabletop,rooms,outdoor,val}``); it is generated there with ``--data-only`` when missing.
"""
from __future__ import annotations

import argparse
import tempfile
import time
from pathlib import Path

import numpy as np
import torch
import torch.nn.functional as F
from torch import nn

from defm_data.data.multicrop import DepthMultiCrop
from _demo_data import demo_sets
from defm_data.demo import demo_mixture
from defm_data.eval.embed import iter_labelled, labelled_images
from defm_data.models.students import create_student
from defm_data.models.vit import build_vit
from defm_data.train.config import img_size, load_config
from defm_data.train.data import pretrain_loader
from defm_data.train.knn_monitor import embed, weighted_knn
from defm_data.train.meta_arch import backbone_config
from defm_data.train.schedules import CosineScheduler
from defm_data.train.trainer import train
from defm_data.data.transforms import Log1p3Transform


def labelled_depths(sets: list[Path]) -> tuple[list[np.ndarray], np.ndarray]:
    samples = [smp for s in sets for smp in iter_labelled(s)]
    return [smp["depth"] for smp in samples], np.asarray([smp["label"] for smp in samples])


class GlobalEmbedding(nn.Module):
    """A CNN student as a module that returns its global embedding (what the kNN monitor's ``embed`` expects)."""

    def __init__(self, cnn: nn.Module):
        super().__init__()
        self.cnn = cnn

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.cnn(x)["global"]


def knn_top1(encoder: nn.Module, knn: dict) -> float:
    ftr, ytr = embed(encoder, knn["train"], device=torch.device("cpu"))
    fva, yva = embed(encoder, knn["val"], device=torch.device("cpu"))
    return weighted_knn(ftr, ytr, fva, yva, num_classes=int(max(ytr.max(), yva.max())) + 1)["top1"]


def supervised(encoder: nn.Module, depths: list[np.ndarray], labels: np.ndarray, knn: dict, cfg: dict,
               crop_size: int, seed: int) -> dict:
    """CE on ``encoder(x)`` through a linear layer; the config's optimiser, lr schedule and global-crop recipe."""
    o, c = cfg["optim"], cfg["crops"]
    iters, warm, batch = int(o["iterations"]), int(o["warmup_iters"]), int(cfg["train"]["batch_size_global"])
    peak = float(o["base_lr"])
    # linear warm-up from peak/warm, reaching peak at step warm - 1, then cosine down to min_lr
    lr = CosineScheduler(peak, float(o["min_lr"]), iters, warmup_iters=warm, start_warmup_value=peak / warm)
    crop = DepthMultiCrop(global_size=crop_size, local_size=crop_size, n_global=1, n_local=0,
                          global_scale=c["global_scale"], transform=Log1p3Transform(cfg["data"]["preset"]))
    with torch.no_grad():
        dim = int(encoder.eval()(knn["val"][0][:1]).shape[1])
    head = nn.Linear(dim, int(labels.max()) + 1)
    params = list(encoder.parameters()) + list(head.parameters())
    opt = torch.optim.AdamW(params, lr=peak, weight_decay=float(o["weight_decay"]))
    rng = np.random.default_rng(seed)
    before = knn_top1(encoder, knn)
    encoder.train()
    t0 = time.perf_counter()
    for it in range(iters):
        for g in opt.param_groups:
            g["lr"] = lr(it)
        idx = rng.choice(len(depths), batch, replace=False)
        x = torch.stack([crop(depths[i], rng)["global"][0] for i in idx])
        loss = F.cross_entropy(head(encoder(x)), torch.from_numpy(labels[idx]).long())
        opt.zero_grad(set_to_none=True)
        loss.backward()
        torch.nn.utils.clip_grad_norm_(params, float(o["clip_grad"]))
        opt.step()
    seconds = time.perf_counter() - t0
    return {"before": before, "after": knn_top1(encoder, knn), "seconds": seconds, "its": iters / seconds}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--data", type=Path, default=Path("demo_out"), help="a `make demo` output directory")
    ap.add_argument("--iters", type=int, default=300)
    ap.add_argument("--threads", type=int, default=0, help="torch threads (0: torch's default)")
    ap.add_argument("--control-iters", type=int, default=0, help="steps of the supervised controls (0: --iters)")
    ap.add_argument("--skip-controls", action="store_true", help="only the ssl run")
    ap.add_argument("--skip-ssl", action="store_true", help="only the supervised controls")
    ap.add_argument("overrides", nargs="*", help="config overrides for the ssl run, key=value")
    args = ap.parse_args()
    if args.threads:
        torch.set_num_threads(args.threads)
    sets, val = demo_sets(args.data)
    it = args.iters
    cfg = load_config("tiny", [f"optim.iterations={it}", f"optim.warmup_iters={max(it // 10, 1)}",
                               f"train.knn_every={max(it // 4, 1)}", "train.checkpoint_every=1000000000",
                               "train.log_every=1000000000"] + args.overrides)
    size = img_size(cfg)
    preset = cfg["data"]["preset"]
    knn = {"train": labelled_images(sets, size, preset), "val": labelled_images([val], size, preset)}
    rows = []
    if not args.skip_ssl:
        with tempfile.TemporaryDirectory() as tmp:
            t0 = time.perf_counter()
            s = train(cfg, pretrain_loader(demo_mixture(args.data)), Path(tmp) / "ssl", False, knn, progress=True)
        curve = ", ".join(f"{r.iter}: {r.knn_top1:.1f}" for r in s.knn)
        rows.append((f"ssl tiny (DINO+iBOT+KoLeo), teacher, {it} steps", s.knn[0].knn_top1,
                     s.knn[-1].knn_top1, time.perf_counter() - t0, s.iters_per_s))
        print(f"ssl kNN curve (iteration: top-1): {curve}")
    if not args.skip_controls:
        depths, labels = labelled_depths(sets)
        seed = int(cfg["train"]["seed"])
        ctl = args.control_iters or it
        ccfg = load_config(cfg, [f"optim.iterations={ctl}", f"optim.warmup_iters={max(ctl // 10, 1)}"])
        torch.manual_seed(seed)
        vit = build_vit(backbone_config(ccfg))
        r = supervised(vit, depths, labels, knn, ccfg, size, seed)
        rows.append((f"supervised ViT (same backbone, labels), {ctl} steps", r["before"], r["after"], r["seconds"],
                     r["its"]))
        knn128 = {"train": labelled_images(sets, 128, preset), "val": labelled_images([val], 128, preset)}
        torch.manual_seed(seed)
        cnn = GlobalEmbedding(create_student("resnet18", width_mult=0.5))
        r = supervised(cnn, depths, labels, knn128, ccfg, 128, seed)
        rows.append((f"supervised ResNet-18x0.5 (128 px, labels), {ctl} steps", r["before"], r["after"],
                     r["seconds"], r["its"]))
    print(f"\nkNN top-1 on the synthetic shape classes ({len(knn['val'][1])} val, {len(knn['train'][1])} train), "
          f"batch {cfg['train']['batch_size_global']}, {torch.get_num_threads()} threads")
    print("| model | init | trained | gain | seconds | it/s |\n| --- | --- | --- | --- | --- | --- |")
    for name, a, b, sec, its in rows:
        print(f"| {name} | {a:.1f} | {b:.1f} | {b - a:+.1f} | {sec:.0f} | {its:.2f} |")


if __name__ == "__main__":
    main()
