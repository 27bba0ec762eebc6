"""The ``defm-data`` command line (Typer). Each command's work lives in the library; this only parses and prints.

Errors are handled once, here (:class:`DefmGroup`): a failure the user caused and can fix is a
:class:`~defm_data.errors.DefmError` and prints one line, ``error: <file>: <reason>``, exit status 2 (or the
error's own ``exit_code``); ``--debug`` or ``DEFM_DEBUG=1`` adds the traceback. Ctrl-C prints how to resume and
exits 130. Anything else is a bug and keeps its traceback.
"""
from __future__ import annotations

import os
import traceback
from pathlib import Path
from typing import Any, List, Optional

import click
import typer
from typer.core import TyperGroup

from ..errors import DefmError
from ..malloc import keep_freed_memory
from . import curate_cmd, model_cmds, train_cmd
from .convert_cmd import convert_app, register_converters

INTERRUPTED_EXIT = 130


def debug_enabled(ctx: click.Context | None = None) -> bool:
    if ctx is not None and ctx.find_root().params.get("debug"):
        return True
    return os.environ.get("DEFM_DEBUG", "").strip().lower() in ("1", "true", "yes", "on")


class DefmGroup(TyperGroup):
    """The root command group: turns user-caused failures and Ctrl-C into one line and an exit status."""

    def invoke(self, ctx: click.Context) -> Any:
        try:
            return super().invoke(ctx)
        except DefmError as e:
            if debug_enabled(ctx):
                traceback.print_exc()
            click.echo(f"error: {e}", err=True)
            raise typer.Exit(int(getattr(e, "exit_code", 2))) from None
        except KeyboardInterrupt:
            if debug_enabled(ctx):
                traceback.print_exc()
            click.echo("\ninterrupted; rerun the same command to resume", err=True)
            raise typer.Exit(INTERRUPTED_EXIT) from None


app = typer.Typer(cls=DefmGroup,
                  help="defm-data: curate metric-depth datasets into self-describing shards, stream them, and "
                       "train DeFM-style depth foundation models.", no_args_is_help=True,
                  context_settings={"help_option_names": ["-h", "--help"]}, pretty_exceptions_enable=False, add_completion=False)


@app.callback()
def _root(debug: bool = typer.Option(False, "--debug", envvar="DEFM_DEBUG",
                                     help="on an error, also print the traceback"),
          storage_option: List[str] = typer.Option(
              [], "--storage-option", metavar="KEY=VALUE",
              help="fsspec option for every s3:// gs:// az:// https:// location (repeatable; dotted keys nest, e.g. "
                   "config_kwargs.read_timeout=30); the standard environment (AWS_ENDPOINT_URL, AWS_PROFILE, "
                   "AWS_ACCESS_KEY_ID/SECRET, GOOGLE_APPLICATION_CREDENTIALS, AZURE_STORAGE_*) needs no flag")) -> None:
    keep_freed_memory()  # every command: large buffers freed and allocated again fault in no pages (malloc.py)
    if storage_option:
        from .. import storage

        storage.set_cli_options(storage.parse_option_args(storage_option))


register_converters()
app.add_typer(convert_app, name="convert")
model_cmds.register(app)
app.command()(train_cmd.train)
app.command()(curate_cmd.curate)


@app.command()
def shard(inputs: List[str] = typer.Argument(..., help="set directories (or conversion part folders), or URLs"),
          out: str = typer.Option(..., "--out", help="new set directory or URL"),
          samples_per_shard: int = typer.Option(1000, help="maximum samples per shard"),
          max_shard_bytes: int = typer.Option(256 * 1024 * 1024, help="maximum bytes per shard"),
          target_count: Optional[int] = typer.Option(None, help="subsample to this many samples (seeded hash)"),
          val_fraction: float = typer.Option(0.0, help="fraction split off into --val-out"),
          val_out: Optional[str] = typer.Option(None, help="validation set directory or URL"),
          seed: int = typer.Option(0, help="seed of the split / subsample hash"),
          name: Optional[str] = typer.Option(None, help="source name of the new set (default: the inputs')"),
          overwrite: bool = typer.Option(False, help="replace finished sets at --out / --val-out"),
          skip_corrupt: bool = typer.Option(False, help="build from inputs whose shards fail their sha256, keeping "
                                                        "the samples that still read (the rest are counted)"),
          selection: Optional[str] = typer.Option(None, "--selection", help="only the samples a `defm-data "
                                                  "curate` selection keeps (the manifest counts the others by "
                                                  "reason)"),
          progress: bool = typer.Option(True, help="show a progress bar")) -> None:
    """Build a new set from existing sets or parts: merge, split off validation, subsample, re-pack."""
    from ..sets.setops import build_set

    written = build_set(inputs, out, samples_per_shard=samples_per_shard, max_shard_bytes=max_shard_bytes,
                        target_count=target_count, val_fraction=val_fraction, val_out=val_out, seed=seed,
                        overwrite=overwrite, name=name, skip_corrupt=skip_corrupt, progress=progress,
                        selection=selection)
    for role, m in written.items():
        typer.echo(f"{role}: {m['num_samples']} samples in {len(m['shards'])} shards")
    corrupt = next(iter(written.values()))["skipped"].get("corrupt_input")
    if corrupt:
        typer.echo(f"skipped {corrupt['count']} corrupt input samples, e.g. {corrupt['examples'][0]}")


