"""``defm-data convert SOURCE ...``: one subcommand per converter, its flags generated from its Options."""
from __future__ import annotations

import dataclasses
import inspect
import os
import typing
from pathlib import Path
from typing import Any, Callable, List, Optional

import typer

from ..convert.converter import Converter, all_converters
from ..convert.curation import CurationOptions
from ..convert.limits import DEFAULT_MAX_PIXELS

convert_app = typer.Typer(help="Convert a dataset into a curated set of depth shards (one subcommand per source; "
                               "`defm-data convert --list` shows them with their expected layouts).",
                          no_args_is_help=False, invoke_without_command=True)


@convert_app.callback()
def _convert_group(ctx: typer.Context,
                   list_sources: bool = typer.Option(False, "--list", help="List the sources with their layouts.")) -> None:
    if list_sources or ctx.invoked_subcommand is None:
        for name, cls in all_converters().items():
            typer.echo(f"{name:14s} [{cls.kind}] {cls.summary}")
            for line in inspect.cleandoc(cls.layout).splitlines():
                typer.echo(f"{'':16s}{line}")
        raise typer.Exit(0)


_COMMON_HELP = {
    "out": "output set directory, or a URL (s3:// gs:// az://: built in a local staging folder, uploaded unit by unit)",
    "workers": "local worker processes",
    "part": "convert only slice i of N (e.g. 0/4) of the work units, for cluster job arrays",
    "samples_per_shard": "maximum samples per shard",
    "max_shard_bytes": "maximum bytes per shard",
    "strict": "exit 1 if any input was skipped",
    "overwrite": "replace the set in --out: the new one is built beside it and swapped in once complete, so a "
                 "failed run leaves the old set as it was; only the old set's own files are removed",
    "float_storage": "how float depth is stored: f16 (≤0.05 % error) or f32 (exact)",
    "zstd_level": "zstd level of the stored depth",
    "executor": "local (processes) or ray",
    "ray_address": "Ray cluster address (default: RAY_ADDRESS, else a local Ray)",
    "dry_run": "decode and curate everything, write nothing, report what would be kept",
    "progress": "show a progress bar",
    "max_pixels": f"refuse images above this many pixels before decoding them (default {DEFAULT_MAX_PIXELS:,})",
    "follow_external_links": "read links that point outside the input folder (by default they are skipped and "
                             "counted)",
}


def _param(name: str, annotation: Any, default: Any, help: str, flag: str | None = None) -> inspect.Parameter:
    cli_name = flag or "--" + name.replace("_", "-")
    if annotation is bool:
        decl = [f"{cli_name}/--no-{cli_name[2:]}"]
    else:
        decl = [cli_name]
    return inspect.Parameter(name, inspect.Parameter.KEYWORD_ONLY, annotation=annotation,
                             default=typer.Option(default, *decl, help=help))


def _cli_type(tp: Any) -> Any:
    """Map dataclass annotations (e.g. ``float | None``, ``list[float]``) to what typer understands."""
    origin = typing.get_origin(tp)
    args = typing.get_args(tp)
    if origin in (typing.Union, getattr(__import__("types"), "UnionType", None)) and type(None) in args:
        inner = [a for a in args if a is not type(None)][0]
        return Optional[_cli_type(inner)]
    if origin in (list, List):
        return List[args[0]]
    return tp


