"""``--dry-run``: every input decoded and curated as a real run would, nothing written."""
from __future__ import annotations

import time
from pathlib import Path

from ..format import manifest as mf
from .converter import Converter
from .plan import Plan
from .summary import ConvertSummary
from .units import curated_samples


def dry_run(plan: Plan, conv: Converter, t0: float) -> ConvertSummary:
    """Decode and curate every input without writing anything; report what would be kept."""
    summary = ConvertSummary(out=Path(plan.spec.out), units_total=plan.num_units,
                             skipped=mf.merge_skips({}, plan.skipped), ignored=dict(plan.ignored))
    dropped: dict[str, int] = {}
    for u in range(plan.num_units):
        # zstd level 1: the bytes are thrown away, and curation judges the decoded depth, which the level does not change
        for _ in curated_samples(plan.spec, conv, plan.unit_items(u), plan.unit_offsets(u), summary.skipped, dropped,
                                 level=1):
            summary.num_samples += 1
    if plan.dropped_by_target:
        dropped["target_count"] = plan.dropped_by_target
    summary.curation = {"kept": summary.num_samples, "dropped": dropped}
    summary.dry_run = True
    summary.seconds = time.perf_counter() - t0
    return summary
