"""``defm-data train``: DINOv2-style pretraining on a mixture (single process, or under torchrun)."""
from __future__ import annotations

from pathlib import Path
from typing import List, Optional

import typer


def train(config: str = typer.Option("tiny", help="packaged config (tiny, vits14, vitl14) or a YAML path"),
          data: str = typer.Option(..., help="mixture YAML, or a set directory (or a URL)"),
          out: Path = typer.Option(..., "--out", help="run directory (resumes when it holds a checkpoint)"),
          knn_train: Optional[List[str]] = typer.Option(None, help="labelled set(s) for the kNN monitor (train)"),
          knn_val: Optional[List[str]] = typer.Option(None, help="labelled set(s) for the kNN monitor (val)"),
          knn_limit: Optional[int] = typer.Option(None, help="at most N images per kNN set"),
          max_steps: Optional[int] = typer.Option(None, help="stop after this many steps (the schedule is kept)"),
          resume: bool = typer.Option(True, help="resume from the latest checkpoint in --out"),
          progress: bool = typer.Option(True, help="show a progress bar"),
          overrides: Optional[List[str]] = typer.Argument(None, help="config overrides key=value, e.g. "
                                                                     "optim.iterations=500 data.preset=defm")) -> None:
    """Pretrain a ViT with DINO + iBOT + KoLeo (Sinkhorn-Knopp teacher, EMA). Works on CPU (gloo) and CUDA; run
    multi-process with `torchrun --nproc-per-node N -m defm_data.cli train ...`. Checkpoints resume exactly; the
    teacher backbone is exported as safetensors + config under OUT/export/."""
    from ..eval.embed import labelled_images
    from ..train.config import ConfigError, img_size, load_config
    from ..train.data import pretrain_loader
    from ..train.trainer import train as run_train

    try:
        cfg = load_config(config, overrides or [])
    except (ConfigError, FileNotFoundError) as e:
        typer.echo(f"error: {e}", err=True)
        raise typer.Exit(2)
    knn = None
    if knn_train or knn_val:
        if not (knn_train and knn_val):
            typer.echo("error: give both --knn-train and --knn-val", err=True)
            raise typer.Exit(2)
        preset = (cfg.get("data") or {}).get("preset") or "paper"
        size = img_size(cfg)
        knn = {"train": labelled_images(knn_train, size, preset, knn_limit),
               "val": labelled_images(knn_val, size, preset, knn_limit)}
    summary = run_train(cfg, pretrain_loader(str(data)), out, resume, knn, max_steps=max_steps, progress=progress)
    typer.echo(f"{summary.iteration}/{summary.total_iterations} iterations, {summary.iters_per_s:.2f} it/s")
    for r in summary.knn:
        typer.echo(f"  iter {r.iter:6d}  teacher kNN top-1 {r.knn_top1:.1f}  top-5 {r.knn_top5:.1f}")
    typer.echo(f"run directory: {out}")
