"""Model-side commands: distill, embed, eval (knn / linear / seg), pca, bench models. Training is in train_cmd."""
from __future__ import annotations

import json
import os
from pathlib import Path
from typing import Any, List, Optional

import typer

from ..errors import DefmError

eval_app = typer.Typer(help="Judge a frozen encoder: weighted kNN, linear probe, linear segmentation probe.",
                       no_args_is_help=True)
bench_app = typer.Typer(help="Benchmarks on the device at hand.", no_args_is_help=True)

_MODEL_HELP = ("an encoder: a run directory or export of ours, a released DeFM .pth, or a registry name "
               "(random init, e.g. vit_small14, resnet18)")


def _fail(msg: str, code: int = 2) -> None:
    typer.echo(f"error: {msg}", err=True)
    raise typer.Exit(code)


def _encoder(model: str, checkpoint: Optional[Path], preset: Optional[str], device: str) -> Any:
    from ..models.exports import EncoderLoadError
    from ..models.loading import load_encoder

    try:
        return load_encoder(model, checkpoint=checkpoint, preset=preset, device=device)
    except (EncoderLoadError, FileNotFoundError, ValueError) as e:
        _fail(str(e))


def _sets(values: List[str]) -> Any:
    return [str(v) for v in values] if len(values) > 1 else str(values[0])


def _print_result(result: Any, keys: tuple[str, ...], out_json: Optional[Path]) -> None:
    res = result.to_dict() if hasattr(result, "to_dict") else dict(result)
    typer.echo("  ".join(f"{k} {res[k]:.2f}" if isinstance(res.get(k), float) else f"{k} {res.get(k)}"
                         for k in keys if k in res))
    if out_json is not None:
        out_json.parent.mkdir(parents=True, exist_ok=True)
        out_json.write_text(json.dumps(res, indent=1, default=str) + "\n")
        typer.echo(f"wrote {out_json}")


def register(app: typer.Typer) -> None:
    app.add_typer(eval_app, name="eval")
    app.add_typer(bench_app, name="bench")
    app.command()(distill)
    app.command()(embed)
    app.command()(pca)


def distill(teacher: str = typer.Option(..., help="teacher: our run dir / export / checkpoint, or a released .pth"),
            students: Optional[str] = typer.Option(None, help="comma-separated student names (default: the config's)"),
            data: Optional[str] = typer.Option(None, help="mixture YAML or set directory (or a URL) to distil on"),
            out: Path = typer.Option(..., "--out", help="run directory (resumes when it holds a checkpoint)"),
            config: str = typer.Option("distill_tiny", help="packaged config name (distill_tiny, distill_vitl14) "
                                                            "or a YAML path"),
            teacher_model: Optional[str] = typer.Option(None, help="release model name for a bare .pth "
                                                                   "(e.g. defm_vit_l14)"),
            knn_train: Optional[str] = typer.Option(None, help="labelled set for the kNN monitor (train side)"),
            knn_val: Optional[str] = typer.Option(None, help="labelled set for the kNN monitor (val side)"),
            max_steps: Optional[int] = typer.Option(None, help="stop after this many steps (the schedule is kept)"),
            resume: bool = typer.Option(True, help="resume from the latest checkpoint in --out"),
            overrides: Optional[List[str]] = typer.Argument(None, help="config overrides key=value")) -> None:
    """Distil a frozen teacher into several students at once (one teacher forward per batch); each student's EMA
    is exported as safetensors + config, loadable with `defm_data.load_encoder`."""
    from ..train.config import ConfigError
    from ..train.distill import distill as run_distill
    from ..train.distill import load_distill_config

    ov = list(overrides or [])
    if students:
        ov.append("students=[" + ",".join(n.strip() for n in students.split(",") if n.strip()) + "]")
    try:
        cfg = load_distill_config(config, ov)
        cfg["teacher"]["path"] = str(teacher)
        if teacher_model:
            cfg["teacher"]["model"] = teacher_model
        if data:
            cfg["data"]["mixture"] = str(data)
        knn = {"train": str(knn_train), "val": str(knn_val)} if knn_train and knn_val else None
        summary = run_distill(cfg, None, out, resume=resume, knn_data=knn, max_steps=max_steps)
    except (ConfigError, FileNotFoundError) as e:
        _fail(str(e))
    for line in distill_summary_lines(summary):
        typer.echo(line)


