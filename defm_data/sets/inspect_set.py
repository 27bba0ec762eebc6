"""``inspect``: a set's summary from its manifest and Parquet index (no shard is read)."""
from __future__ import annotations

from collections import Counter
from pathlib import Path

import numpy as np

from ..format.manifest import ManifestError, load_manifest, read_index, resolve_set_dir
from .. import storage


def _q(a: np.ndarray, q: float) -> float:
    return float(np.quantile(a, q)) if a.size else 0.0


def summary_lines(path: str | Path) -> list[str]:
    d = resolve_set_dir(path)
    m = load_manifest(d)
    ip = storage.join(d, m["index"])
    try:
        t = read_index(ip, max_rows=m["num_samples"])
    except (OSError, ValueError) as e:  # refused from its footer (more rows than the set has samples) or unreadable
        raise ManifestError(f"{e}") from e
    lines = [
        f"set        {d}",
        f"source     {m['source']}  (tool {m['tool_version']}, format v{m['format_version']}, created {m['created']})",
        f"samples    {m['num_samples']} in {len(m['shards'])} shards, {m.get('total_bytes', 0) / 1e6:.1f} MB "
        f"({m.get('total_bytes', 0) / max(m['num_samples'], 1) / 1e3:.1f} kB/sample)",
    ]
    if t.num_rows:
        w, h = np.asarray(t["width"]), np.asarray(t["height"])
        sizes = Counter(zip(w.tolist(), h.tolist())).most_common(3)
        lines.append("resolution " + ", ".join(f"{a}x{b} ({n})" for (a, b), n in sizes))
        lines.append(f"{'':11s}{'p5':>9s} {'median':>9s} {'p95':>9s}")
        for col in ("valid_fraction", "depth_min", "depth_median", "depth_max"):
            a = np.asarray(t[col], dtype=np.float64)
            lines.append(f"{col:11s}{_q(a, .05):9.3f} {_q(a, .5):9.3f} {_q(a, .95):9.3f}")
        labels = [x for x in t["label"].to_pylist() if x is not None]
        if labels:
            c = Counter(labels)
            lines.append("labels     " + ", ".join(f"{k}:{v}" for k, v in sorted(c.items())))
        splits = Counter(t["split"].to_pylist())
        lines.append("splits     " + ", ".join(f"{k}:{v}" for k, v in sorted(splits.items())))
    cur = m.get("curation", {})
    if cur:
        dropped = cur.get("dropped", {})
        lines.append(f"curation   kept {cur.get('kept', 0)}" + "".join(f", {k} {v}" for k, v in sorted(dropped.items())))
    for reason, v in sorted(m.get("skipped", {}).items()):
        lines.append(f"skipped    {reason}: {v['count']}  e.g. {v['examples'][0] if v['examples'] else ''}")
    return lines
