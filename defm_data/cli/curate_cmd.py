"""``defm-data curate``: semantic dedup, evaluation leaks and balanced sampling over a mixture's embeddings."""
from __future__ import annotations

from pathlib import Path
from typing import List, Optional

import typer


def _pairs(values: List[str], flag: str) -> dict[str, float]:
    out = {}
    for v in values:
        name, sep, num = v.rpartition("=")
        try:
            if not sep or not name:
                raise ValueError
            out[name] = float(num)
        except ValueError:
            raise typer.BadParameter(f"{v!r} is not SOURCE=EPS", param_hint=flag) from None
    return out


def _ints(text: Optional[str], flag: str) -> Optional[tuple[int, ...]]:
    if text is None:
        return None
    try:
        return tuple(int(x) for x in text.split(",") if x.strip())
    except ValueError:
        raise typer.BadParameter(f"{text!r} is not a comma-separated list of integers", param_hint=flag) from None


def curate(input: str = typer.Argument(..., help="a set directory, a mixture YAML, or a URL of either"),
           embeddings: str = typer.Option(..., "--embeddings", help="an embedding store (defm-data embed) or an "
                                          "imported Parquet / folder of them with source, key, embedding"),
           out: Path = typer.Option(..., "--out", help="the selection folder to write"),
           dedup_eps: Optional[float] = typer.Option(None, "--dedup-eps", help="cosine distance E: a pair is a "
                                                     "duplicate when 1 - cos < E (0: no dedup)"),
           target_count: Optional[int] = typer.Option(None, "--target-count", help="keep this many samples by "
                                                      "hierarchical balanced sampling"),
           target_fraction: Optional[float] = typer.Option(None, "--target-fraction", help="... or this fraction "
                                                           "of the input's samples"),
           config: Optional[Path] = typer.Option(None, "--config", help="a curation YAML (any field of "
                                                 "CurateConfig); the options here override it"),
           mode: Optional[str] = typer.Option(None, "--mode", help="semdedup (a sample goes when within E of a "
                                              "kept one; default) or components (one kept per connected "
                                              "component, DINOv2)"),
           policy: Optional[str] = typer.Option(None, "--policy", help="which duplicate is kept: valid_fraction "
                                                "(default: more valid pixels, then a seeded key hash) or hash"),
           source_eps: List[str] = typer.Option([], "--source-eps", metavar="SOURCE=E",
                                                help="a source's own E (repeatable; a pair uses the smaller)"),
           against: List[str] = typer.Option([], "--against", help="an evaluation set or mixture: every sample "
                                             "within --against-eps of one of its samples goes (eval_leak); "
                                             "repeatable"),
           against_embeddings: Optional[str] = typer.Option(None, "--against-embeddings",
                                                            help="the evaluation sets' embeddings (default: "
                                                            "--embeddings)"),
           against_eps: Optional[float] = typer.Option(None, "--against-eps", help="the leak distance E' "
                                                       "(default: --dedup-eps)"),
           levels: Optional[int] = typer.Option(None, "--levels", help="levels of the hierarchical k-means "
                                                "(default 3)"),
           clusters_per_level: Optional[str] = typer.Option(None, "--clusters-per-level", metavar="K1,K2,...",
                                                            help="clusters per level, finest first (default: "
                                                            "pool / 64, then 8 times fewer per level)"),
           leaf_strategy: Optional[str] = typer.Option(None, "--leaf-strategy", help="random (default) or "
                                                       "closest (nearest the level-1 centroid first)"),
           balance: Optional[str] = typer.Option(None, "--balance", help="source (default: each source "
                                                 "balanced on its own, budgets by the mixture's shares) or "
                                                 "mixture (one hierarchy over all sources)"),
           seed: Optional[int] = typer.Option(None, "--seed", help="seed of k-means, the keep policy's hash and "
                                              "the sampling (default 0)"),
           workers: int = typer.Option(1, "--workers", help="processes, this one included"),
           executor: str = typer.Option("local", "--executor", help="local or ray"),
           ray_address: Optional[str] = typer.Option(None, "--ray-address", envvar="RAY_ADDRESS",
                                                     help="a Ray cluster (default: a small local Ray)"),
           overwrite: bool = typer.Option(False, "--overwrite", help="replace a selection at --out"),
           pictures: bool = typer.Option(True, "--pictures/--no-pictures", help="draw the clusters, duplicates "
                                         "and cluster-size pictures beside the selection"),
           progress: bool = typer.Option(True, help="show progress bars")) -> None:
    """Curate a mixture in an embedding space: semantic dedup, evaluation leaks, balanced sampling -> a
    selection (SEL/selection.parquet with every sample's reason, SEL/selection.json, pictures)."""
    from ..curate.config import load_config
    from ..curate.executor import EXECUTORS, Runner
    from ..curate.run import run_curate

    if executor not in EXECUTORS:
        raise typer.BadParameter(f"{executor!r} is not one of {', '.join(EXECUTORS)}", param_hint="--executor")
    overrides = {"dedup_eps": dedup_eps, "target_count": target_count, "target_fraction": target_fraction,
                 "mode": mode, "policy": policy, "against_eps": against_eps, "levels": levels,
                 "clusters_per_level": _ints(clusters_per_level, "--clusters-per-level"),
                 "leaf_strategy": leaf_strategy, "balance": balance, "seed": seed}
    if source_eps:
        overrides["source_eps"] = _pairs(source_eps, "--source-eps")
    cfg = load_config(config, overrides)
    meta, result = run_curate(input, embeddings, out, cfg, against=against, against_embeddings=against_embeddings,
                              runner=Runner(executor, workers, ray_address), overwrite=overwrite, pictures=pictures,
                              progress=progress)
    c = meta["counts"]
    typer.echo(f"kept {c['kept']} of {c['total']} samples"
               + "".join(f"; {reason} {n}" for reason, n in sorted(c["by_reason"].items())))
    for level, e in sorted(meta["entropy"].items()):
        typer.echo(f"  {level}: {e['clusters']} clusters, normalised cluster-size entropy "
                   f"{e['before_normalised']:.3f} -> {e['after_normalised']:.3f}")
    typer.echo(f"wrote {out}/selection.parquet, selection.json" + "".join(f", {p}" for p in meta["pictures"]))
