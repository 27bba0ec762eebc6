"""Build small converted sets for loader/stats tests with the real engine pieces (ShardSink, encode_sample, manifest).

Sample ``i`` of set ``name`` has key ``<name>_<i:06d>`` and depth codes ``1000 + i`` (mm) on a tiny frame with a
few holes, so a test can tell from the decoded depth which sample it got.
"""
from __future__ import annotations

from pathlib import Path
from typing import Callable, Sequence

import numpy as np

from defm_data.format import manifest as mf
from defm_data.format.record import encode_sample
from defm_data.format.sample import DepthSample
from defm_data.format.shards import ShardSink


def sample_key(name: str, i: int) -> str:
    return f"{name}_{i:06d}"


def default_depth(i: int, h: int, w: int) -> np.ndarray:
    codes = np.full((h, w), 1000 + i, dtype=np.uint16)
    codes[0, : (i % w)] = 0  # a few holes, varying per sample
    return codes


def make_set(directory: Path, name: str, shard_sizes: Sequence[int], *, h: int = 6, w: int = 8,
             codes_fn: Callable[[int, int, int], np.ndarray] = default_depth,
             extra_members: dict[int, dict[str, bytes]] | None = None,
             divisor_fn: Callable[[int], float] = lambda i: 1000.0,
             metres_fn: Callable[[int, int, int], np.ndarray] | None = None, float_storage: str = "f16") -> Path:
    """A finished set (shards, index.parquet, manifest.json) of ``sum(shard_sizes)`` samples at ``directory``.

    Sample ``i`` holds ``codes_fn(i, h, w)`` with divisor ``divisor_fn(i)``, or, with ``metres_fn``, float metres
    stored as ``float_storage``."""
    directory.mkdir(parents=True, exist_ok=True)
    shards, rows = [], []
    i = 0
    for j, n in enumerate(shard_sizes):
        sink = ShardSink(directory, f"{name}-{j:04d}", max_count=10**9)
        for _ in range(n):
            key = sample_key(name, i)
            depth = ({"depth": metres_fn(i, h, w)} if metres_fn else
                     {"codes": codes_fn(i, h, w), "divisor": divisor_fn(i)})
            s = DepthSample(origin={"path": f"{i:06d}"}, labels={"class": i % 7}, **depth)
            members, rec = encode_sample(s, source=name, key=key, level=1, float_storage=float_storage)
            members.update((extra_members or {}).get(i, {}))
            sink.add(key, members, {"width": rec["width"], "height": rec["height"],
                                    "valid_fraction": rec["valid_fraction"], "depth_min": rec["depth_min"],
                                    "depth_median": rec["depth_median"], "depth_max": rec["depth_max"],
                                    "origin": str(i), "split": "train", "label": i % 7})
            i += 1
        got, r = sink.close()
        shards += [s.to_json() for s in got]
        rows += r
    mf.write_index(directory / mf.INDEX_NAME, rows)
    man = mf.new_manifest(source=name, options={}, curation_options=None, shards=shards, skipped={},
                          curation={"kept": i, "dropped": {}})
    mf.atomic_write_json(directory / mf.MANIFEST_NAME, man)
    return directory


def key_index(key: str) -> int:
    return int(key.rsplit("_", 1)[1])