def _make_command(cls: type[Converter]) -> Callable[..., None]:
    hints = typing.get_type_hints(cls.Options)
    conv_fields = dataclasses.fields(cls.Options)
    cur_fields = dataclasses.fields(CurationOptions)
    cur_defaults = {**{f.name: f.default for f in cur_fields}, **cls.curation_defaults}
    conv_names = {f.name for f in conv_fields}
    params: list[inspect.Parameter] = []
    if cls.needs_input:
        params.append(inspect.Parameter("input", inspect.Parameter.POSITIONAL_OR_KEYWORD, annotation=Path,
                                        default=typer.Argument(..., help="dataset root (see --list for the layout)")))
    params += [
        _param("out", Optional[str], None, _COMMON_HELP["out"] + " (required unless the source only prints info)"),
        _param("workers", int, 1, _COMMON_HELP["workers"]),
        _param("part", Optional[str], None, _COMMON_HELP["part"]),
        _param("samples_per_shard", int, 1000, _COMMON_HELP["samples_per_shard"]),
        _param("max_shard_bytes", int, 256 * 1024 * 1024, _COMMON_HELP["max_shard_bytes"]),
        _param("strict", bool, False, _COMMON_HELP["strict"]),
        _param("overwrite", bool, False, _COMMON_HELP["overwrite"]),
        _param("float_storage", str, "f16", _COMMON_HELP["float_storage"]),
        _param("zstd_level", int, 12, _COMMON_HELP["zstd_level"]),
        _param("executor", str, "local", _COMMON_HELP["executor"]),
        _param("ray_address", Optional[str], None, _COMMON_HELP["ray_address"]),
        _param("dry_run", bool, False, _COMMON_HELP["dry_run"]),
        _param("target_count", Optional[int], None, "keep exactly this many inputs (seeded hash of their names)"),
        _param("max_pixels", Optional[int], None, _COMMON_HELP["max_pixels"]),
        _param("follow_external_links", bool, False, _COMMON_HELP["follow_external_links"]),
        _param("progress", bool, True, _COMMON_HELP["progress"]),
    ]
    taken = {p.name for p in params}
    for f in conv_fields:
        if f.name in taken:
            raise TypeError(f"converter {cls.name}: option {f.name!r} clashes with a common option")
        default = f.default if f.default is not dataclasses.MISSING else f.default_factory()  # type: ignore[misc]
        if isinstance(default, list) and not default:
            default = None
        params.append(_param(f.name, _cli_type(hints[f.name]), default, f.metadata.get("help", ""), f.metadata.get("flag")))
    for f in cur_fields:
        pname = f"cur_{f.name}"
        if f.name in conv_names:
            continue
        params.append(_param(pname, _cli_type(f.type if not isinstance(f.type, str) else eval(f.type)),
                             cur_defaults[f.name], f"curation: {f.name.replace('_', ' ')}",
                             flag="--curation-seed" if f.name == "seed" else "--" + f.name.replace("_", "-")))

    def command(**kw: Any) -> None:
        from ..convert.engine import ConvertSpec, convert

        conv_opts = {}
        for f in conv_fields:
            v = kw.pop(f.name)
            if v is None and f.default is dataclasses.MISSING:  # an empty list option
                v = f.default_factory()  # type: ignore[misc]
            if isinstance(v, tuple):
                v = list(v)
            conv_opts[f.name] = v
        # a converter may answer with information instead of converting (rosbag --list-topics)
        info = cls(Path(kw["input"]) if cls.needs_input else None, cls.Options.from_json(conv_opts)).info()
        if info is not None:
            for line in info:
                typer.echo(line)
            raise typer.Exit(0)
        if kw["out"] is None:
            typer.echo("error: --out is required", err=True)
            raise typer.Exit(2)
        curation = {k[4:]: kw.pop(k) for k in list(kw) if k.startswith("cur_")}
        curation = {k: v for k, v in curation.items() if v != cur_defaults.get(k)}
        spec = ConvertSpec(source=cls.name, root=str(kw["input"]) if cls.needs_input else None, out=str(kw["out"]),
                           options=conv_opts, curation=curation, samples_per_shard=kw["samples_per_shard"],
                           max_shard_bytes=kw["max_shard_bytes"], float_storage=kw["float_storage"],
                           zstd_level=kw["zstd_level"], target_count=kw["target_count"],
                           target_seed=curation.get("seed", 0), max_pixels=kw["max_pixels"],
                           follow_external_links=kw["follow_external_links"])
        summary = convert(spec, workers=kw["workers"], part=kw["part"], overwrite=kw["overwrite"],
                          executor=kw["executor"], ray_address=kw["ray_address"] or os.environ.get("RAY_ADDRESS"),
                          progress=kw["progress"], dry_run=kw["dry_run"])
        for line in summary.lines():
            typer.echo(line)
        if summary.num_samples == 0 and (summary.finished or summary.dry_run):
            typer.echo(f"error: {summary.out}: no samples {'would be ' if summary.dry_run else ''}converted "
                       f"({summary.num_skipped} input(s) skipped, see above)", err=True)
            raise typer.Exit(1)
        if kw["strict"] and summary.num_skipped:
            typer.echo(f"error: {summary.out}: --strict and {summary.num_skipped} input(s) were skipped", err=True)
            raise typer.Exit(1)

    command.__signature__ = inspect.Signature(params)  # type: ignore[attr-defined]
    command.__name__ = cls.name
    doc = inspect.cleandoc(cls.__doc__) if cls.__doc__ else ""
    # \b keeps click from re-wrapping the layout block
    command.__doc__ = f"{cls.summary}\n\n\b\nExpected layout:\n{inspect.cleandoc(cls.layout)}\n\n{doc}"
    return command


def register_converters() -> None:
    for name, cls in all_converters().items():
        convert_app.command(name, help=None)(_make_command(cls))
