"""``shard``: build a new set from existing sets or conversion parts.

Merge several sets (or the part folders of a ``--part i/N`` conversion), split off a validation set, subsample to
a target count, or re-pack to another shard size. Samples are copied member for member (no re-encoding), so
the result decodes bit-identically; the new set gets a fresh manifest and index. Selection is by a seeded hash of
the key, so it does not depend on input order or shard layout.
"""
from __future__ import annotations

import hashlib
import json
from dataclasses import dataclass
from pathlib import Path
from typing import Iterable

from ..format import manifest as mf
from ..convert.engine import clear_set
from ..convert.units import UNITS_DIR, index_row
from .reader import KNOWN_MEMBERS
from ..format.shards import DEFAULT_MAX_BYTES, DEFAULT_MAX_COUNT, ShardReadError, ShardSink, iter_tar_groups
from ..errors import DefmError
from .. import storage


class SetOpError(DefmError):
    pass


@dataclass
class SetInput:
    directory: Path | str
    shards: list[Path | str]
    source: str
    manifest: dict | None


def open_input(path: str | Path) -> SetInput:
    d = mf.resolve_set_dir(path)
    if storage.is_remote(d):
        return _open_remote_input(str(d))
    if (d / mf.MANIFEST_NAME).exists():
        m = mf.load_manifest(d)
        return SetInput(d, [d / s["path"] for s in m["shards"]], m["source"], m)
    units = sorted((d / UNITS_DIR).glob("unit-*.json"))
    if not units:
        raise SetOpError(f"{d}: neither a set (manifest.json) nor a conversion part (units/*.json)")
    shards, source = [], ""
    for u in units:
        rec = json.loads(u.read_text())
        shards += [d / s["path"] for s in rec["shards"]]
    plan = d / ".plan" / "plan.json"
    if plan.exists():
        source = json.loads(plan.read_text())["spec"]["source"]
    return SetInput(d, shards, source, None)


def _h(key: str, seed: int) -> int:
    return int.from_bytes(hashlib.blake2b(f"{seed}:{key}".encode(), digest_size=8).digest(), "little")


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
    outs = {"out": (out if storage.is_remote(out) else Path(out), keep)}
    if n_val:
        outs["val"] = (val_out if storage.is_remote(val_out) else Path(val_out), val_keys)
    written = {}
    for role, (od, wanted) in outs.items():
        written[role] = _write(ins, od, wanted, src, samples_per_shard, max_shard_bytes, overwrite,
                               {"inputs": [str(i.directory) for i in ins], "seed": seed, "role": role,
                                "target_count": target_count, "val_fraction": val_fraction})
    return written


def _write(ins: list[SetInput], od: Path, wanted: set[str], src: str, sps: int, msb: int, overwrite: bool,
           options: dict) -> dict:
    if storage.is_remote(od):
        return _write_remote(ins, str(od), wanted, src, sps, msb, overwrite, options)
    if (od / mf.MANIFEST_NAME).exists():
        if not overwrite:
            raise SetOpError(f"{od} already holds a finished set; pass --overwrite to replace it")
    if od.exists():
        clear_set(od)
    od.mkdir(parents=True, exist_ok=True)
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


def _open_remote_input(d: str) -> SetInput:
    """A set (or a conversion part: unit records, no manifest) at a URL."""
    from ..storage import fs as rfs

    if storage.exists(storage.join(d, mf.MANIFEST_NAME)):
        m = mf.load_manifest(d)
        return SetInput(d, [storage.join(d, s["path"]) for s in m["shards"]], m["source"], m)
    try:
        names = sorted(n for n in rfs.list_objects(d) if n.startswith(f"{UNITS_DIR}/unit-") and n.endswith(".json"))
    except storage.StorageError as e:
        raise SetOpError(str(e)) from e
    if not names:
        raise SetOpError(f"{storage.display(d)}: neither a set (manifest.json) nor a conversion part (units/*.json)")
    shards, source = [], ""
    for n in names:
        rec = json.loads(rfs.read_bytes(str(storage.join(d, n))))
        shards += [storage.join(d, s["path"]) for s in rec["shards"]]
    plan = storage.join(d, ".plan/plan.json")
    if storage.exists(plan):
        source = json.loads(rfs.read_bytes(str(plan)))["spec"]["source"]
    return SetInput(d, shards, source, None)


def _write_remote(ins: list[SetInput], url: str, wanted: set[str], src: str, sps: int, msb: int, overwrite: bool,
                  options: dict) -> dict:
    """Build the set in a local staging folder, then upload shards, index and manifest, in that order."""
    from ..convert.remote_out import remove_old_set
    from ..storage import fs as rfs
    from ..storage.upload import staging_dir, upload_in_order
    from ..storage.urls import READ_ONLY, scheme_of

    try:
        url = storage.check_url(url)
        if scheme_of(url) in READ_ONLY:
            raise SetOpError(f"{storage.display(url)}: {scheme_of(url)}:// locations are read-only")
        listing = rfs.list_objects(url)
    except storage.StorageError as e:
        raise SetOpError(str(e)) from e
    if mf.MANIFEST_NAME in listing and not overwrite:
        raise SetOpError(f"{storage.display(url)} already holds a finished set; pass --overwrite to replace it")
    if listing and not overwrite:
        raise SetOpError(f"{storage.display(url)} is not empty ({len(listing)} objects, e.g. {sorted(listing)[0]}); "
                         "choose an empty prefix or pass --overwrite")
    staged = staging_dir(url)
    clear_set(staged)
    man = _write(ins, staged, wanted, src, sps, msb, True, options)  # the inputs are read in full first
    if listing:
        remove_old_set(url, listing)
    upload_in_order(staged, url, [[s["path"] for s in man["shards"]], [mf.INDEX_NAME], [mf.MANIFEST_NAME]])
    clear_set(staged)
    return man
