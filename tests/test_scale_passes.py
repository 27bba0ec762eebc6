"""The whole-set passes scaled out: ``verify``, ``shard`` and ``stats`` on workers, on ``--part`` slices and on Ray
give the same result as one process; ``kill -9`` mid-pass resumes without redoing what was finished."""
from __future__ import annotations

import json
import subprocess
from pathlib import Path

import numpy as np
import pyarrow.parquet as pq
import pytest

from _procs import CLI, kill_when
from _setmaker import make_set
from defm_data.format.manifest import load_manifest
from defm_data.sets.passes import PassOptions, PassError
from defm_data.sets.setops import build_set
from defm_data.sets.stats import compute_stats
from defm_data.sets.verify import verify_set


def _damaged_set(root: Path) -> Path:
    """12 shards; one with a flipped bit inside a sample's depth, one index row with another sample's offset."""
    d = make_set(root / "d", "d", [5] * 12, h=12, w=16)
    shard = d / "d-0004-0000.tar"
    data = bytearray(shard.read_bytes())
    data[1600] ^= 0x01
    shard.write_bytes(bytes(data))
    t = pq.read_table(d / "index.parquet").to_pylist()
    t[30]["offset"] = t[31]["offset"]
    import pyarrow as pa

    pq.write_table(pa.Table.from_pylist(t, schema=pq.read_schema(d / "index.parquet")), d / "index.parquet")
    return d


def _set_bytes(d: Path) -> dict[str, bytes]:
    return {p.name: p.read_bytes() for p in sorted(d.iterdir()) if p.is_file() and p.suffix in (".tar", ".parquet")}


def _manifest(d: Path) -> dict:
    m = load_manifest(d)
    m.pop("created")
    return m


def test_verify_gives_one_report_whatever_the_workers_or_parts(tmp_path):
    d = _damaged_set(tmp_path)
    one = verify_set(d)
    assert not one.ok and one.shards_checked == 12 and one.samples_checked == 60
    assert any("d-0004-0000.tar: sha256" in p for p in one.problems)
    assert any("index rows (key, offset, size) differ" in p for p in one.problems)
    assert verify_set(d, workers=3).problems == one.problems
    first = verify_set(d, part="0/3")
    assert not first.complete and first.shards_checked == 4 and (d / ".defm-verify").is_dir()
    second = verify_set(d, part="2/3")
    assert not second.complete and second.shards_checked == 4
    last = verify_set(d, part="1/3", workers=2)  # the part that completes the set reports the whole set
    assert last.complete and last.problems == one.problems and last.samples_checked == 60
    assert verify_set(d).problems == one.problems  # a later run is a fresh pass
    assert not (d / ".defm-verify").exists()
    with pytest.raises(PassError, match="--workers"):
        PassOptions(workers=0)


def _converted(out: Path, count: int, per_shard: int) -> Path:
    from defm_data.convert.engine import ConvertSpec, convert

    convert(ConvertSpec(source="synthetic", root=None, out=str(out), samples_per_shard=per_shard, zstd_level=1,
                        options={"count": count, "seed": 3, "width": 24, "height": 16}), progress=False)
    return out


def test_verify_reuses_the_results_of_an_interrupted_run_but_not_of_a_changed_shard(tmp_path):
    d = _converted(tmp_path / "s", 24, 4)
    first = verify_set(d, part="0/2")
    assert first.ok and not first.complete
    shard = sorted(d.glob("*.tar"))[1]
    data = shard.read_bytes()
    shard.unlink()
    shard.write_bytes(data)  # the same bytes in a new file: checked again
    rep = verify_set(d)
    assert rep.ok and rep.complete and rep.shards_reused == 2  # shards 0 and 2 of part 0; shard 1 checked again