def distill_summary_lines(summary: Any) -> list[str]:
    """One line per student (parameters, last kNN of its EMA, export) and the run's totals."""
    lines = []
    for sid, s in summary.students.items():
        knn = f"kNN top-1 {s.knn[-1].knn_top1:.1f}  top-5 {s.knn[-1].knn_top5:.1f}" if s.knn else "kNN -"
        lines.append(f"{sid:24s} {s.params / 1e6:7.2f} M params  {knn}  export {s.export}")
    lines.append(f"{summary.iteration}/{summary.total_iterations} iterations, {summary.iters_per_s:.2f} it/s, "
                 f"teacher forwards {summary.teacher_forwards}")
    return lines


def embed(input: str = typer.Argument(..., metavar="INPUT",  # noqa: A002 - the reference says INPUT
                                     help="a set directory, a mixture YAML, or their URL (s3:// gs:// az:// https://)"),
          model: str = typer.Option(..., help=_MODEL_HELP + "; or thumbnail (an encoder-free log-depth descriptor)"),
          checkpoint: Optional[Path] = typer.Option(None, help="weights for a model name"),
          out: Path = typer.Option(..., "--out", help="an embedding store folder; or, for one set, features.parquet "
                                                      "or features.npy (+ .index.parquet)"),
          batch_size: int = typer.Option(64), preset: Optional[str] = typer.Option(None, help="override the preset"),
          size: Optional[int] = typer.Option(None, help="input side (default: the encoder's; thumbnail: 16)"),
          mode: str = typer.Option("resize", help="resize or center_crop"),
          order: Optional[str] = typer.Option(None, help="input order: metres or release (default: the encoder's)"),
          resample: str = typer.Option("nearest", help="metres resampling: nearest or hole_aware"),
          dtype: str = typer.Option("float16", help="store: float16 or float32"),
          device: str = typer.Option("cpu", help="cpu, cuda, cuda:1, ..."),
          workers: int = typer.Option(1, help="store: processes on this machine (this one and N - 1 workers)"),
          part: Optional[str] = typer.Option(None, help="store: only slice i of N (e.g. 0/4) of the shards; the last "
                                                        "part to finish writes the manifest"),
          executor: str = typer.Option("local", help="store: local (processes) or ray"),
          ray_address: Optional[str] = typer.Option(None, help="Ray cluster address (default: RAY_ADDRESS, else a "
                                                               "local Ray)"),
          overwrite: bool = typer.Option(False, help="store: replace a store made with another encoder or for other "
                                                     "sets (only the store's own files are removed)"),
          progress: bool = typer.Option(True, help="show a progress bar")) -> None:
    """Embed every sample of a set or a mixture: an embedding store (one Parquet part per shard, resumable,
    spread over processes, parts or Ray), or for one set a features file."""
    from ..eval.embed import FEATURE_SUFFIXES, embed_set

    if out.suffix in FEATURE_SUFFIXES:
        store_only = {"--workers": workers != 1, "--part": part is not None, "--executor": executor != "local",
                      "--overwrite": overwrite, "--dtype": dtype != "float16"}
        given = [k for k, v in store_only.items() if v]
        if given:
            _fail(f"{out}: {', '.join(given)} apply to an embedding store (an --out folder), not to a features file")
        enc = "thumbnail" if model == "thumbnail" else _encoder(model, checkpoint, None, device)
        res = embed_set(input, enc, out, batch_size=batch_size, preset=preset, size=size, mode=mode, device=device,
                        progress=progress, order=order)
        typer.echo(f"wrote {res['out']}: {res['rows']} × {res['dim']} features ({res['seconds']:.1f} s, "
                   f"{res['skipped']} skipped)")
        return
    from ..eval.embed_store import embed_mixture
    from ..models.exports import EncoderLoadError

    try:
        s = embed_mixture(input, model, out, checkpoint=checkpoint, preset=preset, size=size, mode=mode, order=order,
                          resample=resample, dtype=dtype, batch_size=batch_size, device=device, workers=workers,
                          part=part, executor=executor, ray_address=ray_address or os.environ.get("RAY_ADDRESS"),
                          overwrite=overwrite, progress=progress)
    except (EncoderLoadError, FileNotFoundError, ValueError) as e:
        if isinstance(e, DefmError):
            raise
        _fail(str(e))
    skipped = ", ".join(f"{n} {r}" for r, n in sorted(s.skipped.items())) or "none"
    typer.echo(f"{s.out}: {s.parts_run} parts embedded now, {s.parts_done_before} already done, of "
               f"{s.parts_in_run}{f' in this part (of {s.parts_total})' if s.parts_in_run != s.parts_total else ''}; "
               f"{s.rows_written} rows written, skipped {skipped}, dim {s.dim} ({s.seconds:.1f} s)")
    typer.echo(f"complete: digest {s.digest}" if s.finished else
               "not complete yet: the other parts (--part) have still to run; the last to finish writes the manifest")