@app.command()
def verify(set_dir: str = typer.Argument(..., help="set directory or its manifest.json (or a URL)"),
           no_decode: bool = typer.Option(False, "--no-decode", help="only recount and rehash, do not decode"),
           progress: bool = typer.Option(True, help="show a progress bar")) -> None:
    """Recount, rehash and decode every sample; exit 1 on any mismatch."""
    from ..sets.verify import verify_set

    rep = verify_set(set_dir, decode=not no_decode, progress=progress)
    for p in rep.problems:
        typer.echo(f"FAIL {p}")
    typer.echo(f"{'OK' if rep.ok else 'FAILED'}: {rep.shards_checked} shards, {rep.samples_checked} samples checked, "
               f"{len(rep.problems)} problem(s)")
    if not rep.ok:
        raise typer.Exit(1)


@app.command("inspect")
def inspect_cmd(set_dir: str = typer.Argument(..., help="set directory or its manifest.json (or a URL)")) -> None:
    """A summary table: counts, bytes, depth ranges, labels, skips and curation decisions."""
    from ..sets.inspect_set import summary_lines

    for line in summary_lines(set_dir):
        typer.echo(line)


@app.command()
def preview(set_dir: str = typer.Argument(..., help="set directory or its manifest.json (or a URL)"),
            out: Path = typer.Option(Path("preview.png"), "--out", help="output PNG"),
            n: int = typer.Option(16, help="number of samples"),
            cols: int = typer.Option(4, help="grid columns")) -> None:
    """A colour-mapped depth grid (turbo, log-scaled, holes black) of the first samples."""
    from ..sets.preview import preview_grid
    from ..sets.reader import iter_samples

    path = preview_grid(iter_samples(set_dir), out, n=n, cols=cols)
    typer.echo(f"wrote {path}")


@app.command()
def report(mixture_or_set: str = typer.Argument(..., help="a set directory or its manifest.json, a mixture YAML "
                                                         "(or a URL)"),
           out: Path = typer.Option(Path("report.html"), "--out", help="the HTML file to write"),
           selection: Optional[str] = typer.Option(None, "--selection", help="a curation selection (its folder, "
                                                   "selection.parquet or selection.json): counts by reason, "
                                                   "examples and cluster galleries"),
           stats: Optional[str] = typer.Option(None, "--stats", help="a stats.json of `defm-data stats`: per-channel "
                                               "mean/std and histograms"),
           samples: int = typer.Option(16, help="samples per source in the grid (a seeded choice)"),
           records: int = typer.Option(256, help="records per source read for sensor, intrinsics and depth type"),
           seed: int = typer.Option(0, help="seed of the choice of samples"),
           progress: bool = typer.Option(True, help="show a progress bar")) -> None:
    """One self-contained HTML report (opens offline, prints): overview, per-source tables and histograms from the
    index, a sample grid per source, skips and curation decisions, the mixture's epoch, and optionally stats and a
    curation selection."""
    from ..report.build import build_report

    s = build_report(mixture_or_set, out, selection=selection, stats=stats, samples=samples, records=records,
                     seed=seed, progress=progress)
    gaps = (f"; {s.undecodable} of them do not decode (shown as gaps)" if s.undecodable else "") + \
        (f"; {s.unreadable_records} sampled records unreadable" if s.unreadable_records else "")
    typer.echo(f"wrote {s.out} ({s.bytes / 1e6:.1f} MB): {s.sources} source(s), {s.samples:,} samples, "
               f"{s.grid} drawn{gaps}, {s.seconds:.1f} s")