def test_shard_gives_the_same_bytes_whatever_the_workers_or_parts(tmp_path):
    a = make_set(tmp_path / "a", "a", [7] * 6)
    b = make_set(tmp_path / "b", "b", [9, 9, 3], extra_members={2: {"txt": b"an unknown member"}})  # not canonical
    common = dict(samples_per_shard=8, val_fraction=0.25, seed=4)
    ref = build_set([a, b], tmp_path / "ref", val_out=tmp_path / "ref_val", **common)
    assert ref["out"]["num_samples"] + ref["val"]["num_samples"] == 63
    build_set([a, b], tmp_path / "w", val_out=tmp_path / "w_val", workers=3, **common)
    assert build_set([a, b], tmp_path / "p", val_out=tmp_path / "p_val", part="1/2", **common) == {}
    assert (tmp_path / ".p.defm-work").is_dir()
    seen = []
    build_set([a, b], tmp_path / "p", val_out=tmp_path / "p_val", part="0/2", workers=2,
              on_pass=lambda name, done: seen.append((name, done.run, done.reused)), **common)
    assert seen[0] == ("check inputs", 4, 0) and seen[1][0] == "write out"
    assert not (tmp_path / ".p.defm-work").exists()
    for name in ("w", "p"):
        assert _set_bytes(tmp_path / name) == _set_bytes(tmp_path / "ref")
        assert _set_bytes(tmp_path / f"{name}_val") == _set_bytes(tmp_path / "ref_val")
        assert _manifest(tmp_path / name) | {"options": None} == _manifest(tmp_path / "ref") | {"options": None}
    assert verify_set(tmp_path / "p").ok and verify_set(tmp_path / "p_val").ok
    assert load_manifest(tmp_path / "ref")["index_sha256"]


def test_shard_writes_what_one_sink_writes_from_samples_that_are_not_canonical(tmp_path):
    """An input member this tool does not know is dropped and the rest rewritten with the fixed headers: the new
    shard is member_bytes of what the readers keep, as a single ShardSink writes it."""
    from defm_data.format.shards import ShardSink
    from defm_data.sets.reader import iter_shard, scan_shard

    b = make_set(tmp_path / "b", "b", [6], extra_members={1: {"txt": b"x" * 700}, 4: {"aaa": b"y"}})
    build_set([b], tmp_path / "out", samples_per_shard=4)
    expect = tmp_path / "expect"
    expect.mkdir()
    sink = ShardSink(expect, "b", max_count=4)
    for ss in scan_shard(b / "b-0000-0000.tar"):
        sink.add(ss.tar.key, ss.tar.members, {})
    sink.close()
    got = sorted((tmp_path / "out").glob("*.tar"))
    assert [p.name for p in got] == ["b-0000.tar", "b-0001.tar"]
    for p in got:
        assert p.read_bytes() == (expect / p.name).read_bytes()
    assert len(list(iter_shard(got[0]))) == 4


def test_a_keep_mask_narrows_what_shard_chooses_from(tmp_path):
    a = make_set(tmp_path / "a", "a", [10, 10])
    m = build_set([a], tmp_path / "out", target_count=5,
                  keep=lambda t: np.asarray([int(k[-6:]) % 2 == 0 for k in t.column("key").to_pylist()]))["out"]
    from defm_data import iter_samples

    keys = [s["key"] for s in iter_samples(tmp_path / "out")]
    assert m["num_samples"] == 5 and all(int(k[-6:]) % 2 == 0 for k in keys)


def test_stats_parts_add_up_to_the_single_run(tmp_path):
    a = make_set(tmp_path / "a", "a", [6] * 5)
    one = compute_stats(a, tmp_path / "one.json", progress=False, plot=False, resume=False)
    for p in (a / ".stats").rglob("*.json"):
        p.unlink()
    part = compute_stats(a, tmp_path / "parts.json", progress=False, plot=False, part="1/2")
    assert part["complete"] is False and part["shards"]["done"] == 3 and not (tmp_path / "parts.json").exists()
    last = compute_stats(a, tmp_path / "parts.json", progress=False, plot=False, part="0/2")
    assert last["shards"] == {"total": 5, "computed": 2, "reused": 3}
    for k in ("mean", "std", "modes", "per_source", "histograms", "valid_fraction", "errors"):
        assert last[k] == one[k]


