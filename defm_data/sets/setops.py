"""``shard``: build a new set from existing sets or conversion parts.

Merge several sets (or the part folders of a ``--part i/N`` conversion), split off a validation set, subsample to
a target count, or re-pack to another shard size. Samples are copied member for member (no re-encoding), so
the result decodes bit-identically; the new set gets a fresh manifest and index. Selection is by a seeded hash of
the key, so it does not depend on input order or shard layout.

Inputs are checked before anything is built: every input shard's size and sha256 against its manifest (or unit
record), then every sample through the readers' validator and decoder. A damaged shard refuses the operation
unless ``skip_corrupt``; then its readable samples are kept. A sample that fails to read or validate is never
copied: it is counted in the new manifest's ``skipped`` (reason ``corrupt_input``, with examples).
"""
from __future__ import annotations

import json
from dataclasses import dataclass, field
from pathlib import Path
from typing import Iterable, Iterator

from ..format import manifest as mf
from ..format import outdir
from ..format.outdir import OutputLock
from ..convert.units import UNITS_DIR, index_row
from .reader import ReadErrors, scan_shard
from ..format.shards import DEFAULT_MAX_BYTES, DEFAULT_MAX_COUNT, ShardSink, sha256_file
from ..errors import DefmError
from ..util import seeded_hash64
from .. import storage

CORRUPT_INPUT = "corrupt_input"


class SetOpError(DefmError):
    pass


@dataclass
class SetInput:
    directory: Path | str
    shards: list[Path | str]
    source: str
    manifest: dict | None
    recorded: list[dict] = field(default_factory=list)  # each shard's path, bytes, sha256 as its writer recorded


def open_input(path: str | Path) -> SetInput:
    d = mf.resolve_set_dir(path)
    if storage.is_remote(d):
        return _open_remote_input(str(d))
    if (d / mf.MANIFEST_NAME).exists():
        m = mf.load_manifest(d)
        return SetInput(d, [d / s["path"] for s in m["shards"]], m["source"], m, m["shards"])
    units = sorted((d / UNITS_DIR).glob("unit-*.json"))
    if not units:
        raise SetOpError(f"{d}: neither a set (manifest.json) nor a conversion part (units/*.json)")
    shards, source, recorded = [], "", []
    for u in units:
        try:
            rec = json.loads(u.read_text())
            part = [s for s in rec["shards"] if isinstance(s, dict)]
        except (OSError, ValueError, KeyError, TypeError) as e:
            raise SetOpError(f"{u}: unreadable unit record ({e})") from e
        bad = [s.get("path") for s in part if not mf.safe_relative_path(s.get("path"))]
        if bad:
            raise SetOpError(f"{u}: unsafe shard path {bad[0]!r}")
        paths = [d / s["path"] for s in part]
        shards += paths
        recorded += part
    plan = d / ".plan" / "plan.json"
    if plan.exists():
        try:
            source = str(json.loads(plan.read_text())["spec"]["source"])
        except (OSError, ValueError, KeyError, TypeError) as e:
            raise SetOpError(f"{plan}: unreadable plan ({e})") from e
    return SetInput(d, shards, source, None, recorded)


def damaged_shards(inp: SetInput) -> list[str]:
    """Why each damaged input shard fails: missing, or its size or sha256 differs from what its writer recorded."""
    out = []
    for sp, rec in zip(inp.shards, inp.recorded):
        if not storage.exists(sp):
            out.append(f"{sp}: missing")
        elif not storage.is_remote(sp) and not Path(sp).is_file():
            out.append(f"{sp}: not a regular file")
        elif (size := storage.size_of(sp)) != rec.get("bytes"):
            out.append(f"{sp}: {size} bytes, its manifest says {rec.get('bytes')}")
        elif sha256_file(sp) != rec.get("sha256"):
            out.append(f"{sp}: sha256 differs from its manifest's")
    return out


def _checked_inputs(ins: list[SetInput], skip_corrupt: bool) -> list[str]:
    problems = [p for inp in ins for p in damaged_shards(inp)]
    if problems and not skip_corrupt:
        more = f" (and {len(problems) - 1} more)" if len(problems) > 1 else ""
        raise SetOpError(f"{problems[0]}{more}; run `defm-data verify` on the input, or pass --skip-corrupt to "
                         f"keep the samples that still read")
    return problems


def _h(key: str, seed: int) -> int:
    return seeded_hash64(seed, key)


