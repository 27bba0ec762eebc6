"""``defm-data curate``: from an input (a set, a mixture YAML, a URL) and its embeddings to a selection folder.

The embeddings are loaded through :func:`defm_data.curate.store.load_mixture_embeddings`, which aligns an
embedding store or an imported Parquet with the input's samples (one row per sample, the mixture's order);
evaluation sets (``--against``) are loaded the same way, from their own store or the same one.
"""
from __future__ import annotations

import os
from pathlib import Path
from typing import Any, Sequence

import numpy as np
import pyarrow as pa
import pyarrow.compute as pc

from .. import storage
from ..format.codec import DEPTH_MEMBER
from ..format.manifest import INDEX_NAME, load_manifest, read_index
from ..format.record import SampleError, decode_members
from ..stream.mixture import MixtureConfig, compute_quotas, load_mixture
from ..stream.tario import ShardFiles, parse_sample
from .config import CurateConfig, CurateError
from .embeddings import MixtureEmbeddings
from .executor import Runner
from .output import check_out, inputs_of, write_selection
from .pictures import draw
from .store import load_mixture_embeddings
from .pipeline import CurateResult, curate

_KEEP = frozenset(("json", DEPTH_MEMBER))


def epoch_shares(mixture: MixtureConfig, emb: MixtureEmbeddings) -> dict[str, float]:
    """Each source's share of the mixture's epoch (its quota over the epoch), the budgets of ``balance: source``."""
    sizes = np.bincount(np.asarray(emb.source_id), minlength=len(emb.sources)).tolist()
    quotas = compute_quotas(mixture, sizes)
    total = sum(quotas) or 1
    return {s.name: q / total for s, q in zip(mixture.sources, quotas)}


def row_reader(mixture: MixtureConfig, emb: MixtureEmbeddings):
    """``read(rows) -> {row: depth}`` for the pictures: each wanted row's sample read from its set by key."""
    def read(rows: list[int]) -> dict[int, np.ndarray]:
        if not rows:
            return {}
        keys = (emb.keys if isinstance(emb.keys, pa.ChunkedArray) else pa.chunked_array([emb.keys]))
        want = pc.take(keys, pa.array(rows)).to_pylist()
        by_key = {k: r for k, r in zip(want, rows)}
        files = ShardFiles()
        out: dict[int, np.ndarray] = {}
        for src in mixture.sources:
            for d in src.paths:
                m = load_manifest(d)
                t = read_index(storage.join(d, m.get("index", INDEX_NAME)), ["key", "shard", "offset", "size"],
                               max_rows=int(m["num_samples"]))
                t = t.filter(pc.is_in(t.column("key"), value_set=pa.array(list(by_key), pa.string())))
                for key, shard, off, size in zip(*(t.column(c).to_pylist() for c in ("key", "shard", "offset", "size"))):
                    row = by_key.get(key)
                    if row is None or row in out or emb.sources[int(emb.source_id[row])] != src.name:
                        continue
                    where = f"{storage.display(str(d))}/{shard}@{off}"
                    try:
                        k, members = parse_sample(files.read(str(storage.join(d, shard)), int(off), int(size)),
                                                  _KEEP, where)
                        out[row] = decode_members(k, members, with_seg=False)["depth"]
                    except (SampleError, OSError, storage.StorageError):
                        continue  # a tile left blank: the picture is not the place to report a broken shard
        return out
    return read


def run_curate(input: str, embeddings: str, out: str | os.PathLike, cfg: CurateConfig, *,
               against: Sequence[str] = (), against_embeddings: str | None = None, runner: Runner | None = None,
               overwrite: bool = False, pictures: bool = True, progress: bool = True) -> tuple[dict[str, Any], CurateResult]:
    """The whole command; returns the selection's JSON and the result."""
    check_out(out, overwrite)  # before any work
    mixture = load_mixture(input)
    emb = load_mixture_embeddings(mixture, embeddings, progress=progress)
    evaluation, against_inputs = None, []
    if against:
        eval_mix = MixtureConfig(tuple(s for a in against for s in load_mixture(a).sources), origin=", ".join(against))
        names = [s.name for s in eval_mix.sources]
        if len(set(names)) != len(names):
            raise CurateError(f"--against: two evaluation sets share the source name {names!r}")
        evaluation = load_mixture_embeddings(eval_mix, against_embeddings or embeddings, progress=progress)
        against_inputs = inputs_of(eval_mix)
    result = curate(emb, cfg, shares=epoch_shares(mixture, emb), evaluation=evaluation, runner=runner,
                    progress=progress)
    draw_fn = (lambda d: draw(Path(d), result, row_reader(mixture, emb), emb.keys, seed=cfg.seed)) if pictures else None
    meta = write_selection(out, emb, result, inputs=inputs_of(mixture), evaluation=evaluation, against=against_inputs,
                           overwrite=overwrite, pictures=draw_fn)
    return meta, result