def _common_eval(model: str, checkpoint: Optional[Path], preset: Optional[str], device: str) -> Any:
    from ..eval import PRESETS

    if preset is not None and preset not in PRESETS:
        _fail(f"unknown preset {preset!r}; expected one of {PRESETS}")
    # rgb_minmax is an evaluation-only baseline, applied by the eval code, not the encoder
    return _encoder(model, checkpoint, None, device)


@eval_app.command("knn")
def eval_knn(model: str = typer.Option(..., help=_MODEL_HELP), checkpoint: Optional[Path] = typer.Option(None),
             train: List[str] = typer.Option(..., help="labelled train set(s) or URLs (repeatable)"),
             val: List[str] = typer.Option(..., help="labelled val set(s) or URLs (repeatable)"),
             k: int = typer.Option(20), temperature: float = typer.Option(0.07, "--T", help="softmax temperature"),
             preset: Optional[str] = typer.Option(None, help="paper | defm | rgb_minmax (default: the encoder's)"),
             size: int = typer.Option(224), batch_size: int = typer.Option(32), device: str = typer.Option("cpu"),
             cache_dir: Optional[Path] = typer.Option(None, help="feature cache (default ~/.cache/defm-data)"),
             limit: Optional[int] = typer.Option(None, help="use at most N samples per set"),
             out_json: Optional[Path] = typer.Option(None, "--json", help="also write the result here")) -> None:
    """Weighted kNN (DINO's) top-1 / top-5 on cached frozen features."""
    from ..eval.knn import run_knn

    enc = _common_eval(model, checkpoint, preset, device)
    res = run_knn(enc, _sets(train), _sets(val), k=k, T=temperature, preset=preset, size=size,
                  batch_size=batch_size, device=device, cache_dir=cache_dir, limit=limit)
    _print_result(res, ("top1", "top5"), out_json)


@eval_app.command("linear")
def eval_linear(model: str = typer.Option(..., help=_MODEL_HELP), checkpoint: Optional[Path] = typer.Option(None),
                train: List[str] = typer.Option(...), val: List[str] = typer.Option(...),
                preset: Optional[str] = typer.Option(None), size: int = typer.Option(224),
                epochs: int = typer.Option(100), seed: int = typer.Option(0), device: str = typer.Option("cpu"),
                cache_dir: Optional[Path] = typer.Option(None), limit: Optional[int] = typer.Option(None),
                out_json: Optional[Path] = typer.Option(None, "--json")) -> None:
    """Linear classifier on frozen features; a small learning-rate grid chosen on a held-out part of train."""
    from ..eval.linear import run_linear

    enc = _common_eval(model, checkpoint, preset, device)
    res = run_linear(enc, _sets(train), _sets(val), preset=preset, size=size, epochs=epochs, seed=seed,
                     device=device, cache_dir=cache_dir, limit=limit)
    _print_result(res, ("top1", "top5", "lr", "feature"), out_json)