def _corrupt_skips(damaged: list[str], errors: ReadErrors) -> dict:
    """The new manifest's ``skipped`` entry for what was left out: samples counted, damaged shards as examples."""
    if not damaged and not errors.total:
        return {}
    examples = [f"damaged shard {p}" for p in damaged]
    examples += [f"{reason}: {ex}" for reason, exs in errors.examples.items() for ex in exs]
    return {CORRUPT_INPUT: {"count": errors.total, "examples": examples[:mf.MAX_EXAMPLES]}}


def _valid_keys(ins: list[SetInput], errors: ReadErrors, progress: bool) -> list[str]:
    """Keys of the inputs' samples that pass the validator and decode; every other one is counted in ``errors``."""
    from tqdm import tqdm

    shards = [sp for inp in ins for sp in inp.shards]
    return [ss.tar.key for sp in tqdm(shards, desc="check inputs", unit="shard", disable=not progress)
            for ss in scan_shard(sp, errors=errors) if ss.sample is not None]


def build_set(inputs: Iterable[str | Path], out: str | Path, *, samples_per_shard: int = DEFAULT_MAX_COUNT,
              max_shard_bytes: int = DEFAULT_MAX_BYTES, target_count: int | None = None,
              val_fraction: float = 0.0, val_out: str | Path | None = None, seed: int = 0,
              overwrite: bool = False, name: str | None = None, skip_corrupt: bool = False,
              progress: bool = False, selection: str | Path | None = None) -> dict[str, dict]:
    """Returns the manifests written ({"out": ..., "val": ...}). ``selection``: only the samples a
    ``defm-data curate`` selection keeps; the new manifest counts the others by the selection's reasons."""
    ins = [open_input(p) for p in inputs]
    if not ins:
        raise SetOpError("no inputs")
    if val_fraction and val_out is None:
        raise SetOpError("--val-fraction needs --val-out")
    if not 0 <= val_fraction < 1:
        raise SetOpError("--val-fraction must be in [0, 1)")
    # the outputs are checked before any input is read: a refusal costs nothing and touches nothing
    if val_fraction:
        outdir.check_separate(val_out, [out], flag="--val-out")
    for od, flag in [(_location(out), "--out")] + ([(_location(val_out), "--val-out")] if val_fraction else []):
        _check_target(od, ins, overwrite, flag=flag)
    chosen = _selected(ins, selection) if selection is not None else None
    damaged = _checked_inputs(ins, skip_corrupt)
    errors = ReadErrors()
    all_keys = _valid_keys(ins, errors, progress)
    if chosen is not None:
        all_keys = [k for k in all_keys if k in chosen[0]]
    corrupt = _corrupt_skips(damaged, errors)
    if len(set(all_keys)) != len(all_keys):
        raise SetOpError("the inputs share sample keys; merging them would duplicate samples")
    ranked = sorted(all_keys, key=lambda k: (_h(k, seed), k))
    n_val = int(round(len(ranked) * val_fraction))
    val_keys = set(ranked[:n_val])
    train_ranked = ranked[n_val:]
    keep = set(train_ranked if target_count is None else train_ranked[:target_count])
    if target_count is not None and target_count > len(train_ranked):
        raise SetOpError(f"--target-count {target_count} but only {len(train_ranked)} samples available")
    sources = sorted({i.source for i in ins})
    src = name or (sources[0] if len(sources) == 1 else "+".join(sources))
    outs = {"out": (_location(out), keep)}
    if n_val:
        outs["val"] = (_location(val_out), val_keys)
    written = {}
    for role, (od, wanted) in outs.items():
        options = {"inputs": [str(i.directory) for i in ins], "seed": seed, "role": role,
                   "target_count": target_count, "val_fraction": val_fraction}
        if chosen is not None:
            options["selection"] = {**chosen[1], "dropped": chosen[2] if role == "out" else {}}
        written[role] = _write(ins, od, wanted, src, samples_per_shard, max_shard_bytes, overwrite, options,
                               corrupt)
    return written


def _selected(ins: list[SetInput], selection: str | Path) -> tuple[set[str], dict, dict[str, int]]:
    """(the keys a selection keeps in the inputs, what the manifest records of it, the others by reason)."""
    from ..format.selection import SelectionError, open_selection

    sel = open_selection(selection)
    kept: set[str] = set()
    dropped: dict[str, int] = {}
    for inp in ins:
        where = storage.display(str(inp.directory))
        if inp.manifest is None:
            raise SelectionError(f"{where}: a conversion part has no manifest for a selection to name; finish "
                                 "the conversion (or merge its parts with shard) first")
        keys = mf.read_index(storage.join(inp.directory, inp.manifest.get("index", mf.INDEX_NAME)), ["key"],
                             max_rows=int(inp.manifest["num_samples"])).column("key")
        t = sel.set_table(inp.manifest, keys, where, ("key", "keep", "reason"))
        kept.update(k for k, keep in zip(t.column("key").to_pylist(), t.column("keep").to_pylist()) if keep)
        for reason in t.column("reason").drop_null().to_pylist():
            dropped[reason] = dropped.get(reason, 0) + 1
    return kept, {"path": storage.display(str(selection)), "digest": sel.digest}, dropped