def _results(folder: Path) -> int:
    return len(list(folder.glob("t-*.json"))) if folder.is_dir() else 0


@pytest.mark.slow
def test_kill_minus_9_mid_verify_resumes_without_redoing_finished_shards(tmp_path):
    d = make_set(tmp_path / "v", "v", [20] * 40, h=16, w=24)
    ref = verify_set(d)
    journal = d / ".defm-verify"
    kill_when(["verify", str(d), "--no-progress"], lambda: _results(journal) >= 4)
    done = _results(journal)
    assert 0 < done < 40
    r = subprocess.run(CLI + ["verify", str(d), "--no-progress"], capture_output=True, text=True)
    *problems, summary = r.stdout.splitlines()
    assert problems == [f"FAIL {p}" for p in ref.problems] and r.returncode == 1
    assert f"40 shards ({done} from an interrupted run), 800 samples checked" in summary and not journal.exists()


@pytest.mark.slow
@pytest.mark.parametrize("stage", ["check inputs", "write out"])
def test_kill_minus_9_mid_shard_resumes_and_gives_the_same_set(tmp_path, stage):
    a = make_set(tmp_path / "a", "a", [20] * 30, h=16, w=24)
    build_set([a], tmp_path / "ref", val_out=tmp_path / "ref_val", samples_per_shard=10, val_fraction=0.1, seed=2)
    args = ["shard", str(a), "--samples-per-shard", "10", "--val-fraction", "0.1", "--seed", "2", "--no-progress",
            "--out", str(tmp_path / "out"), "--val-out", str(tmp_path / "val")]
    work = tmp_path / ".out.defm-work"
    folder = work if stage == "check inputs" else work / "build-out"
    kill_when(args, lambda: _results(folder) >= 3)
    done = _results(folder)
    assert not (tmp_path / "out" / "manifest.json").exists()
    r = subprocess.run(CLI + args, capture_output=True, text=True, check=True)
    assert f"{stage}: {done} of " in r.stdout, r.stdout
    assert _set_bytes(tmp_path / "out") == _set_bytes(tmp_path / "ref")
    assert _set_bytes(tmp_path / "val") == _set_bytes(tmp_path / "ref_val")
    assert not work.exists() and not list(tmp_path.glob(".*staging"))


@pytest.mark.slow
def test_one_ray_session_gives_the_local_results(tmp_path, monkeypatch):
    ray = pytest.importorskip("ray")
    monkeypatch.delenv("RAY_ADDRESS", raising=False)
    d = _damaged_set(tmp_path)
    a = make_set(tmp_path / "a", "a", [7] * 4)
    local_v = verify_set(d)
    local_s = compute_stats(a, tmp_path / "l.json", progress=False, plot=False, resume=False)
    build_set([a], tmp_path / "local", samples_per_shard=5)
    ray.init(num_cpus=2, include_dashboard=False, logging_level="WARNING", log_to_driver=False)
    try:
        assert verify_set(d, executor="ray").problems == local_v.problems
        ray_s = compute_stats(a, tmp_path / "r.json", progress=False, plot=False, resume=False, executor="ray")
        build_set([a], tmp_path / "ray", samples_per_shard=5, executor="ray")
    finally:
        ray.shutdown()
    assert ray_s["mean"] == local_s["mean"] and ray_s["histograms"] == local_s["histograms"]
    assert _set_bytes(tmp_path / "ray") == _set_bytes(tmp_path / "local")
    assert json.loads((tmp_path / "ray" / "manifest.json").read_text())["shards"] == \
        json.loads((tmp_path / "local" / "manifest.json").read_text())["shards"]
