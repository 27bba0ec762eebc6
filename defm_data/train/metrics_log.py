"""A run's metrics: ``metrics.jsonl`` (one JSON object per logged step and per evaluation), a tqdm bar, and
TensorBoard when enabled and installed. Only the main rank writes.

``iter`` is the 0-based step index in step records and the number of steps done in evaluation records (0 = before
the first step). A resumed run first drops what a stopped run logged after its last checkpoint.
"""
from __future__ import annotations

import json
import sys
import warnings
from pathlib import Path
from typing import Any, Mapping

from ..format.bounded import ParseError, parse_json

METRICS_FILE = "metrics.jsonl"


def _before_resume(rec: Mapping[str, Any], start_it: int) -> bool:
    """Records that precede the resume point: steps < start (``iter`` = step index) and evaluations made after
    ``start`` steps or fewer (``iter`` = steps done)."""
    it = int(rec.get("iter", -1))
    return it < start_it or (any(k.endswith("knn_top1") for k in rec) and it == start_it)


def _kept_line(line: str, start_it: int, where: Path) -> bool:
    """A line of a resumed run's log that stays: a JSON object from before the resume point (a line cut short
    by a crash, or anything else, goes)."""
    if not line.strip():
        return False
    try:
        rec = parse_json(line, str(where))
    except ParseError:
        return False
    return isinstance(rec, dict) and _before_resume(rec, start_it)


class MetricsLog:
    def __init__(self, out: Path, enabled: bool, start_it: int, *, progress: bool, total: int, tensorboard: bool):
        self.enabled = enabled
        self.path = out / METRICS_FILE
        self.bar = None
        self.tb = None
        if not enabled:
            return
        if self.path.exists():  # drop what a stopped run logged after its last checkpoint
            kept = [ln for ln in self.path.read_text().splitlines() if _kept_line(ln, start_it, self.path)]
            self.path.write_text("".join(ln + "\n" for ln in kept))
        self.f = self.path.open("a")
        if progress:
            from tqdm import tqdm

            self.bar = tqdm(total=total, initial=start_it, desc="train", dynamic_ncols=True, file=sys.stderr)
        if tensorboard:
            try:
                from torch.utils.tensorboard import SummaryWriter

                self.tb = SummaryWriter(str(out / "tb"))
            except ImportError:
                warnings.warn("train.tensorboard is on but tensorboard is not installed; logging to JSONL only")

    def record(self, rec: Mapping[str, Any]) -> None:
        if not self.enabled:
            return
        self.f.write(json.dumps(rec) + "\n")
        self.f.flush()
        if self.tb is not None:
            for k, v in rec.items():
                if k != "iter" and isinstance(v, (int, float)):
                    self.tb.add_scalar(k, v, rec["iter"])

    def message(self, text: str) -> None:
        if self.bar is not None:
            self.bar.write(text)

    def step(self, n: int = 1) -> None:
        if self.bar is not None:
            self.bar.update(n)

    def postfix(self, **kw: Any) -> None:
        if self.bar is not None:
            self.bar.set_postfix(**kw)

    def close(self) -> None:
        if not self.enabled:
            return
        self.f.close()
        if self.bar is not None:
            self.bar.close()
        if self.tb is not None:
            self.tb.close()
