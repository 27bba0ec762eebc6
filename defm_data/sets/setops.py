"""``shard``: build a new set from existing sets or conversion parts.

Merge several sets (or the part folders of a ``--part i/N`` conversion), split off a validation set, subsample to
a target count, or re-pack to another shard size. Samples are copied member for member (no re-encoding), so
the result decodes bit-identically; the new set gets a fresh manifest and index. Selection is by a seeded hash of
the key, so it does not depend on input order or shard layout.
"""
from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path
from typing import Iterable

from ..format import manifest as mf
from ..format import outdir
from ..format.outdir import OutputLock
from ..convert.units import UNITS_DIR, index_row
from .reader import KNOWN_MEMBERS
from ..format.shards import DEFAULT_MAX_BYTES, DEFAULT_MAX_COUNT, ShardReadError, ShardSink, iter_tar_groups
from ..errors import DefmError
from ..util import seeded_hash64


class SetOpError(DefmError):
    pass


@dataclass
class SetInput:
    directory: Path
    shards: list[Path]
    source: str
    manifest: dict | None


def open_input(path: str | Path) -> SetInput:
    d = mf.resolve_set_dir(path)
    if (d / mf.MANIFEST_NAME).exists():
        m = mf.load_manifest(d)
        return SetInput(d, [d / s["path"] for s in m["shards"]], m["source"], m)
    units = sorted((d / UNITS_DIR).glob("unit-*.json"))
    if not units:
        raise SetOpError(f"{d}: neither a set (manifest.json) nor a conversion part (units/*.json)")
    shards, source = [], ""
    for u in units:
        rec = _part_json(u)
        try:
            shards += [d / s["path"] for s in rec["shards"]]
        except (KeyError, TypeError):
            raise SetOpError(f"{u}: not a unit record (no list of shards with paths)") from None
    plan = d / ".plan" / "plan.json"
    if plan.exists():
        try:
            source = _part_json(plan)["spec"]["source"]
        except (KeyError, TypeError):
            raise SetOpError(f"{plan}: not a conversion plan (no spec.source)") from None
    return SetInput(d, shards, source, None)


def _part_json(p: Path) -> dict:
    try:
        return json.loads(p.read_text())
    except (OSError, ValueError) as e:
        raise SetOpError(f"{p}: unreadable ({e}); the part is damaged: rerun its conversion") from None


def _h(key: str, seed: int) -> int:
    return seeded_hash64(seed, key)


def _keys_of(inp: SetInput) -> list[str]:
    keys = []
    for sp in inp.shards:
        for key, _ in iter_tar_groups(sp, keep=()):
            keys.append(key)
    return keys


def build_set(inputs: Iterable[str | Path], out: str | Path, *, samples_per_shard: int = DEFAULT_MAX_COUNT,
              max_shard_bytes: int = DEFAULT_MAX_BYTES, target_count: int | None = None,
              val_fraction: float = 0.0, val_out: str | Path | None = None, seed: int = 0,
              overwrite: bool = False, name: str | None = None) -> dict[str, dict]:
    """Returns the manifests written ({"out": ..., "val": ...})."""
    ins = [open_input(p) for p in inputs]
    if not ins:
        raise SetOpError("no inputs")
    if val_fraction and val_out is None:
        raise SetOpError("--val-fraction needs --val-out")
    if not 0 <= val_fraction < 1:
        raise SetOpError("--val-fraction must be in [0, 1)")
    all_keys: list[str] = []
    for inp in ins:
        all_keys += _keys_of(inp)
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
    outs = {"out": (Path(out), keep)}
    if n_val:
        outs["val"] = (Path(val_out), val_keys)
        outdir.check_separate(val_out, [out], flag="--val-out")
    for role, (od, _) in outs.items():
        _check_target(od, ins, overwrite, flag="--out" if role == "out" else "--val-out")
    written = {}
    for role, (od, wanted) in outs.items():
        written[role] = _write(ins, od, wanted, src, samples_per_shard, max_shard_bytes, overwrite,
                               {"inputs": [str(i.directory) for i in ins], "seed": seed, "role": role,
                                "target_count": target_count, "val_fraction": val_fraction})
    return written


def _check_target(od: Path, ins: list[SetInput], overwrite: bool, *, flag: str) -> None:
    """Refuse, before anything is read or written, an output that overlaps an input, holds someone else's files,
    or holds a set that may not be replaced."""
    outdir.check_separate(od, [i.directory for i in ins], flag=flag)
    state = outdir.inspect_output(od)
    outdir.refuse_foreign(od, state)
    if state.kind == "finished" and not overwrite:
        raise SetOpError(f"{od}: already holds a finished set; pass --overwrite to replace it")
    if state.kind == "unfinished" and not overwrite:
        raise SetOpError(f"{od}: holds an unfinished conversion; finish it with the same convert command, or pass "
                         "--overwrite to replace it")


def _write(ins: list[SetInput], od: Path, wanted: set[str], src: str, sps: int, msb: int, overwrite: bool,
           options: dict) -> dict:
    """Build the set in a staging folder beside ``od`` and move it in once complete: a failure leaves ``od`` as
    it was (an old set stays intact), and only the old set's own files are ever removed."""
    staging = outdir.staging_dir(od)
    outdir.check_separate(staging, [i.directory for i in ins])
    created = not od.exists()
    try:
        with OutputLock(od, what="shard"), OutputLock(staging, what="shard"):
            outdir.prepare_staging(staging, keep_unfinished=False)
            try:
                with outdir.writing(staging):
                    man = _build(ins, staging, wanted, src, sps, msb, options)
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


def _build(ins: list[SetInput], od: Path, wanted: set[str], src: str, sps: int, msb: int, options: dict) -> dict:
    sink = ShardSink(od, f"{src.replace('+', '_')}", max_count=sps, max_bytes=msb)
    try:
        for inp in ins:
            for sp in inp.shards:
                try:
                    for key, members in iter_tar_groups(sp, keep=KNOWN_MEMBERS):
                        if key not in wanted:
                            continue
                        rec = json.loads(members["json"])
                        sink.add(key, members, index_row(rec))
                except ShardReadError as e:
                    raise SetOpError(f"{sp}: unreadable shard ({e}); run `defm-data verify` on the input") from e
        shards, rows = sink.close()
    except BaseException:
        sink.abort()
        raise
    mf.write_index(od / mf.INDEX_NAME, rows)
    skipped: dict = {}
    curation: dict = {"kept": 0, "dropped": {}}
    for inp in ins:
        if inp.manifest:
            mf.merge_skips(skipped, inp.manifest.get("skipped", {}))
    curation["kept"] = len(rows)
    man = mf.new_manifest(source=src, options=options, curation_options=None, shards=[s.to_json() for s in shards],
                          skipped=skipped, curation=curation, extra={"built_by": "defm-data shard"})
    mf.atomic_write_json(od / mf.MANIFEST_NAME, man)
    return man
