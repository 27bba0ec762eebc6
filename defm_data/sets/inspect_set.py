"""``inspect``: a set's summary from its manifest and Parquet index (no shard is read).

The index is read in batches of the columns the summary needs: what stays is one float32 column per depth
statistic (for its quantiles: the index's own columns) and counts of sizes, labels and splits.
"""
from __future__ import annotations

from collections import Counter
from pathlib import Path
from typing import Iterator

import numpy as np
import pyarrow as pa
import pyarrow.compute as pc

from ..format.manifest import ManifestError, iter_index, load_manifest, resolve_set_dir
from .. import storage

_FLOATS = ("valid_fraction", "depth_min", "depth_median", "depth_max")


def _q(a: np.ndarray, q: float) -> float:
    return float(np.quantile(a, q)) if a.size else 0.0


def _counts(col) -> Counter:
    vc = pc.value_counts(col)
    return Counter(dict(zip(vc.field("values").to_pylist(), vc.field("counts").to_pylist())))


def _batches(index: str | Path, max_rows: int) -> Iterator[pa.Table]:
    """The columns the summary needs, a row group at a time; an index refused from its footer (more rows than
    the set has samples) or unreadable is the manifest's error."""
    try:
        yield from iter_index(index, ["width", "height", *_FLOATS, "label", "split"], max_rows=max_rows)
    except (OSError, ValueError, pa.ArrowException) as e:
        raise ManifestError(f"{e}") from e


def summary_lines(path: str | Path) -> list[str]:
    d = resolve_set_dir(path)
    m = load_manifest(d)
    sizes: Counter = Counter()
    seen_at: dict[tuple[int, int], int] = {}  # the first row of each size: ties rank as Counter.most_common ranks
    labels: Counter = Counter()
    splits: Counter = Counter()
    floats: dict[str, list[np.ndarray]] = {c: [] for c in _FLOATS}
    rows = 0
    for t in _batches(storage.join(d, m["index"]), m["num_samples"]):
        w, h = np.asarray(t["width"], np.int64), np.asarray(t["height"], np.int64)
        wh, at, n = np.unique(np.stack([w, h], axis=1), axis=0, return_index=True, return_counts=True)
        for (a, b), i, k in zip(wh.tolist(), at.tolist(), n.tolist()):
            sizes[(a, b)] += k
            seen_at.setdefault((a, b), rows + i)
        rows += t.num_rows
        for c in _FLOATS:
            floats[c].append(np.asarray(t[c], dtype=np.float32))
        labels.update(_counts(t["label"].drop_null()))
        splits.update(_counts(t["split"]))
    lines = [
        f"set        {d}",
        f"source     {m['source']}  (tool {m['tool_version']}, format v{m['format_version']}, created {m['created']})",
        f"samples    {m['num_samples']} in {len(m['shards'])} shards, {m.get('total_bytes', 0) / 1e6:.1f} MB "
        f"({m.get('total_bytes', 0) / max(m['num_samples'], 1) / 1e3:.1f} kB/sample)",
    ]
    if rows:
        top = sorted(sizes.items(), key=lambda kv: (-kv[1], seen_at[kv[0]]))[:3]
        lines.append("resolution " + ", ".join(f"{a}x{b} ({n})" for (a, b), n in top))
        lines.append(f"{'':11s}{'p5':>9s} {'median':>9s} {'p95':>9s}")
        for col in _FLOATS:
            a = np.concatenate(floats[col]).astype(np.float64)
            floats[col] = []
            lines.append(f"{col:11s}{_q(a, .05):9.3f} {_q(a, .5):9.3f} {_q(a, .95):9.3f}")
        if labels:
            lines.append("labels     " + ", ".join(f"{k}:{v}" for k, v in sorted(labels.items())))
        lines.append("splits     " + ", ".join(f"{k}:{v}" for k, v in sorted(splits.items())))
    cur = m.get("curation", {})
    if cur:
        dropped = cur.get("dropped", {})
        lines.append(f"curation   kept {cur.get('kept', 0)}" + "".join(f", {k} {v}" for k, v in sorted(dropped.items())))
    for reason, v in sorted(m.get("skipped", {}).items()):
        lines.append(f"skipped    {reason}: {v['count']}  e.g. {v['examples'][0] if v['examples'] else ''}")
    return lines