def _location(p: str | Path) -> str | Path:
    """A URL stays a string (``Path`` would fold ``s3://`` into ``s3:/``); a local path becomes a Path."""
    return p if storage.is_remote(p) else Path(p)


def _check_target(od: Path, ins: list[SetInput], overwrite: bool, *, flag: str) -> None:
    """Refuse, before anything is read or written, an output that overlaps an input, holds someone else's files,
    or holds a set that may not be replaced."""
    if storage.is_remote(od):
        _remote_listing(str(od), overwrite)
        return
    outdir.check_separate(od, [i.directory for i in ins], flag=flag)
    state = outdir.inspect_output(od)
    outdir.refuse_foreign(od, state)
    if state.kind == "finished" and not overwrite:
        raise SetOpError(f"{od}: already holds a finished set; pass --overwrite to replace it")
    if state.kind == "unfinished" and not overwrite:
        raise SetOpError(f"{od}: holds an unfinished conversion; finish it with the same convert command, or pass "
                         "--overwrite to replace it")


def _write(ins: list[SetInput], od: Path, wanted: set[str], src: str, sps: int, msb: int, overwrite: bool,
           options: dict, corrupt: dict) -> dict:
    """Build the set in a staging folder beside ``od`` and move it in once complete: a failure leaves ``od`` as
    it was (an old set stays intact), and only the old set's own files are ever removed."""
    if storage.is_remote(od):
        return _write_remote(ins, str(od), wanted, src, sps, msb, overwrite, options, corrupt)
    staging = outdir.staging_dir(od)
    outdir.check_separate(staging, [i.directory for i in ins])
    created = not od.exists()
    try:
        with OutputLock(od, what="shard"), OutputLock(staging, what="shard"):
            outdir.prepare_staging(staging, keep_unfinished=False)
            try:
                with outdir.writing(staging):
                    man = _build(ins, staging, wanted, src, sps, msb, options, corrupt)
            except BaseException:
                outdir.remove_owned(staging, keep_lock=False)
                _rmdir_quietly(staging)
                raise
            with outdir.writing(od):
                outdir.swap_in(staging, od)
    except BaseException:
        if created:  # leave no empty folder behind where there was none
            outdir.remove_owned(od, keep_lock=False)
            _rmdir_quietly(od)
        raise
    return man


def _rmdir_quietly(d: Path) -> None:
    try:
        d.rmdir()
    except OSError:
        pass


def _build(ins: list[SetInput], od: Path, wanted: set[str], src: str, sps: int, msb: int, options: dict,
           corrupt: dict) -> dict:
    sink = ShardSink(od, f"{src.replace('+', '_')}", max_count=sps, max_bytes=msb)
    try:
        for key, members in _wanted_members(ins, wanted):
            sink.add(key, members, index_row(json.loads(members["json"])))
        shards, rows = sink.close()
    except BaseException:
        sink.abort()
        raise
    mf.write_index(od / mf.INDEX_NAME, rows)
    skipped: dict = {}
    curation: dict = {"kept": 0, "dropped": dict((options.get("selection") or {}).get("dropped", {}))}
    for inp in ins:
        if inp.manifest:
            mf.merge_skips(skipped, inp.manifest.get("skipped", {}))
    mf.merge_skips(skipped, corrupt)
    curation["kept"] = len(rows)
    man = mf.new_manifest(source=src, options=options, curation_options=None, shards=[s.to_json() for s in shards],
                          skipped=skipped, curation=curation, extra={"built_by": "defm-data shard"})
    mf.atomic_write_json(od / mf.MANIFEST_NAME, man)
    return man


def _wanted_members(ins: list[SetInput], wanted: set[str]) -> Iterator[tuple[str, dict[str, bytes]]]:
    """The members of the ``wanted`` samples, in input order (all validated by :func:`_valid_keys` first)."""
    for inp in ins:
        for sp in inp.shards:
            for ss in scan_shard(sp, decode=False):
                if ss.tar.key in wanted and ss.tar.problem is None:
                    yield ss.tar.key, ss.tar.members


