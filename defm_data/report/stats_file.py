"""A ``stats.json`` that ``defm-data stats`` wrote, read for the report and checked enough that showing it cannot
fail halfway: the per-channel mean/std (both modes), per source, and the depth and valid-fraction histograms."""
from __future__ import annotations

import os
from typing import Any

from .. import storage
from ..format.documents import read_json_document
from .gather import ReportError

STATS_FORMAT = "defm-stats"


def _numbers(v: Any, n: int | None = None) -> bool:
    """A list of ``n`` (any number of) JSON numbers; NaN and infinity count (a std of nothing is NaN)."""
    return isinstance(v, list) and (n is None or len(v) == n) and all(
        isinstance(x, (int, float)) and not isinstance(x, bool) for x in v)


def load_stats(path: str | os.PathLike) -> dict[str, Any]:
    where = storage.display(str(path))
    if not storage.exists(path):
        raise ReportError(f"{where}: missing")
    st = read_json_document(path, STATS_FORMAT, ReportError, hint=" (a file `defm-data stats` wrote)")
    for k in ("mean", "std"):
        if not _numbers(st.get(k), 3):
            raise ReportError(f"{where}: {k} is not three numbers")
    for name, key, edges in (("histograms", "counts", "edges_m"), ("valid_fraction", "counts", "edges")):
        hs = st.get(name, {})
        if not isinstance(hs, dict):
            raise ReportError(f"{where}: {name} is not an object")
        for src, h in hs.items():
            if not (isinstance(h, dict) and _numbers(h.get(key)) and _numbers(h.get(edges))
                    and len(h[edges]) == len(h[key]) + 1):
                raise ReportError(f"{where}: {name}[{src!r}] has no matching {edges} and {key}")
    per = st.get("per_source", {})
    if not isinstance(per, dict) or not all(isinstance(v, dict) and _numbers(v.get("mean"), 3)
                                            and _numbers(v.get("std"), 3) for v in per.values()):
        raise ReportError(f"{where}: per_source is not a map of sources to mean and std")
    return st