@app.command()
def view(mixture_or_set: str = typer.Argument(..., help="a set directory or its manifest.json, a mixture YAML "
                                                       "(or a URL)"),
         out: Path = typer.Option(Path("set.rrd"), "--out", help="the Rerun recording to write (.rrd)"),
         limit: Optional[int] = typer.Option(None, "--limit", help="at most this many frames per source (stored "
                                             "order; default: all)"),
         spawn: bool = typer.Option(False, "--spawn", help="open the recording in the Rerun viewer when written"),
         progress: bool = typer.Option(True, help="show a progress bar")) -> None:
    """A Rerun recording: each source's frames as depth images under a pinhole camera (a point cloud in the 3D
    view), on a `sample` timeline, with each record as text. Needs the `view` extra (rerun-sdk)."""
    from ..report.view import write_recording

    s = write_recording(mixture_or_set, out, limit=limit, spawn=spawn, progress=progress)
    for name, n in s.frames.items():
        only = s.image_only.get(name, 0)
        typer.echo(f"  {name:24s} {n:>8d} frames" + (f" ({only} as images only: no pinhole camera)" if only else ""))
    if s.errors:
        typer.echo("  samples that did not decode: " + ", ".join(f"{k} {v}" for k, v in sorted(s.errors.items())))
    typer.echo(f"wrote {s.out} ({s.out.stat().st_size / 1e6:.1f} MB, {s.seconds:.1f} s); open it with "
               f"`rerun {s.out}` or `python -m rerun {s.out}`")


def _one_of(*choices: str):
    def check(value: str) -> str:
        if value not in choices:
            raise typer.BadParameter(f"{value!r} is not one of {', '.join(choices)}")
        return value
    return check


@app.command()
def stats(mixture_or_set: str = typer.Argument(..., help="a mixture YAML, a set directory or its manifest.json "
                                                      "(or a URL)"),
          out: Path = typer.Option(Path("stats.json"), "--out", help="stats JSON (a plot PNG is written beside it)"),
          preset: str = typer.Option("paper", help="transform preset: paper or defm",
                                     callback=_one_of("paper", "defm")),
          mode: str = typer.Option("pixels", callback=_one_of("pixels", "weighted"),
                                   help="which mean/std goes to the top-level mean/std: pixels (over "
                                        "every pixel of every sample) or weighted (mixture-weighted); "
                                        "both are always in the file"),
          workers: int = typer.Option(1, help="parallel processes (per-shard partials)"),
          resume: bool = typer.Option(True, help="reuse cached per-shard partials"),
          plot: bool = typer.Option(True, help="write the histogram / valid-fraction plot"),
          selection: Optional[str] = typer.Option(None, "--selection", help="only the samples a `defm-data "
                                                  "curate` selection keeps (a mixture source's own selection: "
                                                  "is honoured without it)"),
          progress: bool = typer.Option(True, help="show a progress bar")) -> None:
    """Dataset-wide per-channel mean/std of the transformed input, depth histograms and valid fractions."""
    from ..sets.stats import compute_stats

    st = compute_stats(mixture_or_set, out, preset=preset, mode=mode, workers=workers, resume=resume,
                       plot=plot, progress=progress, selection=selection)
    fmt = lambda v: "[" + ", ".join(f"{x:.6f}" for x in v) + "]"  # noqa: E731
    typer.echo(f"preset {preset}, mode {mode}: mean {fmt(st['mean'])} std {fmt(st['std'])} "
               f"over {st.get('num_pixels', 0):,} pixels")
    typer.echo(f"wrote {out}" + (f" and {out.with_suffix('.png')}" if plot else ""))


@app.command()
def stream(mixture: str = typer.Argument(..., help="a mixture YAML, a set directory or its manifest.json (or a URL)"),
           world_size: int = typer.Option(1, help="ranks to plan for"),
           seed: Optional[int] = typer.Option(None, help="override the mixture's seed"),
           show: int = typer.Option(0, help="also print the first N (source, key) of rank 0")) -> None:
    """Show how a mixture streams: sizes, per-epoch quotas, passes, what each rank reads."""
    from ..stream import MixtureStream

    ds = MixtureStream(str(mixture), seed=seed, rank=0, world_size=world_size)
    for line in ds.summary_lines():
        typer.echo(line)
    for i, s in enumerate(ds):
        if i >= show:
            break
        typer.echo(f"  {i:6d} {s['source']:16s} {s['key']}")


def main() -> None:
    app()


if __name__ == "__main__":
    main()
