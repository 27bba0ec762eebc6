"""``verify``: recount, rehash and decode every sample of a set; any mismatch is a failure."""
from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import pyarrow.parquet as pq

from ..format.manifest import INDEX_NAME, ManifestError, load_manifest, resolve_set_dir
from .reader import ReadErrors, iter_shard
from ..format.shards import sha256_file
from .. import storage


@dataclass
class VerifyReport:
    set_dir: Path | str
    shards_checked: int = 0
    samples_checked: int = 0
    problems: list[str] = field(default_factory=list)

    @property
    def ok(self) -> bool:
        return not self.problems


def verify_set(path: str | Path, *, decode: bool = True, progress: bool = False) -> VerifyReport:
    d = resolve_set_dir(path)
    rep = VerifyReport(d)
    try:
        m = load_manifest(d)
    except ManifestError as e:
        rep.problems.append(str(e))
        return rep
    index_keys: dict[str, list[str]] = {}
    idx_path = storage.join(d, m.get("index", INDEX_NAME))
    if storage.exists(idx_path):
        t = pq.read_table(storage.local_copy(idx_path), columns=["key", "shard"])
        for k, s in zip(t.column("key").to_pylist(), t.column("shard").to_pylist()):
            index_keys.setdefault(s, []).append(k)
        if t.num_rows != m["num_samples"]:
            rep.problems.append(f"{idx_path}: {t.num_rows} rows, manifest says {m['num_samples']} samples")
    else:
        rep.problems.append(f"{idx_path}: missing")
    total = 0
    shards = m["shards"]
    it = shards
    if progress:
        from tqdm import tqdm

        it = tqdm(shards, desc="verify", unit="shard")
    for s in it:
        sp = storage.join(d, s["path"])
        rep.shards_checked += 1
        if not storage.exists(sp):
            rep.problems.append(f"{sp}: missing")
            continue
        size = storage.size_of(sp)
        if size != s["bytes"]:
            rep.problems.append(f"{sp}: {size} bytes, manifest says {s['bytes']}")
        digest = sha256_file(sp)
        if digest != s["sha256"]:
            rep.problems.append(f"{sp}: sha256 {digest[:12]}…, manifest says {s['sha256'][:12]}…")
        if not decode:
            continue
        errors = ReadErrors()
        keys = []
        for sample in iter_shard(sp, errors=errors):
            keys.append(sample["key"])
            meta, depth = sample["meta"], sample["depth"]
            if depth.shape != (meta["height"], meta["width"]):
                rep.problems.append(f"{sp}: {sample['key']} decodes to {depth.shape}, record says "
                                    f"{meta['height']}x{meta['width']}")
            vf = float((depth > 0).mean())
            if abs(vf - meta["valid_fraction"]) > 1e-5:
                rep.problems.append(f"{sp}: {sample['key']} valid fraction {vf:.6f}, record says {meta['valid_fraction']}")
            if not np.isfinite(depth).all() or (depth < 0).any():
                rep.problems.append(f"{sp}: {sample['key']} has non-finite or negative depth")
        for reason, n in errors.counts.items():
            rep.problems.append(f"{sp}: {n} × {reason} ({errors.examples[reason][0]})")
        if len(keys) != s["num_samples"]:
            rep.problems.append(f"{sp}: {len(keys)} decodable samples, manifest says {s['num_samples']}")
        if s["path"] in index_keys and index_keys[s["path"]] != keys:
            rep.problems.append(f"{sp}: keys differ from the index")
        total += len(keys)
    rep.samples_checked = total
    if decode and total != m["num_samples"]:
        rep.problems.append(f"{d}: {total} samples decoded, manifest says {m['num_samples']}")
    return rep
