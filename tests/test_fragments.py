"""Units cut into fragments (several workers) give the bytes of whole units (one worker): shards, index, records,
skips and every curation decision, including the ones that depend on earlier samples of the unit."""
from __future__ import annotations

import json
import subprocess
from dataclasses import dataclass
from pathlib import Path
from typing import Iterator

import numpy as np
import pytest

from _procs import CLI, kill_when

from defm_data.convert.converter import Converter, ConverterOptions, Skipped, SkipInput, option, register
from defm_data.convert.engine import ConvertSpec, convert
from defm_data.convert.plan import FragmentTask, Plan, UnitTask, plan_tasks
from defm_data.format.manifest import load_manifest, read_index
from defm_data.format.sample import DepthSample
from defm_data.sets.verify import verify_set


@dataclass
class TrickyOptions(ConverterOptions):
    count: int = option(120, "inputs")


@register
class Tricky(Converter):
    """Inputs in two sequences with everything the in-order decisions depend on: repeated origins across the
    unit, multi-frame inputs with a bad frame, unreadable and unencodable inputs, static stretches (near
    duplicates), empty frames, sizes that cut shards by bytes."""

    name = "tricky_fragments"
    needs_input = False
    Options = TrickyOptions

    def items(self) -> list[str]:
        return [f"{'ab'[i % 2]}/{i:04d}" for i in range(self.options.count)]

    def read(self, item: str) -> Iterator[DepthSample | Skipped]:
        i = int(item.split("/")[1])
        rng = np.random.default_rng(i // 8)  # eight inputs in a row look alike: near duplicates
        codes = (rng.integers(500, 4000, (12 + (i // 8) % 5, 16)) + (i % 3)).astype(np.uint16)
        if i % 17 == 5:
            raise SkipInput("unreadable", f"input {i}")
        if i % 11 == 3:
            codes[:] = 0  # low valid fraction
        yield DepthSample(origin={"path": item}, codes=codes, divisor=1000.0)
        if i % 7 == 2:  # a multi-frame input: a bad frame, then a frame repeating an earlier input's origin
            yield Skipped("bad_frame", f"{item} frame 1")
            yield DepthSample(origin={"path": f"{'ab'[(i - 2) % 2]}/{i - 2:04d}"}, codes=codes, divisor=1000.0)
        if i % 13 == 4:
            yield DepthSample(origin={"path": f"{item}#big"}, codes=np.full((3, 3), 70000, np.int64), divisor=1.0)

    def sequence_of(self, item: str) -> str:
        return item.split("/")[0]


def _spec(out: Path, **kw) -> ConvertSpec:
    return ConvertSpec(source="tricky_fragments", root=None, out=str(out), options={"count": kw.pop("count", 120)},
                       curation={"stride": 2, "dedup_threshold": 0.05, "keep_fraction": 0.9, "min_valid_fraction": 0.1,
                                 "min_depth_spread": 0.01},
                       samples_per_shard=kw.pop("samples_per_shard", 1000), max_shard_bytes=kw.pop("max_bytes", 9000),
                       zstd_level=1, **kw)


def _everything(out: Path) -> dict:
    m = load_manifest(out)
    m.pop("created")
    records = {p.name: json.loads(p.read_text()) for p in sorted((out / "units").glob("unit-*.json"))}
    return {"manifest": m, "records": records, "index": read_index(out / "index.parquet").to_pylist(),
            "shards": {p.name: p.read_bytes() for p in sorted(out.glob("*.tar"))}}


@pytest.mark.parametrize("items_per_unit", [None, 45])  # 45: odd sequence offsets, which stride sees
def test_fragments_equal_whole_units(tmp_path, items_per_unit):
    runs = {w: _everything(convert(_spec(tmp_path / f"w{w}", items_per_unit=items_per_unit), workers=w,
                                   progress=False).out) for w in (1, 2, 3)}
    one = runs[1]
    m = one["manifest"]
    assert set(m["skipped"]) >= {"unreadable", "bad_frame", "duplicate_origin", "invalid_sample"}
    assert set(m["curation"]["dropped"]) >= {"stride", "subsample", "low_valid_fraction", "near_duplicate"}
    assert len(one["shards"]) > 2  # cut by bytes inside a unit
    assert runs[2] == one and runs[3] == one
    assert not (tmp_path / "w2" / "units" / "fragments").exists()
    assert verify_set(tmp_path / "w2").ok


def test_plan_tasks_share_one_and_a_bit_units():
    plan = Plan(spec=None, items=[f"{i:05d}" for i in range(1200)], items_per_unit=1000)  # type: ignore[arg-type]
    tasks = plan_tasks(plan, [0, 1], 2, splittable=True)
    assert all(isinstance(t, FragmentTask) for t in tasks) and len(tasks) >= 16
    for u in (0, 1):
        mine = [t for t in tasks if t.unit == u]
        assert [t.index for t in mine] == list(range(mine[0].count)) and mine[0].count == len(mine)
        assert mine[0].start == 0 and mine[-1].stop == len(plan.unit_items(u))
        assert all(a.stop == b.start for a, b in zip(mine, mine[1:]))
    assert plan_tasks(plan, [0, 1], 2, splittable=False) == [UnitTask(0), UnitTask(1)]
    small = Plan(spec=None, items=["a", "b", "c"], items_per_unit=1000)  # type: ignore[arg-type]
    assert plan_tasks(small, [0], 4, splittable=True) == [UnitTask(0)]  # too small to cut


@pytest.mark.slow
def test_kill_minus_9_with_fragments_then_rerun_gives_identical_set(tmp_path):
    ref, victim = tmp_path / "ref", tmp_path / "victim"
    args = ["convert", "synthetic", "--count", "400", "--seed", "5", "--width", "64", "--height", "48",
            "--no-progress", "--workers", "2"]
    subprocess.run(CLI + args[:-2] + ["--out", str(ref)], check=True, capture_output=True)  # one worker
    frags = victim / "units" / "fragments"
    kill_when(args + ["--out", str(victim)], lambda: bool(list(frags.glob("*.part"))), group=True, timeout=120)
    assert not (victim / "manifest.json").exists() and list(frags.glob("*.part"))
    subprocess.run(CLI + args + ["--out", str(victim)], check=True, capture_output=True)
    assert {p.name: p.read_bytes() for p in ref.glob("*.tar")} == {p.name: p.read_bytes() for p in victim.glob("*.tar")}
    assert load_manifest(ref)["shards"] == load_manifest(victim)["shards"]
    assert read_index(ref / "index.parquet").equals(read_index(victim / "index.parquet"))
    assert not list(victim.rglob("*.part")) and not list(victim.rglob(".*.tmp"))
    assert verify_set(victim).ok