@eval_app.command("seg")
def eval_seg(model: str = typer.Option(..., help=_MODEL_HELP), checkpoint: Optional[Path] = typer.Option(None),
             train: List[str] = typer.Option(...), val: List[str] = typer.Option(...),
             preset: Optional[str] = typer.Option(None), size: int = typer.Option(224),
             epochs: int = typer.Option(20), lr: float = typer.Option(1e-2), seed: int = typer.Option(0),
             device: str = typer.Option("cpu"), cache_dir: Optional[Path] = typer.Option(None),
             limit: Optional[int] = typer.Option(None), out_json: Optional[Path] = typer.Option(None, "--json")) -> None:
    """Linear layer on frozen patch tokens (ViT) / the F/16 map (CNN), upsampled to full resolution; mIoU."""
    from ..eval.seg import run_seg

    enc = _common_eval(model, checkpoint, preset, device)
    res = run_seg(enc, _sets(train), _sets(val), preset=preset, size=size, epochs=epochs, lr=lr, seed=seed,
                  device=device, cache_dir=cache_dir, limit=limit)
    _print_result(res, ("miou", "pixel_acc"), out_json)


def pca(model: str = typer.Option(..., help=_MODEL_HELP), checkpoint: Optional[Path] = typer.Option(None),
        images: List[Path] = typer.Option(..., help="sets, depth files or folders (repeatable)"),
        out: Path = typer.Option(Path("pca.png"), "--out"), count: int = typer.Option(8, help="images to show"),
        divisor: float = typer.Option(1000.0, help="units per metre of integer depth files (100 for cm PNGs)"),
        preset: Optional[str] = typer.Option(None), size: int = typer.Option(224),
        threshold: float = typer.Option(0.0, help="PC1 threshold (in std) separating the background"),
        remove_background: bool = typer.Option(True), device: str = typer.Option("cpu")) -> None:
    """First three PCA components of patch features as RGB (fit once across the batch), background removed."""
    from ..eval.pca import run_pca

    enc = _common_eval(model, checkpoint, preset, device)
    res = run_pca(enc, [str(i) for i in images], out, preset=preset, size=size, count=count, divisor=divisor,
                  threshold=threshold, remove_background=remove_background, device=device)
    typer.echo(f"wrote {res['out']}: {len(res['images'])} images, patch grid {res['grid']}, "
               f"foreground {res['foreground_fraction']:.0%}")


@bench_app.command("models")
def bench_models_cmd(families: Optional[List[str]] = typer.Option(None, help="vit, resnet, regnet, efficientnet"),
                     models: Optional[List[str]] = typer.Option(None, help="specific model names"),
                     batch_sizes: Optional[List[int]] = typer.Option(None, help="default 128 and 1 on CUDA, "
                                                                                 "8 and 1 on CPU"),
                     image_size: int = typer.Option(224), device: str = typer.Option("auto"),
                     repeats: int = typer.Option(5), width_mult: float = typer.Option(1.0)) -> None:
    """Parameters, GFLOPs at 224², latency and memory per batch size for every model family (the paper's
    inference-time table, on your hardware)."""
    from ..eval.bench_models import bench_models, format_bench_table

    rows = bench_models(families=families or None, models=models or None, batch_sizes=batch_sizes or None,
                        image_size=image_size, device=device, repeats=repeats, width_mult=width_mult,
                        progress=lambda m: typer.echo(f"  {m}", err=True))
    typer.echo(format_bench_table(rows))
