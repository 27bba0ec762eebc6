"""The stream-index cache stays within its byte budget, removing the indexes used the longest ago, and never
removes what it did not write."""
from __future__ import annotations

import json
import os
import shutil
import time
from pathlib import Path

import numpy as np
import pytest

from _setmaker import make_set

from defm_data.stream import MixtureStream, dataset, index_cache
from defm_data.stream.index import SourceIndex, StreamIndexError


@pytest.fixture
def sets(tmp_path) -> list[Path]:
    return [make_set(tmp_path / f"set{i}", f"s{i}", [3 + i, 2]) for i in range(4)]


def _entries(root: Path) -> set[str]:
    return {p.name for p in root.iterdir()}


def _age(d: Path, seconds: float) -> None:
    t = time.time() - seconds
    os.utime(d / index_cache.COMPLETE, (t, t))


def test_indexes_used_the_longest_ago_go_first_and_foreign_things_stay(sets, tmp_path, monkeypatch):
    root = tmp_path / "cache"
    built = [SourceIndex([d], cache_root=root) for d in sets[:3]]
    for ix in built:
        ix.arrays()
    one = sum(f.stat().st_size for f in built[0]._cache_dir.iterdir())
    for ix, age in zip(built, (300, 100, 200)):  # set0 used the longest ago, then set2, then set1
        _age(ix._cache_dir, age)
    mapped = built[0].arrays()["offset"]  # memory-mapped by this process before its folder goes
    foreign = root / ("f" * 32)  # named like an entry, but holding a file of someone else's
    foreign.mkdir()
    (foreign / "notes.txt").write_text("mine")
    t = time.time() - 10 * index_cache.INCOMPLETE_AFTER_S  # old: only its foreign content protects it
    os.utime(foreign / "notes.txt", (t, t))
    (root / "README").write_text("not a folder")
    (root / "other").mkdir()
    monkeypatch.setenv("DEFM_STREAM_CACHE_BYTES", str(int(2.5 * one)))

    new = SourceIndex([sets[3]], cache_root=root)
    new.arrays()
    names = _entries(root)
    assert built[0]._cache_dir.name not in names and built[2]._cache_dir.name not in names
    assert {built[1]._cache_dir.name, new._cache_dir.name, foreign.name, "README", "other"} <= names
    assert (foreign / "notes.txt").read_text() == "mine"
    assert np.asarray(mapped).sum() > 0  # a removed index stays readable to whoever has it mapped
    again = SourceIndex([sets[0]], cache_root=root)  # a removed index is simply built again
    assert np.array_equal(again.arrays()["offset"], np.asarray(mapped))


def test_a_load_counts_as_a_use(sets, tmp_path, monkeypatch):
    root = tmp_path / "cache"
    a, b = (SourceIndex([d], cache_root=root) for d in sets[:2])
    a.arrays(), b.arrays()
    _age(a._cache_dir, 500)
    _age(b._cache_dir, 100)
    SourceIndex([sets[0]], cache_root=root).arrays()  # loads a: now a is the most recent
    one = sum(f.stat().st_size for f in a._cache_dir.iterdir())
    monkeypatch.setenv("DEFM_STREAM_CACHE_BYTES", str(int(2.5 * one)))
    SourceIndex([sets[2]], cache_root=root).arrays()
    names = _entries(root)
    assert a._cache_dir.name in names and b._cache_dir.name not in names


def test_the_index_being_written_stays_even_over_budget_and_a_write_in_progress_is_left(sets, tmp_path,
                                                                                          monkeypatch):
    root = tmp_path / "cache"
    old = SourceIndex([sets[0]], cache_root=root)
    old.arrays()
    in_progress = root / ("a" * 32)  # another process's write: arrays, no marker yet
    in_progress.mkdir()
    np.save(in_progress / "file.npy", np.zeros(3, np.int32))
    monkeypatch.setenv("DEFM_STREAM_CACHE_BYTES", "1")
    new = SourceIndex([sets[1]], cache_root=root)
    new.arrays()
    assert _entries(root) == {new._cache_dir.name, in_progress.name}
    t = time.time() - 2 * index_cache.INCOMPLETE_AFTER_S  # a crash's leftovers: removed
    os.utime(in_progress / "file.npy", (t, t))
    SourceIndex([sets[2]], cache_root=root).arrays()
    assert in_progress.name not in _entries(root)


