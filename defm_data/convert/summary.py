"""What a conversion did (counts, skips, curation, units, time), and its progress bar."""
from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from ..format import manifest as mf


@dataclass
class ConvertSummary:
    out: Path
    num_samples: int = 0
    total_bytes: int = 0
    skipped: dict[str, dict] = field(default_factory=dict)
    ignored: dict[str, dict] = field(default_factory=dict)
    curation: dict[str, Any] = field(default_factory=dict)
    units_total: int = 0
    units_done_before: int = 0
    units_run: int = 0
    seconds: float = 0.0
    finished: bool = False
    dry_run: bool = False

    def add_unit(self, rec: dict) -> None:
        """Count one committed unit's record into the totals."""
        self.num_samples += sum(s["num_samples"] for s in rec["shards"])
        self.total_bytes += sum(s["bytes"] for s in rec["shards"])
        mf.merge_skips(self.skipped, rec["skipped"])
        mf.merge_curation(self.curation, rec["curation"])

    @property
    def num_skipped(self) -> int:
        return sum(v["count"] for v in self.skipped.values())

    def lines(self) -> list[str]:
        rate = self.num_samples / self.seconds if self.seconds > 0 else 0.0
        if self.dry_run:
            out = [f"dry run for {self.out} (nothing written): {self.num_samples} samples would be kept, "
                   f"{self.num_skipped} inputs skipped; {self.seconds:.1f} s"]
            out += self._skip_lines()
            return out + [f"curation would drop {r}: {n}" for r, n in sorted(self.curation.get("dropped", {}).items())]
        out = [f"set: {self.out}" + ("" if self.finished else "  (unfinished: run the remaining parts)"),
               f"converted: {self.num_samples} samples, {self.total_bytes / 1e6:.1f} MB in {self.seconds:.1f} s"
               f" ({rate:.1f} samples/s); units {self.units_run} run, {self.units_done_before} already done,"
               f" {self.units_total} total"]
        out += self._skip_lines()
        for reason, n in sorted(self.curation.get("dropped", {}).items()):
            out.append(f"curation dropped {reason}: {n}")
        return out

    def _skip_lines(self) -> list[str]:
        lines = []
        for word, table in (("skipped", self.skipped), ("ignored", self.ignored)):
            for reason, v in sorted(table.items()):
                lines.append(f"{word} {reason}: {v['count']}" + (f"  e.g. {v['examples'][0]}" if v["examples"] else ""))
        return lines


class _NoBar:
    def update(self, n: int = 1) -> None: ...
    def set_postfix(self, **kw: Any) -> None: ...
    def close(self) -> None: ...


def progress_bar(*, total: int, initial: int, enabled: bool, desc: str):
    if not enabled:
        return _NoBar()
    from tqdm import tqdm

    return tqdm(total=total, initial=initial, desc=desc, unit="input", dynamic_ncols=True)