def _open_remote_input(d: str) -> SetInput:
    """A set (or a conversion part: unit records, no manifest) at a URL."""
    from ..storage import fs as rfs

    if storage.exists(storage.join(d, mf.MANIFEST_NAME)):
        m = mf.load_manifest(d)
        return SetInput(d, [storage.join(d, s["path"]) for s in m["shards"]], m["source"], m, m["shards"])
    try:
        names = sorted(n for n in rfs.list_objects(d) if n.startswith(f"{UNITS_DIR}/unit-") and n.endswith(".json"))
    except storage.StorageError as e:
        raise SetOpError(str(e)) from e
    if not names:
        raise SetOpError(f"{storage.display(d)}: neither a set (manifest.json) nor a conversion part (units/*.json)")
    shards, source, recorded = [], "", []
    for n in names:
        try:
            rec = json.loads(rfs.read_bytes(str(storage.join(d, n))))
            part = [s for s in rec["shards"] if isinstance(s, dict)]
        except (ValueError, KeyError, TypeError, storage.StorageError) as e:
            raise SetOpError(f"{storage.display(d)}/{n}: unreadable unit record ({e})") from e
        bad = [s.get("path") for s in part if not mf.safe_relative_path(s.get("path"))]
        if bad:
            raise SetOpError(f"{storage.display(d)}/{n}: unsafe shard path {bad[0]!r}")
        shards += [storage.join(d, s["path"]) for s in part]
        recorded += part
    plan = storage.join(d, ".plan/plan.json")
    if storage.exists(plan):
        try:
            source = str(json.loads(rfs.read_bytes(str(plan)))["spec"]["source"])
        except (ValueError, KeyError, TypeError, storage.StorageError) as e:
            raise SetOpError(f"{storage.display(plan)}: unreadable plan ({e})") from e
    return SetInput(d, shards, source, None, recorded)


def _remote_listing(url: str, overwrite: bool) -> dict[str, int]:
    """The objects under an output URL (an interrupted replacement finished first); refuses a read-only scheme,
    a prefix holding someone else's objects, and a set without --overwrite."""
    from ..format import remote_outdir
    from ..storage.urls import READ_ONLY, scheme_of

    try:
        url = storage.check_url(url)
        if scheme_of(url) in READ_ONLY:
            raise SetOpError(f"{storage.display(url)}: {scheme_of(url)}:// locations are read-only")
        remote_outdir.finish_interrupted_swap(url)
        listing = remote_outdir.set_listing(url)
        state = remote_outdir.inspect_output(url, listing)
        outdir.refuse_foreign(storage.display(url), state)  # with or without --overwrite, as a local --out
    except (storage.StorageError, outdir.OutputError) as e:
        raise SetOpError(str(e)) from e
    if state.kind == "finished" and not overwrite:
        raise SetOpError(f"{storage.display(url)} already holds a finished set; pass --overwrite to replace it")
    if state.kind == "unfinished" and not overwrite:
        raise SetOpError(f"{storage.display(url)}: holds an unfinished conversion; finish it with the same convert "
                         "command, or pass --overwrite to replace it")
    return listing


def _write_remote(ins: list[SetInput], url: str, wanted: set[str], src: str, sps: int, msb: int, overwrite: bool,
                  options: dict, corrupt: dict) -> dict:
    """Build the set in a local staging folder, then upload shards, index and manifest, in that order (object
    stores have no rename: the manifest, last, is what makes the set exist). A finished set it replaces stays
    readable until the new one is complete beside it (:func:`defm_data.format.remote_outdir.swap_in`)."""
    from ..format import remote_outdir
    from ..storage.upload import staging_dir, upload_in_order

    listing = _remote_listing(url, overwrite)
    staged = staging_dir(url)
    outdir.remove_owned(staged)
    man = _build(ins, staged, wanted, src, sps, msb, options, corrupt)  # the inputs are read in full first
    order = [[s["path"] for s in man["shards"]], [mf.INDEX_NAME], [mf.MANIFEST_NAME]]
    try:
        if mf.MANIFEST_NAME in listing:
            beside = remote_outdir.staging_url(url)
            remote_outdir.remove_owned_objects(beside)  # what an earlier attempt left there
            upload_in_order(staged, beside, order)
            remote_outdir.swap_in(beside, url)
        else:
            if listing:
                remote_outdir.remove_owned_objects(url, listing)
            upload_in_order(staged, url, order)
    except (storage.StorageError, outdir.OutputError) as e:
        raise SetOpError(str(e)) from e
    outdir.remove_owned(staged)
    return man