def _build_logged(log: Path, original):
    def build(self):
        with open(log, "a") as f:
            f.write(f"{os.getpid()}\n")
        time.sleep(0.3)  # long enough for the others to find the cache empty
        return original(self)
    return build


def _arrays_in_a_process(args: tuple[str, str]) -> list[int]:
    d, root = args
    return SourceIndex([d], cache_root=Path(root)).arrays()["offset"].tolist()


def test_ranks_that_find_the_cache_empty_build_the_index_once(sets, tmp_path, monkeypatch):
    """Three processes ask for one source's index at once: the first builds it under the cache's lock, the others
    wait and map what it wrote."""
    import multiprocessing as mp

    log = tmp_path / "builds.txt"
    monkeypatch.setattr(SourceIndex, "_build", _build_logged(log, SourceIndex._build))
    root = tmp_path / "cache"
    with mp.get_context("fork").Pool(3) as pool:
        got = pool.map(_arrays_in_a_process, [(str(sets[0]), str(root))] * 3)
    assert len(log.read_text().split()) == 1
    assert got[0] == got[1] == got[2] == SourceIndex([sets[0]], cache_root=False).arrays()["offset"].tolist()
    folder, = [p for p in root.iterdir() if p.is_dir()]
    assert (folder / index_cache.COMPLETE).exists() and (folder / index_cache.LOCK).exists()


def _many_sources(tmp_path: Path, n: int) -> dict:
    base = make_set(tmp_path / "base", "base", [2])
    sources = []
    for i in range(n):
        d = tmp_path / f"s{i:03d}"
        shutil.copytree(base, d)
        t = 1_700_000_000_000_000_000 + i * 1_000_003  # an index time of its own: a cache entry of its own
        os.utime(d / "index.parquet", ns=(t, t))  # (copies within one clock tick would share one)
        sources.append({"name": f"src{i:03d}", "path": str(d), "weight": 1})
    return {"seed": 3, "epoch_samples": 40, "sources": sources}


def _keys(stream: MixtureStream) -> list[tuple[str, str]]:
    return [(s["source"], s["key"]) for s in stream]


def test_a_mixture_of_many_sources_builds_each_index_when_first_drawn(tmp_path, monkeypatch):
    """Beyond EAGER_INDEX_SOURCES a cold open builds no index; the stream then builds (and caches) only the
    sources it draws from, and yields what an open that built every index yields."""
    n = dataset.EAGER_INDEX_SOURCES + 6
    mix = _many_sources(tmp_path, n)
    built: list[str] = []
    original = SourceIndex._build
    monkeypatch.setattr(SourceIndex, "_build", lambda self: built.append(str(self.set_dirs[0])) or original(self))
    lazy = MixtureStream(mix, index_cache=tmp_path / "lazy")
    assert built == []
    got = _keys(lazy)
    drawn = {src for src, _ in got}  # 40 draws from 70 sources of equal weight
    assert len(built) == len(set(built)) == len(drawn) < n
    assert len([p for p in (tmp_path / "lazy").iterdir() if p.is_dir()]) == len(drawn)
    monkeypatch.setattr(dataset, "EAGER_INDEX_SOURCES", n)
    assert _keys(MixtureStream(mix, index_cache=tmp_path / "eager")) == got
    monkeypatch.setattr(dataset, "EAGER_INDEX_SOURCES", 0)  # two loader workers build what they draw, into one cache
    workers = MixtureStream(mix, index_cache=tmp_path / "workers").loader(batch_size=4, num_workers=2,
                                                                         collate_fn=list)
    assert [(s["source"], s["key"]) for b in workers for s in b] == got
    assert len([p for p in (tmp_path / "workers").iterdir() if p.is_dir()]) == len(drawn)


def test_an_index_that_disagrees_with_its_manifest_is_an_error_naming_its_set_when_drawn(tmp_path):
    n = dataset.EAGER_INDEX_SOURCES + 1
    mix = _many_sources(tmp_path, n)
    for s in mix["sources"]:
        m = json.loads((Path(s["path"]) / "manifest.json").read_text())
        m["shards"][0]["num_samples"] += 1  # the manifest claims a sample the index does not have
        m["num_samples"] += 1
        (Path(s["path"]) / "manifest.json").write_text(json.dumps(m))
    stream = MixtureStream(mix, index_cache=tmp_path / "cache")  # opens: nothing built yet
    with pytest.raises(StreamIndexError, match=r"s\d{3}: the index has 2 rows, the manifest 3 samples"):
        next(iter(stream))
